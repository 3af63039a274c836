"""DDPG's terms against independent computations (issue 10): the critic target and loss, the actor loss, which
network each pass uses, the target updates of the training loop, its storage of truncated and terminated steps,
acting without touching running statistics, the Q bias and LQR landscapes, the maze's coverage across --resume,
the ET/EE warning and the range checks. Each test names the one-line bug it catches."""

import os
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import ROOT, load_script, scalar_tags

ddpg = load_script("ddpg_mabn.py")
ENV = gym.make("Pendulum-v1")  # 3-d observation, 1-d action in [-2, 2]
B = 8
TERMINATED = torch.tensor([1.0, 0, 0, 1, 0, 0, 0, 0])  # rows 0, 3: terminated
# rows 1, 4: truncated (stored as not terminal: they bootstrap); the other rows are ongoing


# ---- an independent DDPG forward, written from the networks' weights (not the script's forward) ----
def mlp(net, x: torch.Tensor, letter: str, reference: torch.Tensor | None = None) -> torch.Tensor:
    """Linear -> BN -> ReLU per hidden layer, then Linear; BN in T with the (reference) batch's biased statistics,
    in E with the running ones."""
    n = len(x) if reference is None else len(reference)
    h = x if reference is None else torch.cat([reference, x])
    for layer in net.net:
        if hasattr(layer, "running_mean"):
            mean, var = (
                (h[:n].mean(0), h[:n].var(0, unbiased=False))
                if letter == "T"
                else (layer.running_mean, layer.running_var)
            )
            h = (h - mean) / torch.sqrt(var + layer.eps) * layer.weight + layer.bias
        elif hasattr(layer, "weight"):
            h = h @ layer.weight[0].T + layer.bias[0, :, 0]
        else:
            h = torch.relu(h)
    return h if reference is None else h[n:]


def mu(actor, obs, letter):
    return 2.0 * torch.tanh(mlp(actor.net, obs, letter))  # Pendulum's bounds: scale 2, bias 0


def q(critic, obs, actions, letter, reference=None):
    return mlp(critic.net, torch.cat([obs, actions], 1), letter, reference)[:, 0]


def nets(actor_modes="TT", critic_modes="ETT", **kw):
    args = ddpg.Args(env_id="Pendulum-v1", actor_hidden=(8, 8), critic_hidden=(8, 8), batch_size=B, gamma=0.8)
    args.actor_modes, args.critic_modes = actor_modes, critic_modes
    for k, v in kw.items():
        setattr(args, k, v)
    torch.manual_seed(0)
    actor = ddpg.Actor(ENV, args.actor_hidden, ddpg.norm_config(args, "bn"))
    qf = ddpg.Critic(ENV, args.critic_hidden, ddpg.norm_config(args, "bn"))
    with torch.no_grad():  # running statistics away from their initial values
        for net in (actor, qf):
            for name, b in net.named_buffers():
                if "running" in name:
                    b.add_(torch.rand_like(b))
    return args, actor, qf


def perturbed_copy(net, seed):
    target = ddpg.copy.deepcopy(net)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in target.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=g))
        for name, b in target.named_buffers():
            if "running" in name:
                b.mul_(0.5 + torch.rand(b.shape, generator=g)) if "var" in name else b.add_(
                    torch.randn(b.shape, generator=g)
                )
    target.requires_grad_(False)
    return target


