"""DDPG and SAC: per-step BN modes, norm layers, target sync, refusals, smoke runs, determinism."""

import itertools
import math
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn as nn
from conftest import SECTION_6_TAGS, load_script, only_run_dir, read_json, run_cli, scalar_tags

ddpg = load_script("ddpg_mabn.py")
sac = load_script("sac_mabn.py")
MODULES = {"ddpg": ddpg, "sac": sac}
ACTOR_MODES = ["TT", "TE", "ET", "EE"]
CRITIC_MODES = ["".join(p) for p in itertools.product("TE", repeat=3)]
SPACES = SimpleNamespace(observation_space=gym.spaces.Box(-1, 1, (3,)), action_space=gym.spaces.Box(-2, 2, (2,)))
B = 8


def tiny_args(name: str, **kw):
    defaults = {"env_id": "Pendulum-v1", "actor_hidden": (16, 16), "critic_hidden": (16, 16), "batch_size": B}
    return MODULES[name].Args(**defaults | kw)


def random_batch(m, n: int = B, seed: int = 0, act_dim: int = 2):
    g = torch.Generator().manual_seed(seed)
    return m.Batch(
        torch.randn(n, 3, generator=g),
        torch.rand(n, act_dim, generator=g) * 4 - 2,
        torch.randn(n, generator=g),
        torch.randn(n, 3, generator=g),
        (torch.rand(n, generator=g) < 0.2).float(),
    )


def build(name: str, args, spaces=SPACES):
    """The script's networks, named as the step table names them."""
    m = MODULES[name]
    actor = m.Actor(spaces, args.actor_hidden, m.norm_config(args, args.actor_norm))
    critic_cls = m.Critic if name == "ddpg" else m.TwinCritic
    qf = critic_cls(spaces, args.critic_hidden, m.norm_config(args, args.critic_norm))
    nets = {"actor": actor, "qf": qf, "qf_target": m.copy.deepcopy(qf)}
    if name == "ddpg":
        nets["actor_target"] = m.copy.deepcopy(actor)
    return nets


def one_update(name: str, args, nets, data, mix=None) -> dict:
    """One critic update and one actor update, as the training loop runs them."""
    m = MODULES[name]
    q_opt = m.make_optimizer(nets["qf"].parameters(), args, 1e-3)
    a_opt = m.make_optimizer(nets["actor"].parameters(), args, 1e-3)
    update_critic, update_actor = (ddpg_steps if name == "ddpg" else sac_steps)(args, nets, q_opt, a_opt)
    update_critic(data)
    before = snapshot(nets["qf"], buffers=False)
    metrics = update_actor(data, mix)
    after = snapshot(nets["qf"], buffers=False)
    for k in before:  # (a Critic-I T pass moves the critic's running stats: that is checked elsewhere)
        assert torch.equal(before[k], after[k]), f"the actor step changed critic parameter or gradient {k}"
    return metrics


def ddpg_steps(args, nets, q_opt, a_opt):
    """ddpg_mabn.py's update_critic(data) and update_actor(data, buffer_x), as its main builds them."""
    ddpg_nets = ddpg.Nets(nets["actor"], nets["actor_target"], nets["qf"], nets["qf_target"])
    return ddpg.update_steps(ddpg_nets, ddpg.Optimizers(a_opt, q_opt), args)


def sac_steps(args, nets, q_opt, a_opt):
    """sac_mabn.py's update_critic(data) and update_actor(data, buffer_x), as its main builds them (qf_target None under
    --crossq-style)."""
    log_alpha = torch.zeros((), requires_grad=True)
    temperature = sac.Temperature(log_alpha, log_alpha.detach().exp(), -2.0)
    optimizers = sac.Optimizers(a_opt, q_opt, torch.optim.Adam([log_alpha]))
    return sac.update_steps(sac.Nets(nets["actor"], nets["qf"], nets.get("qf_target")), optimizers, temperature, args)


