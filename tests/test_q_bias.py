"""The Q bias of a soft critic (REDQ's estimate, as the authors' SAC and CrossQ runs log it): the pasted soft_returns
and soft_q_bias against sums written out here, then SAC's and CrossQ's estimate_soft_q_bias on hand-made episodes
(rewards, log pis and actions chosen here; Q from the critic written out layer by layer): which states, which return,
which Q, which normalizer; its own random numbers; a run with it trains exactly as a run without it. SD-SAC's
estimate is tested in test_sdsac.py, DDPG's and DrQ-v2's cal_est_bias in their own files."""

import dataclasses
import random

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import load_script, mlp_by_hand, scalar_tags

sac = load_script("sac_mabn.py")
cq = load_script("crossq_mabn.py")
MODULES = {"sac": sac, "crossq": cq}
GAMMA, ALPHA = 0.9, 0.7
if "QBiasPendulum-v0" not in gym.registry:  # short episodes: a few evaluations and estimates in a second
    gym.register("QBiasPendulum-v0", entry_point="gymnasium.envs.classic_control:PendulumEnv", max_episode_steps=20)
# with 6 states wanted, 4 per episode: 4 + 1 + 4 >= 6 after three episodes; the fourth never starts
LENGTHS = [5, 1, 6, 3]


def soft_return_by_hand(rewards, bonuses, gamma: float, n: int, t: int) -> float:
    """G_t = sum_{k>=t} gamma^(k-t) r_k + sum_{j>=1, t+jn<T} gamma^(jn) b_{t+jn}, as two sums."""
    T = len(rewards)
    plain = sum(gamma ** (k - t) * rewards[k] for k in range(t, T))
    return plain + sum(gamma ** (j * n) * bonuses[t + j * n] for j in range(1, T) if t + j * n < T)


def test_soft_returns_are_the_sums_a_soft_critic_regresses_on():
    # bugs caught: G_t holding the bonus of a_t itself (the authors' JAX pairing r_t - alpha log pi_t), or of a later
    # step (a shift the other way); the bonus discounted by one gamma too many or too few; an n-step bonus at every
    # state instead of every n-th; a return crossing the episode's end
    rng = np.random.default_rng(0)
    rewards, bonuses = rng.normal(size=7), rng.normal(size=7) + 1.0
    for n in (1, 3):
        want = [soft_return_by_hand(rewards, bonuses, GAMMA, n, t) for t in range(7)]
        np.testing.assert_allclose(sac.soft_returns(list(rewards), list(bonuses), GAMMA, n), want, rtol=1e-12)
    # n = 1 is REDQ's recursion G_t = r_t + gamma (G_{t+1} + b_{t+1}), G_{T-1} = r_{T-1}
    g = sac.soft_returns(list(rewards), list(bonuses), GAMMA)
    np.testing.assert_allclose(g[:-1], rewards[:-1] + GAMMA * (g[1:] + bonuses[1:]), rtol=1e-12)
    assert g[-1] == rewards[-1]


def test_same_step_returns_are_the_authors_port():
    # bugs caught: the authors' pairing (same_step) with a_{t+1}'s bonus (REDQ's) instead of a_t's own; the last
    # step's bonus kept (their port appends a 0 in its place); the bonus discounted once more than its reward
    rng = np.random.default_rng(1)
    rewards, bonuses = rng.normal(size=6), rng.normal(size=6) + 1.0
    T = len(rewards)
    b = list(bonuses[:-1]) + [0.0]
    want = [sum(GAMMA ** (k - t) * (rewards[k] + b[k]) for k in range(t, T)) for t in range(T)]
    np.testing.assert_allclose(sac.soft_returns(list(rewards), list(bonuses), GAMMA, same_step=True), want, rtol=1e-12)
    # it differs from REDQ's by a_t's own bonus at each state but the last ones
    redq = sac.soft_returns(list(rewards), list(bonuses), GAMMA)
    assert not np.allclose(redq, want)


