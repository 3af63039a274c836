"""Update steps per second of the five scripts on a GPU: eager, --compile and --cudagraphs, in one run, one table.

    python benchmark/gpu_speed.py                          # all five scripts on CUDA (without a GPU it says so, exit 0)
    python benchmark/gpu_speed.py --scripts sac crossq --seconds 20
    python benchmark/gpu_speed.py --device cpu --smoke     # a tiny version on the CPU, for the tests

Each script's update steps are built as its main builds them: its networks at the script's default sizes (the
MLP scripts at Humanoid-v4's observation and action sizes, DrQ-v2 at 84x84 frame stacks and 6 actions, SD-SAC at
Pong's), its optimizers and its update_steps, which for the variants compile the script's gradient functions (--compile)
and tensordict's CudaGraphModule around each whole update step (--cudagraphs, the MLP scripts only: DrQ-v2 and
SD-SAC have no such flag); every script's update_steps makes these choices itself; CrossQ's BatchRenorm past its warm-up
(--brn-warmup-steps 0), as for most of a run.
One "update" is what the training loop does for one environment step after
learning-starts: the critic step, the actor steps that are due, the target update (DrQ-v2 and SD-SAC: one critic
and one actor step). The batches are random tensors already on the device, so replay sampling is left
out. Columns: update SPS after the warm-up; the peak GPU memory of the variant; its warm-up time (the first
--warmup updates, which compile and record) less what as many updates take once warm.
"""

import argparse
import importlib.util
import math
import sys
import time
import warnings
from pathlib import Path
from types import SimpleNamespace

import gymnasium as gym
import torch

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = ("ddpg", "sac", "crossq", "drqv2", "sdsac")
MLP = ("ddpg", "sac", "crossq")
HUMANOID = (376, 17)  # observation and action sizes of Humanoid-v4, the MLP scripts' default environment


