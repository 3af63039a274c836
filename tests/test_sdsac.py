"""Tests of sdsac_mabn.py: per-step BN modes; SD-SAC's soft target and every loss (critic with Q-clip, actor with
the entropy penalty, temperature) and the diagnostics against computations written out here (the networks by hand,
layer by layer), with the target encoder and target critics perturbed away from the online ones and terminated,
truncated and ongoing rows in one batch; the frame replay buffer; the Atari wrappers (episodic life, FIRE after a
reset); the evaluation's Q bias; the training loop (storage at episode ends, acting, target updates, a stop signal
during an evaluation); a CLI smoke run; the range checks of every numeric flag."""

import copy
import dataclasses
import json
import math
import os
import signal
from pathlib import Path
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F
from conftest import SECTION_6_TAGS, load_script, mlp_by_hand, only_run_dir, run_cli, scalar_tags

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "sdsac_mabn.py"
sd = load_script("sdsac_mabn.py")
MAKE_ENV = sd.make_env

ACTOR_MODES = ["TT", "TE", "ET", "EE"]
CRITIC_MODES = ["TTT", "TTE", "TET", "TEE", "ETT", "ETE", "EET", "EEE"]
OBS_SHAPE = (4, 36, 36)  # the smallest frames the Nature-DQN convolutions take
N_ACTIONS, BATCH = 3, 6
GAMMA, ALPHA, LR = 0.9, 0.3, 0.1


def tiny_args(**kw) -> "sd.Args":
    base = dict(batch_size=BATCH, actor_hidden=(8,), critic_hidden=(8,), env_id="ALE/Pong-v5")
    return sd.Args(**(base | kw))


def tiny_agent(args, seed=0):
    torch.manual_seed(seed)
    encoder = sd.Encoder(OBS_SHAPE)
    actor = sd.Actor(encoder.out_dim, N_ACTIONS, args.actor_hidden, sd.norm_config(args, args.actor_norm))
    qf = sd.TwinCritic(encoder.out_dim, N_ACTIONS, args.critic_hidden, sd.norm_config(args, args.critic_norm))
    encoder_target, qf_target = copy.deepcopy(encoder), copy.deepcopy(qf)
    encoder_target.requires_grad_(False)
    qf_target.requires_grad_(False)
    q_opt = torch.optim.Adam([*encoder.parameters(), *qf.parameters()], lr=1e-3)
    actor_opt = torch.optim.Adam(actor.parameters(), lr=1e-3)
    return encoder, encoder_target, actor, qf, qf_target, q_opt, actor_opt


def tiny_batch(seed=1, n=BATCH) -> "sd.Batch":
    g = torch.Generator().manual_seed(seed)
    return sd.Batch(
        obs=torch.randint(0, 256, (n, *OBS_SHAPE), dtype=torch.uint8, generator=g),
        actions=torch.randint(0, N_ACTIONS, (n,), generator=g),
        returns=torch.randn(n, generator=g),
        next_obs=torch.randint(0, 256, (n, *OBS_SHAPE), dtype=torch.uint8, generator=g),
        discounts=torch.rand(n, generator=g),
        old_entropy=torch.rand(n, generator=g),
    )


def update_steps(args, encoder, encoder_target, actor, qf, qf_target, q_opt=None, actor_opt=None, **temperature):
    """sdsac_mabn.py's update_critic(data) and update_actor(data, buffer_x), built by its update_steps as main builds
    them; temperature: log_alpha, alpha (default --alpha), alpha_opt, target_entropy (default 0)."""
    alpha = temperature.get("alpha", torch.tensor(args.alpha))
    log_alpha, target_entropy = temperature.get("log_alpha", alpha.log()), temperature.get("target_entropy", 0.0)
    nets = sd.Nets(encoder, actor, qf, encoder_target, qf_target)
    optimizers = sd.Optimizers(actor_opt, q_opt, temperature.get("alpha_opt"))
    return sd.update_steps(nets, optimizers, sd.Temperature(log_alpha, alpha, target_entropy), args)


def run_update(args, agent, data, mix=None):
    update_critic, update_actor = update_steps(args, *agent)
    m = update_critic(data)
    return m | update_actor(data, mix)


def record_norm_passes(nets: dict) -> list:
    """Hooks on every norm layer: (net name, training flag, running stats changed, batch rows) per forward."""
    log, handles = [], []
    for name, net in nets.items():
        for module in net.modules():
            if isinstance(module, sd.MemberBatchNorm):
                state = {}

                def pre(mod, inputs, state=state):
                    state["before"] = mod.running_mean.clone()

                def post(mod, inputs, output, name=name, state=state):
                    log.append(
                        (name, mod.training, not torch.equal(state["before"], mod.running_mean), inputs[0].shape[-1])
                    )

                handles += [module.register_forward_pre_hook(pre), module.register_forward_hook(post)]
    return log, handles


def snapshot(*nets: nn.Module) -> list[torch.Tensor]:
    return [t.detach().clone() for net in nets for t in [*net.parameters(), *net.buffers()]]


def same(a: list[torch.Tensor], b: list[torch.Tensor]) -> bool:
    return len(a) == len(b) and all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


# ---- the networks written out, layer by layer ----
def encoder_by_hand(encoder: nn.Module, obs: torch.Tensor) -> torch.Tensor:
    """Nature DQN: pixels / 255, three convolutions (strides 4, 2, 1) with ReLU, flattened."""
    h = obs.float() / 255.0
    for conv in [m for m in encoder.modules() if isinstance(m, nn.Conv2d)]:
        h = torch.relu(F.conv2d(h, conv.weight, conv.bias, conv.stride))
    return h.flatten(1)


def perturbed_agent(args, seed=0):
    """tiny_agent with every norm layer's running statistics and affine parameters far from their initial 0, 1, and
    the target encoder and target critics moved away from the online ones (parameters and running statistics): a pass
    that uses the wrong one of a pair gives another number."""
    encoder, _, actor, qf, _, _, _ = tiny_agent(args, seed)
    g = torch.Generator().manual_seed(seed + 100)

    def randomize_norms(net):
        for mod in net.modules():
            if isinstance(mod, nn.BatchNorm1d):
                mod.running_mean.copy_(torch.randn(mod.running_mean.shape, generator=g))
                mod.running_var.copy_(0.5 + 1.5 * torch.rand(mod.running_var.shape, generator=g))
                mod.weight.copy_(0.5 + torch.rand(mod.weight.shape, generator=g))
                mod.bias.copy_(0.1 * torch.randn(mod.bias.shape, generator=g))

    with torch.no_grad():
        randomize_norms(actor)
        randomize_norms(qf)
        encoder_target, qf_target = copy.deepcopy(encoder), copy.deepcopy(qf)
        randomize_norms(qf_target)
        for p in [*encoder_target.parameters(), *qf_target.parameters()]:
            p.add_(0.5 * p.abs().mean() * torch.randn(p.shape, generator=g))
    encoder_target.requires_grad_(False)
    qf_target.requires_grad_(False)
    return encoder, encoder_target, actor, qf, qf_target


M_STEPS = torch.tensor([3, 2, 1, 3, 2, 3])  # steps in each row's n-step window (n = 3)
TERMINATED = torch.tensor([0.0, 1, 0, 1, 0, 0])  # rows 1, 3 end in a termination; 2, 4 were cut short by a truncation


def loss_batch(seed=1) -> "sd.Batch":
    """Rows ongoing (0, 5: a full window, gamma^3), terminated (1, 3: no bootstrap) and truncated (2, 4: the window
    stops at the episode's end and bootstraps with gamma^m), with the discounts the buffer gives them."""
    data = tiny_batch(seed)
    return data._replace(
        discounts=GAMMA**M_STEPS * (1 - TERMINATED), old_entropy=math.log(N_ACTIONS) * torch.rand(BATCH)
    )


MODES = [("TT", "ETT"), ("EE", "TEE")]  # MA-BN; and E wherever MA-BN has T


