"""--compile: each update step's passes, losses and gradients are one torch.compile graph that never recompiles after
the first updates and never breaks, for mode strings whose Critic-I and Critic-II differ too, and the compiled steps
give the eager numbers. Dynamo's guards and graph breaks do not depend on the backend, so no test runs inductor: MA-BN's
modes compile with backend="aot_eager" (AOTAutograd's functionalization, which inductor compiles), the others with
dynamo alone (backend="eager"); a graph costs one to three seconds of tracing. --cudagraphs needs CUDA: here its
refusals, and the benchmark's CPU version of it (CudaGraphModule passes through without CUDA)."""

import copy
import dataclasses
import functools
import os
import sys
from types import SimpleNamespace

import gymnasium as gym
import pytest
import torch
from conftest import ROOT, load_script
from torch._dynamo.eval_frame import _debug_get_cache_entry_list
from torch._dynamo.utils import counters

SPACES = SimpleNamespace(observation_space=gym.spaces.Box(-1, 1, (3,)), action_space=gym.spaces.Box(-1, 1, (2,)))
B = 8
# (actor modes, critic modes): MA-BN, all T, Critic-I E with Critic-II T, Critic-I T with Critic-II E. Each costs a
# few seconds of tracing per script: SAC runs all four, DDPG and CrossQ the two whose Critic-I and Critic-II differ.
# MABN_ALL_COMPILE_TESTS=1 runs all four everywhere. DrQ-v2's and SD-SAC's tests always run (10-15 s each).
MODES = [("TT", "ETT"), ("TE", "TTT"), ("ET", "EET"), ("EE", "TEE")]
ALL = os.environ.get("MABN_ALL_COMPILE_TESTS") == "1"
CASES = [
    (name, *modes)
    for name in ("ddpg", "sac", "crossq")
    for modes in MODES
    if ALL or name == "sac" or modes[1] in ("ETT", "TEE")
]
STEPS = 12


@pytest.fixture
def float64():
    """Compiled steps compute batch norm's statistics with other ops than eager (plain ops that inductor fuses, where
    eager calls the group-norm kernel), so they round differently. In float32 Adam turns that into weight differences
    of about lr (see assert_same_run), 1e-4 in the losses after a dozen updates; in float64 the rounding (1e-17) is far
    below Adam's eps, and compiled and eager agree at the default tolerance."""
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(torch.float32)


def assert_same_run(expected: list[dict], got: list[dict], nets_expected, nets_got) -> None:
    """Compiled and eager agree on every update's metrics and on the final weights. The pixel scripts turn frames into
    float32 themselves, so their tests stay in float32 and train with SGD: Adam's first steps move a weight by about
    lr whatever its gradient's size, and a bias before a T-mode BN has a zero gradient up to rounding, so under Adam
    the rounding of compiled and eager (1e-9) became weight differences of 1e-3."""
    for e, c in zip(expected, got, strict=True):
        torch.testing.assert_close(c, e)
    for e, c in zip(nets_expected, nets_got, strict=True):
        torch.testing.assert_close(c.state_dict(), e.state_dict())


@functools.cache
def script(name: str):
    m = load_script(f"{name}_mabn.py")
    sys.modules[m.__name__] = m  # dynamo resolves the functions' globals through sys.modules
    return m


def batch(m, g: torch.Generator, n: int = B):
    return m.Batch(
        torch.randn(n, 3, generator=g),
        torch.rand(n, 2, generator=g) * 2 - 1,
        torch.randn(n, generator=g),
        torch.randn(n, 3, generator=g),
        (torch.rand(n, generator=g) < 0.2).float(),
    )


