"""Where MA-BN's time goes in sac_mabn.py's update, without the environment: no norm vs MA-BN (actor TT, critic ETT).

    python benchmark/norm_cost.py                 # ms per update step, minimum over interleaved rounds, one thread
    python benchmark/norm_cost.py --threads 2
    python benchmark/norm_cost.py --profile       # the ops whose self CPU time differs most, per update step
    python benchmark/norm_cost.py --relu          # threshold_backward on the tensors it gets in the update, timed alone
    python benchmark/norm_cost.py --stand-ins     # also two changed norms: the cheapest one (a floor) and E folded
    python benchmark/norm_cost.py --compile       # every configuration under torch.compile (a minute of compiling)
    python benchmark/norm_cost.py --ops           # ops dispatched per update step; a small op's time after a norm

The update is CleanRL's SAC at Hopper-v4's sizes (11 observations, 3 actions, batch 256, 256-wide layers, twin
critics, a policy update every second step) on a replay buffer of random transitions. Each of --rounds rounds runs
every configuration for 20 steps in turn, so that another job on the machine slows both alike; the table gives the
minimum and the median over the rounds.

--stand-ins adds two configurations that are not MA-BN, to bound what any change to its norm layers can gain:
"one multiply" replaces each norm layer by a learned per-feature scale (x * w: one elementwise pass forward, the
cheapest layer with a norm's place and shape in the graph, so its cost over no norm is a floor for any norm run as
separate eager ops), and "E folded" is MA-BN with each batch norm that runs in E (Critic-I's) folded into the linear
layer before it (W' = s W, b' = s b + t with s = weight / sqrt(running_var + eps), t = bias - running_mean s), which
removes the E-mode norm's forward and backward passes altogether (other rounding: not a candidate for the scripts
without recording the golden runs again).
"""

import argparse
import copy
import importlib.util
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils._python_dispatch import TorchDispatchMode

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = {"none": "none", "MA-BN": "bn"}  # the actor's and the critic's norm; the modes are the defaults
STAND_INS = {"one multiply": "bn", "E folded": "bn"}  # --stand-ins: MA-BN's modes, its norm layers changed


class Space:
    def __init__(self, n: int):
        self.shape, self.high = (n,), np.ones(n, np.float32)
        self.low = -self.high


class HopperSizes:
    observation_space, action_space = Space(11), Space(3)