@pytest.mark.parametrize("critic_modes", CRITIC_MODES)
@pytest.mark.parametrize("actor_modes", ACTOR_MODES)
def test_every_step_runs_in_its_letters_mode(actor_modes, critic_modes):
    args = tiny_args(actor_modes=actor_modes, critic_modes=critic_modes)
    agent = tiny_agent(args)
    encoder, encoder_target, actor, qf, qf_target, *_ = agent
    # start each network in the opposite mode of its first step, so that no step can rely on a left-over mode
    for net, first_letter in ((actor, actor_modes[1]), (qf, critic_modes[1]), (qf_target, critic_modes[2])):
        net.train(first_letter != "T")
    log, handles = record_norm_passes({"actor": actor, "qf": qf, "qf_target": qf_target})
    data = tiny_batch()
    target_params = [p.clone() for p in [*qf_target.parameters(), *encoder_target.parameters()]]

    update_critic, update_actor = update_steps(args, *agent)
    update_critic(data)
    critic_params = {k: v.clone() for k, v in [*encoder.named_parameters(), *qf.named_parameters()]}
    for p in [*encoder.parameters(), *qf.parameters()]:
        p.grad = None
    update_actor(data, None)
    for h in handles:
        h.remove()

    expected = {
        "actor": [actor_modes[1], actor_modes[0]],  # Actor-II, Actor-I
        "qf": [critic_modes[1], critic_modes[0]],  # Critic-II, Critic-I
        "qf_target": [critic_modes[2], critic_modes[2]],  # Critic-III, Q-clip anchor (Critic-III's mode)
    }
    for name, letters in expected.items():
        passes = [(training, changed) for n, training, changed, _ in log if n == name]
        assert passes == [(letter == "T", letter == "T") for letter in letters], name
    # the actor step leaves every critic parameter (shared encoder included) untouched, with no gradient
    for k, v in [*encoder.named_parameters(), *qf.named_parameters()]:
        assert torch.equal(v, critic_params[k]), k
        assert v.grad is None, k
    # target parameters move only through update_target (their running statistics move in Critic-III T)
    for before, p in zip(target_params, [*qf_target.parameters(), *encoder_target.parameters()], strict=True):
        assert torch.equal(before, p)