def test_soft_q_bias_normalizes_each_state_by_max_abs_g_and_10():
    # bugs caught: REDQ's per-state normalizer max(|G|, 10) replaced by cal_est_bias's |mean G| + 1e-3, by
    # |G| unclipped, by max(G, 10) (no abs: a return of -20 divided by 10), or clipped at another floor; the
    # std of another quantity
    q, g = np.array([1.0, -30.0, 12.0, 0.5, 3.0]), np.array([4.0, -20.0, 15.0, -9.5, 2.0])
    bias = np.array([(1 - 4) / 10, (-30 + 20) / 20, (12 - 15) / 15, (0.5 + 9.5) / 10, (3 - 2) / 10])
    got = sac.soft_q_bias(q, g)
    assert got == pytest.approx(
        {"diagnostics/q_bias_mean": bias.mean(), "diagnostics/q_bias_std": bias.std()}, rel=1e-12
    )


def test_the_estimate_takes_the_authors_numbers_of_states():
    # bug caught: numbers of states other than the authors' callback's, n_mc_eval=1000 and n_mc_cutoff=350 (the
    # tests below shrink both, so no other test would notice)
    for m in (sac, cq, load_script("sdsac_mabn.py")):
        assert (m.SOFT_Q_BIAS_STATES, m.SOFT_Q_BIAS_CUTOFF) == (1000, 350)


class HandMadeEpisodes(gym.Env):
    """Episodes of the given lengths with observations and rewards from a table (rewards large enough that returns fall
    on both sides of REDQ's normalizer floor 10); the last one truncated, the others terminated. Logs each reset's seed
    and every action it receives."""

    observation_space = gym.spaces.Box(-10.0, 10.0, (3,))
    action_space = gym.spaces.Box(-2.0, 2.0, (1,))

    def __init__(self, lengths: list[int]):
        rng = np.random.default_rng(1)
        self.obs = [rng.normal(size=(n + 1, 3)).astype(np.float32) for n in lengths]
        self.rewards = [rng.uniform(-9.0, 9.0, size=n) for n in lengths]
        self.seeds, self.actions = [], []

    def reset(self, seed=None, options=None):
        self.seeds.append(seed)
        self.e, self.t = len(self.seeds) - 1, 0
        self.actions.append([])
        return self.obs[self.e][0], {}

    def step(self, action):
        self.actions[self.e].append(np.array(action))
        reward = self.rewards[self.e][self.t]
        self.t += 1
        end = self.t == len(self.rewards[self.e])
        last = self.e == len(self.rewards) - 1
        return self.obs[self.e][self.t], reward, end and not last, end and last, {}


def nets(m, critic_i: str, seed: int = 0):
    """A tiny actor and twin critic, the critic's running statistics and affine parameters far from 0 and 1 (a Q in
    the wrong mode is another number), and a Critic-I batch as an update leaves it."""
    critic = {"critic_hidden": (8,)} if m is sac else {"critic_width": 8}
    args = m.Args(actor_hidden=(8,), critic_modes=critic_i + "TT", gamma=GAMMA, seed=seed, **critic)
    env = HandMadeEpisodes(LENGTHS)
    torch.manual_seed(seed)
    actor = m.Actor(env, args.actor_hidden, m.norm_config(args, "bn"))
    qf = m.TwinCritic(env, args.critic_hidden if m is sac else args.critic_width, m.norm_config(args, "bn"))
    g = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for mod in qf.modules():
            if isinstance(mod, m.MemberBatchNorm):
                mod.running_mean.copy_(torch.randn(mod.running_mean.shape, generator=g))
                mod.running_var.copy_(0.5 + 1.5 * torch.rand(mod.running_var.shape, generator=g))
                mod.weight.copy_(0.5 + torch.rand(mod.weight.shape, generator=g))
                mod.bias.copy_(0.5 * torch.randn(mod.bias.shape, generator=g))
        for p in qf.parameters():  # the twins apart: their mean and min differ
            p.add_(0.3 * torch.randn(p.shape, generator=g))
    qf.critic_i_batch = torch.cat([torch.randn(16, 3, generator=g) * 2 + 1, torch.rand(16, 1, generator=g) * 2 - 1], 1)
    return args, env, actor, qf


