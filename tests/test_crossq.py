"""Tests of crossq_mabn.py: per-step BN modes and CrossQ's joint pass, the critic target and every loss against
computations written out here, the training loop's storage, action scaling and acting, BatchRenorm against its
formulas, the actor's density, a CLI smoke run on Hopper-v4, divergence, and bad-input refusals."""

import copy
import importlib.util
import json
import math
import os
import subprocess
import sys
import typing
from pathlib import Path
from types import SimpleNamespace

import conftest
import gymnasium as gym
import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "crossq_mabn.py"


def load_script():
    spec = importlib.util.spec_from_file_location("crossq_mabn", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


cq = load_script()

OBS_DIM, ACT_DIM, B = 5, 2, 8
# a stand-in for an environment: the networks only read its spaces (its bounds [-2, 2] must not reach them)
FAKE_ENV = SimpleNamespace(
    observation_space=gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,)), action_space=gym.spaces.Box(-2.0, 2.0, (ACT_DIM,))
)
SECTION_6_TAGS = conftest.SECTION_6_TAGS | {"losses/alpha"}


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Tiny networks on 2 shared cores: one thread beats two (no OpenMP barrier waits); restored after."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def random_batch(n: int, seed: int) -> "cq.Batch":
    g = torch.Generator().manual_seed(seed)
    return cq.Batch(
        obs=torch.randn(n, OBS_DIM, generator=g),
        actions=torch.rand(n, ACT_DIM, generator=g) * 2 - 1,  # the buffer holds actions in [-1, 1]
        rewards=torch.randn(n, generator=g),
        next_obs=torch.randn(n, OBS_DIM, generator=g),
        terminations=(torch.rand(n, generator=g) < 0.2).float(),
    )


def build(norm: str = "bn", **overrides):
    """Tiny actor and critic with their optimizers, as main() builds them."""
    args = cq.Args(
        **{"actor_norm": norm, "critic_norm": norm, "actor_hidden": (8, 8), "critic_width": 8, "brn_warmup_steps": 0}
        | overrides
    )
    torch.manual_seed(0)
    actor = cq.Actor(FAKE_ENV, args.actor_hidden, cq.norm_config(args, args.actor_norm))
    qf = cq.TwinCritic(FAKE_ENV, args.critic_width, cq.norm_config(args, args.critic_norm))
    log_alpha = torch.zeros((), requires_grad=True)
    return SimpleNamespace(
        args=args,
        actor=actor,
        qf=qf,
        q_opt=cq.make_optimizer(qf.parameters(), args, args.q_lr),
        actor_opt=cq.make_optimizer(actor.parameters(), args, args.policy_lr),
        log_alpha=log_alpha,
        alpha=log_alpha.detach().exp(),
        alpha_opt=torch.optim.Adam([log_alpha], lr=args.q_lr),
    )


def update_steps(m, **given) -> tuple:
    """crossq_mabn.py's update_critic(data) and update_actor(data, buffer_x), built as its main builds them from
    build()'s networks, temperature and optimizers, each followed by main's count of BatchRenorm's warm-up; `given`
    replaces some of them (actor=..., q_optimizer=...)."""
    parts = {
        "actor": m.actor,
        "qf": m.qf,
        "log_alpha": m.log_alpha,
        "alpha": m.alpha,
        "target_entropy": -float(ACT_DIM),
    }
    parts |= {"actor_optimizer": m.actor_opt, "q_optimizer": m.q_opt, "alpha_optimizer": m.alpha_opt} | given
    temperature = cq.Temperature(parts["log_alpha"], parts["alpha"], parts["target_entropy"])
    optimizers = cq.Optimizers(parts["actor_optimizer"], parts["q_optimizer"], parts["alpha_optimizer"])
    nets = cq.Nets(parts["actor"], parts["qf"])
    update_critic, update_actor = cq.update_steps(nets, optimizers, temperature, m.args)
    critic_counts, actor_counts = cq.warmup_counted(nets, m.args)  # and the warm-up counted after each, as main does

    def critic_step(data):
        metrics = update_critic(data)
        cq.count_warmup(*critic_counts)
        return metrics

    def actor_step(data, buffer_x):
        metrics = update_actor(data, buffer_x)
        cq.count_warmup(*actor_counts)
        return metrics

    return critic_step, actor_step


def norm_layers(net: torch.nn.Module) -> list[torch.nn.Module]:
    return [m for m in net.modules() if isinstance(m, cq.MemberBatchNorm)]


def record_passes(nets: dict[str, torch.nn.Module]) -> list[dict]:
    """Hooks on every norm layer; each forward of a network is one pass: its layers' training flags,
    batch size, whether the running statistics moved, and the first layer's input and stats."""
    passes: list[dict] = []

    def hooks(name: str, index: int, layer: torch.nn.Module):
        def pre(module, inputs):
            if index == 0:
                passes.append(
                    {
                        "net": name,
                        "training": [],
                        "batch": inputs[0].shape[-1],
                        "moved": [],
                        "input": inputs[0].detach().clone(),
                    }
                )
            passes[-1]["training"].append(module.training)
            module._before = (module.running_mean.clone(), module.running_var.clone())

        def post(module, inputs, output):
            mean, var = module._before
            passes[-1]["moved"].append(
                not (torch.equal(mean, module.running_mean) and torch.equal(var, module.running_var))
            )
            if index == 0:
                passes[-1]["stats"] = (mean, module.running_mean.clone())

        layer.register_forward_pre_hook(pre)
        layer.register_forward_hook(post)

    for name, net in nets.items():
        for i, layer in enumerate(norm_layers(net)):
            hooks(name, i, layer)
    return passes


def params(net: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in net.parameters()]