def test_critic_i_mix_rows_shape_statistics_only():
    args = tiny_args(critic_modes="TTT", critic_i_mix_ratio=2)
    sd.check_args(args)
    agent = tiny_agent(args)
    data = tiny_batch()
    mix = tiny_batch(seed=7, n=BATCH // 2)
    log, handles = record_norm_passes({"qf": agent[3]})
    metrics_mix = run_update(args, agent, data, mix)
    for h in handles:
        h.remove()
    critic_i = [entry for entry in log if entry[0] == "qf"][-1]
    assert critic_i[1] and critic_i[2] and critic_i[3] == BATCH + BATCH // 2  # T mode, stats moved, mixed rows in
    # the mixed rows change Critic-I's batch statistics and hence the actor's loss, and nothing else
    metrics_plain = run_update(args, tiny_agent(args), data)
    assert not torch.isclose(metrics_mix["losses/actor_loss"], metrics_plain["losses/actor_loss"])
    assert torch.equal(metrics_mix["losses/qf_loss"], metrics_plain["losses/qf_loss"])


def test_critic_i_pass_gives_no_gradient_to_any_critic_row():
    args = tiny_args(critic_modes="TTT", critic_i_mix_ratio=2)
    encoder, encoder_target, actor, qf, qf_target, q_opt, actor_opt = tiny_agent(args)
    mix = tiny_batch(seed=7, n=BATCH // 2)
    _, update_actor = update_steps(args, encoder, encoder_target, actor, qf, qf_target, q_opt, actor_opt)
    update_actor(tiny_batch(), mix)
    assert all(p.grad is None for p in [*encoder.parameters(), *qf.parameters()])
    assert all(p.grad is not None for p in actor.parameters())


@pytest.mark.parametrize("stats", ["frozen", "soft", "copy"])
def test_target_norm_stats(stats):
    args = tiny_args()
    _, _, _, qf, qf_target, *_ = tiny_agent(args)
    for b in sd.norm_buffers(qf):
        b.add_(torch.rand_like(b) + 1.0)
    online = [b.clone() for b in sd.norm_buffers(qf)]
    before = [b.clone() for b in sd.norm_buffers(qf_target)]
    sd.update_target(qf, qf_target, 0.25, stats)
    for o, b, t in zip(online, before, sd.norm_buffers(qf_target), strict=True):
        expected = {"frozen": b, "soft": b + 0.25 * (o - b), "copy": o}[stats]
        torch.testing.assert_close(t, expected)


@pytest.mark.parametrize("norms", [("ln", "none"), ("brn", "brn"), ("none", "bn")])
def test_other_norms_update(norms):
    args = tiny_args(actor_norm=norms[0], critic_norm=norms[1], norm_position="before-linear")
    metrics = run_update(args, tiny_agent(args), tiny_batch())
    assert all(torch.isfinite(v) for v in metrics.values())


def test_q_clip_loss_hand_computed():
    q = torch.tensor([[1.0, 2.0], [3.0, 3.0]], requires_grad=True)
    anchor = torch.tensor([[0.0, 2.6], [1.0, 3.0]])
    target = torch.tensor([1.5, 1.0])
    # member 0: clipped Q = [0.5, 2.1], MSEs plain 0.625 < clipped 1.105; member 1: plain 3.125 > clipped 2.0
    loss = sd.q_clip_loss(q, anchor, target, 0.5)
    torch.testing.assert_close(loss, torch.tensor(1.105 + 3.125))
    loss.backward()
    # member 0 takes the clipped branch, whose Q is clipped on both rows: no gradient; member 1 the plain one
    torch.testing.assert_close(q.grad, torch.tensor([[0.0, 0.0], [1.5, 2.0]]))


def test_entropy_penalty_hand_computed():
    entropy, old = torch.tensor([0.5, 1.0, 0.2]), torch.tensor([0.7, 0.4, 0.2])
    torch.testing.assert_close(sd.entropy_penalty(entropy, old, 0.5), torch.tensor(0.5 * (0.04 + 0.36 + 0.0) / 3))


@pytest.mark.parametrize("sdsac", [True, False])
@pytest.mark.parametrize("actor_modes, critic_modes", MODES)
def test_soft_target_and_critic_loss(actor_modes, critic_modes, sdsac):
    # bugs caught: the target pass (or the Q-clip anchor) on the online encoder instead of encoder_target (the
    # issue's bug: it passed while online and target were identical copies); Critic-III or the anchor on qf instead
    # of qf_target; Actor-II on encoder_target or on s_t; the termination mask dropped (y = R + gamma^m V);
    # gamma applied again on top of the stored gamma^m; the entropy term's sign flipped (+ alpha log pi); min
    # instead of the mean over the twin target critics with --avg-q (or the reverse); the anchor against the online
    # critic; the clip bound c not applied (or Q-clip's max taken as a min); the twin losses averaged instead of summed
    args = tiny_args(
        actor_modes=actor_modes, critic_modes=critic_modes, avg_q=sdsac, q_clip=sdsac, q_clip_c=0.05, alpha=ALPHA
    )
    encoder, encoder_target, actor, qf, qf_target = perturbed_agent(args)
    data = loss_batch()
    enc0, enc_t0, actor0, qf0, qf_t0 = (copy.deepcopy(n) for n in (encoder, encoder_target, actor, qf, qf_target))
    rows = torch.arange(BATCH)
    with torch.no_grad():
        # Actor-II: the online actor on the online encoder's features of s_{t+m}
        next_logp = torch.log_softmax(
            mlp_by_hand(actor0.net, encoder_by_hand(enc0, data.next_obs), actor_modes[1])[0], -1
        )
        # Critic-III: the target critics on the target encoder's features
        q_next = mlp_by_hand(qf_t0.net, encoder_by_hand(enc_t0, data.next_obs), critic_modes[2])
        q_next = (q_next[0] + q_next[1]) / 2 if sdsac else torch.minimum(q_next[0], q_next[1])
        v_next = (next_logp.exp() * (q_next - ALPHA * next_logp)).sum(-1)
        anchor = mlp_by_hand(qf_t0.net, encoder_by_hand(enc_t0, data.obs), critic_modes[2])[:, rows, data.actions]
    q = mlp_by_hand(qf0.net, encoder_by_hand(enc0, data.obs), critic_modes[1])[:, rows, data.actions]
    if sdsac:  # returns that put y on the twins' mean: the plain MSE is small, and the clip (c = 0.05) binds
        data = data._replace(returns=q.detach().mean(0) - data.discounts * v_next + 0.01)
    y = data.returns + GAMMA**M_STEPS * (1 - TERMINATED) * v_next
    assert torch.equal(y[TERMINATED == 1], data.returns[TERMINATED == 1])  # the test's own target: no bootstrap there
    q_opt = torch.optim.SGD([*encoder.parameters(), *qf.parameters()], lr=LR)
    update_critic, _ = update_steps(
        args, encoder, encoder_target, actor, qf, qf_target, q_opt, alpha=torch.tensor(ALPHA)
    )
    metrics = update_critic(data)
    plain = [F.mse_loss(q[k], y) for k in range(2)]
    if sdsac:  # the authors' Q-clip per critic: max(MSE(Q, y), MSE(Qbar + clip(Q - Qbar, -c, c), y))
        clipped = [F.mse_loss(anchor[k] + torch.clamp(q[k] - anchor[k], -0.05, 0.05), y) for k in range(2)]
        loss = torch.maximum(plain[0], clipped[0]) + torch.maximum(plain[1], clipped[1])
        assert clipped[0] > plain[0] and clipped[1] > plain[1]  # the clipped branch wins
    else:
        loss = plain[0] + plain[1]
    torch.testing.assert_close(metrics["losses/qf_loss"], loss.detach())
    torch.testing.assert_close(metrics["losses/qf_values"], q.detach().mean())
    # the step taken is the gradient of that loss (SGD: new = old - lr * grad) on the encoder and both critics
    params0 = [*enc0.parameters(), *qf0.parameters()]
    for new, old, g in zip(
        [*encoder.parameters(), *qf.parameters()], params0, torch.autograd.grad(loss, params0), strict=True
    ):
        torch.testing.assert_close(new.detach(), old.detach() - LR * g)
    # no target parameter moves here (update_target moves them)
    assert same(
        list(encoder_target.parameters()) + list(qf_target.parameters()),
        list(enc_t0.parameters()) + list(qf_t0.parameters()),
    )


@pytest.mark.parametrize(
    "actor_modes, critic_modes, mixed, sdsac", [("TT", "ETT", 0, True), ("EE", "TEE", 0, False), ("TT", "TTT", 3, True)]
)
def test_actor_and_temperature_losses_and_diagnostics(actor_modes, critic_modes, mixed, sdsac):
    # bugs caught: min instead of the mean over the twins in Critic-I with --avg-q (or the reverse); Critic-I on the
    # actor's rows only (no mixed-in rows in its batch statistics); the actor loss's sign flipped; alpha dropped from
    # it; the mixed-in rows in the loss; the entropy penalty on the detached entropy (same value, no gradient) or with
    # beta dropped; the temperature loss's sign flipped (alpha then moves the wrong way); alpha not refreshed from
    # log_alpha; a_mean_diff / a_var_diff over the policy's rows only (not Critic-I's whole batch) or with the variance
    # of the probabilities; critic_i_batch without the mixed-in rows
    args = tiny_args(
        actor_modes=actor_modes,
        critic_modes=critic_modes,
        avg_q=sdsac,
        entropy_penalty=sdsac,
        critic_i_mix_ratio=mixed,
        autotune=True,
    )
    encoder, encoder_target, actor, qf, qf_target = perturbed_agent(args)
    data, mix = loss_batch(), tiny_batch(seed=2, n=mixed) if mixed else None
    log_alpha, alpha, target_entropy = torch.tensor(math.log(ALPHA), requires_grad=True), torch.tensor(ALPHA), 0.5
    enc0, actor0, qf0 = copy.deepcopy(encoder), copy.deepcopy(actor), copy.deepcopy(qf)
    actor_opt, alpha_opt = torch.optim.SGD(actor.parameters(), lr=LR), torch.optim.SGD([log_alpha], lr=LR)
    temperature = dict(log_alpha=log_alpha, alpha=alpha, alpha_opt=alpha_opt, target_entropy=target_entropy)
    _, update_actor = update_steps(args, encoder, encoder_target, actor, qf, qf_target, None, actor_opt, **temperature)
    metrics = update_actor(data, mix)
    obs = torch.cat([data.obs, mix.obs]) if mixed else data.obs
    with torch.no_grad():
        features = encoder_by_hand(enc0, obs)
        q = mlp_by_hand(qf0.net, features, critic_modes[0])[:, :BATCH]  # Critic-I: the online critic, the whole batch
        q_pi = (q[0] + q[1]) / 2 if sdsac else torch.minimum(q[0], q[1])
    logp = torch.log_softmax(mlp_by_hand(actor0.net, features[:BATCH], actor_modes[0])[0], -1)
    probs = logp.exp()
    entropy = -(probs * logp).sum(-1)
    loss = (probs * (ALPHA * logp - q_pi)).sum(-1).mean()
    if sdsac:  # the authors' F.mse_loss(old_entropy, entropy) * beta
        penalty = 0.5 * F.mse_loss(entropy, data.old_entropy)
        torch.testing.assert_close(metrics["losses/entropy_penalty"], penalty.detach())
        loss = loss + penalty
    else:
        assert "losses/entropy_penalty" not in metrics
    torch.testing.assert_close(metrics["losses/actor_loss"], loss.detach())
    torch.testing.assert_close(metrics["losses/entropy"], entropy.detach().mean())
    for new, old, g in zip(
        actor.parameters(), actor0.parameters(), torch.autograd.grad(loss, list(actor0.parameters())), strict=True
    ):
        torch.testing.assert_close(new.detach(), old.detach() - LR * g)
    # the temperature loss alpha * (H - target): d/d log_alpha = alpha * (mean H - target); alpha follows log_alpha
    h = entropy.detach().mean()
    torch.testing.assert_close(metrics["losses/alpha_loss"], ALPHA * (h - target_entropy))
    torch.testing.assert_close(log_alpha.detach(), math.log(ALPHA) - LR * ALPHA * (h - target_entropy))
    assert alpha == log_alpha.detach().exp()
    # a_c: the actions of Critic-I's whole batch (pi's probabilities; the mixed-in rows' buffer actions) against the
    # buffer batch's one-hot actions; the variance of a one-hot action with mean probabilities m is m (1 - m)
    a_c = torch.cat([probs.detach(), F.one_hot(mix.actions, N_ACTIONS).float()]) if mixed else probs.detach()
    m_c, m_b = a_c.mean(0), F.one_hot(data.actions, N_ACTIONS).float().mean(0)
    torch.testing.assert_close(metrics["diagnostics/a_mean_diff"], torch.linalg.norm(m_c - m_b))
    torch.testing.assert_close(metrics["diagnostics/a_var_diff"], torch.linalg.norm(m_c * (1 - m_c) - m_b * (1 - m_b)))
    torch.testing.assert_close(qf.critic_i_batch, features)


def test_action_diagnostics_vanish_when_the_policy_is_the_behaviour_policy():
    # bugs caught (issue 10 item 3): a_var_diff from the variance of the probabilities (a uniform policy has none)
    # against that of one-hot actions: 0.46 here for a policy equal to the behaviour policy; item 8: the mixed-in
    # buffer rows left out of a_c
    args = tiny_args(critic_modes="TTT", critic_i_mix_ratio=2)
    encoder, _, actor, qf, *_ = tiny_agent(args)
    with torch.no_grad():  # a uniform policy
        actor.net.net[-1].weight.zero_()
        actor.net.net[-1].bias.zero_()
    data = tiny_batch()._replace(actions=torch.tensor([0, 1, 2, 2, 1, 0]))  # the behaviour policy's draw, balanced
    mix = tiny_batch(seed=3, n=3)._replace(actions=torch.tensor([2, 0, 1]))

    _, update_actor = update_steps(
        args, encoder, None, actor, qf, None, None, torch.optim.SGD(actor.parameters(), lr=0.0)
    )

    def diagnostics(mix):
        m = update_actor(data, mix)
        return m["diagnostics/a_mean_diff"].item(), m["diagnostics/a_var_diff"].item()

    assert diagnostics(mix) == pytest.approx((0.0, 0.0), abs=1e-6)
    # mixed-in rows that all took action 0 move a_c: (6 * uniform + 3 * e_0) / 9
    m_c = (6 * torch.full((3,), 1 / 3) + 3 * torch.tensor([1.0, 0, 0])) / 9
    want = (torch.linalg.norm(m_c - 1 / 3).item(), torch.linalg.norm(m_c * (1 - m_c) - 2 / 9).item())
    assert diagnostics(mix._replace(actions=torch.zeros(3, dtype=torch.int64))) == pytest.approx(want, rel=1e-5)


def stack(frames: list, i: int) -> np.ndarray:
    return np.stack([frames[max(i - k, 0)] for k in range(sd.FRAME_STACK - 1, -1, -1)])


def test_nstep_windows_and_stacks_match_brute_force():
    """Random episodes (terminated, truncated, one still running) through a buffer that wraps around:
    every sampleable transition's stacks, n-step return and discount equal a brute-force reference."""
    rng = np.random.default_rng(0)
    n, gamma, size = 3, 0.9, 40
    rb = sd.ReplayBuffer(size, (2, 3), n, gamma, torch.device("cpu"))
    episodes, slot_of, written = [], {}, 0
    for e in range(14):
        frames = [rng.integers(0, 256, (2, 3), dtype=np.uint8)]
        rb.start(frames[0])
        written += 1
        ep = {"frames": frames, "r": [], "term": [], "ent": [], "a": []}
        episodes.append(ep)
        length, kind = int(rng.integers(1, 9)), rng.choice(["terminated", "truncated"])
        running = e == 13
        for t in range(length):
            last = t == length - 1 and not running
            a, r, ent = int(rng.integers(0, 4)), float(rng.normal()), float(rng.random())
            term = last and kind == "terminated"
            frames.append(rng.integers(0, 256, (2, 3), dtype=np.uint8))
            rb.add(a, r, term, last, ent, frames[-1])
            slot_of[written - 1] = (e, t)
            written += 1
            ep["r"].append(r), ep["term"].append(term), ep["ent"].append(ent), ep["a"].append(a)
    assert rb.written == written

    expected = {s for s in slot_of if written - size + sd.FRAME_STACK - 1 <= s <= written - 1 - n}
    slots = rb.sampleable_slots()
    assert set(slots.tolist()) == expected and len(rb) == len(expected) > 10
    batch = rb.gather(torch.as_tensor(slots))
    for i, s in enumerate(slots.tolist()):
        e, t = slot_of[s]
        ep = episodes[e]
        m = min(n, len(ep["r"]) - t)
        ret = sum(gamma**k * ep["r"][t + k] for k in range(m))
        disc = gamma**m * (1 - ep["term"][t + m - 1])
        np.testing.assert_array_equal(batch.obs[i].numpy(), stack(ep["frames"], t))
        np.testing.assert_array_equal(batch.next_obs[i].numpy(), stack(ep["frames"], t + m))
        assert batch.actions[i].item() == ep["a"][t]
        assert batch.returns[i].item() == pytest.approx(ret, rel=1e-5, abs=1e-6)
        assert batch.discounts[i].item() == pytest.approx(disc, rel=1e-6)
        assert batch.old_entropy[i].item() == pytest.approx(ep["ent"][t], rel=1e-6)
    drawn = rb.sample_slots(2000).numpy()
    assert set(drawn.tolist()) == expected  # uniform over exactly the sampleable transitions


def test_buffer_rebuilds_the_envs_frame_stacks_on_pong():
    """Real Pong observations, with resets forced every 37 steps (as truncations): the buffer's stacks and
    next stacks equal FrameStackObservation's, including the real final observation of a truncated step."""
    env = sd.make_env("ALE/Pong-v5", 0, True, 108_000)
    rb = sd.ReplayBuffer(1000, (84, 84), 1, 0.99, torch.device("cpu"))
    obs, _ = env.reset(seed=0)
    rb.start(obs[-1])
    records = {}
    for step in range(120):
        action = env.action_space.sample()
        next_obs, reward, terminated, truncated, _ = env.step(action)
        cut = truncated or terminated or step % 37 == 36
        records[rb.written - 1] = (obs, next_obs, float(reward), terminated)
        rb.add(action, reward, terminated, cut, 0.0, next_obs[-1])
        obs = env.reset()[0] if cut else next_obs
        if cut:
            rb.start(obs[-1])
    env.close()
    slots = rb.sampleable_slots()
    batch = rb.gather(torch.as_tensor(slots))
    assert len(slots) >= 115
    for i, s in enumerate(slots.tolist()):
        o, no, r, term = records[s]
        np.testing.assert_array_equal(batch.obs[i].numpy(), o)
        np.testing.assert_array_equal(batch.next_obs[i].numpy(), no)
        assert batch.returns[i].item() == r and batch.discounts[i].item() == pytest.approx(0.99 * (1 - term))


def wrapper_names(env: gym.Env) -> list[str]:
    names = []
    while hasattr(env, "env"):
        names.append(type(env).__name__)
        env = env.env
    return names


def test_episodic_life_ends_the_learners_episode_but_not_the_game():
    env = sd.make_env("ALE/Alien-v5", 0, True, 108_000)
    obs, info = env.reset(seed=0)
    lives = info["lives"]
    for _ in range(3000):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert reward in (-1.0, 0.0, 1.0)  # sign-clipped for training
        if terminated:
            break
    assert terminated and 0 < info["lives"] < lives and "episode" not in info  # a life, not the game
    frame_number = info["episode_frame_number"]
    _, info = env.reset()
    assert info["episode_frame_number"] > frame_number  # the same game goes on
    env.close()
    eval_env = sd.make_env("ALE/Alien-v5", 0, False, 108_000)
    assert "EpisodicLife" not in wrapper_names(eval_env) and "TransformReward" not in wrapper_names(eval_env)
    eval_env.close()


def test_fire_after_every_reset_in_games_with_fire_only():
    # bugs caught (issue 10 item 12): no FireReset (Breakout's ball is never served: NOOPs then lose no life); FIRE
    # pressed at the game's start only in training (inside EpisodicLife: the ball is not served again after a lost
    # life); FireReset on a game without FIRE (Freeway: action 1 is UP)
    env = sd.make_env("ALE/Breakout-v5", 0, True, 108_000)
    names = wrapper_names(env)
    assert names.index("FireReset") < names.index("EpisodicLife")  # FireReset wraps EpisodicLife
    env.reset(seed=0)
    lost = []
    for _ in range(200):  # NOOPs only: a life is lost only while a served ball is in play
        _, _, terminated, truncated, info = env.step(0)
        if terminated or truncated:
            lost.append(info["lives"])
            env.reset()
            if len(lost) == 2:
                break
    assert lost == [4, 3]  # served at the start, and again after the lost life
    env.close()
    for env_id, train in (("ALE/Breakout-v5", False), ("ALE/Pong-v5", True)):
        with sd.make_env(env_id, 0, train, 108_000) as env:
            assert "FireReset" in wrapper_names(env)
    with sd.make_env("ALE/Freeway-v5", 0, True, 108_000) as env:
        assert env.unwrapped.get_action_meanings() == ["NOOP", "UP", "DOWN"] and "FireReset" not in wrapper_names(env)


class ScriptedGame:
    """An evaluation env stand-in: stacks of 4 random 36x36 frames, scripted raw rewards, lost lives and game ends
    (episodes: (rewards, steps after which a life is lost, "terminated" or "truncated")); logs what it shows and
    receives, and calls on_step(step) before each step."""

    def __init__(self, episodes, on_step=None):
        self.episodes, self.on_step, self.rng = episodes, on_step, np.random.default_rng(0)
        self.log, self.resets, self.steps = [], 0, 0

    def frame(self) -> np.ndarray:
        return self.rng.integers(0, 256, OBS_SHAPE[1:], dtype=np.uint8)

    def reset(self, **kwargs):
        self.episode, self.t, self.lives = self.episodes[self.resets % len(self.episodes)], 0, 3
        self.resets += 1
        self.stack = np.stack([self.frame()] * OBS_SHAPE[0])
        return self.stack.copy(), {"lives": self.lives}

    def step(self, action):
        self.steps += 1
        if self.on_step:
            self.on_step(self.steps)
        rewards, life_losses, end = self.episode
        obs, reward = self.stack.copy(), rewards[self.t]
        self.t += 1
        self.lives -= self.t in life_losses
        self.stack = np.concatenate([self.stack[1:], self.frame()[None]])
        done = self.t == len(rewards)
        self.log.append((obs, int(action), reward, self.lives, done))
        return (
            self.stack.copy(),
            reward,
            done and end == "terminated",
            done and end == "truncated",
            {"lives": self.lives},
        )


EVAL_EPISODES = [
    ([0.0, 3.0, 0.0, -2.0, 0.0, 5.0, 1.0], {3, 5}, "terminated"),
    ([1.0, 0.0, 0.0, -1.0, 0.0], {1}, "truncated"),
]


class LearnerEpisodes(gym.Env):
    """A training env stand-in for the Q-bias estimate: episodes of the given lengths (the learner's: a lost life ends
    one), stacks of 4 random 36x36 frames, scripted rewards (already sign-clipped, as the training env gives them);
    the last episode truncated, the others terminated. Logs each reset's seed and what it shows and receives."""

    observation_space = gym.spaces.Box(0, 255, OBS_SHAPE, np.uint8)
    action_space = gym.spaces.Discrete(N_ACTIONS)

    def __init__(self, lengths: list[int], on_step=None):
        self.rng, self.on_step = np.random.default_rng(3), on_step
        self.rewards = [self.rng.choice([-1.0, 0.0, 1.0], size=n) for n in lengths]
        self.seeds, self.log = [], []

    def reset(self, seed=None, options=None):
        self.seeds.append(seed)
        self.e, self.t = len(self.seeds) - 1, 0
        self.obs = self.rng.integers(0, 256, OBS_SHAPE, dtype=np.uint8)
        return self.obs.copy(), {}

    def step(self, action):
        if self.on_step:
            self.on_step(len(self.log) + 1)
        self.log.append((self.e, self.obs.copy(), int(action)))
        reward = self.rewards[self.e][self.t]
        self.t += 1
        self.obs = np.concatenate([self.obs[1:], self.rng.integers(0, 256, (1, *OBS_SHAPE[1:]), dtype=np.uint8)])
        end, last = self.t == len(self.rewards[self.e]), self.e == len(self.rewards) - 1
        return self.obs.copy(), reward, end and not last, end and last, {}


EPISODES = [5, 1, 7, 4]  # 6 states wanted, 4 per episode: 4 + 1 + 4 >= 6 after three episodes; the fourth never starts


@pytest.mark.parametrize("critic_modes, avg_q", [("TTT", True), ("ETT", True), ("ETT", False)])
def test_soft_q_bias_estimate_on_hand_made_episodes(critic_modes, avg_q, monkeypatch):
    # bugs caught: the bonus -alpha H (the entropy's sign) or alpha log pi of the sampled action instead of pi's exact
    # entropy; a bonus at every state instead of at every n-th (the n-step target's bootstrap states); the bonus of s_t
    # itself in G_t; the cutoff off by one, or episodes counted by length rather than by the states they give; actions
    # drawn from torch's global RNG, or taken greedily; Qbar the min of the twins with --no-avg-q (REDQ's mean);
    # Critic-I T's Q from the running statistics (or the estimate's own batch statistics) instead of the last Critic-I
    # batch's (its mixed-in rows included); the game not restarted; the estimate moving a running statistic
    monkeypatch.setattr(sd, "SOFT_Q_BIAS_STATES", 6)
    monkeypatch.setattr(sd, "SOFT_Q_BIAS_CUTOFF", 4)
    mixed = 3 if critic_modes[0] == "T" else 0
    args = tiny_args(critic_modes=critic_modes, critic_i_mix_ratio=mixed, avg_q=avg_q, gamma=GAMMA, n_step=3)
    encoder, _, actor, qf, _ = perturbed_agent(args)
    data, mix = loss_batch(), tiny_batch(seed=2, n=mixed) if mixed else None
    _, update_actor = update_steps(
        args, encoder, None, actor, qf, None, None, torch.optim.SGD(actor.parameters(), lr=LR)
    )
    update_actor(data, mix)
    before = snapshot(encoder, actor, qf)
    env = LearnerEpisodes(EPISODES)
    rng_before = torch.get_rng_state()
    metrics = sd.estimate_soft_q_bias(encoder, actor, qf, env, ALPHA, 77, args, torch.device("cpu"))
    assert torch.equal(torch.get_rng_state(), rng_before) and same(before, snapshot(encoder, actor, qf))
    assert env.game_over is True  # set_wrapper_attr reached the env: EpisodicLife would restart the game
    assert len(env.seeds) == 3 and isinstance(env.seeds[0], int) and env.seeds[1:] == [None, None]
    assert len(env.log) == sum(EPISODES[:3])  # every played episode to its end
    with torch.no_grad():
        states = torch.as_tensor(np.stack([obs for _, obs, _ in env.log]))
        actions = torch.tensor([a for _, _, a in env.log])
        features = encoder_by_hand(encoder, states)
        log_probs = F.log_softmax(mlp_by_hand(actor.net, features, "E")[0], -1)
        entropy = -(log_probs.exp() * log_probs).sum(-1).double().numpy()
        assert len(set(actions.tolist())) > 1  # sampled, not greedy
        if critic_modes[0] == "T":  # normalized with the last Critic-I batch's statistics (its mixed rows included)
            reference = encoder_by_hand(encoder, torch.cat([data.obs, mix.obs]))
            q = mlp_by_hand(qf.net, torch.cat([reference, features]), "T", reference_rows=len(reference))[
                :, len(reference) :
            ]
        else:
            q = mlp_by_hand(qf.net, features, "E")
        q = q[:, torch.arange(len(actions)), actions].mean(0).numpy()
    kept, returns, start = [], [], 0
    for e, n in enumerate(EPISODES[:3]):
        r, h = env.rewards[e], ALPHA * entropy[start : start + n]
        for t in range(min(n, 4)):  # G_t: rewards to the episode's end, alpha H at s_{t+3}, s_{t+6}, ... within it
            returns.append(
                sum(GAMMA ** (k - t) * r[k] for k in range(t, n))
                + sum(GAMMA**k * h[t + k] for k in (3, 6) if t + k < n)
            )
            kept.append(start + t)
        start += n
    returns = np.array(returns)
    bias = (q[kept] - returns) / np.maximum(np.abs(returns), 10.0)
    assert metrics["diagnostics/q_bias_mean"] == pytest.approx(bias.mean(), rel=1e-4, abs=1e-6)
    assert metrics["diagnostics/q_bias_std"] == pytest.approx(bias.std(), rel=1e-4, abs=1e-6)


def test_soft_q_bias_estimate_restarts_the_game_and_repeats_itself_on_breakout(monkeypatch):
    # bugs caught: the estimate continuing the last estimate's game (EpisodicLife's reset after a lost life goes on
    # with the game): a resumed run, which repeats a cut evaluation, would then get other numbers; noise or resets not
    # seeded from (seed, step)
    monkeypatch.setattr(sd, "SOFT_Q_BIAS_STATES", 12)
    monkeypatch.setattr(sd, "SOFT_Q_BIAS_CUTOFF", 6)
    args = tiny_args(env_id="ALE/Breakout-v5", critic_modes="ETT", max_episode_frames=400)
    env = sd.make_env(args.env_id, 0, True, args.max_episode_frames)
    torch.manual_seed(0)
    encoder = sd.Encoder(env.observation_space.shape)
    actor = sd.Actor(encoder.out_dim, env.action_space.n, args.actor_hidden, sd.norm_config(args, args.actor_norm))
    qf = sd.TwinCritic(encoder.out_dim, env.action_space.n, args.critic_hidden, sd.norm_config(args, args.critic_norm))
    estimates = [
        sd.estimate_soft_q_bias(encoder, actor, qf, env, ALPHA, step, args, torch.device("cpu"))
        for step in (10, 10, 11)
    ]
    env.close()
    assert estimates[0] == estimates[1] and estimates[2] != estimates[0]


def test_evaluation_stops_at_the_episode_end_and_no_q_bias_before_critic_i_ran():
    # bugs caught: a stop signal ignored (every episode played) or obeyed mid-episode; a Q bias from a T-mode
    # Critic-I that never ran (no batch statistics exist yet); the estimate going on past a stop signal
    args = tiny_args(critic_modes="TTT", eval_episodes=2)
    encoder, _, actor, qf, *_ = tiny_agent(args)
    stop = SimpleNamespace(received=None)
    env = ScriptedGame(EVAL_EPISODES, on_step=lambda step: setattr(stop, "received", "SIGTERM") if step == 2 else None)
    metrics = sd.evaluate(encoder, actor, env, args.eval_episodes, torch.device("cpu"), stop)
    assert env.resets == 1 and len(env.log) == 7 and env.log[-1][-1]  # the first game played to its end, no other
    assert metrics == {"eval/episodic_return": 7.0}
    assert (
        sd.estimate_soft_q_bias(encoder, actor, qf, LearnerEpisodes(EPISODES), ALPHA, 1, args, torch.device("cpu"))
        == {}
    )
    qf.critic_i_batch = torch.zeros(BATCH, encoder.out_dim)
    stop.received = None
    env = LearnerEpisodes([3] * 400, on_step=lambda step: setattr(stop, "received", "SIGTERM") if step == 2 else None)
    assert sd.estimate_soft_q_bias(encoder, actor, qf, env, ALPHA, 1, args, torch.device("cpu"), stop) == {}
    assert len(env.log) == 3  # the episode under way finished, no other began


class Recorder(gym.Wrapper):
    """Logs every reset and step (kind, observation, terminated, truncated); optionally sends this process SIGTERM
    at its n-th step."""

    def __init__(self, env, log: list, tag: str, sigterm_at: int | None = None):
        super().__init__(env)
        self.log, self.tag, self.sigterm_at, self.steps = log, tag, sigterm_at, 0

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.log.append((self.tag, "reset", obs.copy(), False, False))
        return obs, info

    def step(self, action):
        self.steps += 1
        if self.steps == self.sigterm_at:
            os.kill(os.getpid(), signal.SIGTERM)
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.log.append((self.tag, "step", obs.copy(), terminated, truncated))
        return obs, reward, terminated, truncated, info


def record_envs(monkeypatch, log: list, sigterm_in_eval_at: int | None = None) -> None:
    """Wrap main's training, evaluation and Q-bias envs (the real ones) in Recorders."""

    made = []

    def make_env(env_id, seed, train, *a, **kw):
        made.append(None)
        tag = ["train", "eval", "bias"][len(made) - 1]  # main's order; the Q-bias estimate's env is a training env too
        return Recorder(
            MAKE_ENV(env_id, seed, train, *a, **kw), log, tag, sigterm_in_eval_at if tag == "eval" else None
        )

    monkeypatch.setattr(sd, "make_env", make_env)


# Breakout: a lost life ends the learner's episode (a termination) every ~24 steps, and ALE's frame cap of 160
# frames truncates the game soon after; n-step 1, so that a stored transition is one environment step
LOOP_ARGS = dict(
    env_id="ALE/Breakout-v5", max_episode_frames=160, total_timesteps=60, learning_starts=30, update_frequency=2, n_step=1,
    batch_size=8, buffer_size=400, gamma=GAMMA, eval_freq=1000, eval_episodes=1, log_freq=10, checkpoint_freq=0, cuda=False,
)  # fmt: skip


def test_loop_storage_at_terminations_and_truncations_and_acting_moves_no_statistic(tmp_path, monkeypatch):
    # bugs caught: terminated or truncated stored as the terminal flag (a truncated step would not bootstrap); the
    # reset observation stored as an ended step's next frame; the next episode not started in the buffer after a
    # reset; acting without set_mode(actor, "E") (the actor is left in Actor-I's T: a batch of one) or in a mode
    # that moves running statistics; acting by the policy's argmax instead of a sample of it (SD-SAC explores by
    # sampling); the entropy stored for the entropy penalty (H_old) not that of the policy that acted
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sd, "SOFT_Q_BIAS_STATES", 40)  # a short Q-bias estimate (tested on its own above)
    log, stored, acted, buffers, logits, taken = [], [], [], [], [], []
    record_envs(monkeypatch, log)

    class RecordingBuffer(sd.ReplayBuffer):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            buffers.append(self)

        def start(self, frame):
            stored.append(("start", self.written, frame.copy()))
            super().start(frame)

        def add(self, action, reward, terminated, ended, entropy, next_frame):
            stored.append(("add", self.written - 1, terminated, ended, next_frame.copy()))
            taken.append((action, float(entropy)))
            super().add(action, reward, terminated, ended, entropy, next_frame)

    class RecordingActor(sd.Actor):
        def forward(self, features):
            if len(features) > 1:  # an update, not acting
                return super().forward(features)
            before = [b.clone() for b in self.buffers()]
            out = super().forward(features)
            acted.append(not self.training and same(before, list(self.buffers())))
            logits.append((out.detach().clone(), torch.get_rng_state()))  # the action is drawn right after
            return out

    monkeypatch.setattr(sd, "ReplayBuffer", RecordingBuffer)
    monkeypatch.setattr(sd, "Actor", RecordingActor)
    sd.main(tiny_args(**LOOP_ARGS))
    train = [entry for entry in log if entry[0] == "train"]
    assert train[0][1] == "reset" and stored[0][0] == "start"
    np.testing.assert_array_equal(stored[0][2], train[0][2][-1])
    adds = [s for s in stored if s[0] == "add"]
    steps = [i for i, entry in enumerate(train) if entry[1] == "step"]
    assert len(steps) == len(adds) == 60
    kinds, slot_of_step = {"terminated": 0, "truncated": 0}, {}
    for t, i in enumerate(steps):
        _, _, next_obs, terminated, truncated = train[i]
        _, slot, stored_terminated, stored_ended, next_frame = adds[t]
        slot_of_step[slot] = i
        np.testing.assert_array_equal(next_frame, next_obs[-1])  # the step's real next frame, never a reset one
        assert stored_terminated == terminated and stored_ended == (terminated or truncated)  # truncated: not terminal
        if terminated or truncated:
            kinds["terminated" if terminated else "truncated"] += 1
            if t + 1 < len(steps):  # the reset's first frame starts the next episode in the buffer
                assert train[i + 1][1] == "reset"
                start = stored[stored.index(adds[t]) + 1]
                assert start[0] == "start"
                np.testing.assert_array_equal(start[2], train[i + 1][2][-1])
    assert kinds["terminated"] >= 1 and kinds["truncated"] >= 1, kinds
    # what an update samples: s_t and s_{t+1} the env's stacks, a truncated step bootstrapping with gamma, a
    # terminated one not at all
    rb = buffers[0]
    slots = rb.sampleable_slots()
    batch = rb.gather(torch.as_tensor(slots))
    for k, slot in enumerate(slots.tolist()):
        i = slot_of_step[slot]
        _, _, next_obs, terminated, _ = train[i]
        np.testing.assert_array_equal(batch.obs[k].numpy(), train[i - 1][2])
        np.testing.assert_array_equal(batch.next_obs[k].numpy(), next_obs)
        assert batch.discounts[k].item() == pytest.approx(GAMMA * (1 - terminated))
    assert len(acted) >= 30 and all(acted), acted  # acting after the warm-up, and the evaluation
    # steps 30..59 act with the actor: a sample of pi(.|s_t), stored with pi's entropy (the warm-up's: log|A|)
    assert all(entropy == pytest.approx(math.log(4)) for _, entropy in taken[:30])
    samples = []
    for (out, rng), (action, entropy) in zip(logits[:30], taken[30:], strict=True):
        with torch.random.fork_rng():
            torch.set_rng_state(rng)
            samples.append(int(torch.distributions.Categorical(logits=out[0]).sample()))
        p = torch.softmax(out[0].double(), -1)
        assert entropy == pytest.approx(-(p * p.log()).sum().item(), rel=1e-5)
        assert samples[-1] == action
    assert any(a != int(out[0].argmax()) for a, (out, _) in zip(samples, logits, strict=False))  # not the argmax


def test_loop_moves_every_target_by_tau_right_after_its_update(tmp_path, monkeypatch):
    # bugs caught: the target encoder never updated (only qf_target); online and target swapped in a call;
    # tau not passed through; --target-norm-stats not passed through; a target update before the critic and
    # actor updates; an optimizer on another flag's learning rate (alpha's Adam on --q-lr); the critic's
    # optimizer without the encoder's parameters (the critic loss trains the encoder); the target entropy
    # not --target-entropy-ratio * log|A| (a hard-coded 0.5 or the authors' 0.98, -log|A| as in continuous
    # SAC, or log|A| without the ratio); make_optimizer's SGD ignoring its lr
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sd, "SOFT_Q_BIAS_STATES", 40)  # a short Q-bias estimate (tested on its own above)
    events, seen = [], {}
    real = {
        name: getattr(sd, name) for name in ("update_steps", "critic_gradients", "actor_gradients", "update_target")
    }

    def update_steps(nets, optimizers, temperature, args):
        seen.update(nets=nets, optimizers=optimizers, temperature=temperature)
        return real["update_steps"](nets, optimizers, temperature, args)

    def critic_gradients(*a):
        events.append("critic")
        return real["critic_gradients"](*a)

    def actor_gradients(*a):
        events.append("actor")
        return real["actor_gradients"](*a)

    def update_target(online, target, tau, norm_stats):
        old_params, old_stats = [p.clone() for p in target.parameters()], [b.clone() for b in sd.norm_buffers(target)]
        real["update_target"](online, target, tau, norm_stats)
        for new, old, src in zip(target.parameters(), old_params, online.parameters(), strict=True):
            torch.testing.assert_close(new, old + 0.25 * (src - old))
        for new, old, src in zip(sd.norm_buffers(target), old_stats, sd.norm_buffers(online), strict=True):
            torch.testing.assert_close(new, old + 0.25 * (src - old))  # soft
        names = {id(net): name for name, net in seen["nets"]._asdict().items()}
        events.append(f"{names[id(online)]}->{names[id(target)]}")

    for name, spy in (
        ("update_steps", update_steps),
        ("critic_gradients", critic_gradients),
        ("actor_gradients", actor_gradients),
    ):
        monkeypatch.setattr(sd, name, spy)
    monkeypatch.setattr(sd, "update_target", update_target)
    lrs = dict(q_lr=2e-4, policy_lr=1e-4, alpha_lr=3e-3, autotune=True, target_entropy_ratio=0.7)
    sd.main(tiny_args(**LOOP_ARGS | lrs | dict(tau=0.25, target_norm_stats="soft", total_timesteps=40)))
    assert events == ["critic", "actor", "encoder->encoder_target", "qf->qf_target"] * 5  # steps 30, 32, ..., 38
    nets, optimizers, temperature = seen["nets"], seen["optimizers"], seen["temperature"]
    # Breakout's 4 actions (NOOP, FIRE, RIGHT, LEFT)
    assert temperature.target_entropy == pytest.approx(0.7 * math.log(4))
    for optimizer, params, lr in (
        (optimizers.qf, [*nets.encoder.parameters(), *nets.qf.parameters()], 2e-4),
        (optimizers.actor, nets.actor.parameters(), 1e-4),
        (optimizers.alpha, [temperature.log_alpha], 3e-3),
    ):
        (group,) = optimizer.param_groups
        assert group["lr"] == lr and [id(p) for p in group["params"]] == [id(p) for p in params]
    sgd = sd.make_optimizer([torch.zeros(1, requires_grad=True)], tiny_args(optimizer="sgd"), 0.05)
    # --optimizer sgd keeps the flag's rate
    assert isinstance(sgd, torch.optim.SGD) and sgd.param_groups[0]["lr"] == 0.05