@pytest.mark.parametrize("name", ["sac", "crossq"])
@pytest.mark.parametrize("critic_i", ["E", "T"])
def test_estimate_on_hand_made_episodes(name, critic_i, monkeypatch):
    # bugs caught: the cutoff off by one (a state too many or too few per episode); episodes counted by their length
    # rather than the states they give (the third never played); an episode's return cut at the cutoff instead of summed
    # to its end; the bonus +alpha log pi (the entropy's sign); REDQ's pairing instead of the authors'; a stale or fixed
    # alpha; the min of the twins instead of their mean; Critic-I T's Q from the running statistics, Critic-I E's from
    # batch statistics; the env fed the critic's [-1, 1] actions (CrossQ) or the critic fed the env's; the first reset
    # unseeded, or every reset reseeded (each episode then the same)
    m = MODULES[name]
    monkeypatch.setattr(m, "SOFT_Q_BIAS_STATES", 6)
    monkeypatch.setattr(m, "SOFT_Q_BIAS_CUTOFF", 4)
    args, env, actor, qf = nets(m, critic_i)
    rng = np.random.default_rng(2)
    steps = sum(LENGTHS)
    log_pis = torch.as_tensor(rng.normal(-1.0, 2.0, size=steps), dtype=torch.float32)
    actions = torch.as_tensor(rng.uniform(-0.9, 0.9, size=(steps, 1)), dtype=torch.float32)  # as sample() returns them
    drawn = []

    def scripted_sample(obs, generator=None):
        assert isinstance(generator, torch.Generator)  # the estimate's own, never the global RNG
        i = len(drawn)
        drawn.append(obs.clone())
        return actions[i : i + 1], log_pis[i : i + 1]

    monkeypatch.setattr(actor, "sample", scripted_sample)
    got = m.estimate_soft_q_bias(actor, qf, env, ALPHA, 123, args, torch.device("cpu"))

    played = LENGTHS[:3]
    assert len(env.seeds) == 3 and isinstance(env.seeds[0], int) and env.seeds[1:] == [None, None]
    assert len(drawn) == sum(played)  # every played episode to its end
    env_units = 2.0 if m is cq else 1.0  # CrossQ's policy acts in [-1, 1]; the env's bounds are [-2, 2]
    np.testing.assert_allclose(
        np.concatenate([np.concatenate(a) for a in env.actions]), env_units * actions[: sum(played), 0], atol=1e-6
    )
    states, acts, returns, start = [], [], [], 0
    for e, n in enumerate(played):
        bonuses = -ALPHA * log_pis[start : start + n].numpy().astype(np.float64)
        for t in range(min(n, 4)):
            # the authors' port: G_t = sum_k gamma^(k-t) (r_k + b_k), the episode's last bonus dropped
            b = list(bonuses[:-1]) + [0.0]
            returns.append(sum(GAMMA ** (k - t) * (env.rewards[e][k] + b[k]) for k in range(t, n)))
            states.append(env.obs[e][t])
            acts.append(actions[start + t])
        start += n
    returns = np.array(returns)
    assert (np.abs(returns) < 10).any() and (np.abs(returns) > 10).any()  # both sides of the normalizer's floor
    x = torch.cat([torch.as_tensor(np.array(states)), torch.stack(acts)], 1)
    with torch.no_grad():
        if critic_i == "T":
            ref = qf.critic_i_batch
            q = mlp_by_hand(qf.net, torch.cat([ref, x]), "T", reference_rows=len(ref))[:, len(ref) :, 0]
        else:
            q = mlp_by_hand(qf.net, x, "E")[..., 0]
    q = q.mean(0).numpy()
    bias = (q - returns) / np.maximum(np.abs(returns), 10.0)
    assert got["diagnostics/q_bias_mean"] == pytest.approx(bias.mean(), rel=1e-5, abs=1e-6)
    assert got["diagnostics/q_bias_std"] == pytest.approx(bias.std(), rel=1e-5, abs=1e-6)