class Scale(torch.nn.Module):
    """--stand-ins' "one multiply": a learned per-feature scale where a norm layer was."""

    def __init__(self, members: int, features: int):
        super().__init__()
        self.weight = torch.nn.Parameter(torch.ones(members, features, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.weight


def folded_forward(m):
    """--stand-ins' "E folded": sac_mabn.MLP.forward with each E-mode batch norm folded into the linear layer before
    it (after-linear placement); T-mode layers run as in the script."""

    def forward(mlp, x: torch.Tensor) -> torch.Tensor:
        h, layers = x.T.unsqueeze(0).expand(mlp.members, -1, -1), list(mlp.net)
        i = 0
        while i < len(layers):
            layer, after = layers[i], layers[i + 1] if i + 1 < len(layers) else None
            if isinstance(layer, m.EnsembleLinear) and isinstance(after, m.MemberBatchNorm) and not after.training:
                s = (after.weight * (after.running_var + after.eps).rsqrt()).view(mlp.members, -1, 1)
                t = after.bias.view_as(s) - after.running_mean.view_as(s) * s
                h, i = torch.baddbmm(torch.addcmul(t, layer.bias, s), layer.weight * s, h), i + 2
            else:
                h, i = layer(h), i + 1
        return h.transpose(1, 2)

    return forward


def update_step(norm: str, variant: str = "", compile: bool = False):
    """One of sac_mabn.py's update steps (critic, then every second step two actor updates, then the target); with
    variant one of STAND_INS, the norm layers changed as --stand-ins says."""
    spec = importlib.util.spec_from_file_location("sac_mabn", ROOT / "sac_mabn.py")
    m = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(m)
    if variant == "one multiply":
        m.make_norm = lambda cfg, members, features: Scale(members, features)
    elif variant == "E folded":
        m.MLP.forward = folded_forward(m)
    args = m.Args(env_id="Hopper-v4", cuda=False, actor_norm=norm, critic_norm=norm, compile=compile)
    env = HopperSizes()
    actor = m.Actor(
        env, args.actor_hidden, m.norm_config(args, norm), args.log_std_bounds, args.log_std_clip, args.log_prob
    )
    qf = m.TwinCritic(env, args.critic_hidden, m.norm_config(args, norm))
    qf_target = copy.deepcopy(qf).requires_grad_(False)
    log_alpha = torch.tensor(0.0, requires_grad=True)
    temperature = m.Temperature(log_alpha, log_alpha.detach().exp(), target_entropy=-3.0)
    optimizers = m.Optimizers(
        m.make_optimizer(actor.parameters(), args, args.policy_lr),
        m.make_optimizer(qf.parameters(), args, args.q_lr),
        torch.optim.Adam([log_alpha], lr=args.q_lr),
    )
    rb = m.ReplayBuffer(10_000, 11, 3, torch.device("cpu"))
    rng = np.random.default_rng(0)
    for _ in range(5000):
        obs, next_obs = rng.standard_normal(11).astype(np.float32), rng.standard_normal(11).astype(np.float32)
        rb.add(obs, rng.uniform(-1, 1, 3).astype(np.float32), 1.0, next_obs, False)
    update_critic, update_actor = m.update_steps(m.Nets(actor, qf, qf_target), optimizers, temperature, args)

    def step(i: int) -> None:
        data = rb.sample(args.batch_size)
        update_critic(data)
        if i % args.policy_frequency == 0:
            for _ in range(args.policy_frequency):
                update_actor(data, None)
        m.update_target(qf, qf_target, args.tau, args.target_norm_stats)

    return step


def timings(steps: dict, rounds: int) -> dict[str, list[float]]:
    times = {name: [] for name in steps}
    for _ in range(rounds):
        for name, step in steps.items():
            for i in range(4):
                step(i)
            start = time.perf_counter()
            for i in range(20):
                step(i)
            times[name].append((time.perf_counter() - start) / 20 * 1e3)
    return times


def profile(steps: dict, rows: int) -> None:
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile

    per_step = {}
    for name, step in steps.items():
        with torch_profile(activities=[ProfilerActivity.CPU]) as prof:
            for i in range(40):
                step(i)
        per_step[name] = {e.key: e.self_cpu_time_total / 40 / 1e3 for e in prof.key_averages()}
    a, b = per_step["none"], per_step["MA-BN"]
    print(f"{'op (self CPU ms per update step)':60s}    none   MA-BN    diff")
    for key in sorted(set(a) | set(b), key=lambda k: a.get(k, 0) - b.get(k, 0))[:rows]:
        print(f"{key[:60]:60s} {a.get(key, 0):7.3f} {b.get(key, 0):7.3f} {b.get(key, 0) - a.get(key, 0):+7.3f}")


class Capture(TorchDispatchMode):
    """The arguments of every threshold_backward (ReLU's backward) an update calls."""

    def __init__(self):
        super().__init__()
        self.calls = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func is torch.ops.aten.threshold_backward.default:
            self.calls.append(args)
        return func(*args, **(kwargs or {}))


class CountOps(TorchDispatchMode):
    """The number of ATen ops dispatched inside `with` (forward and backward kernels, views included)."""

    def __init__(self):
        super().__init__()
        self.n = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.n += 1
        return func(*args, **(kwargs or {}))


def per_call_us(f, calls: int = 300) -> float:
    """f's time per call in microseconds: the best of 5 runs of `calls` calls, after 20 to warm up."""
    for _ in range(20):
        f()
    best = float("inf")
    for _ in range(5):
        start = time.perf_counter()
        for _ in range(calls):
            f()
        best = min(best, (time.perf_counter() - start) / calls * 1e6)
    return best


def ops(steps: dict) -> None:
    """The ops each configuration dispatches per update step (a critic update and, on average, one actor update), and
    what one layer's pieces cost alone: the group-norm kernel and a multiply on a critic layer's [1, 512, 256]
    activations, six small ops on 512 statistics alone and right after the group norm."""
    for name, step in steps.items():
        for i in range(4):  # past the first update's pass table
            step(i)
        count = CountOps()
        with count:
            step(0), step(1)
        print(f"{name}: {count.n / 2:.0f} ATen ops per update step")
    x, w, b = torch.randn(1, 512, 256), torch.ones(512), torch.zeros(512)
    stats = torch.rand(512) + 1

    def group_norm():
        return torch.native_group_norm(x, w, b, 1, 512, 256, 512, 1e-5)

    def small_ops():
        return [stats.add(1) for _ in range(6)]

    norm, alone, after = (
        per_call_us(group_norm),
        per_call_us(small_ops),
        per_call_us(lambda: (group_norm(), small_ops())),
    )
    print(f"group-norm kernel {norm:.0f} us a call, one multiply {per_call_us(lambda: x * w[:, None]):.0f} us")
    print(f"six small ops: {alone:.0f} us alone, {after - norm:.0f} us right after the group norm")


def relu_alone(steps: dict) -> None:
    for name, step in steps.items():
        capture = Capture()
        with capture:
            step(0)
        us = []
        for grad, result, threshold in capture.calls:
            call = per_call_us(lambda: torch.ops.aten.threshold_backward(grad, result, threshold))  # noqa: B023
            us.append(f"{tuple(grad.shape)} contiguous={grad.is_contiguous() and result.is_contiguous()} {call:.0f} us")
        print(f"{name}: threshold_backward timed alone, per call: " + "; ".join(us))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--rounds", type=int, default=12)
    parser.add_argument("--profile", action="store_true")
    parser.add_argument("--relu", action="store_true")
    parser.add_argument("--profile-rows", type=int, default=20)
    parser.add_argument("--stand-ins", action="store_true", help="also the two changed norms of the docstring")
    parser.add_argument("--compile", action="store_true", help="each configuration's update under torch.compile")
    parser.add_argument("--ops", action="store_true", help="ops per update step; small ops alone and after a norm")
    opts = parser.parse_args()
    torch.set_num_threads(opts.threads)
    configs = {name: (norm, "") for name, norm in CONFIGS.items()}
    configs |= {name: (norm, name) for name, norm in STAND_INS.items()} if opts.stand_ins else {}
    steps = {name: update_step(norm, variant, opts.compile) for name, (norm, variant) in configs.items()}
    if opts.compile:  # the first steps compile: keep them out of the rounds
        for step in steps.values():
            for i in range(6):
                step(i)
    if opts.profile:
        return profile(steps, opts.profile_rows)
    if opts.relu:
        return relu_alone(steps)
    if opts.ops:
        return ops(steps)
    times = timings(steps, opts.rounds)
    best = {name: min(t) for name, t in times.items()}
    compiled = ", under torch.compile" if opts.compile else ""
    print(
        f"sac_mabn.py's update alone, Hopper-v4 sizes, {opts.threads} thread(s), {opts.rounds} rounds of 20 steps"
        f"{compiled}; CPU capability {torch.backends.cpu.get_cpu_capability()}"
    )
    for name, t in times.items():
        print(
            f"{name:12s} min {best[name]:6.2f} ms  median {statistics.median(t):6.2f} ms  "
            f"none / this {best['none'] / best[name]:.3f}"
        )


if __name__ == "__main__":
    main()