def agent(name: str, actor_modes: str, critic_modes: str, **flags):
    """The networks, optimizers and update steps of one script, built as its main builds them (tiny sizes)."""
    m = script(name)
    hidden = {"critic_width": 8} if name == "crossq" else {"critic_hidden": (8,)}
    args = m.Args(
        env_id="Pendulum-v1",
        actor_hidden=(8,),
        batch_size=B,
        actor_modes=actor_modes,
        critic_modes=critic_modes,
        **hidden | flags,
    )
    torch.manual_seed(0)
    actor = m.Actor(SPACES, args.actor_hidden, m.norm_config(args, args.actor_norm))
    if name == "crossq":
        qf = m.TwinCritic(SPACES, args.critic_width, m.norm_config(args, args.critic_norm))
    else:
        qf = (m.Critic if name == "ddpg" else m.TwinCritic)(
            SPACES, args.critic_hidden, m.norm_config(args, args.critic_norm)
        )
    a = SimpleNamespace(m=m, args=args, actor=actor, qf=qf, q_opt=m.make_optimizer(qf.parameters(), args, 1e-3))
    a.actor_opt = m.make_optimizer(actor.parameters(), args, 1e-3)
    if name == "ddpg":
        a.actor_target, a.qf_target = (
            m.copy.deepcopy(actor).requires_grad_(False),
            m.copy.deepcopy(qf).requires_grad_(False),
        )
    else:
        if name == "sac":
            a.qf_target = m.copy.deepcopy(qf).requires_grad_(False)
        a.log_alpha = torch.zeros((), requires_grad=True)
        a.alpha = a.log_alpha.detach().exp()
        a.alpha_opt = torch.optim.Adam([a.log_alpha], lr=1e-3)
    return a


def ddpg_steps(a, compiled: bool, backend: str = "inductor") -> tuple:
    """ddpg_mabn.py's update_critic(data) and update_actor(data, buffer_x), eager or compiled, as its main builds them."""
    m = a.m
    nets, optimizers = m.Nets(a.actor, a.actor_target, a.qf, a.qf_target), m.Optimizers(a.actor_opt, a.q_opt)
    return m.update_steps(nets, optimizers, dataclasses.replace(a.args, compile=compiled), backend)


def sac_steps(a, compiled: bool, backend: str = "inductor") -> tuple:
    """sac_mabn.py's update_critic(data) and update_actor(data, buffer_x), eager or compiled, as its main builds them."""
    m = a.m
    temperature = m.Temperature(a.log_alpha, a.alpha, -2.0)
    nets, optimizers = m.Nets(a.actor, a.qf, a.qf_target), m.Optimizers(a.actor_opt, a.q_opt, a.alpha_opt)
    return m.update_steps(nets, optimizers, temperature, dataclasses.replace(a.args, compile=compiled), backend)


def crossq_steps(a, compiled: bool, backend: str = "inductor") -> tuple:
    """crossq_mabn.py's update_critic(data) and update_actor(data, buffer_x), eager or compiled, as its main builds them."""
    m = a.m
    temperature = m.Temperature(a.log_alpha, a.alpha, -2.0)
    nets, optimizers = m.Nets(a.actor, a.qf), m.Optimizers(a.actor_opt, a.q_opt, a.alpha_opt)
    return m.update_steps(nets, optimizers, temperature, dataclasses.replace(a.args, compile=compiled), backend)


def warmup_steps(a) -> int:
    """Steps until each update step has run twice: BatchRenorm's warm-up count is a constant in the first graph and an
    integer input from the second on (dynamo's automatic dynamic), a recompile within the first updates."""
    return 2 * (a.args.policy_delay if a.m.__name__ == "crossq_mabn" else a.args.policy_frequency)