def test_sigterm_during_evaluation_stops_at_the_episode_end_and_resume_evaluates_first(tmp_path, monkeypatch):
    # bugs caught: evaluate not stopping on the signal (every episode played) or stopping mid-episode; an interrupted
    # evaluation logged as if complete; eval_due not saved in the checkpoint; a resumed run that does not evaluate
    # first (the step's evaluation lost); the run not ending interrupted
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sd, "SOFT_Q_BIAS_STATES", 40)  # a short Q-bias estimate (tested on its own above)
    log = []
    record_envs(monkeypatch, log, sigterm_in_eval_at=3)  # in the first evaluation's first episode
    args = tiny_args(
        **LOOP_ARGS | dict(total_timesteps=40, learning_starts=20, eval_freq=20, eval_episodes=2, checkpoint_freq=1000)
    )
    summary = sd.main(args)
    assert summary["status"] == "interrupted" and summary["steps"] == 20
    evaluation = [entry for entry in log if entry[0] == "eval"]
    assert [entry[1] for entry in evaluation[:2]] == ["reset", "reset"]  # main's seeding reset, the first episode's
    assert all(entry[1] == "step" for entry in evaluation[2:]) and any(evaluation[-1][3:])  # it finished, none began
    run_dir = only_run_dir(tmp_path)
    ckpt = torch.load(run_dir / "checkpoints" / "step_20.pt", weights_only=False)
    assert ckpt["loop"]["eval_due"] is True
    assert "eval/episodic_return" not in scalar_tags(run_dir)

    log.clear()
    record_envs(monkeypatch, log)
    summary = sd.main(sd.Args(resume=str(run_dir)))
    assert summary["status"] == "completed" and summary["steps"] == 40
    first_train_step = next(i for i, entry in enumerate(log) if entry[:2] == ("train", "step"))
    before = [entry for entry in log[:first_train_step] if entry[0] == "eval"][1:]  # after the seeding reset
    starts = [i for i, entry in enumerate(before) if entry[1] == "reset"]
    assert starts[0] == 0 and len(starts) == 2 and any(before[starts[1] - 1][3:]) and any(before[-1][3:])  # two games
    tags = scalar_tags(run_dir)
    # the cut evaluation, at its own step, then the last
    assert [s for s, _ in tags["eval/episodic_return"]] == [19, 39]
    assert [s for s, _ in tags["diagnostics/q_bias_mean"]] == [19, 39]