def snapshot(net: nn.Module, buffers: bool = True) -> dict[str, torch.Tensor]:
    out = {f"p:{k}": v.detach().clone() for k, v in net.named_parameters()}
    out |= {f"g:{k}": v.grad.clone() for k, v in net.named_parameters() if v.grad is not None}
    return out | ({f"b:{k}": v.clone() for k, v in net.named_buffers()} if buffers else {})


def record_norm_forwards(nets: dict[str, nn.Module], norm_type: type) -> dict[str, list[list[tuple]]]:
    """Per network, per norm layer: (training flag, running stats changed, batch size) of each forward."""
    log: dict[str, list[list[tuple]]] = {}
    for net_name, net in nets.items():
        layers = [mod for mod in net.modules() if isinstance(mod, norm_type)]
        log[net_name] = [[] for _ in layers]
        for i, layer in enumerate(layers):

            def pre(mod, inputs, store=log[net_name][i]):
                mod._before = (mod.running_mean.clone(), mod.running_var.clone())

            def post(mod, inputs, output, store=log[net_name][i]):
                changed = not (
                    torch.equal(mod._before[0], mod.running_mean) and torch.equal(mod._before[1], mod.running_var)
                )
                store.append((mod.training, changed, inputs[0].shape[-1]))

            layer.register_forward_pre_hook(pre)
            layer.register_forward_hook(post)
    return log


def expected_modes(name: str, actor_modes: str, critic_modes: str) -> dict[str, list[str]]:
    """The step table: which letters each network runs under during one update, in order."""
    if name == "ddpg":
        return {
            "actor_target": [actor_modes[1]],
            "qf_target": [critic_modes[2]],
            "qf": [critic_modes[1], critic_modes[0]],
            "actor": [actor_modes[0]],
        }
    return {
        "actor": [actor_modes[1], actor_modes[0]],
        "qf_target": [critic_modes[2]],
        "qf": [critic_modes[1], critic_modes[0]],
    }


@pytest.mark.parametrize("name", ["ddpg", "sac"])
@pytest.mark.parametrize("actor_modes", ACTOR_MODES)
@pytest.mark.parametrize("critic_modes", CRITIC_MODES)
def test_every_step_runs_in_its_mode(name, actor_modes, critic_modes):
    m = MODULES[name]
    torch.manual_seed(0)
    args = tiny_args(name, actor_modes=actor_modes, critic_modes=critic_modes)
    nets = build(name, args)
    log = record_norm_forwards(nets, m.MemberBatchNorm)
    one_update(name, args, nets, random_batch(m))
    for net_name, letters in expected_modes(name, actor_modes, critic_modes).items():
        assert log[net_name], f"{net_name} has no norm layer"
        for layer_log in log[net_name]:
            assert [t for t, _, _ in layer_log] == [x == "T" for x in letters], (net_name, layer_log)
            assert [c for _, c, _ in layer_log] == [x == "T" for x in letters], (
                f"{net_name}: running stats must move exactly in T passes"
            )


@pytest.mark.parametrize("actor_modes", ACTOR_MODES)
@pytest.mark.parametrize("critic_modes", CRITIC_MODES)
def test_sac_crossq_style_every_step_runs_in_its_mode(actor_modes, critic_modes):
    # bugs caught: under --crossq-style, Critic-II and Critic-III as two passes where both are T, or one joint pass
    # where they differ or are both E; a pass reading the wrong letter; Critic-III in T not moving the online
    # critic's running statistics (it is the online critic: no target network)
    torch.manual_seed(0)
    args = tiny_args("sac", actor_modes=actor_modes, critic_modes=critic_modes, crossq_style=True)
    nets = build("sac", args)
    del nets["qf_target"]
    log = record_norm_forwards(nets, sac.MemberBatchNorm)
    data = random_batch(sac)
    q_opt, a_opt = (sac.make_optimizer(nets[k].parameters(), args, 1e-3) for k in ("qf", "actor"))
    update_critic, update_actor = sac_steps(args, nets, q_opt, a_opt)
    update_critic(data)
    update_actor(data, None)
    joint = critic_modes[1:] == "TT"
    expected = {
        "actor": [(actor_modes[1], B), (actor_modes[0], B)],
        "qf": ([("T", 2 * B)] if joint else [(critic_modes[2], B), (critic_modes[1], B)]) + [(critic_modes[0], B)],
    }
    for net_name, passes in expected.items():
        for layer_log in log[net_name]:
            assert [(t, n) for t, _, n in layer_log] == [(x == "T", n) for x, n in passes], (net_name, layer_log)
            assert [c for _, c, _ in layer_log] == [x == "T" for x, _ in passes], (
                f"{net_name}: running stats must move exactly in T passes"
            )