def train(name: str, a, passes: tuple, steps: range, g: torch.Generator, after_warmup=None) -> list[dict]:
    """The training loop's update schedule: acting (actor in E), the critic step, the actor steps, the target update,
    and after the warm-up an evaluation (every network in E). passes: the steps' passes (for sac_mabn.py, crossq_mabn.py
    and ddpg_mabn.py their steps, update_critic and update_actor)."""
    m, args, out = a.m, a.args, []
    for step in steps:
        m.set_mode(a.actor, "E")
        data = batch(m, g)
        if name == "ddpg":
            update_critic, update_actor = passes
            metrics = update_critic(data)
            if step % args.policy_frequency == 0:
                metrics |= update_actor(data, None)
                m.update_target(a.actor, a.actor_target, args.tau, args.target_norm_stats)
                m.update_target(a.qf, a.qf_target, args.tau, args.target_norm_stats)
        elif name == "sac":
            update_critic, update_actor = passes
            metrics = update_critic(data)
            if step % args.policy_frequency == 0:
                for _ in range(args.policy_frequency):
                    metrics |= update_actor(data, None)
            m.update_target(a.qf, a.qf_target, args.tau, args.target_norm_stats)
        else:
            update_critic, update_actor = passes
            metrics = update_critic(data)
            if step % args.policy_delay == 0:
                metrics |= update_actor(data, None)
        out.append({k: v.detach().clone() for k, v in metrics.items()})
        if step == steps[0] + warmup_steps(a) - 1 and after_warmup:
            after_warmup()
        if step == steps[0] + warmup_steps(a) + 1:  # an evaluation: acting in E, and the Q bias as Critic-I computes it
            with torch.no_grad():
                m.set_mode(a.actor, "E")
                a.actor(data.obs)
                if args.critic_modes[0] == "E":
                    a.qf.critic_i_q(data.obs, data.actions, "E")
    return out


@pytest.mark.parametrize("name, actor_modes, critic_modes", CASES)
@pytest.mark.usefixtures("float64")
def test_compiled_steps_never_recompile_nor_break_and_give_the_eager_numbers(name, actor_modes, critic_modes):
    # bugs caught: a set_mode that dynamo cannot trace (a graph break per pass), a step whose compiled graph depends on
    # what the previous step or an evaluation left behind (a recompile whenever they differ), an optimizer step inside
    # the graph (graph breaks), a backward left out of the graph, compiled steps that compute something else than eager
    # brn: test_batch_renorm_recompiles_once
    norms = {"actor_norm": "bn", "critic_norm": "bn"} if name == "crossq" else {}
    eager, compiled = agent(name, actor_modes, critic_modes, **norms), agent(name, actor_modes, critic_modes, **norms)
    # aot_eager (AOTAutograd's functionalization, what inductor compiles) for MA-BN's modes; dynamo alone for the others
    backend = "aot_eager" if critic_modes == "ETT" else "eager"
    torch._dynamo.reset()
    counters.clear()
    if name == "sac":
        passes, eager_passes = sac_steps(compiled, True, backend), sac_steps(eager, False)
    elif name == "crossq":
        passes, eager_passes = crossq_steps(compiled, True, backend), crossq_steps(eager, False)
    else:
        passes, eager_passes = ddpg_steps(compiled, True, backend), ddpg_steps(eager, False)
    warm = {}
    torch.manual_seed(1)
    expected = train(name, eager, eager_passes, range(STEPS), torch.Generator().manual_seed(2))
    torch.manual_seed(1)
    got = train(
        name, compiled, passes, range(STEPS), torch.Generator().manual_seed(2), lambda: warm.update(counters["stats"])
    )

    assert not counters["graph_break"], dict(counters["graph_break"])
    # bug caught: update_steps ignoring --compile (the eager steps run and nothing compiled is checked)
    assert warm["unique_graphs"] >= 2, "a graph per update step"
    assert counters["stats"]["unique_graphs"] == warm["unique_graphs"], "a recompile after the first updates"
    for e, c in zip(expected, got, strict=True):
        torch.testing.assert_close(c, e)
    for net in ("actor", "qf"):
        torch.testing.assert_close(getattr(compiled, net).state_dict(), getattr(eager, net).state_dict())