def test_pasted_block_is_identical_to_sac():
    def block(path):
        text = path.read_text()
        start, end = text.index("# ---- pasted block:"), text.index("# ---- end of pasted block ----")
        return text[start:end]

    assert block(SCRIPT) == block(ROOT / "sac_mabn.py")


@pytest.mark.parametrize(
    "kw, message",
    [
        (dict(env_id="Pendulum-v1"), "continuous (Box) action space"),
        (dict(env_id="CartPole-v1"), "not an Atari"),
        (dict(env_id="ALE/NoSuchGame-v5"), "unknown --env-id"),
        (dict(critic_i_mix_ratio=2), "Critic-I in T mode"),
        (dict(critic_modes="TTT", critic_i_mix_ratio=100), "batch_size // ratio = 0"),
        (dict(learning_starts=2, n_step=5), "at least --n-step"),
        (dict(buffer_size=5), "cannot hold"),
    ],
)
def test_bad_input_is_refused_before_anything_is_built(kw, message, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(sd.ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        sd.main(tiny_args(**kw))
    assert not (tmp_path / "runs").exists()


# every numeric flag: a value it refuses, and the sentence's start
REFUSED = [
    ({"seed": -1}, "--seed must be in [0, inf), got -1."),
    ({"max_episode_frames": 0}, "--max-episode-frames must be positive"),
    ({"total_timesteps": 100, "learning_starts": 100}, "--learning-starts 100 must be below --total-timesteps 100"),
    ({"buffer_size": 5}, "--buffer-size 5 cannot hold"),
    ({"gamma": 1.5}, "--gamma must be in [0, 1], got 1.5."),
    ({"gamma": float("nan")}, "--gamma must be in [0, 1], got nan."),
    ({"tau": 0.0}, "--tau must be in (0, 1], got 0.0."),
    ({"tau": 1.5}, "--tau must be in (0, 1]"),
    ({"batch_size": 1}, "--batch-size 1 is too small for bn"),
    ({"batch_size": 0, "actor_norm": "none", "critic_norm": "none"}, "--batch-size must be positive"),
    ({"learning_starts": -1}, "--learning-starts must be in [0, inf)"),
    ({"update_frequency": 0}, "--update-frequency must be positive"),
    ({"n_step": 0}, "--n-step must be positive"),
    ({"policy_lr": 0.0}, "--policy-lr must be in (0, inf)"),
    ({"q_lr": -1e-3}, "--q-lr must be in (0, inf)"),
    ({"alpha_lr": 0.0}, "--alpha-lr must be in (0, inf)"),
    ({"alpha": 0.0}, "--alpha must be in (0, inf)"),
    ({"target_entropy_ratio": 0.0}, "--target-entropy-ratio must be in (0, 1]"),
    ({"target_entropy_ratio": 1.5}, "--target-entropy-ratio must be in (0, 1]"),
    ({"q_clip_c": 0.0}, "--q-clip-c must be in (0, inf), got 0.0."),
    ({"entropy_penalty_beta": -1.0}, "--entropy-penalty-beta must be in [0, inf)"),
    ({"actor_hidden": (8, 0)}, "--actor-hidden widths must be positive"),
    ({"critic_hidden": (0,)}, "--critic-hidden widths must be positive"),
    ({"bn_momentum": 0.0}, "--bn-momentum must be in (0, 1]"),
    ({"bn_eps": 0.0}, "--bn-eps must be in (0, inf)"),
    ({"brn_warmup_steps": -1}, "--brn-warmup-steps must be in [0, inf)"),
    ({"brn_rmax": 0.5}, "--brn-rmax must be in [1, inf)"),
    ({"brn_dmax": -1.0}, "--brn-dmax must be in [0, inf)"),
    ({"critic_i_mix_ratio": -1}, "--critic-i-mix-ratio must be >= 0"),
    ({"eval_freq": 0}, "--eval-freq must be positive"),
    ({"eval_episodes": 0}, "--eval-episodes must be positive"),
    ({"log_freq": 0}, "--log-freq must be positive"),
    ({"checkpoint_freq": -1}, "--checkpoint-freq must be >= 0"),
]
ACCEPTED = {"gamma": [0.0, 1.0], "tau": [1.0], "bn_momentum": [1.0], "seed": [0], "brn_rmax": [1.0], "brn_dmax": [0.0]}
ACCEPTED |= {"brn_warmup_steps": [0], "checkpoint_freq": [0], "critic_i_mix_ratio": [0], "entropy_penalty_beta": [0.0]}
ACCEPTED |= {"target_entropy_ratio": [1.0], "n_step": [1]}


def test_every_numeric_flag_has_a_range_check():
    # bug caught: a numeric flag (a new one, say) without a range check in check_args
    numeric = {f.name for f in dataclasses.fields(sd.Args) if f.type in (int, float, float | None, tuple[int, ...])}
    assert numeric == {k for flags, _ in REFUSED for k in flags} - {"actor_norm", "critic_norm"}


@pytest.mark.parametrize("flags, sentence", REFUSED)
def test_range_checks_refuse_before_anything_is_built(flags, sentence, tmp_path, monkeypatch):
    # bugs caught: a range line removed from check_args, or an open bound made closed ("(0, 1]" -> "[0, 1]" for tau)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sd, "MLP", None)  # building a network would fail loudly
    with pytest.raises(sd.ConfigError) as refused:
        sd.main(tiny_args(**{"total_timesteps": 1000, "learning_starts": 10} | flags))
    assert str(refused.value).startswith(sentence)
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize("flag", sorted(ACCEPTED))
def test_range_checks_accept_the_closed_bounds(flag):
    # bug caught: a closed bound made open ("[0, 1]" -> "(0, 1)" for gamma refuses gamma = 1)
    for value in ACCEPTED[flag]:
        extra = {"critic_i_mix_ratio": {"critic_modes": "TTT"}, "target_entropy_ratio": {"autotune": True}}.get(
            flag, {}
        )
        sd.check_args(tiny_args(**{"total_timesteps": 1000, "learning_starts": 10, flag: value} | extra))


def test_cli_refusals_exit_with_one_sentence_and_no_run_dir(tmp_path):
    # bugs caught: a ConfigError escaping as a traceback, or raised after the run directory exists; a bad mode string
    # reaching main (tyro refuses it, exit 2)
    for flags, code, sentence in (
        (["--q-clip-c", "0"], 1, "error: --q-clip-c must be in (0, inf), got 0.0."),
        (["--env-id", "Pendulum-v1"], 1, "error: Pendulum-v1 has a continuous (Box) action space"),
        (["--critic-modes", "XYZ"], 2, "critic-modes"),
    ):
        proc = run_cli("sdsac_mabn.py", *flags, cwd=tmp_path)
        assert proc.returncode == code, proc.stderr
        assert sentence in proc.stderr
        if code == 1:
            assert len(proc.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "runs").exists()


def test_cli_smoke_on_pong(tmp_path):
    """A few hundred steps with tiny sizes: updates, the log interval, truncated episodes (ALE's frame cap)
    that reach charts/episodic_return, an evaluation with the Q bias, and the run's files."""
    flags = "--total-timesteps 600 --learning-starts 200 --batch-size 8 --buffer-size 1000 --actor-hidden 16 --critic-hidden 16"
    flags += " --update-frequency 4 --log-freq 100 --eval-freq 600 --eval-episodes 1 --max-episode-frames 1000"
    result = run_cli("sdsac_mabn.py", *flags.split(), cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    run_dir = only_run_dir(tmp_path)
    assert run_dir.name.startswith("ALE-Pong-v5__sdsac_mabn__1__")
    lines = result.stdout.splitlines()
    assert lines[0] == f"run runs/{run_dir.name} on cpu; follow it with: tensorboard --logdir runs"
    assert "bytes per stored transition" in lines[1] and lines[-1].startswith("step 600/600  eval return ")
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["steps"] == 600 and summary["updates"] == 100
    assert summary["final_eval_return"] is not None and summary["update_sps"] > 0
    config = json.loads((run_dir / "config.json").read_text())
    assert config["script"] == "sdsac_mabn.py" and config["args"]["critic_modes"] == "ETT"
    tags = scalar_tags(run_dir)
    required = SECTION_6_TAGS | {"losses/alpha", "losses/entropy_penalty"}
    assert required <= set(tags), required - set(tags)
    assert len(tags["losses/qf_loss"]) >= 4  # logged at steps 200, 300, 400, 500
    lengths = [v for _, v in tags["charts/episodic_length"]]
    assert len(lengths) == 2 and all(240 <= n <= 250 for n in lengths)  # 1000 frames less up to 30 no-ops


def test_divergence_stops_the_run_with_status_diverged(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    real_critic_gradients = sd.critic_gradients

    def exploding_critic_gradients(*a):
        return real_critic_gradients(*a) | {"losses/qf_loss": torch.tensor(float("nan"))}

    monkeypatch.setattr(sd, "critic_gradients", exploding_critic_gradients)
    args = tiny_args(
        total_timesteps=400, learning_starts=100, buffer_size=500, log_freq=50, eval_episodes=1, max_episode_frames=400
    )
    summary = sd.main(args)
    assert summary["status"] == "diverged" and summary["steps"] == 101 and summary["updates"] == 1
    assert "diverged at step 101" in capsys.readouterr().err
    assert json.loads((Path(summary["run_dir"]) / "summary.json").read_text())["status"] == "diverged"