@pytest.mark.parametrize("name", ["sac", "crossq"])
def test_estimate_draws_only_its_own_random_numbers_and_moves_no_statistic(name, monkeypatch):
    # bugs caught: actions drawn from torch's global RNG (actor.sample without the estimate's generator), or numpy's
    # or python's; a generator not seeded from (seed, step) (a resumed run, which repeats a cut evaluation, would get
    # other numbers; two evaluations would share their noise); acting in T (a batch of one) or a Q pass that moves a
    # running statistic; an estimate from a Critic-I T that never ran
    m = MODULES[name]
    monkeypatch.setattr(m, "SOFT_Q_BIAS_STATES", 12)
    args, env, actor, qf = nets(m, "T")
    with torch.no_grad():
        for mod in actor.modules():
            if isinstance(mod, m.MemberBatchNorm):
                mod.running_var.fill_(2.0)  # so that a T pass on one state would move them
    before = [t.clone() for t in [*actor.state_dict().values(), *qf.state_dict().values()]]
    torch.manual_seed(5)
    np.random.seed(5)
    random.seed(5)
    rngs = torch.get_rng_state(), np.random.get_state()[1].copy(), random.getstate()
    first = m.estimate_soft_q_bias(actor, qf, HandMadeEpisodes(LENGTHS * 3), ALPHA, 40, args, torch.device("cpu"))
    assert (
        torch.equal(torch.get_rng_state(), rngs[0])
        and np.array_equal(np.random.get_state()[1], rngs[1])
        and random.getstate() == rngs[2]
    )
    after = [*actor.state_dict().values(), *qf.state_dict().values()]
    assert all(torch.equal(a, b) for a, b in zip(before, after, strict=True))
    again = m.estimate_soft_q_bias(actor, qf, HandMadeEpisodes(LENGTHS * 3), ALPHA, 40, args, torch.device("cpu"))
    other_step = m.estimate_soft_q_bias(actor, qf, HandMadeEpisodes(LENGTHS * 3), ALPHA, 41, args, torch.device("cpu"))
    assert again == first and other_step != first
    other_seed = m.estimate_soft_q_bias(
        actor, qf, HandMadeEpisodes(LENGTHS * 3), ALPHA, 40, dataclasses.replace(args, seed=2), torch.device("cpu")
    )
    assert other_seed != first
    qf.critic_i_batch = None
    assert m.estimate_soft_q_bias(actor, qf, HandMadeEpisodes(LENGTHS), ALPHA, 40, args, torch.device("cpu")) == {}


def test_a_sac_run_with_the_estimate_trains_as_one_without_it(tmp_path, monkeypatch):
    # bug caught: the estimate drawing from a training RNG (torch's global one for the action noise, the training or
    # evaluation env's): the run's losses, returns and evaluations then differ from a run whose estimate is skipped
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sac, "SOFT_Q_BIAS_STATES", 30)
    args = sac.Args(
        env_id="QBiasPendulum-v0",
        total_timesteps=60,
        learning_starts=20,
        batch_size=8,
        actor_hidden=(8,),
        critic_hidden=(8,),
    )
    args = dataclasses.replace(args, eval_freq=20, eval_episodes=1, log_freq=10, checkpoint_freq=0, cuda=False)
    runs = []
    for name, estimate in (("with", sac.estimate_soft_q_bias), ("without", lambda *a, **kw: {})):
        monkeypatch.setattr(sac, "estimate_soft_q_bias", estimate)  # (two run names: both runs may start in one second)
        runs.append(scalar_tags(tmp_path / sac.main(dataclasses.replace(args, exp_name=name))["run_dir"]))
    with_it, without = runs
    assert [s for s, _ in with_it["diagnostics/q_bias_mean"]] == [
        19,
        39,
        59,
    ] and "diagnostics/q_bias_mean" not in without
    trained = {k: v for k, v in with_it.items() if not k.startswith(("diagnostics/q_bias", "charts/SPS"))}
    assert trained.keys() == {k: v for k, v in without.items() if k != "charts/SPS"}.keys()
    assert trained == {k: without[k] for k in trained}
    assert len(trained["losses/qf_loss"]) == 5 and len(trained["eval/episodic_return"]) == 3