@pytest.mark.parametrize("count", ["forwards", "updates"])
def test_batch_renorm_recompiles_once_when_its_warmup_ends(count):
    # bugs caught: BatchRenorm's host-side warm-up count read as a constant (a recompile at every step until dynamo
    # gives up and runs eagerly), whether its forward advances it or count_warmup does outside the graph (CrossQ's
    # updates); the warm-up switch missed by the compiled graph (plain BN forever), or not recorded in `renormalized`
    m = script("crossq")
    torch.manual_seed(0)
    net = m.MLP(3, (8,), 1, m.NormConfig("brn", brn_warmup_steps=3, brn_count=count), members=2)
    reference = copy.deepcopy(net)

    def passes(net, x):
        m.set_mode(net, "T")
        y = net(x)
        y.square().sum().backward(inputs=list(net.parameters()))
        return y.detach()

    torch._dynamo.reset()
    counters.clear()
    compiled, graphs = m.compile_gradients(passes, backend="eager"), []
    for step in range(8):
        x = torch.randn(B, 3) + step
        torch.testing.assert_close(compiled(net, x), passes(reference, x))
        if count == "updates":
            m.count_warmup(net)
            m.count_warmup(reference)
        graphs.append(counters["stats"]["unique_graphs"])
    # a constant count at the first call, an integer input from the second, the switch at the fourth (count 3)
    assert graphs == [1, 2, 2, 3, 3, 3, 3, 3], graphs
    torch.testing.assert_close(net.state_dict(), reference.state_dict())
    # the compiled passes record their branch as eager ones do (the Q bias of a T Critic-I reads it)
    layers = [layer for layer in net.modules() if isinstance(layer, m.BatchRenorm)]
    assert layers and all(layer.renormalized for layer in layers)


def test_main_compiles_each_step_once(tmp_path, monkeypatch):
    # bugs caught: --compile ignored by main (the eager steps run), a step compiled per call, acting, evaluation or
    # logging in the training loop leaving the networks in a state that makes a later update recompile
    m = script("sac")
    monkeypatch.chdir(tmp_path)
    compiled = []
    real = m.compile_gradients
    monkeypatch.setattr(
        m,
        "compile_gradients",
        lambda gradients, backend: compiled.append(gradients.__name__) or real(gradients, "eager"),
    )
    sizes = {"actor_hidden": (8,), "critic_hidden": (8,), "batch_size": B}
    args = m.Args(
        env_id="Pendulum-v1",
        compile=True,
        total_timesteps=70,
        learning_starts=20,
        eval_freq=30,
        eval_episodes=1,
        log_freq=10,
        checkpoint_freq=0,
        **sizes,
    )
    torch._dynamo.reset()
    counters.clear()
    first = m.main(args)
    graphs = counters["stats"]["unique_graphs"]
    second = m.main(args)  # new networks: the first run's graphs serve them, nothing compiles again
    assert compiled == ["critic_gradients", "actor_gradients"] * 2
    assert first["status"] == second["status"] == "completed"
    assert 2 <= graphs <= 4 and counters["stats"]["unique_graphs"] == graphs, (graphs, counters["stats"])
    assert not counters["graph_break"]


@pytest.mark.parametrize("name", ["ddpg", "sac", "crossq"])
def test_cudagraphs_needs_compile_and_a_cuda_device(name, tmp_path, monkeypatch):
    # bugs caught: --cudagraphs accepted without --compile, or on a machine without CUDA (a crash deep in tensordict)
    m = script(name)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(m.ConfigError, match="give --compile too"):
        m.main(m.Args(env_id="Pendulum-v1", cudagraphs=True, total_timesteps=100, learning_starts=10))
    monkeypatch.setattr(m.torch.cuda, "is_available", lambda: False)
    with pytest.raises(m.ConfigError, match="needs a CUDA device"):
        m.main(m.Args(env_id="Pendulum-v1", compile=True, cudagraphs=True, total_timesteps=100, learning_starts=10))
    assert not (tmp_path / "runs").exists()