def load(name: str):
    """A script as a module, registered in sys.modules (dynamo resolves the compiled functions' globals there)."""
    if f"{name}_mabn" in sys.modules:
        return sys.modules[f"{name}_mabn"]
    spec = importlib.util.spec_from_file_location(f"{name}_mabn", ROOT / f"{name}_mabn.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[module.__name__] = module
    spec.loader.exec_module(module)
    return module


def make_update(
    name: str,
    variant: str,
    device: torch.device,
    smoke: bool = False,
    backend: str = "inductor",
    dims=HUMANOID,
    **flags,
):
    """(update(step, data) -> metrics, batch(generator) -> a random batch on the device) for one script and one variant
    ("eager", "compiled", "graphed"), wired as the script's main wires them; dims: the MLP scripts' observation and
    action sizes; flags: Args fields."""
    m = load(name)
    compiled, graphed = variant in ("compiled", "graphed"), variant == "graphed"
    tiny = {"actor_hidden": (8,), "batch_size": 8}
    if name in MLP:
        tiny |= {"critic_width": 8} if name == "crossq" else {"critic_hidden": (8,)}
    elif name == "drqv2":
        tiny |= {"critic_hidden": (8,), "feature_dim": 6}
    else:
        tiny |= {"critic_hidden": (8,)}
    extra = {"cudagraphs": graphed} if name in MLP else {}
    # BatchRenorm past its warm-up, as for most of a run (and so that --cudagraphs records at once)
    if name == "crossq":
        extra["brn_warmup_steps"] = 0
    args = m.Args(compile=compiled, **extra | (tiny if smoke else {}) | flags)
    capturable = graphed and torch.cuda.is_available()
    b = args.batch_size
    if name in MLP:
        obs_dim, act_dim = (3, 2) if smoke else dims
        spaces = SimpleNamespace(
            observation_space=gym.spaces.Box(-1, 1, (obs_dim,)), action_space=gym.spaces.Box(-1, 1, (act_dim,))
        )

        def batch(g):
            u = lambda *shape: torch.rand(*shape, generator=g, device=device)  # noqa: E731
            return m.Batch(
                u(b, obs_dim) * 2 - 1, u(b, act_dim) * 2 - 1, u(b), u(b, obs_dim) * 2 - 1, (u(b) < 0.01).float()
            )

        actor = m.Actor(spaces, args.actor_hidden, m.norm_config(args, args.actor_norm)).to(device)
        if name == "crossq":
            qf = m.TwinCritic(spaces, args.critic_width, m.norm_config(args, args.critic_norm)).to(device)
        else:
            qf = (m.Critic if name == "ddpg" else m.TwinCritic)(
                spaces, args.critic_hidden, m.norm_config(args, args.critic_norm)
            ).to(device)
        q_lr, policy_lr = (args.learning_rate, args.learning_rate) if name == "ddpg" else (args.q_lr, args.policy_lr)
        q_opt, actor_opt = (
            m.make_optimizer(qf.parameters(), args, q_lr),
            m.make_optimizer(actor.parameters(), args, policy_lr),
        )
        if name == "ddpg":  # update_steps makes the eager / --compile / --cudagraphs choice (in every MLP script)
            actor_target, qf_target = (
                m.copy.deepcopy(actor).requires_grad_(False),
                m.copy.deepcopy(qf).requires_grad_(False),
            )
            nets = m.Nets(actor, actor_target, qf, qf_target)
            critic_step, actor_step = m.update_steps(nets, m.Optimizers(actor_opt, q_opt), args, backend)
        else:
            qf_target = m.copy.deepcopy(qf).requires_grad_(False) if name == "sac" else None
            log_alpha = torch.zeros((), device=device, requires_grad=True)
            alpha = log_alpha.detach().exp()
            alpha_opt = torch.optim.Adam([log_alpha], lr=1e-3, capturable=capturable)
            target_entropy = -float(act_dim)

            nets = m.Nets(actor, qf, qf_target) if name == "sac" else m.Nets(actor, qf)
            optimizers = m.Optimizers(actor_opt, q_opt, alpha_opt)
            critic_step, actor_step = m.update_steps(
                nets, optimizers, m.Temperature(log_alpha, alpha, target_entropy), args, backend
            )
        delay = args.policy_delay if name == "crossq" else args.policy_frequency

        def update(step, data):
            metrics = critic_step(data)
            if step % delay == 0:
                # SAC updates its actor delay times, DDPG and CrossQ once
                for _ in range(delay if name == "sac" else 1):
                    metrics |= actor_step(data, None)
            if name == "ddpg" and step % delay == 0:
                m.update_target(actor, actor_target, args.tau, args.target_norm_stats)
                m.update_target(qf, qf_target, args.tau, args.target_norm_stats)
            if name == "sac" and step % args.target_network_frequency == 0:
                m.update_target(qf, qf_target, args.tau, args.target_norm_stats)
            return metrics

        return update, batch
    if graphed:
        raise ValueError(f"{name}_mabn.py has no --cudagraphs")
    if name == "drqv2":
        obs_shape, act_dim = ((9, 16, 16) if smoke else (9, 84, 84)), 6
        nets = m.make_nets(obs_shape, act_dim, args, device)
        optimizers = m.Optimizers(
            encoder=m.make_optimizer(nets.encoder.parameters(), args, args.q_lr),
            actor=m.make_optimizer(nets.actor.parameters(), args, args.policy_lr),
            critic=m.make_optimizer(nets.critic.parameters(), args, args.q_lr),
        )
        update_critic, update_actor = m.update_steps(nets, optimizers, args, backend)  # its eager / --compile choice

        def batch(g):
            frames = lambda: torch.randint(0, 256, (b, *obs_shape), dtype=torch.uint8, generator=g, device=device)  # noqa: E731
            u = lambda *shape: torch.rand(*shape, generator=g, device=device)  # noqa: E731
            return m.Batch(frames(), u(b, act_dim) * 2 - 1, u(b), torch.full((b,), 0.99**3, device=device), frames())

        def update(step, data):
            h, metrics = update_critic(data, 0.5)
            metrics |= update_actor(h, data, None, 0.5)
            m.update_target(nets.critic, nets.critic_target, args.tau, args.target_norm_stats)
            return metrics

        return update, batch
    obs_shape, n_actions = ((4, 36, 36) if smoke else (4, 84, 84)), 6
    encoder = m.Encoder(obs_shape).to(device)
    actor = m.Actor(encoder.out_dim, n_actions, args.actor_hidden, m.norm_config(args, args.actor_norm)).to(device)
    qf = m.TwinCritic(encoder.out_dim, n_actions, args.critic_hidden, m.norm_config(args, args.critic_norm)).to(device)
    encoder_target, qf_target = (
        m.copy.deepcopy(encoder).requires_grad_(False),
        m.copy.deepcopy(qf).requires_grad_(False),
    )
    q_opt = m.make_optimizer([*encoder.parameters(), *qf.parameters()], args, args.q_lr)
    actor_opt = m.make_optimizer(actor.parameters(), args, args.policy_lr)
    log_alpha = torch.tensor(math.log(args.alpha), device=device, requires_grad=True)
    alpha_opt = torch.optim.Adam([log_alpha], lr=args.alpha_lr) if args.autotune else None
    temperature = m.Temperature(log_alpha, log_alpha.detach().exp(), args.target_entropy_ratio * math.log(n_actions))
    nets, optimizers = m.Nets(encoder, actor, qf, encoder_target, qf_target), m.Optimizers(actor_opt, q_opt, alpha_opt)
    # eager or --compile, its own choice
    critic_step, actor_step = m.update_steps(nets, optimizers, temperature, args, backend)

    def batch(g):
        frames = lambda: torch.randint(0, 256, (b, *obs_shape), dtype=torch.uint8, generator=g, device=device)  # noqa: E731
        u = lambda *shape: torch.rand(*shape, generator=g, device=device)  # noqa: E731
        actions = torch.randint(0, n_actions, (b,), generator=g, device=device)
        return m.Batch(frames(), actions, u(b), frames(), u(b) * 0.97, u(b) * math.log(n_actions))

    def update(step, data):
        metrics = critic_step(data)
        metrics |= actor_step(data, None)
        m.update_target(encoder, encoder_target, args.tau, args.target_norm_stats)
        m.update_target(qf, qf_target, args.tau, args.target_norm_stats)
        return metrics

    return update, batch


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def measure(name: str, variant: str, device: torch.device, opts) -> dict:
    """Warm-up updates (compiling, recording), then updates for --seconds; SPS, peak memory, compile time."""
    torch.manual_seed(0)
    torch._dynamo.reset()  # each variant compiles its own graphs (inductor's on-disk cache may serve the second)
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)
    update, batch = make_update(name, variant, device, opts.smoke, opts.backend)
    g = torch.Generator(device=device).manual_seed(1)
    pool = [batch(g) for _ in range(8)]
    t = time.perf_counter()
    for step in range(opts.warmup):
        update(step, pool[step % len(pool)])
    sync(device)
    warm = time.perf_counter() - t
    done, t = 0, time.perf_counter()
    while True:
        metrics = update(opts.warmup + done, pool[done % len(pool)])
        done += 1
        if done % 16 == 0 or opts.smoke:
            sync(device)
            if time.perf_counter() - t >= opts.seconds:
                break
    elapsed = time.perf_counter() - t
    assert all(math.isfinite(v.item()) for v in metrics.values()), f"{name} {variant}: a non-finite loss"
    sps = done / elapsed
    memory = torch.cuda.max_memory_allocated(device) / 2**20 if device.type == "cuda" else float("nan")
    return {
        "sps": sps,
        "memory_mib": memory,
        "compile_s": max(warm - opts.warmup / sps, 0.0) if variant != "eager" else 0.0,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scripts", nargs="+", default=list(SCRIPTS), choices=SCRIPTS)
    parser.add_argument("--device", default="cuda", choices=("cuda", "cpu"))
    parser.add_argument(
        "--seconds", type=float, default=5.0, help="timed seconds per script and variant, after the warm-up"
    )
    parser.add_argument(
        "--warmup", type=int, default=40, help="updates before the timing (compile and CUDA-graph recording)"
    )
    parser.add_argument(
        "--smoke", action="store_true", help="tiny networks and batches, backend 'eager' (for the tests on a CPU)"
    )
    parser.add_argument("--backend", default=None, help="torch.compile backend (default inductor; eager with --smoke)")
    parser.add_argument(
        "--variants", nargs="+", default=["eager", "compiled", "graphed"], choices=("eager", "compiled", "graphed")
    )
    opts = parser.parse_args(argv)
    opts.backend = opts.backend or ("eager" if opts.smoke else "inductor")
    if opts.smoke:
        opts.seconds, opts.warmup = min(opts.seconds, 0.2), min(opts.warmup, 6)
    if opts.device == "cuda" and not torch.cuda.is_available():
        print("gpu_speed.py: no CUDA device here, nothing measured (--device cpu --smoke runs a tiny CPU version).")
        return 0
    device = torch.device(opts.device)
    warnings.filterwarnings("ignore")  # tensordict's CPU pass-through warning, gymnasium's, dynamo's
    where = (
        torch.cuda.get_device_name(device) if device.type == "cuda" else f"the CPU ({torch.get_num_threads()} threads)"
    )
    rows = []
    for name in opts.scripts:
        for variant in opts.variants:
            if variant == "graphed" and name not in MLP:
                rows.append((name, variant, None))
                continue
            rows.append((name, variant, measure(name, variant, device, opts)))
            print(f"  {name} {variant}: done", file=sys.stderr, flush=True)
    print(
        f"\nupdate steps per second on {where}, torch {torch.__version__}, backend {opts.backend}, {opts.seconds:g} s "
        f"each after {opts.warmup} warm-up updates"
    )
    print(f"{'script':<8}{'variant':<10}{'update SPS':>12}{'vs eager':>10}{'peak MiB':>10}{'compile s':>11}")
    eager = {}
    for name, variant, r in rows:
        if r is None:
            print(f"{name:<8}{variant:<10}{'n/a (the script has no --cudagraphs)':>53}")
            continue
        eager.setdefault(name, r["sps"])  # the first variant measured (eager, unless --variants leaves it out)
        print(
            f"{name:<8}{variant:<10}{r['sps']:12.1f}{r['sps'] / eager[name]:9.2f}x{r['memory_mib']:10.0f}{r['compile_s']:11.1f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