class RecordSteps(gym.Wrapper):
    """Keeps each step's observation, action and reward, and where episodes end."""

    def __init__(self, env):
        super().__init__(env)
        self.steps: list[tuple[np.ndarray, np.ndarray, float]] = []
        self.episode_ends: list[int] = []

    def reset(self, **kwargs):
        self.obs, info = self.env.reset(**kwargs)
        return self.obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.steps.append((self.obs.copy(), np.array(action, dtype=np.float32), float(reward)))
        if terminated or truncated:
            self.episode_ends.append(len(self.steps))
        self.obs = obs
        return obs, reward, terminated, truncated, info


@pytest.mark.parametrize("name", ["ddpg", "sac"])
@pytest.mark.parametrize("critic_i", ["T", "E"])
def test_acting_and_evaluation_leave_running_stats_alone(name, critic_i):
    # bugs caught: an evaluation (or DDPG's Q-bias pass) that moves running statistics; with Critic-I in T, a Q bias
    # computed with the evaluation states' own batch statistics or with the running ones; with Critic-I in E, a Q
    # bias in T; returns that cross an episode's end; a bias over only some of the evaluation states. (SAC's
    # evaluation logs only its return: its Q bias is REDQ's estimate, tested in test_q_bias.py)
    from test_sac_terms import mlp_by_hand

    m = MODULES[name]
    torch.manual_seed(0)
    args = tiny_args(name, critic_modes=critic_i + "TT", eval_episodes=2, gamma=0.8)
    env = RecordSteps(gym.make("Pendulum-v1", max_episode_steps=20))
    nets = build(name, args, env)
    one_update(name, args, nets, random_batch(m, act_dim=1))  # a real Critic-I pass (in T the Q bias needs its batch)
    actor, qf = nets["actor"], nets["qf"]
    before = snapshot(actor) | snapshot(qf)
    cpu = torch.device("cpu")
    result = (
        m.evaluate(actor, qf, env, args, cpu) if name == "ddpg" else m.evaluate(actor, env, args.eval_episodes, cpu)
    )
    after = snapshot(actor) | snapshot(qf)
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert math.isfinite(result["eval/episodic_return"]) and env.episode_ends == [20, 40]
    if name == "sac":
        assert result.keys() == {"eval/episodic_return"}
        return
    # the Q bias by hand: Q as Critic-I computes it, in T the T pass on [Critic-I's last batch; evaluation (s, a)]
    # normalized with the statistics of Critic-I's rows only, in E with the running statistics
    obs, actions, rewards = (np.array(column) for column in zip(*env.steps, strict=True))
    x = torch.as_tensor(np.concatenate([obs, actions], 1), dtype=torch.float32)
    reference = qf.critic_i_batch
    assert reference is not None and reference.shape == (B, 4)
    with torch.no_grad():
        if critic_i == "T":
            q = mlp_by_hand(qf.net, torch.cat([reference, x]), "T", reference_rows=len(reference))[
                :, len(reference) :, 0
            ]
        else:
            q = mlp_by_hand(qf.net, x, "E")[..., 0]
    q = q.min(0).values.numpy()  # DDPG's one critic: itself
    returns, start = np.zeros(len(rewards)), 0
    for end in env.episode_ends:
        g = 0.0
        for t in reversed(range(start, end)):
            g = rewards[t] + args.gamma * g
            returns[t] = g
        start = end
    bias = (q - returns) / (abs(returns.mean()) + 1e-3)
    assert result["diagnostics/q_bias_mean"] == pytest.approx(bias.mean(), rel=1e-4, abs=1e-5)
    assert result["diagnostics/q_bias_std"] == pytest.approx(bias.std(), rel=1e-4, abs=1e-5)


