"""sac_mabn.py term by term: the soft target, the critic, actor and temperature losses and the diagnostics against
computations written out here (the networks by hand, layer by layer), with the target critics perturbed away from
the online ones and terminated, truncated and ongoing rows in one batch; then the training loop: target updates,
storage at episode ends, acting, a stop signal during an evaluation, and the range checks of every numeric flag."""

import copy
import dataclasses
import math
import os
import signal
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F
from conftest import load_script, mlp_by_hand, only_run_dir, run_cli, scalar_tags

sac = load_script("sac_mabn.py")
MAKE_ENV = sac.make_env

B = 9
LOW, HIGH = torch.tensor([-1.0, 0.0]), torch.tensor([3.0, 3.0])  # scale (2, 1.5), bias (1, 1.5): sum of log scales != 0
SPACES = SimpleNamespace(
    observation_space=gym.spaces.Box(-1, 1, (3,)), action_space=gym.spaces.Box(LOW.numpy(), HIGH.numpy())
)
GAMMA, ALPHA, LR = 0.9, 0.3, 0.1
# a time limit of a few steps: Hopper-v4 both terminates (it falls) and is truncated within 60 random steps
if "SacTermsHopper-v0" not in gym.registry:
    gym.register("SacTermsHopper-v0", entry_point="gymnasium.envs.mujoco.hopper_v4:HopperEnv", max_episode_steps=15)
if "SacTermsVideoHopper-v0" not in gym.registry:  # rendering is slow on CPUs: few, small frames
    kwargs = {"width": 64, "height": 64}
    gym.register(
        "SacTermsVideoHopper-v0",
        entry_point="gymnasium.envs.mujoco.hopper_v4:HopperEnv",
        max_episode_steps=4,
        kwargs=kwargs,
    )
if "SacTermsPendulum-v0" not in gym.registry:
    gym.register("SacTermsPendulum-v0", entry_point="gymnasium.envs.classic_control:PendulumEnv", max_episode_steps=10)