@pytest.mark.parametrize("norm", ["bn", "brn"])
@pytest.mark.parametrize("critic_modes", cq.CriticModes.__args__)
@pytest.mark.parametrize("actor_modes", cq.ActorModes.__args__)
def test_every_step_runs_in_its_mode(actor_modes, critic_modes, norm):
    m = build(norm, actor_modes=actor_modes, critic_modes=critic_modes)
    data = random_batch(B, seed=1)
    passes = record_passes({"actor": m.actor, "critic": m.qf})
    joint = critic_modes[1:] == "TT"
    expected = [("actor", actor_modes[1], B)]  # Actor-II
    expected += [("critic", "T", 2 * B)] if joint else [("critic", critic_modes[2], B), ("critic", critic_modes[1], B)]
    expected += [("actor", actor_modes[0], B), ("critic", critic_modes[0], B)]  # Actor-I, Critic-I

    update_critic, update_actor = update_steps(m)
    actor_before = params(m.actor)
    update_critic(data)
    assert all(torch.equal(a, b) for a, b in zip(actor_before, params(m.actor), strict=True)), (
        "the critic step moved the actor"
    )
    critic_before = params(m.qf)
    metrics = update_actor(data, None)
    assert all(torch.equal(a, b) for a, b in zip(critic_before, params(m.qf), strict=True)), (
        "the actor step moved the critic"
    )
    assert not all(torch.equal(a, b) for a, b in zip(actor_before, params(m.actor), strict=True)), (
        "the actor step did nothing"
    )
    assert all(p.requires_grad for p in m.qf.parameters())
    assert all(torch.isfinite(v) for v in metrics.values())

    assert [(p["net"], p["batch"]) for p in passes] == [(net, n) for net, _, n in expected]
    for p, (net, letter, _) in zip(passes, expected, strict=True):
        assert p["training"] == [letter == "T"] * len(p["training"]), f"{net} pass in the wrong mode"
        assert p["moved"] == [letter == "T"] * len(p["moved"]), (
            f"{net} running statistics moved in an E pass or stayed in a T pass"
        )

    if joint:
        # the joint pass: its rows are [(s_t, a_t); (s_{t+1}, a_{t+1})], its statistics span both halves
        p = passes[1]
        x = p["input"][0]  # member 0, [features, 2B]
        assert torch.equal(x[:, :B], torch.cat([data.obs, data.actions], 1).T)
        assert torch.equal(x[:OBS_DIM, B:], data.next_obs.T)
        old, new = p["stats"]
        momentum = m.qf.net.net[0].momentum
        assert torch.allclose(new.view(2, -1), (1 - momentum) * old.view(2, -1) + momentum * x.mean(1), atol=1e-6)
        assert not torch.allclose(
            new.view(2, -1)[0], (1 - momentum) * old.view(2, -1)[0] + momentum * x[:, :B].mean(1), atol=1e-3
        )