@pytest.mark.parametrize("name", ["ddpg", "sac"])
def test_buffer_mixing_shapes_statistics_but_not_the_loss(name):
    m = MODULES[name]
    torch.manual_seed(0)
    args = tiny_args(name, critic_modes="TTT", critic_i_mix_ratio=2)
    nets = build(name, args)
    log = record_norm_forwards(nets, m.MemberBatchNorm)
    data, mix = random_batch(m), random_batch(m, B // 2, seed=1)
    outputs = []

    def keep_output(mod, inputs, out):
        if out.requires_grad:
            out.retain_grad()
            outputs.append(out)

    nets["qf"].register_forward_hook(keep_output)
    one_update(name, args, nets, data, mix)
    # Critic-I (the second forward of the online critic) normalized over B actor rows + B/2 buffer rows
    assert all(layer[1][2] == B + B // 2 for layer in log["qf"])
    q_critic_i = outputs[-1]
    grad = q_critic_i.grad.reshape(-1, B + B // 2)
    assert torch.all(grad[:, B:] == 0), "mixed-in buffer rows must not enter the actor's loss"
    assert torch.all(grad[:, :B].abs().sum(0) != 0)  # every actor row reaches the loss (through the min, for SAC)


@pytest.mark.parametrize("name", ["ddpg", "sac"])
@pytest.mark.parametrize("stats", ["frozen", "soft", "copy"])
def test_target_norm_stats(name, stats):
    m = MODULES[name]
    args = tiny_args(name)
    nets = build(name, args)
    online, target = nets["qf"], nets["qf_target"]
    with torch.no_grad():
        for b in m.norm_buffers(online):
            b.add_(torch.rand_like(b))
        for p in online.parameters():
            p.add_(1.0)
    old_params = [p.clone() for p in target.parameters()]
    old_stats = [b.clone() for b in m.norm_buffers(target)]
    m.update_target(online, target, 0.25, stats)
    for old, new, src in zip(old_params, target.parameters(), online.parameters(), strict=True):
        torch.testing.assert_close(new, old + 0.25 * (src - old))
    for old, new, src in zip(old_stats, m.norm_buffers(target), m.norm_buffers(online), strict=True):
        want = {"frozen": old, "soft": old + 0.25 * (src - old), "copy": src}[stats]
        torch.testing.assert_close(new, want)


def test_member_batchnorm_matches_batchnorm1d_per_member():
    torch.manual_seed(0)
    x = torch.randn(2, 5, 32) * 3 + 1  # [members, features, batch]
    norm = sac.MemberBatchNorm(10, momentum=0.1)
    ref = [nn.BatchNorm1d(5, momentum=0.1) for _ in range(2)]
    y = norm(x)
    for e in range(2):
        torch.testing.assert_close(y[e], ref[e](x[e].T).T)
        torch.testing.assert_close(norm.running_mean[5 * e : 5 * e + 5], ref[e].running_mean)
        torch.testing.assert_close(norm.running_var[5 * e : 5 * e + 5], ref[e].running_var)
    # the BN equations: normalized with the biased batch variance
    mean, var = x.mean(-1, keepdim=True), x.var(-1, unbiased=False, keepdim=True)
    torch.testing.assert_close(y, (x - mean) / torch.sqrt(var + 1e-5))
    norm.eval()
    want = (x - norm.running_mean.view(2, 5, 1)) / torch.sqrt(norm.running_var.view(2, 5, 1) + 1e-5)
    torch.testing.assert_close(norm(x), want)


def test_batch_renorm_warmup_is_batchnorm_bit_for_bit():
    torch.manual_seed(0)
    brn = sac.BatchRenorm(6, momentum=0.01, eps=1e-3, warmup_steps=3, rmax=3.0, dmax=5.0)
    bn = sac.MemberBatchNorm(6, momentum=0.01, eps=1e-3)
    for _ in range(3):
        x = torch.randn(1, 6, 16) * 2 + 0.5
        assert torch.equal(brn(x), bn(x))
        assert torch.equal(brn.running_mean, bn.running_mean) and torch.equal(brn.running_var, bn.running_var)
    assert brn.host_steps == 3 and int(brn.num_batches_tracked) == 3


def test_batch_renorm_after_warmup_clips_and_detaches_r_and_d():
    torch.manual_seed(0)
    brn = sac.BatchRenorm(4, momentum=0.01, eps=1e-3, warmup_steps=0, rmax=1.5, dmax=0.5)
    x = (torch.randn(1, 4, 64) * 10 + 7).requires_grad_()  # far from the running stats (0, 1): r and d clip
    y = brn(x)
    mean, var = x.detach().mean((0, 2)), x.detach().var((0, 2), unbiased=False)
    std = (var + 1e-3).sqrt()
    r = (std / math.sqrt(1 + 1e-3)).clamp(1 / 1.5, 1.5)
    d = (mean / math.sqrt(1 + 1e-3)).clamp(-0.5, 0.5)
    assert torch.all(r == 1.5) and torch.all(d == 0.5)
    torch.testing.assert_close(y.detach(), (x.detach() - mean[:, None]) / std[:, None] * r[:, None] + d[:, None])
    # r and d are constants to autograd: the gradient is plain BN's gradient times r
    g = torch.randn_like(y)
    (y * g).sum().backward()
    xr = x.detach().clone().requires_grad_()
    x_hat = (xr - xr.mean((0, 2), keepdim=True)) / (xr.var((0, 2), unbiased=False, keepdim=True) + 1e-3).sqrt()
    (x_hat * r[:, None] * g).sum().backward()
    torch.testing.assert_close(x.grad, xr.grad)
    # running stats still follow the batch (unbiased variance, PyTorch momentum convention)
    torch.testing.assert_close(brn.running_mean, 0.01 * mean)
    torch.testing.assert_close(brn.running_var, 0.99 + 0.01 * x.detach().var((0, 2), unbiased=True))
    brn.eval()
    torch.testing.assert_close(
        brn(x).detach(), (x.detach() - brn.running_mean[:, None]) / (brn.running_var[:, None] + 1e-3).sqrt()
    )


def test_batch_renorm_state_dict_restores_warmup_count():
    brn = sac.BatchRenorm(3, momentum=0.01, eps=1e-3, warmup_steps=5, rmax=3.0, dmax=5.0)
    for _ in range(7):
        brn(torch.randn(1, 3, 8))
    fresh = sac.BatchRenorm(3, momentum=0.01, eps=1e-3, warmup_steps=5, rmax=3.0, dmax=5.0)
    fresh.load_state_dict(brn.state_dict())
    assert fresh.host_steps == 7


def test_layer_norm_and_placements():
    x = torch.randn(2, 5, 7)
    ln = sac.MemberLayerNorm(2, 5)
    torch.testing.assert_close(ln(x), nn.functional.layer_norm(x.transpose(1, 2), (5,)).transpose(1, 2))
    after = sac.MLP(3, (4, 4), 1, sac.NormConfig("bn", "after-linear"))
    before = sac.MLP(3, (4, 4), 1, sac.NormConfig("bn", "before-linear"))
    kinds = lambda mlp: [type(mod).__name__ for mod in mlp.net]  # noqa: E731
    assert kinds(after) == [
        "EnsembleLinear",
        "MemberBatchNorm",
        "ReLU",
        "EnsembleLinear",
        "MemberBatchNorm",
        "ReLU",
        "EnsembleLinear",
    ]
    assert kinds(before) == ["MemberBatchNorm", "EnsembleLinear", "ReLU"] * 2 + ["MemberBatchNorm", "EnsembleLinear"]
    assert before.net[0].num_features == 3  # the network input is normalized too


def test_ensemble_members_are_independent_networks():
    torch.manual_seed(0)
    mlp = sac.MLP(3, (8,), 2, sac.NormConfig("bn"), members=2)
    x = torch.randn(10, 3)
    y = mlp(x)
    for e in range(2):
        lin1, lin2 = mlp.net[0], mlp.net[3]
        bn = nn.BatchNorm1d(8)
        h = torch.relu(bn(x @ lin1.weight[e].T + lin1.bias[e, :, 0]))
        torch.testing.assert_close(y[e], h @ lin2.weight[e].T + lin2.bias[e, :, 0])


BAD_INPUT = [
    ({"critic_modes": "ETX"}, "--critic-modes must be one of"),
    ({"actor_modes": "T"}, "--actor-modes must be one of"),
    ({"critic_modes": "ETT", "critic_i_mix_ratio": 2}, "needs --critic-norm bn or brn and Critic-I in T mode"),
    ({"critic_modes": "TTT", "critic_i_mix_ratio": -1}, "must be >= 0"),
    ({"batch_size": 1}, "batch statistics need at least 2 samples"),
    ({"env_id": "CartPole-v1"}, "has a Discrete action space"),
    ({"env_id": "NoSuchEnv-v0"}, "unknown --env-id"),
    ({"learning_starts": 500, "total_timesteps": 500}, "or no update would ever run"),
]


@pytest.mark.parametrize("name", ["ddpg", "sac"])
@pytest.mark.parametrize("flags,sentence", BAD_INPUT)
def test_bad_input_is_refused_before_anything_is_built(name, flags, sentence, tmp_path, monkeypatch):
    m = MODULES[name]
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(m, "MLP", None)  # building a network would fail loudly
    with pytest.raises(m.ConfigError, match=sentence.replace("-", r"\-").replace(".", r"\.")):
        m.main(m.Args(**{"total_timesteps": 1000, "learning_starts": 10} | flags))
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize("script", ["ddpg_mabn.py", "sac_mabn.py"])
def test_cli_refusal_exits_nonzero_with_one_sentence(script, tmp_path):
    proc = run_cli(script, "--critic-modes", "ETT", "--critic-i-mix-ratio", "2", cwd=tmp_path)
    assert proc.returncode != 0
    assert proc.stderr.strip().splitlines()[-1].startswith("error: --critic-i-mix-ratio only changes")
    proc = run_cli(script, "--critic-modes", "XYZ", cwd=tmp_path)
    assert proc.returncode != 0 and "XYZ" in proc.stderr


SMOKE = {
    "ddpg_mabn.py": [
        "--env-id",
        "Pendulum-v1",
        "--gamma",
        "0.9",
        "--critic-modes",
        "TTT",
        "--critic-i-mix-ratio",
        "2",
        "--norm-position",
        "before-linear",
    ],
    "sac_mabn.py": ["--env-id", "Hopper-v4"],  # --capture-video: test_sac_terms.py, on a short Hopper (frames are slow)
}


@pytest.mark.parametrize("script", ["ddpg_mabn.py", "sac_mabn.py"])
def test_smoke_cli_run(script, tmp_path):
    tiny = [
        "--total-timesteps",
        "400",
        "--learning-starts",
        "200",
        "--batch-size",
        "16",
        "--eval-freq",
        "200",
        "--eval-episodes",
        "1",
    ]
    tiny += ["--log-freq", "50", "--actor-hidden", "32", "32", "--critic-hidden", "32", "32", "--save-model"]
    proc = run_cli(script, *tiny, *SMOKE[script], cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    run_dir = only_run_dir(tmp_path)
    summary = read_json(run_dir / "summary.json")
    assert summary["status"] == "completed" and summary["steps"] == 400 and summary["updates"] == 200
    assert math.isfinite(summary["final_eval_return"]) and summary["update_sps"] > 0
    config = read_json(run_dir / "config.json")
    assert config["script"] == script and config["args"]["batch_size"] == 16 and "torch" in config["versions"]
    tags = scalar_tags(run_dir)
    missing = SECTION_6_TAGS - set(tags)
    if script == "ddpg_mabn.py":  # Pendulum only truncates at 200 steps: episode stats exist, and no alpha
        assert "losses/alpha" not in tags
    else:
        assert "losses/alpha" in tags
    assert not missing, missing
    assert [s for s, _ in tags["losses/qf_loss"]] == [200, 250, 300, 350, 399]
    assert (run_dir / "model.pt").exists()
    assert "eval return" in proc.stdout  # progress on the console


def test_divergence_ends_the_run_cleanly(tmp_path):
    flags = ["--env-id", "Pendulum-v1", "--total-timesteps", "600", "--learning-starts", "100", "--batch-size", "16"]
    flags += [
        "--optimizer",
        "sgd",
        "--learning-rate",
        "1e30",
        "--log-freq",
        "10",
        "--critic-norm",
        "none",
        "--actor-norm",
        "none",
    ]
    proc = run_cli("ddpg_mabn.py", *flags, cwd=tmp_path)
    assert proc.returncode == 3, proc.stderr[-2000:]
    assert "diverged at step" in proc.stderr
    summary = read_json(only_run_dir(tmp_path) / "summary.json")
    assert summary["status"] == "diverged" and summary["steps"] < 600


def test_truncated_steps_store_the_real_next_observation(tmp_path, monkeypatch):
    """Pendulum truncates at --max-episode-steps: the stored next_obs is the last real one, not the reset one."""
    stored = []

    class RecordingBuffer(sac.ReplayBuffer):
        def add(self, obs, action, reward, next_obs, terminated):
            stored.append((obs.copy(), next_obs.copy(), terminated))
            super().add(obs, action, reward, next_obs, terminated)

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sac, "ReplayBuffer", RecordingBuffer)
    gym.register("ShortPendulum-v0", entry_point="gymnasium.envs.classic_control:PendulumEnv", max_episode_steps=7)
    args = tiny_args(
        "sac", env_id="ShortPendulum-v0", total_timesteps=30, learning_starts=20, eval_freq=1000, eval_episodes=1
    )
    sac.main(args)
    for t in range(len(stored) - 1):
        obs, next_obs, terminated = stored[t]
        assert not terminated  # Pendulum never terminates: every episode end is a truncation
        if (t + 1) % 7 == 0:  # after a truncation the next transition starts from a fresh reset
            assert not np.allclose(stored[t + 1][0], next_obs)
        else:
            np.testing.assert_array_equal(stored[t + 1][0], next_obs)


@pytest.mark.parametrize("name", ["ddpg", "sac"])
def test_same_seed_same_numbers(name, tmp_path, monkeypatch):
    m = MODULES[name]
    results = []
    for i in range(2):
        monkeypatch.chdir(tmp_path / str(i) if (tmp_path / str(i)).mkdir() is None else None)
        args = tiny_args(
            name,
            total_timesteps=300,
            learning_starts=100,
            eval_freq=150,
            eval_episodes=1,
            log_freq=20,
            torch_deterministic=True,
        )
        summary = m.main(args)
        tags = scalar_tags(tmp_path / str(i) / summary["run_dir"])
        results.append(
            (
                summary["final_eval_return"],
                {k: v for k, v in tags.items() if k.startswith(("losses/", "eval/", "diagnostics/"))},
            )
        )
    assert results[0] == results[1]
    assert len(results[0][1]["losses/qf_loss"]) >= 10