def sample_by_hand(
    actor: nn.Module, obs: torch.Tensor, mode: str, noise: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """CleanRL's Actor.get_action: log-std squashed into [-5, 2], a reparameterized Normal sample, tanh, scaled to
    the bounds, log-probability with the tanh correction log(scale * (1 - y^2) + 1e-6)."""
    mean, log_std = mlp_by_hand(actor.net, obs, mode)[0].chunk(2, dim=-1)
    log_std = -5 + 0.5 * (2 - -5) * (torch.tanh(log_std) + 1)
    normal = torch.distributions.Normal(mean, log_std.exp())
    x = mean + log_std.exp() * noise
    y = torch.tanh(x)
    scale, bias = (HIGH - LOW) / 2, (HIGH + LOW) / 2
    return y * scale + bias, (normal.log_prob(x) - torch.log(scale * (1 - y.square()) + 1e-6)).sum(-1)


def script_noise(n: int = B) -> torch.Tensor:
    """The script's draw, torch.randn_like(mean), after the same seed: it keeps the feature-major memory layout of
    the MLP's output, and torch draws a non-contiguous tensor's numbers in another order than a contiguous one's."""
    return torch.randn_like(torch.empty(2, n).T)


def tiny_args(**kw):
    return sac.Args(
        **{"env_id": "Pendulum-v1", "actor_hidden": (8, 8), "critic_hidden": (8, 8), "batch_size": B, "gamma": GAMMA}
        | kw
    )


def make_nets(args):
    """Actor, twin critic and a target critic perturbed away from it (parameters and running statistics); every
    norm layer with running statistics and affine parameters far from their initial 0, 1."""
    torch.manual_seed(0)
    actor = sac.Actor(
        SPACES,
        args.actor_hidden,
        sac.norm_config(args, args.actor_norm),
        args.log_std_bounds,
        args.log_std_clip,
        args.log_prob,
    )
    qf = sac.TwinCritic(SPACES, args.critic_hidden, sac.norm_config(args, args.critic_norm))
    qf_target = copy.deepcopy(qf)
    with torch.no_grad():
        for net in (actor, qf, qf_target):
            for mod in net.modules():
                if isinstance(mod, nn.BatchNorm1d):
                    mod.running_mean.normal_()
                    mod.running_var.uniform_(0.5, 2.0)
                    mod.weight.uniform_(0.5, 1.5)
                    mod.bias.normal_(0, 0.1)
        for p in qf_target.parameters():
            p.add_(0.2 * torch.randn_like(p))
    qf_target.requires_grad_(False)
    return actor, qf, qf_target


def make_batch(n: int = B, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    obs, actions = torch.randn(n, 3, generator=g), LOW + (HIGH - LOW) * torch.rand(n, 2, generator=g)
    rewards, next_obs = torch.randn(n, generator=g), torch.randn(n, 3, generator=g)
    # rows 0-2 terminated; 3-5 truncated (stored as not terminal, so they bootstrap); 6-8 ongoing
    terminations = torch.tensor([1.0, 1, 1, 0, 0, 0, 0, 0, 0])[:n]
    return sac.Batch(obs, actions, rewards, next_obs, terminations)


def update_steps(
    args,
    actor,
    qf,
    qf_target,
    q_optimizer=None,
    actor_optimizer=None,
    log_alpha=None,
    alpha=ALPHA,
    alpha_optimizer=None,
):
    """The script's update_critic(data) and update_actor(data, buffer_x) on these networks and optimizers, as main builds them."""
    temperature, optimizers = (
        sac.Temperature(log_alpha, torch.as_tensor(alpha), -2.0),
        sac.Optimizers(actor_optimizer, q_optimizer, alpha_optimizer),
    )
    return sac.update_steps(sac.Nets(actor, qf, qf_target), optimizers, temperature, args)


MODES = [("TT", "ETT"), ("EE", "TEE")]  # MA-BN; and E wherever MA-BN has T


@pytest.mark.parametrize("actor_modes, critic_modes", MODES)
def test_soft_target_and_critic_loss(actor_modes, critic_modes):
    # bugs caught: the termination mask dropped (r + gamma * next_q); gamma dropped; the entropy term's sign flipped
    # (+ alpha * log pi); max instead of min over the twin target critics; Critic-III on qf instead of qf_target;
    # Critic-II on qf_target; the twin losses averaged instead of summed; Actor-II on s_t instead of s_{t+1}
    args = tiny_args(actor_modes=actor_modes, critic_modes=critic_modes)
    actor, qf, qf_target = make_nets(args)
    data = make_batch()
    actor0, qf0, target0 = (copy.deepcopy(net) for net in (actor, qf, qf_target))
    torch.manual_seed(7)
    update_critic, _ = update_steps(args, actor, qf, qf_target, q_optimizer=torch.optim.SGD(qf.parameters(), lr=LR))
    metrics = update_critic(data)
    torch.manual_seed(7)  # the same noise as the script's one draw
    noise = script_noise()
    with torch.no_grad():
        next_actions, next_log_pi = sample_by_hand(actor0, data.next_obs, actor_modes[1], noise)
        q_next = mlp_by_hand(target0.net, torch.cat([data.next_obs, next_actions], 1), critic_modes[2])[..., 0]
        y = data.rewards + GAMMA * (1 - data.terminations) * (torch.minimum(q_next[0], q_next[1]) - ALPHA * next_log_pi)
    assert torch.equal(y[:3], data.rewards[:3])  # the test's own target: terminated rows do not bootstrap
    q = mlp_by_hand(qf0.net, torch.cat([data.obs, data.actions], 1), critic_modes[1])[..., 0]
    loss = F.mse_loss(q[0], y) + F.mse_loss(q[1], y)
    torch.testing.assert_close(metrics["losses/qf_loss"], loss.detach())
    torch.testing.assert_close(metrics["losses/qf_values"], q.detach().mean())
    # the step taken is the gradient of that loss (SGD: new = old - lr * grad), and the target critics stay as they were
    grads = torch.autograd.grad(loss, list(qf0.parameters()))
    for new, old, g in zip(qf.parameters(), qf0.parameters(), grads, strict=True):
        torch.testing.assert_close(new.detach(), old.detach() - LR * g)
    assert all(torch.equal(a, b) for a, b in zip(qf_target.parameters(), target0.parameters(), strict=True))


@pytest.mark.parametrize("actor_modes, critic_modes, mixed", [(*MODES[0], 0), (*MODES[1], 3)])
def test_actor_and_temperature_losses_and_diagnostics(actor_modes, critic_modes, mixed):
    # bugs caught: max instead of min over the twins in Critic-I; the actor loss's sign flipped; alpha dropped from it;
    # mixed-in buffer rows in the loss; the temperature loss's sign flipped (alpha then moves the wrong way); log_alpha
    # instead of log_alpha.exp() in it; alpha not refreshed from log_alpha; a_mean_diff / a_var_diff over the
    # policy's rows only (not Critic-I's whole batch); critic_i_batch without the mixed-in rows
    args = tiny_args(actor_modes=actor_modes, critic_modes=critic_modes, critic_i_mix_ratio=mixed)
    actor, qf, _ = make_nets(args)
    data, mix = make_batch(), make_batch(3, seed=2) if mixed else None
    log_alpha, alpha = torch.tensor(math.log(ALPHA), requires_grad=True), torch.tensor(ALPHA)
    actor0, qf0 = copy.deepcopy(actor), copy.deepcopy(qf)
    actor_optimizer, alpha_optimizer = (
        torch.optim.SGD(actor.parameters(), lr=LR),
        torch.optim.Adam([log_alpha], lr=0.01),
    )
    torch.manual_seed(7)
    _, update_actor = update_steps(args, actor, qf, None, None, actor_optimizer, log_alpha, alpha, alpha_optimizer)
    metrics = update_actor(data, mix)
    torch.manual_seed(7)
    pi, log_pi = sample_by_hand(actor0, data.obs, actor_modes[0], script_noise())
    obs, actions = (torch.cat([data.obs, mix.obs]), torch.cat([pi, mix.actions])) if mixed else (data.obs, pi)
    q = mlp_by_hand(qf0.net, torch.cat([obs, actions], 1), critic_modes[0])[:, :B, 0]  # Critic-I on the online critic
    loss = (ALPHA * log_pi - torch.minimum(q[0], q[1])).mean()
    torch.testing.assert_close(metrics["losses/actor_loss"], loss.detach())
    grads = torch.autograd.grad(loss, list(actor0.parameters()))
    for new, old, g in zip(actor.parameters(), actor0.parameters(), grads, strict=True):
        torch.testing.assert_close(new.detach(), old.detach() - LR * g)
    # CleanRL's temperature loss, (-log_alpha.exp() * (log_pi + target_entropy)).mean(), on Actor-I's log pi
    log_pi = log_pi.detach()
    torch.testing.assert_close(metrics["losses/alpha_loss"], (-ALPHA * (log_pi - 2.0)).mean())
    grad = -ALPHA * (log_pi - 2.0).mean()  # d loss / d log_alpha; Adam's first step is lr * sign(grad)
    torch.testing.assert_close(log_alpha.detach(), torch.tensor(math.log(ALPHA)) - 0.01 * torch.sign(grad))
    assert alpha == log_alpha.detach().exp()
    # the paper's a_c: all of Critic-I's actions, mixed-in rows included, against the buffer batch's
    a_c = actions.detach()
    torch.testing.assert_close(
        metrics["diagnostics/a_mean_diff"], torch.linalg.norm(a_c.mean(0) - data.actions.mean(0))
    )
    torch.testing.assert_close(metrics["diagnostics/a_var_diff"], torch.linalg.norm(a_c.var(0) - data.actions.var(0)))
    torch.testing.assert_close(qf.critic_i_batch, torch.cat([obs, a_c], 1))


def assert_sample_is(by_hand, actor: nn.Module, obs: torch.Tensor, log_std_shift: tuple[float, float]) -> torch.Tensor:
    """Shift the actor's two raw log stds, then require its sample (action and log pi) to be `by_hand`'s with the
    same noise; returns the action."""
    with torch.no_grad():
        actor.net.net[-1].bias[0, 2:] += torch.tensor([[log_std_shift[0]], [log_std_shift[1]]])
    torch.manual_seed(3)
    action, log_pi = actor.sample(obs)
    torch.manual_seed(3)
    want_action, want_log_pi = by_hand(actor, obs, "E", script_noise())
    torch.testing.assert_close(action, want_action)
    torch.testing.assert_close(log_pi, want_log_pi)
    return action


def test_actor_sample_and_deterministic_action_are_cleanrls():
    # bugs caught: log std clamped instead of tanh-squashed into [-5, 2]; the action bias or scale dropped; the
    # tanh correction without the scale; the deterministic action not squashed
    args = tiny_args(actor_norm="none")
    actor, _, _ = make_nets(args)
    obs = torch.randn(B, 3)
    # raw log stds inside [-5, 2]: a clamp keeps them
    action = assert_sample_is(sample_by_hand, actor, obs, (0.5, -3.0))
    mean = mlp_by_hand(actor.net, obs, "E")[0, :, :2]
    torch.testing.assert_close(actor.deterministic(obs), torch.tanh(mean) * (HIGH - LOW) / 2 + (HIGH + LOW) / 2)
    assert torch.all((action >= LOW) & (action <= HIGH))


def test_loop_runs_cleanrls_schedule_and_moves_the_target_by_tau(tmp_path, monkeypatch):
    # bugs caught: the target updated every step (the frequency test dropped); online and target swapped in the
    # call; 1 - tau (or another tau); --target-norm-stats not passed through; the actor updated once instead of
    # policy_frequency times every policy_frequency steps; the target moved before the critic update of its step
    monkeypatch.chdir(tmp_path)
    real_update_target, events = sac.update_target, []
    real_critic_gradients, real_actor_gradients = sac.critic_gradients, sac.actor_gradients

    def update_target(online, target, tau, norm_stats):
        old = [p.clone() for p in target.parameters()]
        real_update_target(online, target, tau, norm_stats)
        assert all(p.requires_grad for p in online.parameters()) and not any(
            p.requires_grad for p in target.parameters()
        )
        for new, o, src in zip(target.parameters(), old, online.parameters(), strict=True):
            torch.testing.assert_close(new, o + 0.2 * (src - o))
        assert all(torch.equal(a, b) for a, b in zip(sac.norm_buffers(target), sac.norm_buffers(online), strict=True))
        events.append(("target", tau, norm_stats))

    def critic_gradients(*a):
        events.append("critic")
        return real_critic_gradients(*a)

    def actor_gradients(*a):
        events.append("actor")
        return real_actor_gradients(*a)

    monkeypatch.setattr(sac, "update_target", update_target)
    monkeypatch.setattr(sac, "critic_gradients", critic_gradients)
    monkeypatch.setattr(sac, "actor_gradients", actor_gradients)
    args = tiny_args(total_timesteps=30, learning_starts=10, policy_frequency=2, target_network_frequency=3, tau=0.2)
    sac.main(dataclasses.replace(args, target_norm_stats="copy", batch_size=8, eval_freq=1000, eval_episodes=1))
    want = []
    for step in range(10, 30):  # CleanRL's loop: critic; every 2nd step the actor twice; every 3rd step the target
        want += ["critic"] + ["actor"] * 2 * (step % 2 == 0) + [("target", 0.2, "copy")] * (step % 3 == 0)
    assert events == want


def test_main_tunes_alpha_toward_minus_the_action_dim_and_each_optimizer_takes_its_flags_rate(tmp_path, monkeypatch):
    # bugs caught: the target entropy +|A| instead of -|A| (the temperature tuned toward the opposite entropy), or -1
    # whatever |A|; the critics' optimizer on --policy-lr or the actor's on --q-lr; the temperature's Adam on
    # --policy-lr instead of CleanRL's --q-lr; an optimizer given another network's parameters (or not log alpha)
    monkeypatch.chdir(tmp_path)
    seen = {}
    real_update_steps = sac.update_steps

    def update_steps(nets, optimizers, temperature, args):
        seen.update(nets=nets, optimizers=optimizers, temperature=temperature)
        return real_update_steps(nets, optimizers, temperature, args)

    monkeypatch.setattr(sac, "update_steps", update_steps)
    args = tiny_args(
        env_id="SacTermsHopper-v0",
        total_timesteps=12,
        learning_starts=10,
        batch_size=8,
        eval_freq=1000,
        eval_episodes=1,
    )
    # both apart from 3e-4, 1e-3
    assert sac.main(dataclasses.replace(args, policy_lr=2e-4, q_lr=5e-4))["status"] == "completed"
    nets, optimizers, temperature = seen["nets"], seen["optimizers"], seen["temperature"]
    assert temperature.target_entropy == -3.0  # -|A|: Hopper has 3 torques
    for optimizer, params, lr in (
        (optimizers.qf, nets.qf.parameters(), 5e-4),
        (optimizers.actor, nets.actor.parameters(), 2e-4),
        (optimizers.alpha, [temperature.log_alpha], 5e-4),
    ):
        (group,) = optimizer.param_groups
        assert isinstance(optimizer, torch.optim.Adam) and group["lr"] == lr
        assert [id(p) for p in group["params"]] == [id(p) for p in params]
    sgd = sac.make_optimizer([torch.zeros(1, requires_grad=True)], tiny_args(optimizer="sgd"), 0.05)
    assert isinstance(sgd, torch.optim.SGD) and sgd.param_groups[0]["lr"] == 0.05


class Recorder(gym.Wrapper):
    """Logs every reset and step; optionally sends this process SIGTERM at its n-th step."""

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
    """main's first make_env is the training env, its second the evaluation env, its third the Q-bias estimate's: wrap
    them in Recorders (which see no make_env's seeding reset)."""
    made = []

    def make_env(*a, **kw):
        made.append(None)
        tag = ["train", "eval", "bias"][len(made) - 1]
        return Recorder(MAKE_ENV(*a, **kw), log, tag, sigterm_in_eval_at if tag == "eval" else None)

    monkeypatch.setattr(sac, "make_env", make_env)


def test_loop_storage_at_terminations_and_truncations_and_acting_moves_no_statistic(tmp_path, monkeypatch):
    # bugs caught: terminated or truncated stored as the terminal flag; the reset observation stored as a truncated
    # (or terminated) step's next observation; the episode not reset after its end; acting without set_mode(actor,
    # "E") (the actor is left in Actor-I's T and acts with a batch of one) or in a mode that moves running statistics
    monkeypatch.chdir(tmp_path)
    log, stored, acted = [], [], []
    record_envs(monkeypatch, log)

    class RecordingBuffer(sac.ReplayBuffer):
        def add(self, obs, action, reward, next_obs, terminated):
            stored.append((obs.copy(), next_obs.copy(), terminated))
            super().add(obs, action, reward, next_obs, terminated)

    class RecordingActor(sac.Actor):
        def sample(self, obs, generator=None):
            if len(obs) > 1 or generator is not None:  # an update or the Q-bias estimate (test_q_bias.py), not acting
                return super().sample(obs, generator)
            before = [b.clone() for b in self.buffers()]
            out = super().sample(obs)
            acted.append(
                not self.training and all(torch.equal(a, b) for a, b in zip(before, self.buffers(), strict=True))
            )
            return out

    monkeypatch.setattr(sac, "ReplayBuffer", RecordingBuffer)
    monkeypatch.setattr(sac, "Actor", RecordingActor)
    sac.main(
        tiny_args(
            env_id="SacTermsHopper-v0",
            total_timesteps=60,
            learning_starts=40,
            batch_size=8,
            eval_freq=1000,
            eval_episodes=1,
        )
    )
    train = [entry for entry in log if entry[0] == "train"]
    assert train[0][1] == "reset"
    steps = [i for i, entry in enumerate(train) if entry[1] == "step"]
    assert len(steps) == len(stored) == 60
    kinds = {"terminated": 0, "truncated": 0}
    for t, i in enumerate(steps):
        _, _, next_obs, terminated, truncated = train[i]
        np.testing.assert_array_equal(stored[t][1], next_obs)  # the step's real next observation, never a reset one
        assert stored[t][2] == terminated  # a truncated step is stored as not terminal
        if t + 1 < len(stored):
            if terminated or truncated:
                kinds["terminated" if terminated else "truncated"] += 1
                assert train[i + 1][1] == "reset"
                np.testing.assert_array_equal(stored[t + 1][0], train[i + 1][2])
            else:
                np.testing.assert_array_equal(stored[t + 1][0], next_obs)
    assert kinds["terminated"] >= 1 and kinds["truncated"] >= 1, kinds
    assert len(acted) == 20 and all(acted), acted


def test_sigterm_during_evaluation_stops_at_the_episode_end_and_resume_evaluates_first(tmp_path, monkeypatch):
    # bugs caught: evaluate not stopping on the signal (all episodes run) or stopping mid-episode; an interrupted
    # evaluation logged as if complete; eval_due not saved in the checkpoint; a resumed run that does not evaluate
    # first (the step's evaluation lost); the run not ending interrupted; the autotuned temperature starting at
    # --alpha instead of CleanRL's alpha = 1; the Q-bias estimate run after the signal, or not run by the repeated
    # evaluation
    monkeypatch.chdir(tmp_path)
    log = []
    record_envs(monkeypatch, log, sigterm_in_eval_at=3)  # during the first evaluation's first episode (10 steps)
    args = tiny_args(
        env_id="SacTermsPendulum-v0",
        total_timesteps=40,
        learning_starts=20,
        batch_size=8,
        eval_freq=20,
        eval_episodes=3,
    )
    summary = sac.main(args)
    assert summary["status"] == "interrupted" and summary["steps"] == 20
    evaluation = [entry[1] for entry in log if entry[0] == "eval"]
    assert evaluation == ["reset"] + ["step"] * 10  # the episode under way finished, no other began
    assert not [entry for entry in log if entry[0] == "bias"]  # the estimate skipped: its evaluation is discarded
    run_dir = only_run_dir(tmp_path)
    ckpt = torch.load(run_dir / "checkpoints" / "step_20.pt", weights_only=False)
    assert ckpt["loop"]["eval_due"] is True
    assert ckpt["objects"]["log_alpha"] == 0.0  # no update yet: CleanRL's tuned temperature starts at 1, not --alpha
    assert "eval/episodic_return" not in scalar_tags(run_dir)

    log.clear()
    record_envs(monkeypatch, log)
    summary = sac.main(sac.Args(resume=str(run_dir)))
    assert summary["status"] == "completed" and summary["steps"] == 40
    first_train_step = next(i for i, entry in enumerate(log) if entry[:2] == ("train", "step"))
    assert [entry[1] for entry in log[:first_train_step] if entry[0] == "eval"] == (["reset"] + ["step"] * 10) * 3
    assert [entry[1] for entry in log[:first_train_step] if entry[0] == "bias"][:2] == ["reset", "step"]
    tags = scalar_tags(run_dir)
    # the cut evaluation, at its own step, then the last
    assert [s for s, _ in tags["eval/episodic_return"]] == [19, 39]
    assert [s for s, _ in tags["diagnostics/q_bias_mean"]] == [19, 39]


def test_capture_video_records_the_first_episode_of_each_evaluation(tmp_path, monkeypatch):
    # bugs caught: no episode trigger (every evaluation episode recorded); the evaluation env seeded after RecordVideo
    # wraps it (its episode 0 is then the seeding reset's, and the evaluation's first episode goes unrecorded)
    monkeypatch.chdir(tmp_path)
    args = tiny_args(
        env_id="SacTermsVideoHopper-v0",
        total_timesteps=20,
        learning_starts=10,
        batch_size=8,
        eval_freq=1000,
        eval_episodes=2,
    )
    summary = sac.main(dataclasses.replace(args, capture_video=True))
    assert sorted(p.name for p in (tmp_path / summary["run_dir"] / "videos").glob("*.mp4")) == [
        "rl-video-episode-0.mp4"
    ]


# every numeric flag: a value it refuses, and the sentence's start
REFUSED = [
    ({"seed": -1}, "--seed must be in [0, inf), got -1."),
    ({"total_timesteps": -1, "learning_starts": 0}, "--learning-starts 0 must be below --total-timesteps -1"),
    ({"buffer_size": 0}, "--buffer-size must be positive"),
    ({"gamma": 1.5}, "--gamma must be in [0, 1], got 1.5."),
    ({"gamma": float("nan")}, "--gamma must be in [0, 1], got nan."),
    ({"tau": 0.0}, "--tau must be in (0, 1], got 0.0."),
    ({"tau": 1.5}, "--tau must be in (0, 1]"),
    ({"batch_size": 1}, "--batch-size 1 is too small for bn"),
    ({"batch_size": 0, "actor_norm": "none", "critic_norm": "none"}, "--batch-size must be positive"),
    ({"learning_starts": -1}, "--learning-starts must be in [0, inf)"),
    ({"policy_lr": 0.0}, "--policy-lr must be in (0, inf)"),
    ({"q_lr": -1e-3}, "--q-lr must be in (0, inf)"),
    ({"adam_beta1": 1.0}, "--adam-beta1 must be in [0, 1)"),
    ({"log_std_bounds": (2.0, -20.0)}, "--log-std-bounds must be two finite numbers, low < high"),
    ({"log_std_bounds": (-math.inf, 2.0)}, "--log-std-bounds must be two finite numbers, low < high"),
    ({"policy_frequency": 0}, "--policy-frequency must be positive"),
    ({"target_network_frequency": 0}, "--target-network-frequency must be positive"),
    ({"alpha": 0.0}, "--alpha must be in (0, inf)"),
    ({"actor_hidden": (8, 0)}, "--actor-hidden widths must be positive"),
    ({"critic_hidden": (0,)}, "--critic-hidden widths must be positive"),
    ({"bn_momentum": 0.0}, "--bn-momentum must be in (0, 1]"),
    ({"bn_momentum": 1.5}, "--bn-momentum must be in (0, 1]"),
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
ACCEPTED = {
    "gamma": [0.0, 1.0],
    "tau": [1.0],
    "bn_momentum": [1.0],
    "seed": [0],
    "learning_starts": [0],
    "brn_rmax": [1.0],
}
ACCEPTED |= {
    "brn_dmax": [0.0],
    "brn_warmup_steps": [0],
    "checkpoint_freq": [0],
    "critic_i_mix_ratio": [0],
    "adam_beta1": [0.0],
}


def test_every_numeric_flag_has_a_range_check():
    # bug caught: a new numeric flag (or an existing one) without a range check in check_args
    numeric = {
        f.name
        for f in dataclasses.fields(sac.Args)
        if f.type in (int, float, float | None, tuple[int, ...], tuple[float, float])
    }
    assert numeric == {k for flags, _ in REFUSED for k in flags} - {"actor_norm", "critic_norm"}


@pytest.mark.parametrize("flags, sentence", REFUSED)
def test_range_checks_refuse_before_anything_is_built(flags, sentence, tmp_path, monkeypatch):
    # bugs caught: a range line removed from check_args, or an open bound made closed ("(0, 1]" -> "[0, 1]" for tau)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sac, "MLP", None)  # building a network would fail loudly
    with pytest.raises(sac.ConfigError) as refused:
        sac.main(sac.Args(**{"env_id": "Pendulum-v1", "total_timesteps": 1000, "learning_starts": 10} | flags))
    assert str(refused.value).startswith(sentence)
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize("flag", sorted(ACCEPTED))
def test_range_checks_accept_the_closed_bounds(flag):
    # bug caught: a closed bound made open ("[0, 1]" -> "(0, 1)" for gamma refuses gamma = 1)
    for value in ACCEPTED[flag]:
        extra = {"critic_modes": "TTT"} if flag == "critic_i_mix_ratio" else {}
        sac.check_args(
            sac.Args(**{"env_id": "Pendulum-v1", "total_timesteps": 1000, "learning_starts": 10, flag: value} | extra)
        )


def test_a_discrete_env_is_pointed_to_the_script_that_takes_it():
    # bug caught: the refusal pointing to sdsac_mabn.py for any discrete env (CartPole), which sdsac_mabn.py refuses
    # too: it takes Atari games only
    with pytest.raises(sac.ConfigError, match=r"sdsac_mabn\.py trains on Atari games: --env-id ALE/<Game>-v5\)\.$"):
        sac.check_args(sac.Args(env_id="CartPole-v1"))
    sdsac = load_script("sdsac_mabn.py")
    sdsac.check_args(sdsac.Args(env_id="ALE/Pong-v5"))


CLI_REFUSED = [
    ("--gamma", "1.5", "--gamma must be in [0, 1], got 1.5."),
    ("--tau", "0", "--tau must be in (0, 1], got 0.0."),
]


@pytest.mark.parametrize("flag, value, sentence", CLI_REFUSED)
def test_cli_range_refusal_exits_1_with_one_sentence_and_no_run_dir(flag, value, sentence, tmp_path):
    # bug caught: a ConfigError escaping as a traceback, or raised after the run directory exists
    proc = run_cli("sac_mabn.py", "--env-id", "Pendulum-v1", flag, value, cwd=tmp_path)
    assert proc.returncode == 1
    assert proc.stderr.strip().splitlines() == [f"error: {sentence}"]
    assert not (tmp_path / "runs").exists()


# ---- --crossq-style: the paper's SAC (the authors' SBX SAC), no target critic ----


def sample_by_hand_sbx(
    actor: nn.Module, obs: torch.Tensor, mode: str, noise: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The authors' SBX actor: log-std clipped to [-20, 2]; log pi of the tanh output in [-1, 1], tanh correction
    log(1 - tanh(u)^2) exact (computed in float64, far from saturation here); the action then scaled to the bounds."""
    mean, log_std = mlp_by_hand(actor.net, obs, mode)[0].chunk(2, dim=-1)
    log_std = torch.clamp(log_std, -20, 2)
    u = mean + log_std.exp() * noise
    log_det = torch.log1p(-torch.tanh(u.double()).square()).float()
    log_pi = (torch.distributions.Normal(mean, log_std.exp()).log_prob(u) - log_det).sum(-1)
    return torch.tanh(u) * (HIGH - LOW) / 2 + (HIGH + LOW) / 2, log_pi


SBX_ACTOR = {"log_std_bounds": (-20.0, 2.0), "log_std_clip": True, "log_prob": "sbx"}


def test_sbx_actor_clips_the_log_std_and_takes_log_pi_of_the_unit_action():
    # bugs caught: the log std tanh-squashed under --log-std-clip (a raw log std of 3 stays in (-20, 2) by tanh,
    # the clip gives 2); the tanh correction with the action scale under --log-prob sbx (sum log scale != 0 here);
    # the bounds ignored (CleanRL's -5 kept: a raw log std of -8 is then -5)
    args = tiny_args(actor_norm="none", **SBX_ACTOR)
    actor, _, _ = make_nets(args)
    obs = torch.randn(B, 3)
    assert_sample_is(sample_by_hand_sbx, actor, obs, (3.0, -8.0))  # one raw log std above 2, one below -5
    assert (actor(obs)[1][:, 0] == 2).all()  # clipped at the upper bound


def count_forwards(net: nn.Module) -> list[int]:
    """The batch size of each forward of `net` from now on."""
    sizes: list[int] = []
    net.register_forward_pre_hook(lambda mod, inputs: sizes.append(len(inputs[0])))
    return sizes


@pytest.mark.parametrize("actor_modes, critic_modes", [("TT", "ETT"), ("ET", "TTT"), ("TE", "ETE"), ("EE", "EEE")])
def test_crossq_style_target_runs_on_the_online_critic(actor_modes, critic_modes):
    # bugs caught: Critic-II and Critic-III as two T passes (each half with its own statistics) where both are T; the
    # target half not detached (its gradient enters the loss); Critic-III on a copy of the critic from before the
    # run; two forwards per critic update in the joint case; the joint pass used where Critic-III is E (it would then
    # run in T); Actor-II on s_t; the entropy term's sign; min over the twins replaced by max
    args = tiny_args(actor_modes=actor_modes, critic_modes=critic_modes, crossq_style=True, **SBX_ACTOR)
    actor, qf, _ = make_nets(args)
    data = make_batch()
    actor0, qf0 = copy.deepcopy(actor), copy.deepcopy(qf)
    sizes = count_forwards(qf)
    torch.manual_seed(7)
    update_critic, _ = update_steps(args, actor, qf, None, q_optimizer=torch.optim.SGD(qf.parameters(), lr=LR))
    metrics = update_critic(data)
    torch.manual_seed(7)
    with torch.no_grad():
        next_actions, next_log_pi = sample_by_hand_sbx(actor0, data.next_obs, actor_modes[1], script_noise())
    now, later = torch.cat([data.obs, data.actions], 1), torch.cat([data.next_obs, next_actions], 1)
    if critic_modes[1:] == "TT":  # one pass, both halves normalized with the joint batch's statistics
        assert sizes == [2 * B]
        q_both = mlp_by_hand(qf0.net, torch.cat([now, later]), "T")[..., 0]
        q, q_next = q_both[:, :B], q_both[:, B:].detach()
    else:  # Critic-III (E here: the running statistics as they were) then Critic-II
        assert sizes == [B, B]
        with torch.no_grad():
            q_next = mlp_by_hand(qf0.net, later, critic_modes[2])[..., 0]
        q = mlp_by_hand(qf0.net, now, critic_modes[1])[..., 0]
    y = data.rewards + GAMMA * (1 - data.terminations) * (torch.minimum(q_next[0], q_next[1]) - ALPHA * next_log_pi)
    loss = F.mse_loss(q[0], y) + F.mse_loss(q[1], y)
    torch.testing.assert_close(metrics["losses/qf_loss"], loss.detach())
    grads = torch.autograd.grad(loss, list(qf0.parameters()))
    for new, old, g in zip(qf.parameters(), qf0.parameters(), grads, strict=True):
        torch.testing.assert_close(new.detach(), old.detach() - LR * g)


def test_crossq_style_run_has_no_target_critic_and_resumes(tmp_path, monkeypatch):
    # bugs caught: --crossq-style still building (and Polyak-averaging, checkpointing) a target critic; a checkpoint
    # that a --crossq-style run cannot restore
    monkeypatch.chdir(tmp_path)
    flags = {
        "env_id": "SacTermsPendulum-v0",
        "total_timesteps": 60,
        "learning_starts": 20,
        "batch_size": 16,
        "eval_freq": 60,
    }
    flags |= {
        "eval_episodes": 1,
        "actor_hidden": (8,),
        "critic_hidden": (8,),
        "checkpoint_freq": 40,
        "crossq_style": True,
    }
    calls = []
    monkeypatch.setattr(sac, "update_target", lambda *a: calls.append(a))
    summary = sac.main(sac.Args(**flags))
    assert summary["status"] == "completed" and calls == []
    ckpt = torch.load(next((tmp_path / summary["run_dir"] / "checkpoints").glob("step_40.pt")), weights_only=False)
    assert "qf_target" not in ckpt["objects"] and "qf" in ckpt["objects"]
    resumed = sac.main(sac.Args(resume=str(tmp_path / summary["run_dir"] / "checkpoints" / "step_40.pt")))
    assert resumed["status"] == "completed"


# The authors' values (monster476/ma-bn: CrossQ/train.py with -algo sac, CrossQ/scripts/Humanoid_TT_SAC.sh,
# CrossQ/sbx/sac/sac.py and policies.py), written out here from their code, not from our recipe.
AUTHORS_SAC = {
    "crossq_style": True,  # -crossq_style 1 (default): tau 1.0, joint forward pass
    "actor_modes": "TT",  # -update_mode TTETT
    "critic_modes": "ETT",
    "actor_norm": "bn",  # -actor_use_bn True -bn_mode bn
    "critic_norm": "bn",  # -bn default True
    "norm_position": "before-linear",  # BN on the input and before every Dense
    "bn_momentum": 1 - 0.99,  # -bn_momentum 0.99 (flax)
    "policy_lr": 1e-3,  # -lr
    "q_lr": 1e-3,
    "adam_beta1": 0.5,  # -adam_b1
    "policy_frequency": 1,  # -policy_delay
    "actor_hidden": (256, 256),
    "critic_hidden": (256, 256),  # -n_neurons 256
    "log_std_bounds": (-20.0, 2.0),
    "log_std_clip": True,
    "log_prob": "sbx",
    "autotune": True,  # ent_coef "auto"
    "batch_size": 256,
    "buffer_size": 1_000_000,
    "gamma": 0.99,
    "learning_starts": 5000,
    "total_timesteps": 5_000_000,  # -total_timesteps 5e6
    "eval_freq": 5_000_000 // 300,  # eval_freq = 5_000_000 // log_freq
    "eval_episodes": 1,
}


def readme_recipe() -> list[str]:
    import re
    import shlex

    from conftest import ROOT

    readme = (ROOT / "README.md").read_text()
    section = readme[readme.index("## The paper's SAC runs") :]
    command = shlex.split(re.search(r"```bash\n(.*?)```", section, re.S).group(1))
    assert command[:2] == ["python", "sac_mabn.py"]
    return command[2:]


def test_readme_recipe_is_the_authors_sac():
    # bugs caught: a value of the recipe that differs from the authors' code (e.g. CleanRL's --policy-frequency 2 or
    # momentum 0.1 left in); the actor study's SAC cells drifting away from the recipe
    import sys

    import tyro
    from conftest import ROOT

    args = tyro.cli(sac.Args, args=readme_recipe())
    assert args.env_id == "Humanoid-v4"
    for field, value in AUTHORS_SAC.items():
        assert getattr(args, field) == pytest.approx(value), field
    sys.path.insert(0, str(ROOT / "benchmark"))
    import studies

    for run in studies.expand("actor", seeds=(1,)):
        if run.script == "sac_mabn.py" and run.config in ("TT", "TE", "ET", "Origin"):
            cell = tyro.cli(sac.Args, args=run.argv()[1:])
            expected = AUTHORS_SAC | {"actor_modes": run.config if run.config != "Origin" else "TT"}
            expected |= {"actor_norm": "none"} if run.config == "Origin" else {}  # WOACTORBN: no -actor_use_bn
            for field, value in expected.items():
                assert getattr(cell, field) == pytest.approx(value), (run.config, field)