@pytest.mark.parametrize("norm", ["bn", "brn"])
@pytest.mark.parametrize("critic_modes", ["TTT", "TET", "TTE", "TEE"])
def test_critic_i_mixed_rows_shape_only_the_statistics(critic_modes, norm):
    m = build(norm, critic_modes=critic_modes, critic_i_mix_ratio=2)
    data, buffer_x = random_batch(B, seed=1), random_batch(B // 2, seed=2)
    update_critic, update_actor = update_steps(m)
    update_critic(data)
    actor0, qf0 = copy.deepcopy(m.actor), copy.deepcopy(m.qf)
    passes = record_passes({"critic": m.qf})
    grads = []

    def capture_grad(module, inputs, output):
        output.register_hook(grads.append)

    m.qf.net.net[-1].register_forward_hook(capture_grad)
    alpha = m.alpha.clone()
    torch.manual_seed(3)
    metrics = update_actor(data, buffer_x)

    # Critic-I ran once, in T, on the actor rows plus batch_size // 2 buffer rows, and moved the stats
    assert [(p["batch"], p["training"][0], all(p["moved"])) for p in passes] == [(B + B // 2, True, True)]
    # the mixed rows' Q values get no gradient; the actor rows' do
    (grad,) = grads
    assert torch.count_nonzero(grad[..., B:]) == 0
    assert torch.count_nonzero(grad[..., :B]) > 0
    # the loss is over the actor rows only
    torch.manual_seed(3)
    cq.set_mode(actor0, m.args.actor_modes[0])
    pi, log_pi = actor0.sample(data.obs)
    cq.set_mode(qf0, "T")
    q = qf0(torch.cat([data.obs, buffer_x.obs]), torch.cat([pi, buffer_x.actions]))[:, :B].min(0).values
    assert torch.allclose(metrics["losses/actor_loss"], (alpha * log_pi - q).mean(), atol=1e-6)


def test_joint_pass_detaches_the_target_half():
    """Without norm layers the joint pass (ETT) and two passes (ETE) are the same computation, so they
    must give the same critic step; a target half that leaked gradient would change it."""
    results = []
    for modes in ("ETT", "ETE"):
        m = build("none", critic_modes=modes)
        calls: list[int] = []

        def count(module, inputs, output, calls=calls):
            calls.append(output.shape[1])

        m.qf.register_forward_hook(count)
        torch.manual_seed(5)
        metrics = update_steps(m)[0](random_batch(B, seed=1))
        results.append((calls, metrics["losses/qf_loss"], params(m.qf)))
    (joint_calls, joint_loss, joint_params), (two_calls, two_loss, two_params) = results
    assert joint_calls == [2 * B] and two_calls == [B, B]
    assert torch.allclose(joint_loss, two_loss, atol=1e-6)
    assert all(torch.allclose(a, b, atol=1e-6) for a, b in zip(joint_params, two_params, strict=True))


# ---- the critic target and the losses against computations written out here ----


def running_stats(net: torch.nn.Module) -> list[tuple[torch.Tensor, torch.Tensor]]:
    return [(layer.running_mean.clone(), layer.running_var.clone()) for layer in norm_layers(net)]


def perturb_running_stats(net: torch.nn.Module, seed: int = 9) -> None:
    """Move the running statistics away from their initial 0 / 1, so that an E pass differs from a T pass."""
    g = torch.Generator().manual_seed(seed)
    for layer in norm_layers(net):
        layer.running_mean.copy_(torch.randn(layer.running_mean.shape, generator=g))
        layer.running_var.copy_(torch.rand(layer.running_var.shape, generator=g) + 0.5)


def by_hand(mlp, x: torch.Tensor, letter: str, running: list, stats_rows: slice = slice(None)):
    """The script's MLP computed here from its parameters, member by member on [rows, features]: a batch norm in T
    normalizes with the mean and biased variance of the rows `stats_rows` and returns PyTorch's update of the running
    statistics (unbiased variance); in E it normalizes with `running`. Returns ([members, rows, out], new running)."""
    hs, new_running, k = [x] * mlp.members, [], 0
    for layer in mlp.net:
        if isinstance(layer, cq.EnsembleLinear):
            hs = [h @ layer.weight[e].T + layer.bias[e, :, 0] for e, h in enumerate(hs)]
        elif isinstance(layer, torch.nn.ReLU):
            hs = [h.clamp(min=0) for h in hs]
        else:
            mean_run, var_run = running[k]
            width, m = hs[0].shape[1], layer.momentum
            outs, means, variances = [], [], []
            for e, h in enumerate(hs):
                cols = slice(e * width, (e + 1) * width)
                if letter == "T":
                    ref = h[stats_rows]
                    mean, var = ref.mean(0), ref.var(0, unbiased=False)
                    means.append((1 - m) * mean_run[cols] + m * mean.detach())
                    variances.append((1 - m) * var_run[cols] + m * ref.detach().var(0))
                else:
                    mean, var = mean_run[cols], var_run[cols]
                outs.append((h - mean) / (var + layer.eps).sqrt() * layer.weight[cols] + layer.bias[cols])
            hs, k = outs, k + 1
            new_running.append((torch.cat(means), torch.cat(variances)) if letter == "T" else (mean_run, var_run))
    return torch.stack(hs), new_running


class FixedPolicy(torch.nn.Module):
    """Actor-II's stand-in: sample() returns fixed next actions and log-probabilities and records what it was fed."""

    def __init__(self, actions: torch.Tensor, log_probs: torch.Tensor):
        super().__init__()
        self.actions, self.log_probs, self.fed = actions, log_probs, []

    def sample(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        self.fed.append(obs)
        return self.actions, self.log_probs


def mixed_batch() -> "cq.Batch":
    """Terminated rows (1) next to truncated and ongoing ones (0: a truncated step is stored as not terminal)."""
    return random_batch(B, seed=1)._replace(terminations=torch.tensor([1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0]))


TOL = {"atol": 1e-5, "rtol": 1e-4}


@pytest.mark.parametrize("critic_modes", ["ETT", "ETE", "EET", "EEE"])
def test_critic_target_and_loss_by_hand(critic_modes):
    # bugs caught: (1 - done) dropped or inverted; gamma dropped; + alpha log pi (the entropy's sign); max or mean
    # instead of min over the twins; the 0.5 dropped; the joint pass's statistics over one half only, or the joint
    # pass run as two; Critic-II and Critic-III in each other's mode or order; Actor-II fed s_t instead of s_{t+1};
    # the joint pass's target half not detached, or Critic-III outside no_grad (the gradient check)
    m = build("bn", critic_modes=critic_modes, gamma=0.9)
    perturb_running_stats(m.qf)
    data = mixed_batch()
    g = torch.Generator().manual_seed(7)
    next_actions, next_log_pi = torch.rand(B, ACT_DIM, generator=g) * 2 - 1, torch.randn(B, generator=g)
    policy = FixedPolicy(next_actions, next_log_pi)
    running = running_stats(m.qf)
    no_step = torch.optim.SGD(m.qf.parameters(), lr=0.0)  # keeps the parameters; the gradient stays in .grad
    metrics = update_steps(m, actor=policy, alpha=torch.tensor(0.3), q_optimizer=no_step)[0](data)
    assert len(policy.fed) == 1 and torch.equal(policy.fed[0], data.next_obs)

    x, x_next = torch.cat([data.obs, data.actions], 1), torch.cat([data.next_obs, next_actions], 1)
    if critic_modes[1:] == "TT":  # one pass; batch statistics over all 2B rows
        both, _ = by_hand(m.qf.net, torch.cat([x, x_next]), "T", running)
        q, next_q = both[:, :B, 0], both[:, B:, 0]
    else:  # Critic-III first: in T it moves the running statistics that an E Critic-II then uses
        next_q, running = by_hand(m.qf.net, x_next, critic_modes[2], running)
        q = by_hand(m.qf.net, x, critic_modes[1], running)[0][..., 0]
        next_q = next_q[..., 0]
    soft_next_value = torch.minimum(next_q[0], next_q[1]) - 0.3 * next_log_pi
    target = (data.rewards + 0.9 * (1 - data.terminations) * soft_next_value).detach()
    loss = 0.5 * ((q[0] - target).square().mean() + (q[1] - target).square().mean())
    torch.testing.assert_close(metrics["losses/qf_loss"], loss.detach(), **TOL)
    torch.testing.assert_close(metrics["losses/qf_values"], q.detach().mean(), **TOL)
    for p, want in zip(m.qf.parameters(), torch.autograd.grad(loss, list(m.qf.parameters())), strict=True):
        torch.testing.assert_close(p.grad, want, **TOL)


@pytest.mark.parametrize("target_entropy", [-50.0, 50.0])
@pytest.mark.parametrize(("critic_modes", "mix"), [("ETT", False), ("TTT", False), ("TTT", True)])
def test_actor_and_temperature_losses_by_hand(critic_modes, mix, target_entropy):
    # bugs caught: max instead of min over the twins in Critic-I; - alpha log pi in the actor loss; Critic-I in the
    # other mode; the temperature loss's sign flipped, or + H_target; alpha not refreshed from log alpha; a_mean_diff
    # over the policy's actions only (not Critic-I's whole batch); Critic-I's batch not kept for the Q bias
    m = build("bn", critic_modes=critic_modes, critic_i_mix_ratio=2 if mix else 0)
    perturb_running_stats(m.qf)
    data, extra = mixed_batch(), random_batch(B // 2, seed=2) if mix else None
    actor0, running = copy.deepcopy(m.actor), running_stats(m.qf)
    log_alpha = torch.tensor(math.log(0.3), requires_grad=True)
    alpha = log_alpha.detach().exp()
    no_step = torch.optim.SGD(m.actor.parameters(), lr=0.0)
    torch.manual_seed(3)
    temperature = {"log_alpha": log_alpha, "alpha": alpha, "target_entropy": target_entropy}
    _, update_actor = update_steps(
        m, **temperature, actor_optimizer=no_step, alpha_optimizer=torch.optim.Adam([log_alpha], lr=0.1)
    )
    metrics = update_actor(data, extra)

    torch.manual_seed(3)  # the same noise: Actor-I's sample
    cq.set_mode(actor0, m.args.actor_modes[0])
    pi, log_pi = actor0.sample(data.obs)
    x = torch.cat([data.obs, pi], 1)
    if mix:
        x = torch.cat([x, torch.cat([extra.obs, extra.actions], 1)])
    q = by_hand(m.qf.net, x, critic_modes[0], running)[0][:, :B, 0]
    loss = (0.3 * log_pi - torch.minimum(q[0], q[1])).mean()
    torch.testing.assert_close(metrics["losses/actor_loss"], loss.detach(), **TOL)
    for p, want in zip(m.actor.parameters(), torch.autograd.grad(loss, list(actor0.parameters())), strict=True):
        torch.testing.assert_close(p.grad, want, **TOL)
    # temperature: -alpha (log pi + H_target); alpha rises when the entropy -log pi is below its target
    torch.testing.assert_close(metrics["losses/alpha_loss"], -(0.3 * (log_pi.detach() + target_entropy)).mean(), **TOL)
    assert (log_alpha.item() > math.log(0.3)) == (target_entropy > 0) and torch.equal(alpha, log_alpha.detach().exp())
    a_c = x[:, OBS_DIM:].detach()  # every action of Critic-I's batch
    torch.testing.assert_close(
        metrics["diagnostics/a_mean_diff"], torch.linalg.vector_norm(a_c.mean(0) - data.actions.mean(0)), **TOL
    )
    torch.testing.assert_close(
        metrics["diagnostics/a_var_diff"], torch.linalg.vector_norm(a_c.var(0) - data.actions.var(0)), **TOL
    )
    torch.testing.assert_close(m.qf.critic_i_batch, x.detach(), **TOL)


class StepLog(gym.Wrapper):
    """Records each step: its observation, the action the environment got, reward and flags."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.steps: list[dict] = []

    def reset(self, **kwargs):
        self.obs, info = self.env.reset(**kwargs)
        return self.obs, info

    def step(self, action):
        next_obs, reward, terminated, truncated, info = self.env.step(action)
        self.steps.append({"obs": self.obs, "action": np.array(action), "reward": reward, "next_obs": next_obs})
        self.steps[-1] |= {"terminated": terminated, "truncated": truncated}
        self.obs = next_obs
        return next_obs, reward, terminated, truncated, info


def test_evaluation_acts_deterministically_in_env_units_and_moves_nothing():
    # bugs caught: the env fed the policy's [-1, 1] action instead of its own units; a stochastic evaluation action or
    # one from the running statistics' opposite (a T pass on one state); a running statistic moved by evaluation; a
    # return summed over the wrong steps. (The Q bias is REDQ's estimate, tested with CrossQ's units in test_q_bias.py)
    env = StepLog(gym.make("Pendulum-v1", max_episode_steps=6))  # actions in [-2, 2]
    env.reset(seed=0)
    args = cq.Args(actor_norm="bn", critic_norm="bn", actor_hidden=(8,), critic_width=8, eval_episodes=2)
    torch.manual_seed(0)
    actor = cq.Actor(env, args.actor_hidden, cq.norm_config(args, "bn"))
    perturb_running_stats(actor)
    with torch.no_grad():
        actor.net.net[-1].bias[0, 0, 0] = 1.5  # tanh(mean) far from 0, so that units matter
    before = {k: v.clone() for k, v in actor.state_dict().items()}
    result = cq.evaluate(actor, env, args.eval_episodes, torch.device("cpu"))
    assert all(torch.equal(v, actor.state_dict()[k]) for k, v in before.items())
    assert len(env.steps) == 12 and result.keys() == {"eval/episodic_return"}
    obs = torch.as_tensor(np.array([s["obs"] for s in env.steps]), dtype=torch.float32)
    mean = by_hand(actor.net, obs, "E", running_stats(actor))[0][0, :, :1]
    np.testing.assert_allclose(
        np.array([s["action"] for s in env.steps]), 2 * torch.tanh(mean).detach().numpy(), rtol=1e-5
    )
    assert result["eval/episodic_return"] == pytest.approx(sum(s["reward"] for s in env.steps) / 2, rel=1e-6)


# ---- the training loop ----

STEPS: dict[bytes, dict] = {}  # every step of the test Hopper, by its next observation


def make_test_hopper(**kwargs) -> gym.Env:
    """Hopper-v4 (it terminates when it falls) with actions rescaled to [0, 4] and episodes truncated at 20 steps."""
    from gymnasium.envs.mujoco.hopper_v4 import HopperEnv

    class Logged(StepLog):
        def step(self, action):
            result = super().step(action)
            STEPS[result[0].tobytes()] = self.steps[-1]
            return result

    low, high = np.zeros(3, np.float32), np.full(3, 4.0, np.float32)
    return Logged(gym.wrappers.TimeLimit(gym.wrappers.RescaleAction(HopperEnv(**kwargs), low, high), 20))


def test_training_loop_storage_scaling_acting_and_policy_delay(tmp_path, monkeypatch):
    # bugs caught: a warm-up action stored in the env's units (scale_action skipped) or the policy's [-1, 1] action
    # sent to the env as is; the critic fed env units; a truncated step stored as terminal, a terminated one as not,
    # or the reset observation stored as a step's next observation; acting without set_mode(actor, "E") (a batch of
    # one moves BatchRenorm's running statistics); the actor updated at every critic update, not every third
    stored, acting, critic_max, calls = [], [], [], []

    class RecordingBuffer(cq.ReplayBuffer):
        def add(self, obs, action, reward, next_obs, terminated):
            stored.append((obs.copy(), np.array(action), next_obs.copy(), terminated))
            super().add(obs, action, reward, next_obs, terminated)

    class RecordingActor(cq.Actor):
        def sample(self, obs, generator=None):
            if len(obs) > 1 or generator is not None:  # an update, or the Q-bias estimate (tested in test_q_bias.py)
                return super().sample(obs, generator)
            before = [b.clone() for b in self.buffers()]
            result = super().sample(obs)
            acting.append((self.training, all(torch.equal(a, b) for a, b in zip(before, self.buffers(), strict=True))))
            return result

    class RecordingCritic(cq.TwinCritic):
        def forward(self, obs, actions):
            critic_max.append(actions.detach().abs().max().item())
            return super().forward(obs, actions)

    real_update_steps = cq.update_steps

    def recording_update_steps(*a):
        update_critic, update_actor = real_update_steps(*a)
        return (lambda *d: calls.append("critic") or update_critic(*d)), (
            lambda *d: calls.append("actor") or update_actor(*d)
        )

    monkeypatch.setattr(cq, "update_steps", recording_update_steps)
    for name, cls in (("ReplayBuffer", RecordingBuffer), ("Actor", RecordingActor), ("TwinCritic", RecordingCritic)):
        monkeypatch.setattr(cq, name, cls)
    if "CrossQTestHopper-v0" not in gym.registry:
        gym.register("CrossQTestHopper-v0", entry_point=make_test_hopper)
    monkeypatch.chdir(tmp_path)
    args = cq.Args(
        env_id="CrossQTestHopper-v0",
        total_timesteps=100,
        learning_starts=40,
        batch_size=8,
        actor_hidden=(8, 8),
        critic_width=8,
    )
    args.brn_warmup_steps, args.eval_freq, args.eval_episodes, args.checkpoint_freq = 0, 1000, 1, 0
    assert cq.main(args)["status"] == "completed"

    kinds = []
    for i, (obs, action, next_obs, terminated) in enumerate(stored):
        step = STEPS[next_obs.tobytes()]
        np.testing.assert_array_equal(obs, step["obs"])
        # SB3's scale_action
        np.testing.assert_allclose(action, 2 * (step["action"] - 0.0) / (4.0 - 0.0) - 1, atol=1e-6)
        assert terminated == step["terminated"]
        if i + 1 < len(stored):  # the next transition continues the episode unless it ended
            assert np.array_equal(stored[i + 1][0], next_obs) == (not (step["terminated"] or step["truncated"]))
        kinds.append("terminated" if step["terminated"] else "truncated" if step["truncated"] else "ongoing")
    assert {"terminated", "truncated", "ongoing"} <= set(kinds)
    assert max(np.abs(a).max() for _, a, _, _ in stored) <= 1 and max(critic_max) <= 1
    assert max(STEPS[n.tobytes()]["action"].max() for _, _, n, _ in stored[:40]) > 3  # warm-up: env units, up to 4
    assert len(acting) == 60 and all(not training and unchanged for training, unchanged in acting)
    assert calls == ["critic", "critic", "critic", "actor"] * 20


def test_main_tunes_alpha_toward_minus_the_action_dim_at_the_actors_rate(tmp_path, monkeypatch):
    # bugs caught: the temperature's Adam built with --q-lr instead of CrossQ's --policy-lr (the two are equal at the
    # defaults, so they are set apart here); the target entropy +|A| instead of -|A|, or -1 whatever |A|; the critics'
    # optimizer on --policy-lr or the actor's on --q-lr; an optimizer given another network's parameters
    seen = {}
    real_update_steps = cq.update_steps

    def update_steps(nets, optimizers, temperature, args):
        seen.update(nets=nets, optimizers=optimizers, temperature=temperature)
        return real_update_steps(nets, optimizers, temperature, args)

    monkeypatch.setattr(cq, "update_steps", update_steps)
    if "CrossQTestHopper-v0" not in gym.registry:
        gym.register("CrossQTestHopper-v0", entry_point=make_test_hopper)
    monkeypatch.chdir(tmp_path)
    args = cq.Args(
        env_id="CrossQTestHopper-v0",
        total_timesteps=13,
        learning_starts=10,
        batch_size=8,
        actor_hidden=(8, 8),
        critic_width=8,
    )
    args.policy_lr, args.q_lr, args.eval_freq, args.eval_episodes, args.checkpoint_freq = 2e-4, 5e-4, 1000, 1, 0
    assert cq.main(args)["status"] == "completed"
    (actor, qf), optimizers, temperature = seen["nets"], seen["optimizers"], seen["temperature"]
    assert temperature.target_entropy == -3.0  # -|A|: Hopper has 3 torques
    for optimizer, params, lr in (
        (optimizers.qf, qf.parameters(), 5e-4),
        (optimizers.actor, actor.parameters(), 2e-4),
        # CrossQ (and SB3): the entropy coefficient learns at the actor's rate
        (optimizers.alpha, [temperature.log_alpha], 2e-4),
    ):
        (group,) = optimizer.param_groups
        assert isinstance(optimizer, torch.optim.Adam) and group["lr"] == lr
        assert [id(p) for p in group["params"]] == [id(p) for p in params]
    sgd = cq.make_optimizer([torch.zeros(1, requires_grad=True)], cq.Args(optimizer="sgd"), 0.05)
    assert isinstance(sgd, torch.optim.SGD) and sgd.param_groups[0]["lr"] == 0.05


# ---- BatchRenorm against its formulas ----


def brn(features: int, warmup: int, momentum: float = 0.01, eps: float = 1e-3, members: int = 1) -> "cq.BatchRenorm":
    cfg = cq.NormConfig("brn", "before-linear", momentum, eps, warmup, 3.0, 5.0)
    layer = cq.make_norm(cfg, members, features)
    assert isinstance(layer, cq.BatchRenorm)
    return layer


def test_brn_warmup_is_batchnorm_bit_for_bit():
    torch.manual_seed(0)
    layer, reference = brn(4, warmup=5, members=2), cq.MemberBatchNorm(8, eps=1e-3, momentum=0.01)
    torch.nn.init.normal_(layer.weight)
    torch.nn.init.normal_(layer.bias)
    reference.load_state_dict(layer.state_dict())
    plain, plain_layer = torch.nn.BatchNorm1d(8, eps=1e-3, momentum=0.01), brn(8, warmup=5)
    for step in range(5):
        x = (torch.randn(2, 4, 16) * 3 + step).requires_grad_()
        x_ref = x.detach().clone().requires_grad_()
        out, out_ref = layer(x), reference(x_ref)
        assert torch.equal(out, out_ref)
        out.square().sum().backward()
        out_ref.square().sum().backward()
        assert torch.equal(x.grad, x_ref.grad)
        assert torch.equal(layer.running_mean, reference.running_mean) and torch.equal(
            layer.running_var, reference.running_var
        )
        # and torch.nn.BatchNorm1d on the usual [B, F] layout
        rows = torch.randn(16, 8) * 2 + 1
        assert torch.allclose(plain_layer(rows.T[None])[0].T, plain(rows), atol=1e-6)
        assert torch.allclose(plain_layer.running_mean, plain.running_mean) and torch.allclose(
            plain_layer.running_var, plain.running_var
        )
    assert layer.host_steps == 5 and int(layer.num_batches_tracked) == 5


def renorm_reference(x, layer, running_mean, running_var, detach: bool):
    """Ioffe (2017) with the running statistics before the step: [F, B] -> [F, B]."""
    mean, var = x.mean(1), x.var(1, unbiased=False)
    std, running_std = (var + layer.eps).sqrt(), (running_var + layer.eps).sqrt()
    r = (std.detach() if detach else std) / running_std
    d = ((mean.detach() if detach else mean) - running_mean) / running_std
    r, d = r.clamp(1 / layer.rmax, layer.rmax), d.clamp(-layer.dmax, layer.dmax)
    return (
        ((x - mean[:, None]) / std[:, None] * r[:, None] + d[:, None]) * layer.weight[:, None] + layer.bias[:, None],
        r,
        d,
    )


def test_brn_after_warmup_clips_and_detaches_r_and_d():
    torch.manual_seed(0)
    layer = brn(6, warmup=2, momentum=0.1)
    torch.nn.init.normal_(layer.weight)
    torch.nn.init.normal_(layer.bias)
    for _ in range(2):
        layer(torch.randn(1, 6, 32))
    # features 0-1 close to the running stats (r, d inside their clips), 2-3 wide (r clipped), 4-5 shifted (d clipped)
    scale, shift = torch.tensor([1.1, 0.9, 20.0, 30.0, 1.0, 1.0]), torch.tensor([0.2, -0.1, 0.0, 0.0, 40.0, -40.0])
    x = (torch.randn(6, 32) * scale[:, None] + shift[:, None]).requires_grad_()
    old_mean, old_var = layer.running_mean.clone(), layer.running_var.clone()
    expected, r, d = renorm_reference(x, layer, old_mean, old_var, detach=True)
    leaky, _, _ = renorm_reference(x, layer, old_mean, old_var, detach=False)
    out = layer(x[None])[0]
    assert torch.allclose(out, expected, atol=1e-5)
    assert (
        torch.all((r[:2] > 1 / 3) & (r[:2] < 3) & (d[:2].abs() < 5))
        and torch.all(r[2:4] == 3)
        and torch.all(d[4:].abs() == 5)
    )
    # r and d are constants for autograd: the gradient matches the detached formula, not the other
    w = torch.randn(6, 32)
    (grad,) = torch.autograd.grad((out * w).sum(), x)
    (grad_detached,) = torch.autograd.grad((expected * w).sum(), x)
    (grad_leaky,) = torch.autograd.grad((leaky * w).sum(), x)
    assert torch.allclose(grad, grad_detached, atol=1e-5) and not torch.allclose(grad, grad_leaky, atol=1e-3)
    # running statistics: PyTorch momentum convention, unbiased batch variance
    assert torch.allclose(layer.running_mean, old_mean + 0.1 * (x.detach().mean(1) - old_mean), atol=1e-6)
    assert torch.allclose(layer.running_var, old_var + 0.1 * (x.detach().var(1) - old_var), rtol=1e-5)
    assert layer.host_steps == 3 and int(layer.num_batches_tracked) == 3


def test_brn_eval_uses_running_stats_and_moves_nothing():
    torch.manual_seed(0)
    layer = brn(4, warmup=1)
    torch.nn.init.normal_(layer.weight)
    torch.nn.init.normal_(layer.bias)
    for _ in range(3):
        layer(torch.randn(1, 4, 16) * 2 + 1)
    state = copy.deepcopy(layer.state_dict())
    layer.eval()
    x = torch.randn(1, 4, 16) * 5
    x_hat = (x[0] - layer.running_mean[:, None]) / (layer.running_var[:, None] + layer.eps).sqrt()
    expected = x_hat * layer.weight[:, None] + layer.bias[:, None]
    assert torch.allclose(layer(x)[0], expected, atol=1e-6)
    assert all(torch.equal(v, layer.state_dict()[k]) for k, v in state.items()) and layer.host_steps == 3


def test_brn_state_dict_restores_the_warmup_count():
    torch.manual_seed(0)
    trained = brn(4, warmup=3)
    for _ in range(3):
        trained(torch.randn(1, 4, 16))
    restored, fresh = brn(4, warmup=3), brn(4, warmup=3)
    restored.load_state_dict(trained.state_dict())
    fresh.load_state_dict(trained.state_dict() | {"num_batches_tracked": torch.tensor(0)})
    assert restored.host_steps == 3 and fresh.host_steps == 0
    x = torch.randn(1, 4, 16) * 4 + 3
    out_trained, out_restored, out_fresh = trained(x), restored(x), fresh(x)
    assert torch.equal(out_trained, out_restored)  # both past warmup: renormalized
    assert not torch.allclose(out_trained, out_fresh, atol=1e-3)  # still warming up: plain BN


def reference_warmup_counts(
    actor_modes: str, critic_modes: str, critic_updates: int, delay: int
) -> list[tuple[str, int, int]]:
    """(update, actor's count, critic's count) after each update of the first `critic_updates` critic updates (and the
    actor updates among them) in the authors' SBX (CrossQ/sbx/sac/sac.py), whose update_mode letters are [Actor-I,
    Actor-II, Critic-I, Critic-II, Critic-III]: a T apply advances a BatchRenorm's `steps` where its batch_stats are
    kept. update_critic keeps the joint pass (crossq_style needs Critic-II = Critic-III); update_actor keeps Actor-I's
    and drops Critic-I's (`qf_pi, _ = ...`); _train keeps Actor-II's (actor_state_updates) only `if update_mode[0] ==
    "E"`. adityab/CrossQ and araffin/sbx run Actor-I and the joint pass in T, Actor-II and Critic-I in E: the same."""
    mode, actor, critic, after = actor_modes + critic_modes, 0, 0, []
    for n in range(1, critic_updates + 1):
        critic += mode[3] == "T"
        actor += mode[1] == "T" and mode[0] == "E"
        after.append(("critic", actor, critic))
        if n % delay == 0:
            actor += mode[0] == "T"
            after.append(("actor", actor, critic))
    return after


def brn_layers(net: torch.nn.Module) -> list["cq.BatchRenorm"]:
    return [m for m in net.modules() if isinstance(m, cq.BatchRenorm)]


def record_brn_branches(nets: dict[str, torch.nn.Module], seen: list, context=lambda: None) -> None:
    """On each T pass of a network: (its name, whether its first BatchRenorm renormalized, context())."""
    for name, net in nets.items():

        def hook(module, inputs, output, name=name):
            if module.training:
                seen.append((name, module.renormalized, context()))

        brn_layers(net)[0].register_forward_hook(hook)


@pytest.mark.parametrize(("actor_modes", "critic_modes"), [("TT", "ETT"), ("TT", "TTT"), ("ET", "ETT"), ("TE", "TTT")])
def test_brn_warmup_counts_updates_as_crossqs_code(actor_modes, critic_modes):
    # bug caught: BatchRenorm counting its training forwards (brn_count "forwards" in norm_config), so that Actor-II's
    # T passes advance the TT actor's count (it left its warm-up after 30 of the 90 critic updates CrossQ waits here)
    # and a T Critic-I's the critic's: counts of 60 and 60 instead of 15 and 45 after 45 updates
    warmup, delay = 10, 3
    m = build("brn", actor_modes=actor_modes, critic_modes=critic_modes, brn_warmup_steps=warmup, policy_delay=delay)
    expected = iter(reference_warmup_counts(actor_modes, critic_modes, 45, delay))
    now = {"actor": 0, "critic": 0}  # the reference counts while an update runs
    seen = []
    record_brn_branches({"actor": m.actor, "critic": m.qf}, seen, lambda: dict(now))
    update_critic, update_actor = update_steps(m)
    for i, (update, actor_count, critic_count) in enumerate(expected):
        data = random_batch(B, seed=i)
        if update == "critic":
            update_critic(data)
        else:
            update_actor(data, None)
        now = {"actor": actor_count, "critic": critic_count}
        for name, net in (("actor", m.actor), ("critic", m.qf)):
            counts = {(layer.host_steps, int(layer.num_batches_tracked)) for layer in brn_layers(net)}
            assert counts == {(now[name], now[name])}, (update, name, counts, now)
    # every T pass took the branch of the reference count at its time: plain BN below --brn-warmup-steps,
    # then renormalizing
    assert all(renormalized == (counts[name] >= warmup) for name, renormalized, counts in seen)
    for name in ("actor", "critic"):  # and each network went through its switch within the run
        assert {r for net, r, _ in seen if net == name} == {False, True}, name


@pytest.mark.parametrize(("actor_modes", "critic_modes"), [("TT", "ETT"), ("TT", "TTT"), ("ET", "TTT"), ("TE", "ETT")])
def test_cudagraphs_record_each_step_past_every_warmup_switch(actor_modes, critic_modes):
    # bug caught: the critic step recorded after --brn-warmup-steps + 10 calls under actor TT, when the actor has had a
    # third as many updates: its Actor-II is still plain BN, and every replay would repeat that branch for good
    warmup, delay = 10, 3
    m = build("brn", actor_modes=actor_modes, critic_modes=critic_modes, brn_warmup_steps=warmup, policy_delay=delay)
    record = dict(zip(("critic", "actor"), cq.cudagraph_warmups(m.args), strict=True))
    seen = []
    record_brn_branches({"actor": m.actor, "critic": m.qf}, seen)
    state = ("actor", "qf", "q_opt", "actor_opt", "log_alpha", "alpha", "alpha_opt")

    def step(kind: str, data) -> None:
        update_critic, update_actor = update_steps(m)  # on m's networks of now (a copy of them restored below)
        if kind == "critic":
            update_critic(data)
        else:
            update_actor(data, None)

    branches, calls = {}, {"critic": 0, "actor": 0}
    for n in range(1, record["critic"] + record["actor"] * delay + 1):
        data = random_batch(B, seed=n)
        for kind in ("critic", "actor") if n % delay == 0 else ("critic",):
            calls[kind] += 1
            step(kind, data)
            if calls[kind] == record[kind]:
                # CudaGraphModule's `warmup`-th call runs the step (the update above), then runs it again under capture,
                # whose branches every replay repeats: that run here, on a copy that is then dropped
                saved = copy.deepcopy({k: getattr(m, k) for k in state})
                seen.clear()
                step(kind, data)
                branches[kind] = [renormalized for _, renormalized, _ in seen]
                for k, v in saved.items():
                    setattr(m, k, v)
    assert branches["critic"] and branches["actor"]  # each step has a T pass of BatchRenorm to record
    assert all(branches["critic"]) and all(branches["actor"]), branches


def test_main_counts_the_brn_warmup_in_updates(tmp_path, monkeypatch):
    # bug caught: a training loop whose updates do not advance the warm-up as the update functions do (counts of
    # training forwards in model.pt: 80 for the actor, 80 for the critic, instead of 20 and 60)
    monkeypatch.chdir(tmp_path)
    args = cq.Args(
        env_id="Pendulum-v1", total_timesteps=100, learning_starts=40, batch_size=8, actor_hidden=(8,), critic_width=8
    )
    args.actor_modes, args.critic_modes, args.brn_warmup_steps, args.policy_delay = "TT", "TTT", 10, 3
    args.eval_freq, args.eval_episodes, args.checkpoint_freq, args.save_model = 1000, 1, 0, True
    summary = cq.main(args)
    assert summary["status"] == "completed" and summary["updates"] == 60
    saved = torch.load(os.path.join(summary["run_dir"], "model.pt"))
    (_, actor_count, critic_count) = reference_warmup_counts("TT", "TTT", 60, 3)[-1]
    for net, count in (("actor", actor_count), ("qf", critic_count)):
        tracked = {int(v) for k, v in saved[net].items() if k.endswith("num_batches_tracked")}
        assert tracked == {count}, (net, tracked)


# ---- networks and defaults ----


def test_actor_density_and_log_std_clip_match_crossq():
    torch.manual_seed(0)
    actor = cq.Actor(FAKE_ENV, (8,), cq.NormConfig("none"))
    with torch.no_grad():
        actor.net.net[-1].bias[0, ACT_DIM:, 0] = torch.tensor([50.0, -50.0])  # log std far outside [-20, 2]
    obs = torch.randn(64, OBS_DIM)
    mean, log_std = actor(obs)
    assert torch.all(log_std[:, 0] == 2.0) and torch.all(log_std[:, 1] == -20.0)
    with torch.no_grad():
        actor.net.net[-1].bias[0, ACT_DIM:, 0] = torch.tensor([0.3, -1.0])
    mean, log_std = actor(obs)
    torch.manual_seed(1)
    noise = torch.randn_like(mean)
    torch.manual_seed(1)
    action, log_prob = actor.sample(obs)
    u = (mean + log_std.exp() * noise).double()
    reference = torch.distributions.Normal(mean.double(), log_std.exp().double()).log_prob(u) - torch.log1p(
        -torch.tanh(u).square()
    )
    assert torch.allclose(action, torch.tanh(u).float())  # in [-1, 1] whatever the bounds ([-2, 2] here)
    assert torch.allclose(log_prob.double(), reference.sum(-1), atol=1e-4)


def test_defaults_are_crossq():
    args = cq.Args()
    assert (args.critic_width, args.actor_hidden, args.batch_size) == (2048, (256, 256), 256)
    assert (args.learning_starts, args.buffer_size, args.env_id) == (5000, 1_000_000, "Humanoid-v4")
    assert (args.policy_lr, args.q_lr, args.adam_beta1, args.policy_delay, args.gamma, args.alpha) == (
        1e-3,
        1e-3,
        0.5,
        3,
        0.99,
        1.0,
    )
    assert (args.actor_modes, args.critic_modes, args.actor_norm, args.critic_norm) == ("TT", "ETT", "brn", "brn")
    assert not hasattr(args, "tau") and not hasattr(args, "target_norm_stats")
    qf = cq.TwinCritic(FAKE_ENV, 16, cq.norm_config(args, args.critic_norm))
    # CrossQ's layout: BRN on the input and after every hidden ReLU, i.e. before every Linear
    kinds = [type(layer).__name__ for layer in qf.net.net]
    assert kinds == ["BatchRenorm", "EnsembleLinear", "ReLU"] * 2 + ["BatchRenorm", "EnsembleLinear"]
    layer = qf.net.net[0]
    assert (layer.momentum, layer.eps, layer.warmup_steps, layer.rmax, layer.dmax) == (0.01, 1e-3, 100_000, 3.0, 5.0)
    optimizer = cq.make_optimizer(qf.parameters(), args, args.q_lr)
    assert optimizer.defaults["betas"] == (0.5, 0.999) and optimizer.defaults["lr"] == 1e-3


# ---- the command line ----


def run_cli(tmp_path: Path, *flags: str) -> subprocess.CompletedProcess:
    env = os.environ | {"MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}  # tiny networks: one thread is faster
    return subprocess.run(
        [sys.executable, str(SCRIPT), *flags], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600
    )


TINY = (
    "--env-id",
    "Hopper-v4",
    "--critic-width",
    "32",
    "--actor-hidden",
    "16",
    "16",
    "--batch-size",
    "16",
    "--learning-starts",
    "100",
)


def test_cli_smoke_hopper(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    flags = (
        "--total-timesteps",
        "300",
        "--log-freq",
        "50",
        "--eval-freq",
        "300",
        "--eval-episodes",
        "1",
        "--brn-warmup-steps",
        "50",
    )
    result = run_cli(tmp_path, *TINY, *flags)
    assert result.returncode == 0, result.stderr
    (run_dir,) = (tmp_path / "runs").iterdir()
    assert run_dir.name.startswith("Hopper-v4__crossq_mabn__1__")
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["steps"] == 300 and summary["updates"] == 200
    assert math.isfinite(summary["final_eval_return"]) and summary["update_sps"] > 0
    config = json.loads((run_dir / "config.json").read_text())
    assert (
        config["script"] == "crossq_mabn.py" and config["args"]["critic_width"] == 32 and "torch" in config["versions"]
    )
    events = EventAccumulator(str(run_dir))
    events.Reload()
    assert SECTION_6_TAGS <= set(events.Tags()["scalars"])
    assert len(events.Scalars("losses/qf_loss")) >= 4  # the log interval was reached several times
    # the console: the start line (where the run is, how to follow it) and the evaluation line
    note = "Hopper-v4: MuJoCo v4, the version the paper ran (gymnasium's warning that v4 is out of date is not shown)"
    assert f"run runs/{run_dir.name} on cpu; {note}; follow it with: tensorboard --logdir runs" in result.stdout
    assert "out of date" not in result.stderr  # gymnasium's own warning, left out
    assert "step 300/300  eval return" in result.stdout


def test_cli_divergence_ends_cleanly(tmp_path):
    flags = (
        "--critic-modes",
        "TTT",
        "--q-lr",
        "1e10",
        "--policy-lr",
        "1e10",
        "--total-timesteps",
        "400",
        "--log-freq",
        "50",
    )
    result = run_cli(tmp_path, *TINY, *flags, "--eval-freq", "400", "--eval-episodes", "1")
    assert result.returncode == 3, result.stderr
    assert "diverged at step" in result.stderr and "Traceback" not in result.stderr
    (run_dir,) = (tmp_path / "runs").iterdir()
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "diverged" and 100 < summary["steps"] < 400


class UnboundedActions(gym.Env):
    observation_space = gym.spaces.Box(-1.0, 1.0, (2,))
    action_space = gym.spaces.Box(-np.inf, np.inf, (1,))


BAD_INPUT = [
    ({"critic_i_mix_ratio": 2}, "needs --critic-norm bn or brn and Critic-I in T mode"),
    (
        {"critic_i_mix_ratio": 2, "critic_modes": "TTT", "critic_norm": "ln"},
        "needs --critic-norm bn or brn and Critic-I in T mode",
    ),
    ({"critic_i_mix_ratio": -1}, "--critic-i-mix-ratio must be >= 0"),
    ({"critic_i_mix_ratio": 300, "critic_modes": "TTT"}, "mixes in batch_size // ratio = 0 rows"),
    ({"batch_size": 1}, "--batch-size 1 is too small for brn"),
    ({"batch_size": 0, "actor_norm": "none", "critic_norm": "none"}, "--batch-size must be positive, got 0"),
    ({"learning_starts": 10, "total_timesteps": 10}, "must be below --total-timesteps"),
    ({"learning_starts": 0, "total_timesteps": 0}, "must be below --total-timesteps"),
    # every number's range (DESIGN.md section 5)
    ({"seed": -1}, "--seed must be in [0, inf), got -1."),
    ({"learning_starts": -1}, "--learning-starts must be in [0, inf), got -1."),
    ({"buffer_size": 0}, "--buffer-size must be positive, got 0."),
    ({"gamma": 1.5}, "--gamma must be in [0, 1], got 1.5."),
    ({"gamma": float("nan")}, "--gamma must be in [0, 1], got nan."),
    ({"policy_lr": 0.0}, "--policy-lr must be in (0, inf), got 0.0."),
    ({"q_lr": -1e-3}, "--q-lr must be in (0, inf), got -0.001."),
    ({"adam_beta1": 1.0}, "--adam-beta1 must be in [0, 1), got 1.0."),
    ({"adam_beta1": -0.1}, "--adam-beta1 must be in [0, 1), got -0.1."),
    ({"policy_delay": 0}, "--policy-delay must be positive, got 0."),
    ({"alpha": 0.0}, "--alpha must be in (0, inf), got 0.0."),
    ({"actor_hidden": (8, 0)}, "--actor-hidden widths must be positive, got 0."),
    ({"critic_width": 0}, "--critic-width must be positive, got 0."),
    ({"bn_momentum": 0.0}, "--bn-momentum must be in (0, 1], got 0.0."),
    ({"bn_momentum": 1.5}, "--bn-momentum must be in (0, 1], got 1.5."),
    ({"bn_eps": 0.0}, "--bn-eps must be in (0, inf), got 0.0."),
    ({"brn_warmup_steps": -1}, "--brn-warmup-steps must be in [0, inf), got -1."),
    ({"brn_rmax": 0.5}, "--brn-rmax must be in [1, inf), got 0.5."),
    ({"brn_dmax": -1.0}, "--brn-dmax must be in [0, inf), got -1.0."),
    ({"eval_freq": 0}, "--eval-freq must be positive, got 0."),
    ({"eval_episodes": 0}, "--eval-episodes must be positive, got 0."),
    ({"log_freq": 0}, "--log-freq must be positive, got 0."),
    ({"checkpoint_freq": -1}, "--checkpoint-freq must be >= 0"),
    ({"env_id": "NoSuchEnv-v0"}, "unknown --env-id 'NoSuchEnv-v0'"),
    ({"env_id": "CartPole-v1"}, "needs continuous (Box) actions"),
    ({"env_id": "CrossQUnboundedActions-v0"}, "has unbounded actions"),
]


@pytest.mark.parametrize(("overrides", "sentence"), BAD_INPUT)
def test_bad_input_is_refused_before_anything_is_built(overrides, sentence, tmp_path, monkeypatch):
    # bug caught: a range check missing (the run would start, or fail later with a traceback)
    if "CrossQUnboundedActions-v0" not in gym.registry:
        gym.register("CrossQUnboundedActions-v0", entry_point=UnboundedActions)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(cq, "MLP", None)  # building a network would fail loudly
    with pytest.raises(cq.ConfigError) as error:
        cq.main(cq.Args(**overrides))
    assert sentence in str(error.value) and str(error.value).endswith(".")
    assert not (tmp_path / "runs").exists()


def test_every_numeric_flag_has_a_refused_value():
    # bug caught: a numeric flag added without a range check (or without a case above)
    hints = typing.get_type_hints(cq.Args)
    numeric = {name for name, hint in hints.items() if {int, float} & {hint, *typing.get_args(hint)}}
    covered = {k for overrides, _ in BAD_INPUT for k in overrides}
    assert numeric and numeric <= covered, numeric - covered


@pytest.mark.parametrize(
    ("flags", "status", "message"),
    [
        (("--adam-beta1", "1.0"), 1, "error: --adam-beta1 must be in [0, 1), got 1.0."),
        (("--brn-rmax", "0.5"), 1, "error: --brn-rmax must be in [1, inf), got 0.5."),
        (("--critic-modes", "TXT"), 2, "TXT"),  # tyro refuses a wrong choice while parsing
    ],
)
def test_cli_refuses_bad_input_before_building_anything(tmp_path, flags, status, message):
    # bug caught: a check that runs after the run directory is made, or that exits 0 or with a traceback
    result = run_cli(tmp_path, *flags)
    assert result.returncode == status and "Traceback" not in result.stderr
    assert message in (result.stderr.strip().splitlines()[-1] if status == 1 else result.stderr)
    assert not (tmp_path / "runs").exists()