def batch(seed=0, n=B):
    g = torch.Generator().manual_seed(seed)
    return ddpg.Batch(
        torch.randn(n, 3, generator=g),
        torch.rand(n, 1, generator=g) * 4 - 2,
        torch.randn(n, generator=g),
        torch.randn(n, 3, generator=g),
        TERMINATED.repeat(-(-n // B))[:n],
    )


def update_steps(args, actor, qf, actor_target=None, qf_target=None, actor_optimizer=None, q_optimizer=None):
    """The script's update_critic(data) and update_actor(data, buffer_x) on these networks and optimizers, as main builds them."""
    return ddpg.update_steps(
        ddpg.Nets(actor, actor_target, qf, qf_target), ddpg.Optimizers(actor_optimizer, q_optimizer), args
    )


@pytest.mark.parametrize(
    "actor_modes, critic_modes, perturb",
    [
        ("TT", "ETT", "both"),
        ("EE", "EEE", "both"),
        ("TE", "TET", "both"),
        ("TT", "ETT", "actor_target"),
        ("TT", "ETT", "qf_target"),
    ],
)
def test_critic_target_and_loss(actor_modes, critic_modes, perturb):
    # bugs caught: gamma hard-coded (0.99 instead of --gamma), the (1 - terminated) mask dropped or applied to
    # truncated rows, Critic-III run on the online critic (qf instead of qf_target), Actor-II fed s_t instead of
    # s_{t+1}, a step run in another step's letter (e.g. Critic-II in critic_modes[2]), loss summed instead of averaged
    args, actor, qf = nets(actor_modes, critic_modes)
    actor_target = perturbed_copy(actor, 1) if perturb in ("both", "actor_target") else ddpg.copy.deepcopy(actor)
    qf_target = perturbed_copy(qf, 2) if perturb in ("both", "qf_target") else ddpg.copy.deepcopy(qf)
    data = batch()
    with torch.no_grad():
        next_q = q(qf_target, data.next_obs, mu(actor_target, data.next_obs, actor_modes[1]), critic_modes[2])
        y = data.rewards + 0.8 * (1 - TERMINATED) * next_q
    q2 = q(qf, data.obs, data.actions, critic_modes[1])
    loss = (q2 - y).square().mean()
    grads = torch.autograd.grad(loss, list(qf.parameters()))
    before = [p.detach().clone() for p in qf.parameters()]
    args.optimizer = "sgd"
    update_critic, _ = update_steps(
        args, actor, qf, actor_target, qf_target, q_optimizer=ddpg.make_optimizer(qf.parameters(), args, 0.1)
    )
    metrics = update_critic(data)
    torch.testing.assert_close(metrics["losses/qf_loss"], loss.detach())
    torch.testing.assert_close(metrics["losses/qf_values"], q2.detach().mean())
    for p, old, g in zip(qf.parameters(), before, grads, strict=True):  # the loss that was backpropagated
        torch.testing.assert_close(p.detach(), old - 0.1 * g)


def test_target_policy_smoothing_noises_critic_iii_action_only():
    # bugs caught: the smoothing noise not scaled by the action scale, not clipped to --target-noise-clip, the noisy
    # action not kept in the action bounds, the noise put on Critic-II's buffer action instead of Critic-III's
    args, actor, qf = nets(target_policy_noise=1.0, target_noise_clip=0.6)
    actor_target, qf_target = perturbed_copy(actor, 1), perturbed_copy(qf, 2)
    data = batch(n=64)
    torch.manual_seed(5)
    with torch.no_grad():
        clean = mu(actor_target, data.next_obs, "T")
        noise = torch.randn(clean.shape).clamp(-0.6, 0.6)
        noisy = (clean + 2.0 * noise).clamp(-2.0, 2.0)
        y = data.rewards + 0.8 * (1 - data.terminations) * q(qf_target, data.next_obs, noisy, "T")
    assert (noise.abs() == 0.6).any() and (noisy.abs() == 2.0).any()  # the batch exercises both clips
    loss = (q(qf, data.obs, data.actions, "T") - y).square().mean()
    torch.manual_seed(5)
    update_critic, _ = update_steps(
        args, actor, qf, actor_target, qf_target, q_optimizer=ddpg.make_optimizer(qf.parameters(), args, 0.0)
    )
    metrics = update_critic(data)
    torch.testing.assert_close(metrics["losses/qf_loss"], loss.detach())


@pytest.mark.parametrize("critic_modes, mix_rows", [("TTT", 4), ("ETT", 0), ("TET", 0)])
def test_actor_loss_critic_i_batch_and_action_diagnostics(critic_modes, mix_rows):
    # bugs caught: actor loss +Q instead of -Q, the loss averaged over the mixed-in buffer rows too, the mixed-in rows
    # left out of Critic-I's batch statistics, a_mean_diff / a_var_diff over the policy's actions only (item 8),
    # critic_i_batch holding the buffer's (s, a) instead of Critic-I's input
    args, actor, qf = nets("TT", critic_modes, critic_i_mix_ratio=2 if mix_rows else 0)
    data, mix = batch(), (batch(seed=1, n=mix_rows) if mix_rows else None)
    pi = mu(actor, data.obs, "T")
    obs, actions = (torch.cat([data.obs, mix.obs]), torch.cat([pi, mix.actions])) if mix else (data.obs, pi)
    loss = -q(qf, obs, actions, critic_modes[0])[:B].mean()
    grads = torch.autograd.grad(loss, list(actor.parameters()))
    before = [p.detach().clone() for p in actor.parameters()]
    args.optimizer = "sgd"
    _, update_actor = update_steps(args, actor, qf, actor_optimizer=ddpg.make_optimizer(actor.parameters(), args, 0.1))
    metrics = update_actor(data, mix)
    torch.testing.assert_close(metrics["losses/actor_loss"], loss.detach())
    for p, old, g in zip(actor.parameters(), before, grads, strict=True):
        torch.testing.assert_close(p.detach(), old - 0.1 * g)
    a_c, a_b = actions.detach().numpy(), data.actions.numpy()
    np.testing.assert_allclose(metrics["diagnostics/a_mean_diff"], np.linalg.norm(a_c.mean(0) - a_b.mean(0)), rtol=1e-5)
    np.testing.assert_allclose(
        metrics["diagnostics/a_var_diff"], np.linalg.norm(a_c.var(0, ddof=1) - a_b.var(0, ddof=1)), rtol=1e-5
    )
    torch.testing.assert_close(qf.critic_i_batch, torch.cat([obs, actions], 1).detach())


@pytest.mark.parametrize("letter", ["T", "E"])
def test_q_bias_is_critic_i_q_against_the_discounted_return(letter):
    # bugs caught: Q bias with Critic-I T computed with the running statistics or the evaluation states' own batch
    # statistics instead of the last Critic-I batch's; E computed in T; the return discounted with the wrong gamma
    args, actor, qf = nets("TT", letter + "TT", eval_episodes=2)
    qf.critic_i_batch = torch.cat([torch.randn(16, 3), torch.rand(16, 1) * 4 - 2], 1)
    envs = [gym.make("Pendulum-v1", max_episode_steps=12) for _ in range(2)]
    for env in envs:
        env.reset(seed=5)
    result = ddpg.evaluate(actor, qf, envs[0], args, torch.device("cpu"))
    all_q, all_g = [], []
    with torch.no_grad():
        for _ in range(2):
            obs, _ = envs[1].reset()
            rewards, states, actions, done = [], [], [], False
            while not done:
                o = torch.as_tensor(obs, dtype=torch.float32)[None]
                a = mu(actor, o, "E")
                states.append(o), actions.append(a)
                obs, r, terminated, truncated, _ = envs[1].step(a[0].numpy())
                rewards.append(r)
                done = terminated or truncated
            all_g += [sum(0.8**k * r for k, r in enumerate(rewards[t:])) for t in range(len(rewards))]
            reference = qf.critic_i_batch if letter == "T" else None
            all_q.append(q(qf, torch.cat(states), torch.cat(actions), letter, reference))
    q_eval, g = torch.cat(all_q).numpy(), np.array(all_g)
    bias = (q_eval - g) / (abs(g.mean()) + 1e-3)
    assert result["diagnostics/q_bias_mean"] == pytest.approx(bias.mean(), rel=1e-4)
    assert result["diagnostics/q_bias_std"] == pytest.approx(bias.std(), rel=1e-4)


def test_lqr_t_landscape_uses_the_last_critic_i_batch(tmp_path):
    # bugs caught: the T landscape normalized with the grid's own statistics (the old deepcopy in T) or with the
    # running statistics; an LQR landscape drawn before any Critic-I pass
    env = gym.make("LQR-v0")
    args = ddpg.Args(env_id="LQR-v0", actor_hidden=(8,), critic_hidden=(8,), batch_size=16, critic_modes="TTT")
    torch.manual_seed(0)
    actor = ddpg.Actor(env, args.actor_hidden, ddpg.norm_config(args, "bn"))
    qf = ddpg.Critic(env, args.critic_hidden, ddpg.norm_config(args, "bn"))
    assert ddpg.toy_diagnostics(env, actor, qf, args, torch.device("cpu"), str(tmp_path), 1) == {}
    qf.critic_i_batch = torch.cat([torch.rand(16, 1) * 0.5, torch.rand(16, 1) * 0.2 - 0.5], 1)  # a skewed policy batch
    ddpg.toy_diagnostics(env, actor, qf, args, torch.device("cpu"), str(tmp_path), 2)
    z = np.load(tmp_path / "lqr_landscape_2.npz")
    grid = torch.as_tensor(np.stack([z["s"].ravel(), z["a"].ravel()], 1), dtype=torch.float32)
    with torch.no_grad():
        want_t = mlp(qf.net, grid, "T", qf.critic_i_batch)[:, 0].numpy().reshape(z["s"].shape)
        want_e = mlp(qf.net, grid, "E")[:, 0].numpy().reshape(z["s"].shape)
    np.testing.assert_allclose(z["q_train"], want_t, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(z["q_eval"], want_e, rtol=1e-4, atol=1e-5)


# ---- the training loop, watched by spies on its update steps ----
@pytest.fixture(scope="module")
def spied_run(tmp_path_factory):
    """One tiny Pendulum run (updates from step 20, actor every 2nd step) recording every call of update_critic,
    update_actor (the steps update_steps builds) and update_target: its arguments, and the state of all four networks
    at its entry and exit. Also the Nets main built."""
    calls, watched = [], {}
    real_update_steps, real_update_target = ddpg.update_steps, ddpg.update_target

    def state():
        return {name: {k: v.detach().clone() for k, v in net.state_dict().items()} for name, net in watched.items()}

    def spy(name, step):
        def wrapper(*a):
            entry = state()
            out = step(*a)
            calls.append({"name": name, "args": a, "entry": entry, "exit": state()})
            return out

        return wrapper

    def update_steps(nets, optimizers, args):
        watched.update(nets._asdict())
        update_critic, update_actor = real_update_steps(nets, optimizers, args)
        return spy("update_critic", update_critic), spy("update_actor", update_actor)

    mp = pytest.MonkeyPatch()
    mp.setattr(ddpg, "update_steps", update_steps)
    mp.setattr(ddpg, "update_target", spy("update_target", real_update_target))
    mp.chdir(tmp_path_factory.mktemp("spied"))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    args = ddpg.Args(env_id="Pendulum-v1", actor_hidden=(8, 8), critic_hidden=(8, 8), batch_size=B, total_timesteps=40)
    args.learning_starts, args.tau, args.eval_freq, args.eval_episodes, args.save_model = 20, 0.3, 1000, 1, True
    summary = ddpg.main(args)
    summary["run_dir"] = os.path.abspath(summary["run_dir"])
    mp.undo()
    torch.set_num_threads(threads)
    return calls, summary, ddpg.Nets(**watched)


def test_loop_gives_the_update_steps_the_target_actor_and_target_critic(spied_run):
    # bugs caught: main building Nets with the online actor as the target actor (Actor-II would run the online
    # actor) or the online critic as the target critic (Critic-III on qf); update_target pairing an online network
    # with the wrong target
    calls, _, nets = spied_run
    assert nets.actor_target is not nets.actor and nets.qf_target is not nets.qf
    targets = {id(c["args"][0]): id(c["args"][1]) for c in calls if c["name"] == "update_target"}
    assert targets == {id(nets.actor): id(nets.actor_target), id(nets.qf): id(nets.qf_target)}


def test_loop_moves_both_targets_by_tau_after_each_actor_update(spied_run):
    # bugs caught: the target update run before the actor update, tau swapped for 1 - tau, the target actor (or the
    # target critic) left out, targets moved at every step instead of with the delayed actor update
    calls, _, _ = spied_run
    names = [c["name"] for c in calls]
    steps = range(20, 40)
    expected = []
    for step in steps:
        expected += ["update_critic"] + (["update_actor", "update_target", "update_target"] if step % 2 == 0 else [])
    assert names == expected
    checked = 0
    for i, c in enumerate(calls):
        if c["name"] != "update_actor" or i + 3 >= len(calls):
            continue
        old, after = c["exit"], calls[i + 3]["entry"]  # after: the next step's update_critic, before its passes
        for online, target in (("actor", "actor_target"), ("qf", "qf_target")):
            for k, v in old[target].items():
                if v.is_floating_point():  # parameters and running statistics (--target-norm-stats soft)
                    torch.testing.assert_close(after[target][k], v + 0.3 * (old[online][k] - v))
        checked += 1
    assert checked == 10  # steps 20, 22, ..., 38


def test_acting_in_the_loop_leaves_running_statistics_alone(spied_run):
    # bug caught: the acting step not switching the actor to E (set_mode(actor, "E") removed): acting would run the
    # actor in Actor-I's T mode and move (or, with a batch of one, break) its running statistics
    calls, summary, _ = spied_run
    assert summary["status"] == "completed"
    for prev, c in zip(calls, calls[1:], strict=False):
        if c["name"] == "update_critic":  # between the two: acting, the env step and storing
            for net, sd in prev["exit"].items():
                if net in c["entry"]:
                    for k, v in sd.items():
                        assert torch.equal(c["entry"][net][k], v), (net, k)


def test_tt_moves_the_online_actor_statistics_and_et_warns_that_nothing_does(spied_run, tmp_path, monkeypatch, capsys):
    # bug caught: no warning for --actor-modes ET/EE (item 13), whose online actor acts on its initial statistics
    _, summary, _ = spied_run
    trained = torch.load(os.path.join(summary["run_dir"], "model.pt"), weights_only=False)
    assert not torch.equal(trained["actor"]["net.net.1.running_mean"], torch.zeros(8))  # TT: Actor-I moves them
    monkeypatch.chdir(tmp_path)
    args = ddpg.Args(env_id="Pendulum-v1", actor_hidden=(8, 8), critic_hidden=(8, 8), batch_size=B, total_timesteps=30)
    args.learning_starts, args.eval_freq, args.eval_episodes, args.save_model, args.actor_modes = (
        20,
        1000,
        1,
        True,
        "ET",
    )
    summary = ddpg.main(args)
    err = capsys.readouterr().err
    assert "warning: with --actor-modes ET no pass updates the online actor's running statistics" in err
    actor = torch.load(os.path.join(summary["run_dir"], "model.pt"), weights_only=False)["actor"]
    for k, v in actor.items():
        if "running_mean" in k or "running_var" in k:
            assert torch.equal(v, torch.zeros_like(v) if "mean" in k else torch.ones_like(v)), k


# ---- acting and the optimizers, on Pendulum with its torque rescaled to [-1, 3] (scale 2, bias 1) ----
SENT: list[np.ndarray] = []  # every action the shifted Pendulum received, in its [-1, 3] units


class SentActions(gym.ActionWrapper):
    def action(self, action):
        SENT.append(np.array(action))
        return action


def make_shifted_pendulum(**kwargs) -> gym.Env:
    from gymnasium.envs.classic_control import PendulumEnv

    low, high = np.array([-1.0], np.float32), np.array([3.0], np.float32)
    return SentActions(gym.wrappers.RescaleAction(PendulumEnv(**kwargs), low, high))


@pytest.fixture(scope="module")
def noisy_run(tmp_path_factory):
    """A tiny run on the shifted Pendulum with a wide exploration noise (std 2 on a range of 4: many noisy actions
    fall outside the bounds) and a learning rate apart from the default. Records each acting pass of the actor (its
    output and torch's RNG state right after it, from which the script draws the noise), every stored action, and
    each network with the optimizer main gave update_steps for it."""
    if "DdpgTermsShiftedPendulum-v0" not in gym.registry:
        gym.register("DdpgTermsShiftedPendulum-v0", entry_point=make_shifted_pendulum, max_episode_steps=40)
    acted, stored, optimizers = [], [], {}

    class RecordingActor(ddpg.Actor):
        def forward(self, obs):
            out = super().forward(obs)
            if len(obs) == 1:  # acting (or evaluating, after the last step), not an update
                acted.append((out.detach().clone(), torch.get_rng_state()))
            return out

    class RecordingBuffer(ddpg.ReplayBuffer):
        def add(self, obs, action, reward, next_obs, terminated):
            stored.append(np.array(action))
            super().add(obs, action, reward, next_obs, terminated)

    real_update_steps = ddpg.update_steps

    def update_steps(nets, steps_optimizers, args):
        optimizers.update({name: (getattr(nets, name), getattr(steps_optimizers, name)) for name in ("qf", "actor")})
        return real_update_steps(nets, steps_optimizers, args)

    mp = pytest.MonkeyPatch()
    for name, value in (("Actor", RecordingActor), ("ReplayBuffer", RecordingBuffer), ("update_steps", update_steps)):
        mp.setattr(ddpg, name, value)
    mp.chdir(tmp_path_factory.mktemp("noisy"))
    threads = torch.get_num_threads()  # a module fixture runs before conftest's one-thread fixture
    torch.set_num_threads(1)
    SENT.clear()
    args = ddpg.Args(
        env_id="DdpgTermsShiftedPendulum-v0",
        actor_hidden=(8, 8),
        critic_hidden=(8, 8),
        batch_size=B,
        total_timesteps=50,
    )
    args.learning_starts, args.exploration_noise, args.learning_rate, args.eval_freq, args.eval_episodes = (
        10,
        1.0,
        7e-4,
        1000,
        1,
    )
    summary = ddpg.main(args)
    mp.undo()
    torch.set_num_threads(threads)
    return summary, acted, stored, list(SENT[:50]), optimizers  # SENT[50:]: the evaluation's actions


def test_loop_acts_with_gaussian_noise_in_action_scale_units_clipped_to_the_bounds(noisy_run):
    # bugs caught: the exploration noise added without the clip to [low, high] (out-of-bound actions reach the env
    # and the buffer); clipped to [-scale, scale] (here [-2, 2]) or [-1, 1] instead of the env's bounds; the noise not
    # scaled by the action scale (std 1 instead of 2); no noise at all; a warm-up action not from the action space
    summary, acted, stored, sent, _ = noisy_run
    assert summary["status"] == "completed" and len(stored) == len(sent) == 50
    for action in stored[:10]:  # warm-up: uniform in the bounds
        assert -1.0 <= action[0] <= 3.0
    expected = []
    for out, rng in acted[:40]:  # steps 10..49 act with the actor; the rest is the final evaluation
        mu = out[0]
        with torch.random.fork_rng():
            torch.set_rng_state(rng)
            noise = torch.randn(mu.shape)
        # std: scale * --exploration-noise
        expected.append(torch.clamp(mu + (3.0 - -1.0) / 2 * 1.0 * noise, -1.0, 3.0).numpy())
    expected = np.array(expected)
    np.testing.assert_allclose(np.array(stored[10:]), expected, rtol=1e-6)  # stored as taken ...
    np.testing.assert_allclose(np.array(sent[10:]), expected, rtol=1e-6)  # ... and sent to the env
    # the run exercises both clips, and leaves actions inside too; a clip to [-2, 2] or [-1, 1] would move those at 3
    assert (expected == 3.0).any() and (expected == -1.0).any() and ((expected > -1.0) & (expected < 3.0)).any()


def test_both_optimizers_take_learning_rate_and_their_own_networks_parameters(noisy_run):
    # bugs caught: an optimizer built with a hard-coded 3e-4 (the default) instead of --learning-rate; the actor's
    # optimizer given the critic's parameters (or the reverse); the SGD branch of make_optimizer ignoring its lr
    _, _, _, _, optimizers = noisy_run
    for name in ("qf", "actor"):
        net, optimizer = optimizers[name]
        (group,) = optimizer.param_groups
        assert isinstance(optimizer, torch.optim.Adam) and group["lr"] == 7e-4, name
        assert [id(p) for p in group["params"]] == [id(p) for p in net.parameters()], name
    sgd = ddpg.make_optimizer([torch.zeros(1, requires_grad=True)], ddpg.Args(optimizer="sgd"), 0.05)
    assert isinstance(sgd, torch.optim.SGD) and sgd.param_groups[0]["lr"] == 0.05


class EndsEnv(gym.Env):
    """obs = (t, episode): even episodes terminate at t = 4, odd ones run into the TimeLimit (6 steps)."""

    observation_space = gym.spaces.Box(-100.0, 100.0, (2,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self, render_mode=None):
        self.episode, self.t = -1, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.episode, self.t = self.episode + 1, 0
        return np.array([0.0, self.episode], np.float32), {}

    def step(self, action):
        self.t += 1
        return (
            np.array([self.t, self.episode], np.float32),
            0.1 * self.t,
            self.episode % 2 == 0 and self.t == 4,
            False,
            {},
        )


def test_loop_stores_truncated_steps_as_bootstrapping_and_terminated_ones_as_terminal(tmp_path, monkeypatch):
    # bugs caught: storing `terminated or truncated` as the done flag (truncations would stop bootstrapping), storing
    # the reset observation as a truncated step's next observation, no reset after a truncation
    stored = []

    class RecordingBuffer(ddpg.ReplayBuffer):
        def add(self, obs, action, reward, next_obs, terminated):
            stored.append((obs.copy(), next_obs.copy(), bool(terminated)))
            super().add(obs, action, reward, next_obs, terminated)

    if "EndsTest-v0" not in gym.registry:
        gym.register("EndsTest-v0", entry_point=EndsEnv, max_episode_steps=6)
    monkeypatch.setattr(ddpg, "ReplayBuffer", RecordingBuffer)
    monkeypatch.chdir(tmp_path)
    args = ddpg.Args(env_id="EndsTest-v0", actor_hidden=(8,), critic_hidden=(8,), batch_size=B, total_timesteps=40)
    args.learning_starts, args.eval_freq, args.eval_episodes = 20, 1000, 1
    ddpg.main(args)
    ends = {"terminated": 0, "truncated": 0}
    for i, (obs, next_obs, terminated) in enumerate(stored):
        t, episode = obs
        np.testing.assert_array_equal(next_obs, [t + 1, episode])  # the real next observation, never a reset one
        assert terminated == (episode % 2 == 0 and t + 1 == 4)
        if terminated or t + 1 == 6:
            ends["terminated" if terminated else "truncated"] += 1
            if i + 1 < len(stored):
                np.testing.assert_array_equal(stored[i + 1][0], [0, episode + 1])  # a fresh episode follows
    assert ends["terminated"] >= 3 and ends["truncated"] >= 3


def test_maze_coverage_goes_on_after_resume(tmp_path, monkeypatch):
    # bug caught (item 4): the maze's visited grid left out of the checkpoint (or not restored), so a resumed run's
    # coverage restarts from the reset cell
    monkeypatch.chdir(tmp_path)
    tiny = dict(
        env_id="Maze-v0", actor_hidden=(8,), critic_hidden=(8,), batch_size=B, learning_starts=100, eval_freq=150
    )
    tiny |= dict(eval_episodes=1, checkpoint_freq=300)
    first = ddpg.main(ddpg.Args(**tiny, total_timesteps=300))
    ckpt_path = os.path.join(first["run_dir"], "checkpoints", "step_300.pt")
    saved = torch.load(ckpt_path, weights_only=False)["objects"]["maze"]["visited"]
    coverage_300 = dict(scalar_tags(first["run_dir"])["diagnostics/coverage"])[299]
    assert coverage_300 == pytest.approx(saved.sum().item() / ddpg.MazeEnv().free_fine.sum(), abs=1e-6)
    resumed = ddpg.main(ddpg.Args(resume=first["run_dir"], total_timesteps=450))
    after = torch.load(os.path.join(first["run_dir"], "checkpoints", "step_450.pt"), weights_only=False)["objects"][
        "maze"
    ]
    assert torch.all(after["visited"] | ~saved)  # every cell visited before the checkpoint is still counted
    coverage = dict(scalar_tags(resumed["run_dir"])["diagnostics/coverage"])
    # an uninterrupted run of the same seed: the same up to the checkpoint, then another episode from the reset
    straight = ddpg.main(ddpg.Args(**tiny, total_timesteps=450, exp_name="uninterrupted"))
    straight = dict(scalar_tags(straight["run_dir"])["diagnostics/coverage"])
    assert coverage[299] == straight[299] and coverage[449] >= coverage[299]
    assert coverage[449] >= 0.8 * straight[449]  # the resumed env restarted its episode; the count did not restart


RANGE_CASES = [
    ("seed", -1, "--seed must be in [0, inf)"),
    ("learning_starts", -1, "--learning-starts must be in [0, inf)"),
    ("gamma", 1.5, "--gamma must be in [0, 1]"),
    ("gamma", -0.1, "--gamma must be in [0, 1]"),
    ("gamma", float("nan"), "--gamma must be in [0, 1]"),
    ("tau", 0.0, "--tau must be in (0, 1]"),
    ("tau", 1.5, "--tau must be in (0, 1]"),
    ("learning_rate", 0.0, "--learning-rate must be in (0, inf)"),
    ("exploration_noise", -0.1, "--exploration-noise must be in [0, inf)"),
    ("bn_momentum", 0.0, "--bn-momentum must be in (0, 1]"),
    ("bn_momentum", 1.5, "--bn-momentum must be in (0, 1]"),
    ("bn_eps", 0.0, "--bn-eps must be in (0, inf)"),
    ("brn_warmup_steps", -1, "--brn-warmup-steps must be in [0, inf)"),
    ("brn_rmax", 0.5, "--brn-rmax must be in [1, inf)"),
    ("brn_dmax", -1.0, "--brn-dmax must be in [0, inf)"),
    ("buffer_size", 0, "--buffer-size must be positive"),
    ("eval_freq", 0, "--eval-freq must be positive"),
    ("eval_episodes", 0, "--eval-episodes must be positive"),
    ("log_freq", 0, "--log-freq must be positive"),
    ("policy_frequency", 0, "--policy-frequency must be positive"),
    ("checkpoint_freq", -1, "--checkpoint-freq must be >= 0"),
    ("critic_i_mix_ratio", -1, "--critic-i-mix-ratio must be >= 0"),
    ("total_timesteps", 0, "--learning-starts 0 must be below --total-timesteps 0"),
    ("actor_hidden", (8, 0), "--actor-hidden widths must be positive"),
    ("critic_hidden", (0,), "--critic-hidden widths must be positive"),
]


@pytest.mark.parametrize("flag, value, sentence", RANGE_CASES)
def test_every_numeric_flag_is_range_checked(flag, value, sentence, tmp_path, monkeypatch):
    # bug caught: any one range check of check_args removed (e.g. the --tau or --exploration-noise line)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(ddpg, "MLP", None)  # building a network would fail loudly
    args = ddpg.Args(env_id="Pendulum-v1", total_timesteps=1000, learning_starts=0 if flag == "total_timesteps" else 10)
    setattr(args, flag, value)
    with pytest.raises(ddpg.ConfigError) as refused:
        ddpg.main(args)
    assert str(refused.value).startswith(sentence) and str(refused.value).endswith(".")
    assert not (tmp_path / "runs").exists()


def test_range_checks_through_the_cli(tmp_path):
    # bug caught: a refusal that raises a traceback or exits 0 instead of one sentence and exit 1
    env = dict(os.environ, PYTHONWARNINGS="ignore", OMP_NUM_THREADS="1")
    cases = {"--tau": ("0", "(0, 1]"), "--exploration-noise": ("-0.1", "[0, inf)")}  # two processes at once: 2 cores
    procs = {
        flag: subprocess.Popen(
            [sys.executable, str(ROOT / "ddpg_mabn.py"), flag, value],
            cwd=tmp_path,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for flag, (value, _) in cases.items()
    }
    for flag, proc in procs.items():
        _, err = proc.communicate(timeout=600)
        value, interval = cases[flag]
        assert proc.returncode == 1
        assert err.strip().splitlines() == [f"error: {flag} must be in {interval}, got {float(value)}."]
    assert not (tmp_path / "runs").exists()