def frames(shape: tuple[int, ...], g: torch.Generator) -> torch.Tensor:
    return torch.randint(0, 256, (B, *shape), dtype=torch.uint8, generator=g)


def test_drqv2_update_compiles_once_and_gives_the_eager_numbers():
    # bugs caught: DrQ-v2's exploration std (a new float every step) read as a constant (a recompile per step), the
    # encoder's pass or a step's passes breaking the graph, compiled passes that compute something else than eager,
    # update_steps leaving a pass eager under --compile
    m = script("drqv2")
    obs_shape, act_dim = (9, 16, 16), 2
    args = m.Args(
        batch_size=B,
        feature_dim=6,
        actor_hidden=(8,),
        critic_hidden=(8,),
        env_id="cartpole_swingup",
        critic_modes="ETT",
    )
    runs, warm = {}, {}
    torch._dynamo.reset()
    counters.clear()
    for kind in ("eager", "compiled"):
        torch.manual_seed(0)
        nets = m.make_nets(obs_shape, act_dim, args, torch.device("cpu"))
        optimizers = m.Optimizers(
            *(torch.optim.SGD(getattr(nets, k).parameters(), lr=1e-2) for k in m.Optimizers._fields)
        )
        compiled = dataclasses.replace(args, compile=kind == "compiled")
        update_critic, update_actor = m.update_steps(nets, optimizers, compiled, backend="aot_eager")
        g, out = torch.Generator().manual_seed(1), []
        torch.manual_seed(2)
        for step in range(6):
            data = m.Batch(
                frames(obs_shape, g),
                torch.rand(B, act_dim, generator=g) * 2 - 1,
                torch.rand(B, generator=g),
                torch.full((B,), 0.97),
                frames(obs_shape, g),
            )
            m.set_mode(nets.actor, "E")  # acting
            std = 1.0 - 0.1 * step
            h, metrics = update_critic(data, std)
            out.append(metrics | update_actor(h, data, None, std))
            m.update_target(nets.critic, nets.critic_target, args.tau, args.target_norm_stats)
            if step == 1:
                warm.update(counters["stats"])
        runs[kind] = (out, nets)
    assert not counters["graph_break"], dict(counters["graph_break"])
    for f in (m.encode, m.critic_loss, m.actor_loss):  # each compiled by update_steps under --compile
        assert _debug_get_cache_entry_list(f.__code__), f"{f.__name__} ran eagerly"
    assert counters["stats"]["unique_graphs"] == warm["unique_graphs"], "a recompile after the first updates"
    assert_same_run(runs["eager"][0], runs["compiled"][0], runs["eager"][1], runs["compiled"][1])


def test_sdsac_steps_compile_once_and_give_the_eager_numbers():
    # bugs caught: the shared encoder's passes or the categorical policy breaking the graph, a backward that misses the
    # encoder (trained by the critic loss only), compiled passes that compute something else than eager, --compile
    # ignored by update_steps
    m = script("sdsac")
    obs_shape, n_actions = (4, 36, 36), 3
    args = m.Args(
        batch_size=B, actor_hidden=(8,), critic_hidden=(8,), env_id="ALE/Pong-v5", critic_modes="ETT", autotune=True
    )
    runs, warm = {}, {}
    torch._dynamo.reset()
    counters.clear()
    for kind in ("eager", "compiled"):
        torch.manual_seed(0)
        encoder = m.Encoder(obs_shape)
        actor = m.Actor(encoder.out_dim, n_actions, args.actor_hidden, m.norm_config(args, args.actor_norm))
        qf = m.TwinCritic(encoder.out_dim, n_actions, args.critic_hidden, m.norm_config(args, args.critic_norm))
        encoder_target, qf_target = (
            copy.deepcopy(encoder).requires_grad_(False),
            copy.deepcopy(qf).requires_grad_(False),
        )
        q_opt, actor_opt = (
            torch.optim.SGD([*encoder.parameters(), *qf.parameters()], lr=1e-2),
            torch.optim.SGD(actor.parameters(), lr=1e-2),
        )
        log_alpha = torch.tensor(-1.0, requires_grad=True)
        alpha, alpha_opt = log_alpha.detach().exp(), torch.optim.Adam([log_alpha], lr=1e-3)
        nets, optimizers = (
            m.Nets(encoder, actor, qf, encoder_target, qf_target),
            m.Optimizers(actor_opt, q_opt, alpha_opt),
        )
        temperature = m.Temperature(log_alpha, alpha, 0.5)
        steps_args = dataclasses.replace(args, compile=kind == "compiled")
        update_critic, update_actor = m.update_steps(nets, optimizers, temperature, steps_args, backend="aot_eager")
        g, out = torch.Generator().manual_seed(1), []
        for step in range(6):
            data = m.Batch(
                frames(obs_shape, g),
                torch.randint(0, n_actions, (B,), generator=g),
                torch.randn(B, generator=g),
                frames(obs_shape, g),
                torch.rand(B, generator=g),
                torch.rand(B, generator=g),
            )
            m.set_mode(actor, "E")  # acting
            metrics = update_critic(data)
            metrics |= update_actor(data, None)
            m.update_target(encoder, encoder_target, args.tau, args.target_norm_stats)
            m.update_target(qf, qf_target, args.tau, args.target_norm_stats)
            out.append(metrics)
            if step == 1:
                warm.update(counters["stats"])
        runs[kind] = (out, (encoder, actor, qf))
    assert not counters["graph_break"], dict(counters["graph_break"])
    assert warm["unique_graphs"] >= 2, "a step not compiled"
    assert counters["stats"]["unique_graphs"] == warm["unique_graphs"], "a recompile after the first updates"
    assert_same_run(runs["eager"][0], runs["compiled"][0], runs["eager"][1], runs["compiled"][1])


def test_gpu_speed_says_it_has_no_gpu_and_runs_a_tiny_cpu_version(capsys):
    # bugs caught: the GPU benchmark failing (instead of saying so) on a machine without CUDA, or broken on
    # the paths a CPU can run: the scripts' update wiring, the compiled passes, CudaGraphModule's wrapping
    # (which passes through here)
    sys.path.insert(0, str(ROOT / "benchmark"))
    import gpu_speed

    if not torch.cuda.is_available():
        assert gpu_speed.main([]) == 0
        assert "no CUDA device" in capsys.readouterr().out
    assert gpu_speed.main(["--device", "cpu", "--smoke", "--scripts", "sac", "--variants", "eager", "graphed"]) == 0
    table = capsys.readouterr().out.splitlines()
    assert [line.split()[:2] for line in table[-2:]] == [["sac", "eager"], ["sac", "graphed"]], table


@pytest.mark.parametrize("name", ["ddpg", "sac", "crossq", "drqv2", "sdsac"])
def test_a_run_may_resume_with_compile_switched_on(name, monkeypatch):
    # bug caught: --compile (or --cudagraphs) left out of RESUMABLE_FLAGS, so a run started eager could not be resumed
    # compiled on a faster machine (the same math; only the float rounding differs, as with --cuda)
    m = script(name)
    saved = m.asdict(m.Args())
    monkeypatch.setattr(
        m, "read_checkpoint", lambda path: {"config": saved, "path": path, "objects": {"buffer": None}, "step": 10}
    )
    switched = {"compile": True} | ({"cudagraphs": True} if "cudagraphs" in saved else {})
    args, _ = m.resume_args(m.Args(resume="step_10.pt", **switched))
    assert all(getattr(args, k) is True for k in switched)
    with pytest.raises(m.ConfigError, match="--gamma changed"):
        m.resume_args(m.Args(resume="step_10.pt", gamma=0.5))
