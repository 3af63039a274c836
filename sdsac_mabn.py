# Docs and the paper's recipes: README.md. SD-SAC with Mode-Aware Batch Normalization (MA-BN).
"""Stable Discrete SAC (Zhou et al., "Revisiting Discrete Soft Actor-Critic", 2022) on Atari, with Batch
Normalization whose train/eval mode is chosen per update step.

Discrete SAC: the critic maps a state to Q for every action, and the actor's loss and the soft target
are expectations over the policy's action probabilities, so no action is sampled inside an update.
SD-SAC's three changes, each behind a flag and on by default: double average Q-learning (the mean of
the twin critics, not their min, in the target and the actor loss), Q-clip on the critic loss and
the entropy penalty in the actor loss.

The five steps of one update (Wang et al., "An Investigation of Batch Normalization in Off-Policy
Actor-Critic Algorithms", ICLR 2026), in the order they run:
    critic update: Actor-II   pi(.|s_{t+n}) for the soft target                  --actor-modes  [1]
                   Critic-III target twin critics Q(s_{t+n}, .); the Q-clip anchor
                              Q_target(s_t, a_t) runs in the same mode           --critic-modes [2]
                   Critic-II  twin critics Q(s_t, .)[a_t] regress on the target  --critic-modes [1]
    actor update:  Actor-I    pi(.|s_t)                                          --actor-modes  [0]
                   Critic-I   twin critics Q(s_t, .) for E_pi[Q]                 --critic-modes [0]
MA-BN is actor TT, critic ETT. Acting and evaluation always run every network in E mode.

The losses are the authors' (coldsummerday/Revisiting-Discrete-SAC, src/libs/discrete_sac.py), term by
term: target V(s') = sum_a pi(a|s') [Qbar_target(s', a) - alpha log pi(a|s')] on the n-step window
(tianshou's compute_nstep_return: cut at an episode's end, gamma^m with m <= n steps, no bootstrap after
a termination), Q-clip against the target critic at the buffer's (s_t, a_t), the actor loss
E_pi[alpha log pi - Qbar] + beta * MSE(H, H_old). Where this script departs from their code, and why:
- Layers: their Nature-DQN net includes the 3136 -> 512 layer and is shared by the actor and both
  critics, whose heads are one Linear(512, |A|) each. Here the shared encoder stops at the convolutions
  and each head has its own 3136 -> 512 layer, followed by its norm layer: the paper sets BN's mode per
  network (Actor-I/II, Critic-I/II/III), which a BN in a layer shared by actor and critics could not do.
- Encoder updates: their three Adam optimizers (critic 1, critic 2, actor) each hold and step the
  shared net, so it moves three times per update, once on the actor loss. Here it moves once, on the
  critic loss (twin losses summed), and the actor reads detached features (as DrQ and DrQ-v2 do): one
  optimizer per parameter, and the actor step leaves the critics alone.
- Pixels: theirs feed raw 0-255 values (scale_obs=0); here obs / 255 as in Nature DQN and CleanRL, so
  that Origin (no norm layers) gets O(1) inputs and a BN-vs-Origin comparison is not about input scale.
- Warm-up: they collect 640 steps (batch size x 10 envs) with the initial policy and then train; here
  --learning-starts 20000 uniform random steps first (CleanRL's sac_atari), so that the first batch
  statistics come from a buffer of diverse states. Their 10 parallel training envs are one env here
  (the same 0.1 gradient steps per environment step).
- Truncation: tianshou 0.4.9 bootstraps through a time-limit end only when the env reports
  info["TimeLimit.truncated"], else treats it as a termination; here a truncated step (ALE's frame cap)
  always bootstraps from its real last observation.
- Hyperparameters: their README's runs fix alpha at 0.05 (no --auto-alpha) and keep their run script's
  learning rates, actor and critic 1e-5; these are the defaults here. With --autotune: their alpha
  starts at 1 (log alpha 0) with target entropy 0.98 log|A| and loss -log_alpha (target - H); here it
  starts at --alpha, the target is --target-entropy-ratio (0.5) log|A| (0.98 log|A| is nearly the uniform
  policy's entropy), and the loss is alpha (H - target) as in sac_mabn.py: the same direction, a gradient
  scaled by alpha, which Adam's normalization mostly absorbs; --alpha-lr 3e-4 is theirs.
- Environment: gymnasium's AtariPreprocessing (frameskip 1, no sticky actions) instead of their
  baselines wrappers; FIRE after every reset and EpisodicLife as theirs.
- Entropy penalty under MA-BN: H_old is the acting policy's entropy (E mode, running statistics) and H is
  Actor-I's (T under MA-BN, batch statistics), so the penalty also pulls the batch-statistics policy towards the
  running-statistics one, a regularizer that their code, without BN, does not have.
"""

import copy
import json
import math
import os
import random
import signal
import sys
import time
import warnings
from dataclasses import asdict, dataclass
from importlib.metadata import version
from typing import Literal, NamedTuple

import ale_py
import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro
from torch.utils.tensorboard import SummaryWriter

gym.register_envs(ale_py)

ActorModes = Literal["TT", "TE", "ET", "EE"]
CriticModes = Literal["TTT", "TTE", "TET", "TEE", "ETT", "ETE", "EET", "EEE"]
NormKind = Literal["none", "bn", "brn", "ln"]
FRAME_STACK = 4


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment (part of the run directory's name)"""
    seed: int = 1
    """seed of python, numpy, torch and the environments"""
    torch_deterministic: bool = True
    """use deterministic torch algorithms: on a CPU, two runs with one seed give identical numbers"""
    cuda: bool = True
    """use CUDA when it is available"""
    compile: bool = False
    """compile each update step's passes, losses and gradients into one torch.compile graph (the first updates wait
    for it)"""
    track: bool = False
    """log to Weights and Biases as well (needs `pip install wandb`)"""
    wandb_project_name: str = "ma-bn"
    """the wandb project"""
    wandb_entity: str | None = None
    """the wandb entity (team)"""
    capture_video: bool = False
    """record the first episode of each evaluation to `<run dir>/videos`"""
    save_model: bool = False
    """save the networks' state dicts to `<run dir>/model.pt` at the end"""

    env_id: str = "ALE/Pong-v5"
    """an Atari id of ale-py (ALE/Pong-v5, ALE/Alien-v5, ALE/Freeway-v5, ...); made with frameskip=1 and no
    sticky actions, then frame skip 4 with max-pooling, up to 30 no-ops, 84x84 grayscale, 4 stacked frames"""
    max_episode_frames: int = 108_000
    """emulator frames after which ALE truncates an episode (108000, 30 minutes of play, is the standard)"""
    total_timesteps: int = 10_000_000
    """environment steps (agent steps, 4 frames each) of the whole run"""
    buffer_size: int = 100_000
    """replay buffer capacity (frames; each is stored once, stacks and n-step returns are rebuilt by index)"""
    gamma: float = 0.99
    """discount factor"""
    tau: float = 0.005
    """target network Polyak coefficient, applied at every gradient step"""
    batch_size: int = 64
    """batch size of the updates"""
    learning_starts: int = 20_000
    """steps of uniform random actions before the first update (the entropy penalty records log|A| for them;
    CleanRL's sac_atari value: the authors' code instead collects 640 steps with the initial policy)"""
    update_frequency: int = 10
    """environment steps per gradient step, the first at --learning-starts (SD-SAC's 0.1 updates per step)"""
    n_step: int = 3
    """steps of the n-step return; a window never crosses the end of an episode"""
    policy_lr: float = 1e-5
    """learning rate of the actor (the authors' --actor-lr default, which their README's runs keep)"""
    q_lr: float = 1e-5
    """learning rate of the critics and the shared encoder (the authors' --critic-lr default)"""
    alpha_lr: float = 3e-4
    """learning rate of log alpha with --autotune (the authors' --alpha-lr)"""
    optimizer: Literal["adam", "sgd"] = "adam"
    """optimizer of actor and critics (the paper's SGD study is plain SGD); alpha always uses Adam"""
    alpha: float = 0.05
    """entropy coefficient (its initial value with --autotune)"""
    autotune: bool = False
    """tune the entropy coefficient towards a target entropy of --target-entropy-ratio * log|A|"""
    target_entropy_ratio: float = 0.5
    """with --autotune, the target entropy as a fraction of the uniform policy's log|A| (the authors': 0.98)"""
    avg_q: bool = True
    """SD-SAC's double average Q-learning: the mean of the twin critics in the target and the actor loss
    (--no-avg-q takes their min, as discrete SAC does)"""
    q_clip: bool = True
    """SD-SAC's Q-clip: each critic's loss is max(MSE(Q, y), MSE(Q_target + clip(Q - Q_target, -c, c), y))
    with Q_target the target critic at the buffer's (s_t, a_t)"""
    q_clip_c: float = 0.5
    """the c of Q-clip"""
    entropy_penalty: bool = True
    """SD-SAC's entropy penalty: beta * (H(pi(.|s_t)) - H_old)^2 in the actor loss, with H_old the policy's
    entropy recorded in the buffer when the step was collected"""
    entropy_penalty_beta: float = 0.5
    """the beta of the entropy penalty"""
    actor_hidden: tuple[int, ...] = (512,)
    """hidden layer widths of the actor head on the encoder's features"""
    critic_hidden: tuple[int, ...] = (512,)
    """hidden layer widths of each critic head on the encoder's features"""

    actor_modes: ActorModes = "TT"
    """BN modes of Actor-I and Actor-II (T = batch statistics, E = running statistics)"""
    critic_modes: CriticModes = "ETT"
    """BN modes of Critic-I, Critic-II and Critic-III"""
    actor_norm: NormKind = "bn"
    """norm layers of the actor head; none is the paper's Origin"""
    critic_norm: NormKind = "bn"
    """norm layers of the critic heads; none is the paper's Origin"""
    norm_position: Literal["after-linear", "before-linear"] = "after-linear"
    """Linear -> Norm -> ReLU (the paper's), or Norm -> Linear -> ReLU with the head's input normalized too"""
    bn_momentum: float | None = None
    """running-statistics momentum (PyTorch convention); default 0.1 for bn, 0.01 for brn"""
    bn_eps: float | None = None
    """norm epsilon; default 1e-5 for bn, 1e-3 for brn"""
    brn_warmup_steps: int = 100_000
    """training forwards of each BatchRenorm layer that behave as plain BN (crossq_mabn.py counts updates instead, as
    CrossQ's code)"""
    brn_rmax: float = 3.0
    """BatchRenorm's clip of r"""
    brn_dmax: float = 5.0
    """BatchRenorm's clip of d"""
    critic_i_mix_ratio: int = 0
    """the paper's buffer_x, ratio 1:x ("augmented the mini-batch with additional state-action pairs" from the
    buffer, x actor samples per buffer sample): Critic-I's batch_size states get batch_size // x buffer states
    added, none replaced, that only shape its batch statistics (no gradient, not in the loss); 0 = off; needs
    Critic-I in T mode"""
    target_norm_stats: Literal["frozen", "soft", "copy"] = "soft"
    """running statistics of the target critics: never synced (BN-0), Polyak-averaged (BN-soft),
    or copied from the online critics (BN-critic); parameters are always Polyak-averaged"""

    eval_freq: int = 50_000
    """environment steps between greedy evaluations (and at the end)"""
    eval_episodes: int = 10
    """full-game episodes per evaluation (no episodic life, raw rewards)"""
    log_freq: int = 1_000
    """environment steps between logged losses (at the next gradient step), which is also when divergence is checked"""
    checkpoint_freq: int = 250_000
    """environment steps between checkpoints in `<run dir>/checkpoints` (the two newest are kept, and one at the end);
    0 = off. SIGTERM or Ctrl-C finishes the step, writes a checkpoint and exits with status 130"""
    checkpoint_buffer: bool = True
    """save the replay buffer's filled part in checkpoints (without it, a resumed run refills the buffer first)"""
    resume: str | None = None
    """continue a run in its run directory, from a checkpoint file or the directory's newest one (the environment
    restarts from a reset); flags left out take the run's values, and a changed flag that shapes the run is refused"""


def env_generators(env: gym.Env, eval_env: gym.Env) -> dict[str, np.random.Generator]:
    """The numpy Generators of the environments (no-op resets draw from them), which a checkpoint saves
    besides the global RNGs. ALE's own emulator state restarts with the env (sticky actions are off)."""
    return {
        "env": env.unwrapped.np_random,
        "action_space": env.action_space.np_random,
        "eval_env": eval_env.unwrapped.np_random,
    }


def make_env(
    env_id: str, seed: int, train: bool, max_frames: int, video_dir: str | None = None, video_every: int = 1
) -> gym.Env:
    """The standard Atari preprocessing. Training adds episodic life and sign-clipped rewards; evaluation
    plays full games with raw rewards. The episode statistics are those of full games and raw rewards."""
    env = gym.make(
        env_id,
        frameskip=1,
        repeat_action_probability=0.0,
        max_num_frames_per_episode=max_frames,
        render_mode="rgb_array" if video_dir else None,
    )
    if video_dir:
        # episode 0 is the seeding reset in main(); evaluation k's first episode is then 1 + k * video_every
        env = gym.wrappers.RecordVideo(
            env, video_dir, episode_trigger=lambda ep: ep > 0 and (ep - 1) % video_every == 0
        )
    env = gym.wrappers.AtariPreprocessing(env, noop_max=30, frame_skip=4, screen_size=84, grayscale_obs=True)
    env = gym.wrappers.RecordEpisodeStatistics(env)
    if train:
        env = EpisodicLife(env)
        env = gym.wrappers.TransformReward(env, lambda r: float(np.sign(r)))
    if "FIRE" in env.unwrapped.get_action_meanings():
        env = FireReset(env)
    env = gym.wrappers.FrameStackObservation(env, FRAME_STACK)
    env.action_space.seed(seed)
    return env


class Encoder(nn.Module):
    """The Nature-DQN convolutions (Mnih et al., 2015): uint8 frames [B, 4, H, W] -> features [B, 3136]."""

    def __init__(self, obs_shape: tuple[int, ...]):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(obs_shape[0], 32, kernel_size=8, stride=4),
            nn.ReLU(),
            nn.Conv2d(32, 64, kernel_size=4, stride=2),
            nn.ReLU(),
            nn.Conv2d(64, 64, kernel_size=3, stride=1),
            nn.ReLU(),
            nn.Flatten(),
        )
        with torch.no_grad():
            self.out_dim = self.net(torch.zeros(1, *obs_shape)).shape[1]

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        # the authors' code feeds raw 0-255 pixels (module docstring)
        return self.net(obs.to(torch.get_default_dtype()) / 255.0)


class Actor(nn.Module):
    """Categorical policy head on the encoder's features: [B, F] -> logits [B, |A|]."""

    def __init__(self, feature_dim: int, n_actions: int, hidden: tuple[int, ...], norm: "NormConfig"):
        super().__init__()
        self.net = MLP(feature_dim, hidden, n_actions, norm)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.net(features)[0]


class TwinCritic(nn.Module):
    """Q1 and Q2 heads as one ensemble of two MLPs on the encoder's features: [B, F] -> [2, B, |A|]."""

    def __init__(self, feature_dim: int, n_actions: int, hidden: tuple[int, ...], norm: "NormConfig"):
        super().__init__()
        self.net = MLP(feature_dim, hidden, n_actions, norm, members=2)
        self.critic_i_batch: torch.Tensor | None = None  # the last Critic-I pass's input (features), for the Q bias

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.net(features)

    def critic_i_q(self, features: torch.Tensor, actions: torch.Tensor, letter: str) -> torch.Tensor:
        """Q_k(s, a) of both critics [2, B] as Critic-I computes them, moving no running statistic: in E
        with the running statistics, in T with the batch statistics of the last Critic-I batch (the Q the
        actor was trained on)."""
        if letter == "T":
            q = self.net.with_batch_stats(features, self.critic_i_batch)
        else:
            set_mode(self, "E")
            q = self.net(features)
        return at_actions(q, actions)


def policy(logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Action probabilities, their logs, and the entropy of pi(.|s)."""
    log_probs = F.log_softmax(logits, dim=-1)
    probs = log_probs.exp()
    return probs, log_probs, -(probs * log_probs).sum(-1)


def at_actions(q: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """Q of each member at the given actions: [E, B, |A|], [B] -> [E, B]."""
    return q.gather(2, actions.view(1, -1, 1).expand(len(q), -1, 1)).squeeze(2)


def twin_reduce(q: torch.Tensor, avg_q: bool) -> torch.Tensor:
    """SD-SAC's double average Q (the mean of the two critics), or discrete SAC's min."""
    return q.mean(0) if avg_q else q.min(0).values


def q_clip_loss(q: torch.Tensor, q_anchor: torch.Tensor, target: torch.Tensor, c: float) -> torch.Tensor:
    """SD-SAC's Q-clip, per critic k: max(MSE(Q_k, y), MSE(Qbar_k + clip(Q_k - Qbar_k, -c, c), y)),
    summed over k. Qbar_k is the target critic k at the buffer's (s_t, a_t) and the max is taken between
    the two batch means, as in the authors' code. q, q_anchor: [2, B]; target: [B]."""
    clipped = q_anchor + (q - q_anchor).clamp(-c, c)
    plain_mse = (q - target).square().mean(1)
    clipped_mse = (clipped - target).square().mean(1)
    return torch.maximum(plain_mse, clipped_mse).sum()


def entropy_penalty(entropy: torch.Tensor, old_entropy: torch.Tensor, beta: float) -> torch.Tensor:
    """SD-SAC's entropy penalty: beta * mean((H(pi(.|s_t)) - H_old(s_t))^2)."""
    return beta * (entropy - old_entropy).square().mean()


class Batch(NamedTuple):
    """Transitions as ReplayBuffer (below main) gathers them."""

    obs: torch.Tensor  # uint8 [B, 4, H, W], s_t
    actions: torch.Tensor  # int64 [B]
    returns: torch.Tensor  # sum_{k<m} gamma^k r_{t+k}, with m <= n cut at the episode's end
    next_obs: torch.Tensor  # uint8 [B, 4, H, W], s_{t+m}
    discounts: torch.Tensor  # gamma^m, or 0 when the window ends in a termination
    old_entropy: torch.Tensor  # the acting policy's entropy at s_t, recorded at collection time


def make_optimizer(params, args: Args, lr: float) -> torch.optim.Optimizer:
    if args.optimizer == "sgd":
        return torch.optim.SGD(params, lr=lr)
    return torch.optim.Adam(params, lr=lr)


def norm_config(args: Args, kind: NormKind) -> "NormConfig":
    return NormConfig(
        kind, args.norm_position, args.bn_momentum, args.bn_eps, args.brn_warmup_steps, args.brn_rmax, args.brn_dmax
    )


class Nets(NamedTuple):
    encoder: Encoder  # the shared convolutions, trained by the critic loss only
    actor: Actor
    qf: TwinCritic  # the twin critic heads Q1, Q2
    encoder_target: Encoder
    qf_target: TwinCritic


class Temperature(NamedTuple):
    log_alpha: torch.Tensor  # what the temperature loss trains (with --autotune)
    alpha: torch.Tensor  # exp(log_alpha), a device tensor refreshed after each temperature step
    target_entropy: float


class Optimizers(NamedTuple):
    actor: torch.optim.Optimizer
    qf: torch.optim.Optimizer  # the critic heads and the shared encoder
    alpha: torch.optim.Optimizer | None  # None without --autotune


# The shared encoder, its target copy and its training are described in the module docstring (Layers, Encoder
# updates). The encoder has no norm layer, so its train/eval flag does nothing and no step sets it; the norm
# layers are in the actor and critic heads, whose mode every step sets.
def critic_gradients(data: Batch, nets: Nets, alpha: torch.Tensor, args: Args) -> dict[str, torch.Tensor]:
    """The critic update's passes (Actor-II, Critic-III, Critic-II), its loss and the loss's gradients."""
    encoder, actor, qf, encoder_target, qf_target = nets
    with torch.no_grad():
        # Actor-II: the current policy's probabilities at s_{t+n}
        set_mode(actor, args.actor_modes[1], "Actor-II")
        next_probs, next_log_probs, _ = policy(actor(encoder(data.next_obs)))
        # Critic-III: soft target y = R + gamma^m (1 - terminated) sum_a pi(a|s') (Qbar_target(s', a) - alpha log
        # pi(a|s')), s' = s_{t+m}, m <= n steps (data.discounts holds gamma^m (1 - terminated)) The target encoder has
        # no norm layer, so one pass over s_{t+n} and s_t is two passes' worth.
        target_features = encoder_target(torch.cat([data.next_obs, data.obs]) if args.q_clip else data.next_obs)
        set_mode(qf_target, args.critic_modes[2], "Critic-III")
        next_q = twin_reduce(qf_target(target_features[: len(data.obs)]), args.avg_q)
        next_v = (next_probs * (next_q - alpha * next_log_probs)).sum(-1)
        target = data.returns + data.discounts * next_v
        if args.q_clip:
            # Critic-III mode again, for the Q-clip anchor Qbar(s_t, a_t): the same target network. In T its
            # running statistics move a second time, but Critic-III T never reads them.
            set_mode(qf_target, args.critic_modes[2], "Critic-III (Q-clip anchor)")
            q_anchor = at_actions(qf_target(target_features[len(data.obs) :]), data.actions)
    # Critic-II: both critics regress on the buffer's (s_t, a_t)
    set_mode(qf, args.critic_modes[1], "Critic-II")
    q = at_actions(qf(encoder(data.obs)), data.actions)
    if args.q_clip:
        qf_loss = q_clip_loss(q, q_anchor, target, args.q_clip_c)
    else:
        qf_loss = (q - target).square().mean(1).sum()
    qf_loss.backward(inputs=[*encoder.parameters(), *qf.parameters()])
    return {"losses/qf_loss": qf_loss.detach(), "losses/qf_values": q.detach().mean()}


def actor_gradients(
    data: Batch, buffer_x: Batch | None, nets: Nets, temperature: Temperature, args: Args
) -> dict[str, torch.Tensor]:
    """The actor update's passes (Actor-I, Critic-I), the actor and temperature losses and their gradients."""
    encoder, actor, qf = nets.encoder, nets.actor, nets.qf
    log_alpha, alpha, target_entropy = temperature
    with torch.no_grad():
        obs = data.obs if buffer_x is None else torch.cat([data.obs, buffer_x.obs])
        features = encoder(obs)
    # Actor-I: pi(.|s_t) on the shared encoder's (detached) features
    set_mode(actor, args.actor_modes[0], "Actor-I")
    probs, log_probs, entropy = policy(actor(features[: len(data.obs)]))
    with torch.no_grad():
        # Critic-I: Q(s_t, .) for the expectation over pi. Its input is the state alone, and the states are
        # the buffer's, the very distribution Critic-II trains on: the action mismatch that makes Critic-I T
        # fail with continuous actions cannot arise, so T and E differ only by batch versus running
        # statistics (the paper's appendix finds them alike on Pong, Alien and Freeway). buffer_x rows are
        # more buffer states and only enlarge the statistics' batch. The policy gradient flows through
        # pi's probabilities, never through Q, so this pass needs no gradient at all.
        set_mode(qf, args.critic_modes[0], "Critic-I")
        q_pi = twin_reduce(qf(features)[:, : len(data.obs)], args.avg_q)
        qf.critic_i_batch = features  # the whole Critic-I batch, for the Q bias of a T-mode Critic-I
    actor_loss = (probs * (alpha * log_probs - q_pi)).sum(-1).mean()
    metrics = {}
    if args.entropy_penalty:
        penalty = entropy_penalty(entropy, data.old_entropy, args.entropy_penalty_beta)
        actor_loss = actor_loss + penalty
        metrics["losses/entropy_penalty"] = penalty.detach()
    # The paper's a_c vs a_b, per action: Critic-I's whole batch acts with pi's probabilities on its own rows
    # and with the buffer's one-hot actions on the mixed-in rows; a_b is the buffer batch's one-hot actions.
    # Like is compared with like: m is each batch's mean (one-hot) action, and m (1 - m) the variance of a
    # one-hot action drawn with those probabilities, so a policy equal to the behaviour policy gives 0 for
    # both (the variance of the probabilities themselves is not comparable with that of one-hot actions).
    n_actions = probs.shape[-1]
    rows = (
        probs.detach()
        if buffer_x is None
        else torch.cat([probs.detach(), F.one_hot(buffer_x.actions, n_actions).to(probs.dtype)])
    )
    m_c, m_b = rows.mean(0), F.one_hot(data.actions, n_actions).to(probs.dtype).mean(0)
    metrics |= {
        "losses/actor_loss": actor_loss.detach(),
        "losses/entropy": entropy.detach().mean(),
        "diagnostics/a_mean_diff": torch.linalg.vector_norm(m_c - m_b),
        "diagnostics/a_var_diff": torch.linalg.vector_norm(m_c * (1 - m_c) - m_b * (1 - m_b)),
    }
    if not args.autotune:
        actor_loss.backward(inputs=list(actor.parameters()))
        return metrics
    # the temperature loss reuses Actor-I's entropy: no second actor pass. The two losses share no parameter, so one
    # backward of their sum gives each its own gradients.
    alpha_loss = (log_alpha.exp() * (entropy.detach() - target_entropy)).mean()
    (actor_loss + alpha_loss).backward(inputs=[*actor.parameters(), log_alpha])
    return metrics | {"losses/alpha_loss": alpha_loss.detach()}


def update_steps(nets: Nets, optimizers: Optimizers, temperature: Temperature, args: Args, backend: str = "inductor"):
    """The two update steps main calls, update_critic(data) and update_actor(data, buffer_x): each zeroes the
    gradients, computes them and steps its optimizers. The one place where --compile acts: each step's gradients
    function is then one torch.compile graph, and the optimizers step eagerly around it (dynamo cannot trace them
    without a graph break). backend: torch.compile's (the tests compile with lighter ones)."""
    critic_grads, actor_grads = critic_gradients, actor_gradients
    if args.compile:
        critic_grads, actor_grads = (
            compile_gradients(critic_gradients, backend),
            compile_gradients(actor_gradients, backend),
        )

    def update_critic(data: Batch) -> dict[str, torch.Tensor]:
        optimizers.qf.zero_grad(set_to_none=True)
        metrics = critic_grads(data, nets, temperature.alpha, args)
        optimizers.qf.step()
        return metrics

    def update_actor(data: Batch, buffer_x: Batch | None) -> dict[str, torch.Tensor]:
        optimizers.actor.zero_grad(set_to_none=True)
        if optimizers.alpha is not None:
            optimizers.alpha.zero_grad(set_to_none=True)
        metrics = actor_grads(data, buffer_x, nets, temperature, args)
        optimizers.actor.step()
        if optimizers.alpha is not None:
            optimizers.alpha.step()
            temperature.alpha.copy_(temperature.log_alpha.detach().exp())
        return metrics

    return show_first_update(nets, update_critic, update_actor, compiled=args.compile)


def compile_gradients(gradients, backend: str = "inductor"):
    """A gradients function under torch.compile as --compile runs it: one graph, or an error (fullgraph), with each
    backward traced into it (trace_autograd_ops) and BatchRenorm's host-side count of training forwards read as an
    integer input rather than a constant to recompile on."""
    # inductor draws random numbers as eager does (fallback_random), so that a compiled run reproduces the eager one
    options = {"fallback_random": True} if backend == "inductor" else None
    compiled = torch.compile(gradients, fullgraph=True, backend=backend, options=options)
    return torch._dynamo.config.patch(trace_autograd_ops=True, allow_unspec_int_on_nn_module=True)(compiled)


@torch.no_grad()
def evaluate(
    encoder: Encoder, actor: Actor, env: gym.Env, episodes: int, device: torch.device, stop: "StopSignals | None" = None
) -> dict[str, float]:
    """Greedy full-game episodes with raw rewards, every network in E mode: their mean return. A stop signal ends the
    evaluation at the next episode's end. (The Q bias is estimate_soft_q_bias's, on episodes of its own.)"""
    set_mode(actor, "E")
    episode_returns = []
    for _ in range(episodes):
        obs, _ = env.reset()
        ret, done = 0.0, False
        while not done:
            action = actor(encoder(torch.as_tensor(obs, device=device)[None])).argmax(-1)
            obs, reward, terminated, truncated, _ = env.step(int(action.item()))
            ret += float(reward)
            done = terminated or truncated
        episode_returns.append(ret)
        if stop is not None and stop.received:
            break
    return {"eval/episodic_return": float(np.mean(episode_returns))}


@torch.no_grad()
def estimate_soft_q_bias(
    encoder: Encoder,
    actor: Actor,
    qf: TwinCritic,
    env: gym.Env,
    alpha: float,
    step: int,
    args: Args,
    device: torch.device,
    stop: "StopSignals | None" = None,
) -> dict[str, float]:
    """REDQ's Q bias of the soft critic at an evaluation (see soft_returns, soft_q_bias), against the soft return that
    SD-SAC's critic learns. Its target R_t + gamma^n sum_a pi(a|s_{t+n}) (Qbar(s_{t+n}, a) - alpha log pi(a|s_{t+n}))
    = R_t + gamma^n (E_pi Qbar(s_{t+n}, .) + alpha H(pi(.|s_{t+n}))), on episodes of the current policy, has the fixed
    point Q(s_t, a_t) = E[sum_{k>=t} gamma^(k-t) r_k + sum_{j>=1} gamma^(jn) alpha H(pi(.|s_{t+jn}))]: soft_returns
    with the bonus alpha H(pi(.|s_k)) (exact, from pi's probabilities) added at every n-th state, none at s_t itself,
    none past the episode's end (a window cut by a termination does not bootstrap; a truncation by ALE's frame cap,
    which the target bootstraps, ends the return as REDQ's does). `env` is a training env: the learner's episodes (a
    lost life ends one) and sign-clipped rewards, as the critic sees them; each estimate starts a new game.
    Actions are sampled from pi in E, as in acting, with the current alpha (as theirs); Q is the mean of the twins
    (REDQ's, whatever --avg-q) as Critic-I computes it (E: running statistics; T: the last Critic-I batch's). The
    env's reset and the action draws are seeded from (--seed, step): the estimate draws no training random number,
    and a resumed run (which repeats a cut evaluation) gets the same numbers without a checkpoint holding its RNGs.
    {} while Critic-I is T and has not run yet, or after a stop signal, which also ends it at the next episode's end
    (the evaluation is then discarded)."""
    if (args.critic_modes[0] == "T" and qf.critic_i_batch is None) or (stop is not None and stop.received):
        return {}
    env_seed, noise_seed = (int(s) for s in np.random.SeedSequence([args.seed, step]).generate_state(2))
    generator = torch.Generator(device).manual_seed(noise_seed)
    set_mode(actor, "E")
    env.set_wrapper_attr("game_over", True)  # EpisodicLife's reset then restarts the game, not the last one's next life
    all_features, all_actions, all_g, n = [], [], [], 0
    while n < SOFT_Q_BIAS_STATES:
        obs, _ = env.reset(seed=env_seed if n == 0 else None)
        rewards, entropies, done = [], [], False
        while not done:
            features = encoder(torch.as_tensor(obs, device=device)[None])
            probs, _, entropy = policy(actor(features))
            action = torch.multinomial(probs, 1, generator=generator)[:, 0]
            if len(rewards) < SOFT_Q_BIAS_CUTOFF:
                all_features.append(features)
                all_actions.append(action)
            obs, reward, terminated, truncated, _ = env.step(int(action.item()))
            rewards.append(float(reward))
            entropies.append(entropy)
            done = terminated or truncated
        bonuses = (alpha * torch.cat(entropies)).cpu().numpy()
        all_g.append(soft_returns(rewards, bonuses, args.gamma, args.n_step)[:SOFT_Q_BIAS_CUTOFF])
        n += len(all_g[-1])
        if stop is not None and stop.received:
            return {}
    q = qf.critic_i_q(torch.cat(all_features), torch.cat(all_actions), args.critic_modes[0]).mean(0)
    return soft_q_bias(q.cpu().numpy(), np.concatenate(all_g))


def main(args: Args) -> dict:
    """Train; return the run's summary (also written to `<run dir>/summary.json`)."""
    run = Run(args, check_args, inert_flags, package_versions)  # the run block: --resume, checks, seeding
    args, device = run.args, run.device  # under --resume the resumed run's flags

    frames = args.max_episode_frames
    env = make_env(args.env_id, args.seed, True, frames)
    # the evaluation env is seeded seed + 10_000, apart from training's (README, "Kept as the archived runs had it")
    eval_env = make_env(args.env_id, args.seed + 10_000, False, frames, run.video_dir, args.eval_episodes)
    eval_env.reset(seed=args.seed + 10_000)
    # the Q-bias estimate's episodes: the learner's (a training env), reseeded at each evaluation
    bias_env = make_env(args.env_id, args.seed + 20_000, True, frames)
    obs_shape, n_actions = env.observation_space.shape, int(env.action_space.n)

    encoder = Encoder(obs_shape).to(device)
    actor = Actor(encoder.out_dim, n_actions, args.actor_hidden, norm_config(args, args.actor_norm)).to(device)
    qf = TwinCritic(encoder.out_dim, n_actions, args.critic_hidden, norm_config(args, args.critic_norm)).to(device)
    encoder_target, qf_target = copy.deepcopy(encoder).requires_grad_(False), copy.deepcopy(qf).requires_grad_(False)
    nets = Nets(encoder, actor, qf, encoder_target, qf_target)
    log_alpha = torch.tensor(math.log(args.alpha), device=device, requires_grad=True)
    target_entropy = args.target_entropy_ratio * math.log(n_actions)
    temperature = Temperature(log_alpha, log_alpha.detach().exp(), target_entropy)
    optimizers = Optimizers(
        actor=make_optimizer(actor.parameters(), args, args.policy_lr),
        qf=make_optimizer([*encoder.parameters(), *qf.parameters()], args, args.q_lr),  # the encoder learns from it
        alpha=torch.optim.Adam([log_alpha], lr=args.alpha_lr) if args.autotune else None,
    )
    storage = buffer_device(args.buffer_size * math.prod(obs_shape[1:]), device)  # the GPU when the frames fit
    rb = ReplayBuffer(args.buffer_size, obs_shape[1:], args.n_step, args.gamma, device, storage)
    update_critic, update_actor = update_steps(nets, optimizers, temperature, args)  # eager, or --compile

    # what a checkpoint holds
    saved = dict(nets._asdict()) | {"q_optimizer": optimizers.qf, "actor_optimizer": optimizers.actor}
    saved |= {"log_alpha": log_alpha, "alpha": temperature.alpha}
    saved |= {"alpha_optimizer": optimizers.alpha} if args.autotune else {}
    saved |= {"buffer": rb}
    run.resume(saved, env_generators(env, eval_env))  # under --resume: all of it as the checkpoint saved it
    if run.resumed:
        rb.end_episode()  # the episode the killed run was collecting ends here: the env restarts from a reset
    obs, _ = env.reset(seed=None if run.resumed else args.seed)  # a resumed env's RNG goes on as saved
    rb.start(obs[-1])
    run.counters.setdefault("next_log", args.learning_starts)  # the step from which the next update is logged

    def evaluation() -> dict[str, float]:
        result = evaluate(encoder, actor, eval_env, args.eval_episodes, device, run.stop)
        alpha, step = temperature.alpha.item(), run.summary["steps"]
        return result | estimate_soft_q_bias(encoder, actor, qf, bias_env, alpha, step, args, device, run.stop)

    with run.start(saved, env_generators(env, eval_env)):
        run.progress.write(rb.describe())
        if run.evaluation_due():  # a resumed run first repeats an evaluation that a stop signal cut short
            run.log_evaluation(evaluation())
        for global_step in run.steps():
            # ALGO LOGIC: acting (acting never updates running statistics)
            if global_step < args.learning_starts:
                # the entropy recorded for the entropy penalty is that of the policy that acted: uniform here
                action, entropy = env.action_space.sample(), math.log(n_actions)
            else:
                set_mode(actor, "E")
                with torch.no_grad():
                    logits = actor(encoder(torch.as_tensor(obs, device=device)[None]))[0]
                    action = int(torch.distributions.Categorical(logits=logits).sample().item())
                    entropy = policy(logits)[2]

            next_obs, reward, terminated, truncated, info = env.step(action)
            if "episode" in info:
                run.log_episode(global_step, info["episode"]["r"], info["episode"]["l"])
            # a lost life is a termination for the learner (episodic life); a truncated step keeps its
            # real next frame and bootstraps through it
            rb.add(action, reward, terminated, terminated or truncated, entropy, next_obs[-1])
            if terminated or truncated:
                obs, _ = env.reset()
                rb.start(obs[-1])
            else:
                obs = next_obs

            # ALGO LOGIC: training (a gradient step every --update-frequency steps, the first at --learning-starts)
            since = global_step - args.learning_starts
            if since >= 0 and since % args.update_frequency == 0:
                data = rb.sample(args.batch_size)
                run.metrics |= update_critic(data)
                buffer_x = rb.sample(args.batch_size // args.critic_i_mix_ratio) if args.critic_i_mix_ratio else None
                run.metrics |= update_actor(data, buffer_x)
                update_target(encoder, encoder_target, args.tau, args.target_norm_stats)
                update_target(qf, qf_target, args.tau, args.target_norm_stats)
                run.count_update()
                last = global_step + args.update_frequency >= args.total_timesteps
                if global_step >= run.counters["next_log"] or last:  # every --log-freq steps, and the last update
                    run.counters["next_log"] = global_step + args.log_freq
                    run.log_metrics(global_step, {"losses/alpha": temperature.alpha})

            if run.evaluation_due():  # every --eval-freq steps, and after the last
                run.log_evaluation(evaluation())

    if args.save_model:
        model = {k: v.state_dict() for k, v in nets._asdict().items()} | {"log_alpha": log_alpha.detach()}
        torch.save(model, os.path.join(run.dir, "model.pt"))
    for e in (env, eval_env, bias_env):
        e.close()
    return run.summary


class EpisodicLife(gym.Wrapper):
    """DQN's episodic life, for training only: a lost life ends the learner's episode (a termination), and
    reset() then goes on with the same game by one no-op step instead of restarting it."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.lives, self.game_over = 0, True

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.game_over = terminated or truncated
        life_lost = 0 < info["lives"] < self.lives
        self.lives = info["lives"]
        return obs, reward, terminated or life_lost, truncated, info

    def reset(self, **kwargs):
        if self.game_over:
            obs, info = self.env.reset(**kwargs)
        else:
            obs, _, terminated, truncated, info = self.env.step(0)  # action 0 is NOOP in every ALE game
            if terminated or truncated:
                obs, info = self.env.reset(**kwargs)
        self.lives, self.game_over = info["lives"], False
        return obs, info


class FireReset(gym.Wrapper):
    """Press FIRE after every reset, as both references do (the SD-SAC authors' FireResetEnv, CleanRL's via
    SB3): Breakout and games like it stand still until FIRE is pressed, and a greedy policy that never picks
    FIRE would stall a whole evaluation game until ALE's frame cap. Wrapping EpisodicLife, it follows every
    lost life in training; in evaluation a game's start (as theirs). Only games with FIRE get it."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.fire = env.unwrapped.get_action_meanings().index("FIRE")

    def reset(self, **kwargs):
        self.env.reset(**kwargs)
        obs, _, terminated, truncated, info = self.env.step(self.fire)
        if terminated or truncated:  # FIRE itself ended the episode (a lost life): begin the next one
            obs, info = self.env.reset()
        return obs, info


GPU_BUFFER_SHARE = 0.5  # the replay buffer's frames go on the GPU when they take at most this share of its free memory


def buffer_device(nbytes: int, device: torch.device, mem_get_info=None) -> torch.device:
    """Where a replay buffer's `nbytes` of frames live: on the training device when it is a GPU with GPU_BUFFER_SHARE
    of its free memory to spare for them (batches are then gathered there), else in host memory (batches are gathered
    there and copied over). `mem_get_info` stands in for torch.cuda.mem_get_info in tests."""
    if device.type != "cuda":
        return torch.device("cpu")
    free, _ = (mem_get_info or torch.cuda.mem_get_info)(device)
    return device if nbytes <= GPU_BUFFER_SHARE * free else torch.device("cpu")


def to_device(x: torch.Tensor, device: torch.device) -> torch.Tensor:
    """x on `device` without making the host wait: from host memory to a GPU through pinned (page-locked) memory and a
    non-blocking copy; a tensor already on `device` as it is."""
    if x.device.type != "cpu" or device.type == "cpu":
        return x.to(device)
    staged = torch.empty(x.shape, dtype=x.dtype, pin_memory=device.type == "cuda")
    return staged.copy_(x).to(device, non_blocking=True)


class ReplayBuffer:
    """A ring of frames, each frame stored once (uint8); frame stacks and n-step returns are rebuilt by
    index and never cross an episode's boundary.

    Slot p holds the newest frame of one observation and, when an action was taken there, the transition
    from it. An episode of T steps takes T + 1 slots: its last slot is the final observation, kept so that a
    truncated episode bootstraps from its real last state; it is never sampled as a transition. Stacks at
    an episode's start repeat its first frame, as FrameStackObservation pads. Slots are counted absolutely
    (they never wrap); transition k lives at slot trans_slot[k % size], and the sampleable transitions are a
    contiguous range of k tracked on the host, so sampling needs no device sync and no rejection.

    Every tensor lives on `storage` (the training GPU when it holds them, see buffer_device; else host memory) and
    batches go to `device`. k is drawn on the host (torch's CPU generator, so the batches do not depend on where the
    buffer lives), its slots are one copy to `storage`, and the index arithmetic and the gather run there; from host
    memory to a GPU, the frames are gathered into pinned memory and every copy is non-blocking.
    """

    # what a checkpoint saves (and trans_slot)
    TENSORS = ("frames", "first", "actions", "rewards", "terminations", "ends", "entropies")
    COUNTERS = ("written", "episode_first", "transitions", "lo", "hi")

    def __init__(
        self,
        size: int,
        frame_shape: tuple[int, ...],
        n_step: int,
        gamma: float,
        device: torch.device,
        storage: torch.device | None = None,
    ):
        self.size, self.n_step, self.device = size, n_step, device
        self.storage = storage = device if storage is None else storage
        self.frames = torch.zeros(size, *frame_shape, dtype=torch.uint8, device=storage)
        self.first = torch.zeros(size, dtype=torch.int64, device=storage)  # absolute slot of the episode's first frame
        self.actions = torch.zeros(size, dtype=torch.int64, device=storage)
        self.rewards = torch.zeros(size, device=storage)
        self.terminations = torch.zeros(size, device=storage)
        # 1 where the transition ends its episode (termination or truncation)
        self.ends = torch.zeros(size, device=storage)
        self.entropies = torch.zeros(size, device=storage)
        self.trans_slot_host = np.zeros(size, dtype=np.int64)  # absolute slot of transition k, at k % size
        self.discount_powers = gamma ** torch.arange(n_step + 1, device=storage, dtype=torch.get_default_dtype())
        self.written = 0  # absolute slots written
        self.episode_first = 0
        self.transitions, self.lo, self.hi = 0, 0, 0  # transitions stored; sampleable ones are [lo, hi)

    @property
    def nbytes(self) -> int:
        return sum(getattr(self, k).nbytes for k in self.TENSORS) + self.trans_slot_host.nbytes

    def describe(self) -> str:
        """The console's line on the buffer: its size, where it lives, and what frame stacks would take."""
        per_slot, stacks = self.nbytes / self.size, 2 * FRAME_STACK * self.frames[0].numel()
        return (
            f"replay buffer: {self.size} slots x {per_slot:.0f} bytes "
            f"per stored transition = {self.nbytes / 2**20:.0f} MiB"
            f" on {self.storage} (each frame stored once as uint8; obs and next_obs stacks would take {stacks} bytes)"
        )

    def __len__(self) -> int:
        return self.hi - self.lo

    def _write_frame(self, frame: np.ndarray) -> None:
        p = self.written % self.size
        # on a GPU, neither waits for it: a non-blocking copy (the driver stages the frame) and a fill kernel (x[p] = v
        # copies a CPU scalar and syncs in recent torch, pytorch#186482; x[p : p + 1] = v is a fill)
        self.frames[p].copy_(torch.as_tensor(frame), non_blocking=True)
        self.first[p : p + 1] = self.episode_first
        self.written += 1
        self._advance()

    def _advance(self) -> None:
        """A transition is sampleable once its stack's oldest frame is live and its n-step window written."""
        while (
            self.lo < self.transitions
            and self.trans_slot_host[self.lo % self.size] < self.written - self.size + FRAME_STACK - 1
        ):
            self.lo += 1
        while (
            self.hi < self.transitions and self.trans_slot_host[self.hi % self.size] <= self.written - 1 - self.n_step
        ):
            self.hi += 1
        self.hi = max(self.hi, self.lo)

    def start(self, frame: np.ndarray) -> None:
        """The first observation's newest frame of a new episode."""
        self.episode_first = self.written
        self._write_frame(frame)

    def add(
        self,
        action: int,
        reward: float,
        terminated: bool,
        ended: bool,
        entropy: torch.Tensor | float,
        next_frame: np.ndarray,
    ) -> None:
        """The transition from the last written observation, and the next observation's newest frame.
        `ended` is termination or truncation; a truncated step bootstraps from `next_frame`."""
        i = self.written - 1
        p = i % self.size
        self.actions[p : p + 1] = action  # slices: on a GPU, fill kernels that do not sync (see _write_frame)
        self.rewards[p : p + 1] = float(reward)
        self.terminations[p : p + 1] = float(terminated)
        self.ends[p : p + 1] = float(ended)
        self.entropies[p : p + 1] = entropy
        self.trans_slot_host[self.transitions % self.size] = i
        self.transitions += 1
        self._write_frame(next_frame)

    def stacks(self, slots: torch.Tensor) -> torch.Tensor:
        """The frame stacks [B, 4, H, W] of absolute slots [B] (on the buffer's storage), padded with the episode's
        first frame, on the training device."""
        offsets = torch.arange(FRAME_STACK - 1, -1, -1, device=self.storage)
        idx = torch.maximum(slots[:, None] - offsets, self.first[slots % self.size][:, None]) % self.size
        pinned = self.storage.type == "cpu" and self.device.type == "cuda"  # a host gather bound for a GPU
        out = torch.empty(
            (idx.numel(), *self.frames.shape[1:]), dtype=torch.uint8, device=self.storage, pin_memory=pinned
        )
        torch.index_select(self.frames, 0, idx.view(-1), out=out)
        return out.to(self.device, non_blocking=True).view(*idx.shape, *self.frames.shape[1:])

    def gather(self, slots: torch.Tensor) -> Batch:
        """Transitions at absolute slots [B] (host or storage) with their n-step returns, cut at the episode's end,
        on the training device."""
        slots = to_device(slots, self.storage)
        window = (slots[:, None] + torch.arange(self.n_step, device=self.storage)) % self.size
        ends = self.ends[window]
        alive = torch.cat([torch.ones_like(ends[:, :1]), torch.cumprod(1 - ends, 1)[:, :-1]], 1)
        returns = (alive * self.discount_powers[: self.n_step] * self.rewards[window]).sum(1)
        steps = alive.sum(1).long()
        terminated = self.terminations[(slots + steps - 1) % self.size]
        discounts = self.discount_powers[steps] * (1 - terminated)
        p = slots % self.size
        values = (self.actions[p], returns, discounts, self.entropies[p])
        actions, returns, discounts, entropies = (to_device(v, self.device) for v in values)
        return Batch(self.stacks(slots), actions, returns, self.stacks(slots + steps), discounts, entropies)

    def end_episode(self) -> None:
        """End the episode being collected as a truncation, for a resumed run whose env restarts: its last
        transition bootstraps from its real last frame and no n-step window runs into the next episode."""
        if self.episode_first < self.written - 1:
            self.ends[(self.written - 2) % self.size] = 1.0

    def state_dict(self) -> dict:
        """The written slots only."""
        n = min(self.written, self.size)
        tensors = {k: filled_part(getattr(self, k), n) for k in self.TENSORS} | {
            "trans_slot": filled_part(self.trans_slot_host, n)
        }
        return {k: getattr(self, k) for k in self.COUNTERS} | tensors

    def load_state_dict(self, state: dict) -> None:
        for k in self.COUNTERS:
            setattr(self, k, state[k])
        for k in self.TENSORS:
            getattr(self, k)[: len(state[k])] = state[k]
        self.trans_slot_host[: len(state["trans_slot"])] = state["trans_slot"].numpy()

    def sample_slots(self, n: int) -> torch.Tensor:
        """n absolute slots of sampleable transitions, uniform, on the host."""
        k = torch.randint(self.lo, self.hi, (n,))
        return torch.from_numpy(self.trans_slot_host)[k % self.size]

    def sample(self, n: int) -> Batch:
        return self.gather(self.sample_slots(n))

    def sampleable_slots(self) -> np.ndarray:
        """Absolute slots of every sampleable transition (for tests and inspection)."""
        return self.trans_slot_host[np.arange(self.lo, self.hi) % self.size]


def check_args(args: Args) -> None:
    """Refuse bad input before anything is built."""
    if args.actor_modes not in ActorModes.__args__:
        raise ConfigError(f"--actor-modes must be one of {', '.join(ActorModes.__args__)}, got {args.actor_modes!r}.")
    if args.critic_modes not in CriticModes.__args__:
        raise ConfigError(
            f"--critic-modes must be one of {', '.join(CriticModes.__args__)}, got {args.critic_modes!r}."
        )
    for flag, kind in (("--actor-norm", args.actor_norm), ("--critic-norm", args.critic_norm)):
        if kind not in NormKind.__args__:
            raise ConfigError(f"{flag} must be one of {', '.join(NormKind.__args__)}, got {kind!r}.")
    batch_norms = {"bn", "brn"} & {args.actor_norm, args.critic_norm}
    if args.batch_size < 2 and batch_norms:
        raise ConfigError(
            f"--batch-size {args.batch_size} is too small for "
            f"{'/'.join(sorted(batch_norms))}: batch statistics need at least 2 samples."
        )
    if args.batch_size < 1:
        raise ConfigError(f"--batch-size must be positive, got {args.batch_size}.")
    if args.critic_i_mix_ratio < 0:
        raise ConfigError(f"--critic-i-mix-ratio must be >= 0 (0 turns mixing off), got {args.critic_i_mix_ratio}.")
    if args.critic_i_mix_ratio > 0:
        if args.critic_modes[0] != "T" or args.critic_norm not in ("bn", "brn"):
            raise ConfigError(
                "--critic-i-mix-ratio only changes Critic-I's batch statistics, so it needs --critic-norm bn or brn "
                "and Critic-I in T mode (--critic-modes T..)."
            )
        if args.batch_size // args.critic_i_mix_ratio < 1:
            raise ConfigError(
                f"--critic-i-mix-ratio {args.critic_i_mix_ratio} mixes in batch_size // ratio = 0 rows; use a ratio of "
                f"at most --batch-size {args.batch_size}."
            )
    if args.learning_starts >= args.total_timesteps:
        raise ConfigError(
            f"--learning-starts {args.learning_starts} must be below "
            f"--total-timesteps {args.total_timesteps}, or no update would ever run."
        )
    for flag, value in (
        ("--eval-freq", args.eval_freq),
        ("--eval-episodes", args.eval_episodes),
        ("--log-freq", args.log_freq),
        ("--update-frequency", args.update_frequency),
        ("--n-step", args.n_step),
        ("--max-episode-frames", args.max_episode_frames),
    ):
        if value < 1:
            raise ConfigError(f"{flag} must be positive, got {value}.")
    if args.checkpoint_freq < 0:
        raise ConfigError(
            f"--checkpoint-freq must be >= 0 (0 turns periodic checkpoints off), got {args.checkpoint_freq}."
        )
    for flag, value, interval in (
        ("--seed", args.seed, "[0, inf)"),
        ("--learning-starts", args.learning_starts, "[0, inf)"),
        ("--gamma", args.gamma, "[0, 1]"),
        ("--tau", args.tau, "(0, 1]"),
        ("--policy-lr", args.policy_lr, "(0, inf)"),
        ("--q-lr", args.q_lr, "(0, inf)"),
        ("--alpha-lr", args.alpha_lr, "(0, inf)"),
        ("--alpha", args.alpha, "(0, inf)"),
        # above log|A| no policy reaches the target and alpha grows without bound
        ("--target-entropy-ratio", args.target_entropy_ratio, "(0, 1]"),
        ("--q-clip-c", args.q_clip_c, "(0, inf)"),
        ("--entropy-penalty-beta", args.entropy_penalty_beta, "[0, inf)"),
        ("--bn-momentum", args.bn_momentum, "(0, 1]"),
        ("--bn-eps", args.bn_eps, "(0, inf)"),
        ("--brn-warmup-steps", args.brn_warmup_steps, "[0, inf)"),
        ("--brn-rmax", args.brn_rmax, "[1, inf)"),
        ("--brn-dmax", args.brn_dmax, "[0, inf)"),
    ):
        check_range(flag, value, interval)
    # a flag that another flag of the run turns off would do nothing: refused (not under --resume, so that a run
    # started before this check still resumes)
    for off, names, why, fix in (
        (
            not args.track,
            ("wandb_project_name", "wandb_entity"),
            "without --track nothing is logged to Weights and Biases",
            "give --track too",
        ),
        (
            not args.autotune,
            ("alpha_lr", "target_entropy_ratio"),
            "without --autotune the entropy coefficient stays at --alpha",
            "give --autotune too",
        ),
        (not args.q_clip, ("q_clip_c",), "--no-q-clip turns Q-clip off", "use it with --q-clip"),
        (
            not args.entropy_penalty,
            ("entropy_penalty_beta",),
            "--no-entropy-penalty turns the entropy penalty off",
            "use it with --entropy-penalty",
        ),
    ):
        given = changed_flags(args, names) if off and args.resume is None else []
        if given:
            raise ConfigError(f"{why}, so {' and '.join(given)} would do nothing: {fix}.")
    widths = [("--actor-hidden", w) for w in args.actor_hidden] + [("--critic-hidden", w) for w in args.critic_hidden]
    for flag, width in widths:
        if width < 1:
            raise ConfigError(f"{flag} widths must be positive, got {width}.")
    if args.learning_starts < args.n_step:
        raise ConfigError(
            f"--learning-starts {args.learning_starts} must be at least --n-step {args.n_step}, so that a complete "
            "n-step window exists at the first update."
        )
    if args.buffer_size < args.n_step + FRAME_STACK + 2:
        raise ConfigError(
            f"--buffer-size {args.buffer_size} cannot hold a {FRAME_STACK}-frame stack and an {args.n_step}-step "
            f"window; use at least {args.n_step + FRAME_STACK + 2}."
        )
    if args.env_id not in gym.registry:
        raise ConfigError(
            f"unknown --env-id {args.env_id!r}; Atari ids look like ALE/Pong-v5, ALE/Alien-v5 or ALE/Freeway-v5."
        )
    if gym.spec(args.env_id).entry_point != "ale_py.env:AtariEnv":
        probe = gym.make(args.env_id)
        space = probe.action_space
        probe.close()
        if isinstance(space, gym.spaces.Box):
            raise ConfigError(
                f"{args.env_id} has a continuous (Box) action space; this script needs an Atari game with discrete "
                "actions (sac_mabn.py handles continuous ones)."
            )
        raise ConfigError(
            f"{args.env_id} is not an Atari (ale-py) environment; "
            "this script needs pixel observations, e.g. ALE/Pong-v5."
        )
    # Actor-I and Actor-II are the only T passes of the actor
    if args.actor_modes == "EE" and args.actor_norm in ("bn", "brn"):
        print(
            "warning: with --actor-modes EE no pass updates the actor's running statistics, so every actor pass "
            "normalizes with their initial values.",
            file=sys.stderr,
        )


def inert_flags(args: Args) -> list[str]:
    """The flags given that these networks leave idle, each with why: the startup line names them. They are not
    refused, as a study that sweeps the norms gives every cell the same flags (benchmark/studies.py's actor study
    gives --bn-momentum to its Origin+critic-none cell)."""
    norms = {args.actor_norm, args.critic_norm}
    idle = {}
    if not norms & {"bn", "brn"}:
        idle["no bn or brn layer"] = ("bn_momentum", "bn_eps")
    if "brn" not in norms:
        idle["no brn layer"] = ("brn_warmup_steps", "brn_rmax", "brn_dmax")
    if norms == {"none"}:
        idle["no norm layer"] = ("norm_position",)
    if args.actor_norm not in ("bn", "brn"):
        idle["no bn or brn layer in the actor"] = ("actor_modes",)
    if args.critic_norm not in ("bn", "brn"):
        idle["no bn or brn layer in the critics"] = ("critic_modes", "target_norm_stats")
    return [f"{flag} ({why})" for why, names in idle.items() for flag in changed_flags(args, names)]


def package_versions() -> dict[str, str]:
    return {name: version(name) for name in ("torch", "gymnasium", "ale-py", "numpy", "tyro", "tensorboard")}


# ---- everything below is pasted verbatim in every script ----


# ---- pasted block: norm layers, networks, mode control (identical in every script) ----
# Activations are kept feature-major, [members, features, batch], so that twin critics run as one
# batched matmul and one batch norm over members*features normalizes every member's features over
# the batch without a copy. A plain network is an ensemble of one.
@dataclass(frozen=True)
class NormConfig:
    kind: Literal["none", "bn", "brn", "ln"] = "bn"
    position: Literal["after-linear", "before-linear"] = "after-linear"
    momentum: float | None = None  # None: 0.1 for bn, CrossQ's 0.01 for brn
    eps: float | None = None  # None: 1e-5 for bn, CrossQ's 1e-3 for brn
    brn_warmup_steps: int = 100_000
    brn_rmax: float = 3.0
    brn_dmax: float = 5.0
    # one step of BatchRenorm's warm-up: each training forward, or each count_warmup call (CrossQ's own updates)
    brn_count: Literal["forwards", "updates"] = "forwards"


class MemberBatchNorm(nn.BatchNorm1d):
    """torch.nn.BatchNorm1d on a [members, features, batch] tensor: statistics per member and feature.

    BatchNorm1d's equations on this layout. T: normalize with the batch mean and biased variance, then the affine,
    computed as one group norm with a group per feature (the same output and gradient, and faster on a CPU: README,
    "Speed options"); the running mean and the unbiased running variance move by `momentum`, PyTorch's convention.
    E: batch norm's own kernel with the running statistics.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training:
            x2, stats = x.reshape(1, -1, x.shape[-1]), (self.running_mean, self.running_var)
            return torch.nn.functional.batch_norm(x2, *stats, self.weight, self.bias, False, 0.0, self.eps).view_as(x)
        y, mean, inv_std = group_norm(x, self.weight, self.bias, self.eps)
        self.update_running_stats(mean, inv_std, x.shape[-1])
        return y

    def update_running_stats(self, mean: torch.Tensor, inv_std: torch.Tensor, n: int) -> None:
        """running <- (1 - momentum) * running + momentum * batch, the batch variance unbiased (from 1 / sigma_B)."""
        if n < 2:
            raise ValueError(f"Expected more than 1 value per channel when training, got a batch of {n}")
        var = inv_std.pow(-2).sub_(self.eps).mul_(n / (n - 1))
        torch._foreach_lerp_([self.running_mean, self.running_var], [mean, var], self.momentum)
        self.count_forward()

    def count_forward(self) -> None:
        """BatchNorm1d's count of training forwards."""
        self.num_batches_tracked.add_(1)

    def reference_forward(self, x: torch.Tensor, n: int) -> torch.Tensor:
        """The T-mode output with the batch statistics of x's first n columns (the reference batch) applied to
        every column; running statistics untouched."""
        x2 = x.reshape(1, -1, x.shape[-1])
        var, mean = torch.var_mean(x2[..., :n], dim=(0, 2), unbiased=False)
        return torch.nn.functional.batch_norm(x2, mean, var, self.weight, self.bias, False, 0.0, self.eps).view_as(x)


def group_norm(x: torch.Tensor, weight: torch.Tensor | None, bias: torch.Tensor | None, eps: float):
    """Batch norm's T output for x = [members, features, batch], statistics over the batch, computed as a
    group norm with one group per member and feature; and the batch mean and 1 / sqrt(var + eps), detached,
    [members * features]."""
    c, n = x.shape[0] * x.shape[1], x.shape[2]
    if torch.compiler.is_compiling():  # the same math as plain ops, which inductor fuses; its group norm runs slower
        var, mean = torch.var_mean(x.reshape(c, n), dim=1, unbiased=False, keepdim=True)
        inv_std = (var + eps).rsqrt()
        y = (x.reshape(c, n) - mean) * inv_std
        y = y if weight is None else torch.addcmul(bias[:, None], y, weight[:, None])
        return y.view_as(x), mean.detach().view(c), inv_std.detach().view(c)
    y, mean, inv_std = torch.native_group_norm(x.reshape(1, c, n).contiguous(), weight, bias, 1, c, n, c, eps)
    return y.view_as(x), mean.detach().view(c), inv_std.detach().view(c)


class BatchRenorm(MemberBatchNorm):
    """Batch Renormalization (Ioffe 2017) as CrossQ uses it.

    For its first `warmup_steps` steps it is exactly BatchNorm1d. After that the batch is
    normalized with its own statistics and corrected towards the running ones:
    x_hat = (x - mu_B) / sigma_B * r + d, r = clip(sigma_B / sigma, 1/rmax, rmax),
    d = clip((mu_B - mu) / sigma, -dmax, dmax), with r and d detached. Eval mode uses running stats.
    A step is a training forward, or with counts_forwards False (CrossQ, whose code counts the network's
    updates) a call of count_warmup. The count is BatchNorm1d's `num_batches_tracked` buffer, so a state
    dict restores the warmup state; `host_steps` mirrors it so forward() branches without a device sync.
    """

    def __init__(
        self,
        features: int,
        momentum: float,
        eps: float,
        warmup_steps: int,
        rmax: float,
        dmax: float,
        counts_forwards: bool = True,
    ):
        super().__init__(features, eps=eps, momentum=momentum)
        self.warmup_steps, self.rmax, self.dmax, self.counts_forwards = warmup_steps, rmax, dmax, counts_forwards
        self.host_steps = 0
        self.renormalized = False  # whether the last training forward renormalized (for reference_forward)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
        self.host_steps = int(self.num_batches_tracked)

    def count_forward(self) -> None:
        if self.counts_forwards:
            self.count_step()

    def count_step(self) -> None:
        """One step of the warm-up, on the host and in the state dict."""
        self.host_steps += 1
        self.num_batches_tracked.add_(1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training:
            return super().forward(x)
        if self.host_steps < self.warmup_steps:
            self.renormalized = False
            return super().forward(x)
        self.renormalized = True
        with torch.no_grad():  # r and d need the batch statistics first: one more pass over x
            _, mean, inv_std = group_norm(x, None, None, self.eps)
        # BN with r and d folded into its affine; r and d are detached, so the gradient is BN's with weight r * weight
        y, _, _ = group_norm(x, *self.renormalize(mean, inv_std.reciprocal()), self.eps)
        self.update_running_stats(mean, inv_std, x.shape[-1])  # after r and d, which use the old running stats
        return y

    def renormalize(self, mean: torch.Tensor, std: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The weight and bias that turn BN's (x - mu_B) / sigma_B into ((x - mu_B) / sigma_B * r + d) * weight + bias:
        r = clip(sigma_B / sigma, 1/rmax, rmax), d = clip((mu_B - mu) / sigma, -dmax, dmax), from the batch's mu_B and
        sigma_B (`std`) and the running statistics (sigma = sqrt(running_var + eps)), all detached."""
        inv_running_std = (self.running_var + self.eps).rsqrt()
        r = (std * inv_running_std).clamp_(1 / self.rmax, self.rmax)
        d = ((mean - self.running_mean) * inv_running_std).clamp_(-self.dmax, self.dmax)
        return r * self.weight, torch.addcmul(self.bias, d, self.weight)

    def reference_forward(self, x: torch.Tensor, n: int) -> torch.Tensor:
        if not self.renormalized:  # the last T pass was still plain BN
            return super().reference_forward(x, n)
        x2 = x.reshape(1, -1, x.shape[-1])
        var, mean = torch.var_mean(x2[..., :n], dim=(0, 2), unbiased=False)
        weight, bias = self.renormalize(mean, (var + self.eps).sqrt())
        return torch.nn.functional.batch_norm(x2, mean, var, weight, bias, False, 0.0, self.eps).view_as(x)


class MemberLayerNorm(nn.Module):
    """LayerNorm over the features of each member and sample of a [members, features, batch] tensor."""

    def __init__(self, members: int, features: int, eps: float = 1e-5):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(members, features, 1))
        self.bias = nn.Parameter(torch.zeros(members, features, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        var, mean = torch.var_mean(x, dim=1, keepdim=True, unbiased=False)
        return (x - mean) * torch.rsqrt(var + self.eps) * self.weight + self.bias


def make_norm(cfg: NormConfig, members: int, features: int) -> nn.Module:
    if cfg.kind == "bn":
        momentum = 0.1 if cfg.momentum is None else cfg.momentum
        return MemberBatchNorm(members * features, eps=1e-5 if cfg.eps is None else cfg.eps, momentum=momentum)
    if cfg.kind == "brn":
        momentum = 0.01 if cfg.momentum is None else cfg.momentum
        eps = 1e-3 if cfg.eps is None else cfg.eps
        counts_forwards = cfg.brn_count == "forwards"
        return BatchRenorm(
            members * features, momentum, eps, cfg.brn_warmup_steps, cfg.brn_rmax, cfg.brn_dmax, counts_forwards
        )
    if cfg.kind == "ln":
        return MemberLayerNorm(members, features)
    return nn.Identity()


class EnsembleLinear(nn.Module):
    """`members` independent Linear layers as one batched matmul: [E, in, B] -> [E, out, B]."""

    def __init__(self, members: int, in_features: int, out_features: int):
        super().__init__()
        bound = in_features**-0.5  # nn.Linear's default initialization, per member
        self.weight = nn.Parameter(torch.empty(members, out_features, in_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(members, out_features, 1).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, self.weight, x)


class MLP(nn.Module):
    """`members` MLPs with ReLU, evaluated together on one shared input [B, in] -> [E, B, out].

    after-linear: (Linear -> Norm -> ReLU) per hidden layer, then Linear (the paper's placement).
    before-linear: (Norm -> Linear -> ReLU) per hidden layer, then Norm -> Linear; the input included.
    """

    def __init__(self, in_dim: int, hidden: tuple[int, ...], out_dim: int, norm: NormConfig, members: int = 1):
        super().__init__()
        self.members = members
        dims = (in_dim, *hidden, out_dim)
        layers: list[nn.Module] = []
        for i, (d_in, d_out) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
            last = i == len(dims) - 2
            if norm.position == "before-linear":
                layers.append(make_norm(norm, members, d_in))
            layers.append(EnsembleLinear(members, d_in, d_out))
            if not last:
                if norm.position == "after-linear":
                    layers.append(make_norm(norm, members, d_out))
                layers.append(nn.ReLU())
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = x.T.unsqueeze(0).expand(self.members, -1, -1)
        return self.net(h).transpose(1, 2)

    @torch.no_grad()
    def with_batch_stats(self, x: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
        """This MLP on x as a T-mode pass on the batch `reference` computes it: every batch norm normalizes x with
        the batch statistics of reference's activations, and no running statistic moves. The Q bias of a critic
        whose Critic-I runs in T uses it with Critic-I's last batch (the authors' cal_est_bias)."""
        n = len(reference)
        h = torch.cat([reference, x]).T.unsqueeze(0).expand(self.members, -1, -1)
        for layer in self.net:
            h = layer.reference_forward(h, n) if isinstance(layer, MemberBatchNorm) else layer(h)
        return h[..., n:].transpose(1, 2)


def set_mode(net: nn.Module, letter: str, step: str = "") -> None:
    """The paper's mode letter for one step: T = batch statistics (and update the running ones),
    E = running statistics, nothing updated. `step` names the pass that follows (Actor-I, ...) for PassTrace."""
    training = letter == "T"
    # train() walks every submodule: skip it when nothing changes. Under torch.compile always call it: the
    # flags are then set in the graph, not read, so the graph does not depend on the previous step's modes
    if torch.compiler.is_compiling() or net.training != training:
        net.train(training)
    if step and not torch.compiler.is_compiling():
        net.__dict__["step_name"] = step  # a plain attribute: no state, nothing a checkpoint saves


class PassTrace:
    """What the norm layers of `nets` did during the updates run inside `with trace:`: each pass in the order it ran,
    named by the step that set its network's mode (set_mode's `step`), with the mode of each of its batch-norm layers
    read from the layer as it runs (a forward pre-hook reads its `training` flag), and which networks' running
    statistics moved. Without hooks (--compile: the passes run inside a graph) only the running statistics."""

    def __init__(self, nets: dict[str, nn.Module | None], hooks: bool = True):
        self.nets = {name: net for name, net in nets.items() if isinstance(net, nn.Module)}
        self.passes: list[list] = []  # [step, network, one letter per layer call, index of its last layer]
        self.moved: set[str] = set()
        self.use_hooks, self.hooks = hooks, []

    def __enter__(self) -> "PassTrace":
        self.before = {name: [b.clone() for b in norm_buffers(net)] for name, net in self.nets.items()}
        batch_norms = nn.modules.batchnorm._BatchNorm
        for name, net in self.nets.items() if self.use_hooks else ():
            layers = [m for m in net.modules() if isinstance(m, batch_norms)]
            self.hooks += [
                layer.register_forward_pre_hook(self.recorder(name, net, i)) for i, layer in enumerate(layers)
            ]
        return self

    def recorder(self, name: str, net: nn.Module, index: int):
        def record(layer: nn.Module, inputs) -> None:
            step, last = net.__dict__.get("step_name", "?"), self.passes[-1] if self.passes else None
            if last is None or last[:2] != [step, name] or index <= last[3]:  # a new pass starts at its first layer
                self.passes.append([step, name, "", -1])
            self.passes[-1][2] += "T" if layer.training else "E"
            self.passes[-1][3] = index

        return record

    def __exit__(self, *exc) -> None:
        for hook in self.hooks:
            hook.remove()
        self.hooks = []
        for name, net in self.nets.items():
            if any(not torch.equal(a, b) for a, b in zip(self.before[name], norm_buffers(net), strict=True)):
                self.moved.add(name)

    def line(self) -> str:
        """E.g. "first update: Actor-II T (actor), ..., Critic-I E (qf); running stats moved: actor, qf"."""
        modes = [(step, m[0] if len(set(m)) == 1 else f"mixed {m}", name) for step, name, m, _ in self.passes]
        passes = ", ".join(f"{step} {mode} ({name})" for step, mode, name in modes) or "no batch-norm layer ran"
        if not self.use_hooks:
            passes = "its passes ran inside torch.compile graphs, whose modes no hook sees"
        moved = ", ".join(name for name in self.nets if name in self.moved) or "none"
        return f"first update: {passes}; running stats moved: {moved}"


def show_first_update(nets: NamedTuple, update_critic, update_actor, compiled: bool = False):
    """update_critic and update_actor, the first call of each traced by a PassTrace of the networks `nets`, whose line
    is printed once both have run: a run shows in its own console the modes its passes ran in."""
    trace, pending = PassTrace(nets._asdict(), hooks=not compiled), {"critic", "actor"}

    def traced(which: str, update):
        def call(*args, **kwargs):
            if which not in pending:
                return update(*args, **kwargs)
            with trace:
                result = update(*args, **kwargs)
            pending.discard(which)
            if not pending:
                print(trace.line(), flush=True)
            return result

        return call

    return traced("critic", update_critic), traced("actor", update_actor)


def count_warmup(*nets: nn.Module) -> None:
    """One step of the warm-up of every BatchRenorm layer of `nets` that counts updates, not forwards."""
    for layer in (layer for net in nets for layer in net.modules()):
        if isinstance(layer, BatchRenorm) and not layer.counts_forwards:
            layer.count_step()


def norm_buffers(net: nn.Module) -> list[torch.Tensor]:
    """The float buffers of the norm layers (running mean and variance)."""
    return [b for b in net.buffers() if b.is_floating_point()]


@torch.no_grad()
def update_target(online: nn.Module, target: nn.Module, tau: float, norm_stats: str) -> None:
    """Polyak-average the parameters; the running statistics are never synced (frozen, the paper's
    BN-0), Polyak-averaged with the parameters (soft, BN-soft), or copied (copy, BN-critic)."""
    params, online_params = list(target.parameters()), list(online.parameters())
    if norm_stats != "frozen":
        stats, online_stats = norm_buffers(target), norm_buffers(online)
        if norm_stats == "soft":  # one lerp for the parameters and the statistics
            params, online_params = params + stats, online_params + online_stats
        elif stats:
            torch._foreach_copy_(stats, online_stats)
    torch._foreach_lerp_(params, online_params, tau)


# ---- end of pasted block ----


# ---- pasted block: Q bias (identical in every script) ----
# The Q-bias estimates (DESIGN.md section 6): the authors' normalized bias for DDPG and DrQ-v2, REDQ's for a soft
# critic; each script's evaluate (DDPG, DrQ-v2) or estimate_soft_q_bias runs the episodes and calls one of these.
def discounted_returns(rewards: list[float], gamma: float) -> np.ndarray:
    """The discounted Monte-Carlo return of every step of one episode, summed up to the episode's end."""
    returns, g = np.zeros(len(rewards)), 0.0
    for t in reversed(range(len(rewards))):
        g = rewards[t] + gamma * g
        returns[t] = g
    return returns


def q_bias(q: np.ndarray, returns: np.ndarray) -> dict[str, float]:
    """The normalized Q bias of the authors' cal_est_bias, (Q(s,a) - G) / (|mean G| + 1e-3), over every state of the
    evaluation episodes (their rule: no state is left out, returns end with the episode): its mean and std."""
    bias = (q - returns) / (abs(returns.mean()) + 1e-3)
    return {"diagnostics/q_bias_mean": float(bias.mean()), "diagnostics/q_bias_std": float(bias.std())}


# The Q bias of a soft critic (SAC, CrossQ, SD-SAC) is REDQ's estimate (Chen et al., 2021, redq/utils/bias_utils.py
# get_mc_return_with_entropy_on_reset), which the authors' CrossQ runs log (their CrossQ scripts pass -eval_qbias 1;
# their SAC scripts do not, and train.py adds the estimate only when it is set): stochastic episodes from a reset,
# each giving its first SOFT_Q_BIAS_CUTOFF states, until at least SOFT_Q_BIAS_STATES states.
SOFT_Q_BIAS_STATES, SOFT_Q_BIAS_CUTOFF = 1000, 350


def soft_returns(
    rewards: list[float], bonuses: list[float], gamma: float, n: int = 1, same_step: bool = False
) -> np.ndarray:
    """The soft Monte-Carlo return of every step of one episode, the value a soft critic regresses on, summed up to the
    episode's end (no bootstrap, as REDQ): G_t = sum_{k>=t} gamma^(k-t) r_k + sum_{j>=1, t+jn<T} gamma^(jn) b_{t+jn}.
    b_k is state k's entropy bonus (SAC: -alpha log pi(a_k|s_k); SD-SAC: alpha H(pi(.|s_k))); an n-step target adds it
    at its bootstrap state s_{t+n} only. For n = 1 this is REDQ's G_t = r_t + gamma (G_{t+1} - alpha log pi_{t+1}):
    Q(s_t, a_t) holds no bonus for a_t itself. same_step: the authors' JAX port of it (their
    actor_critic_evaluation_callback.py, which their CrossQ runs ran; the paper shows no SAC or CrossQ Q-bias curve),
    G_t = sum_{k>=t} gamma^(k-t) (r_k + b_k) with b_{T-1} = 0: r_t paired with a_t's own bonus, one step's entropy more
    than the soft target y = r + gamma (Q' - alpha log pi') holds."""
    if same_step:
        return discounted_returns(
            list(np.asarray(rewards) + np.append(np.asarray(bonuses[:-1], dtype=float), 0.0)), gamma
        )
    extra = np.zeros(len(rewards))
    for t in reversed(range(len(rewards) - n)):
        extra[t] = gamma**n * (bonuses[t + n] + extra[t + n])
    return discounted_returns(rewards, gamma) + extra


def soft_q_bias(q: np.ndarray, returns: np.ndarray) -> dict[str, float]:
    """REDQ's normalized Q bias, (Q(s, a) - G) / max(|G|, 10) per state, over the estimate's states: its mean and std
    (under the tags of q_bias, which the other scripts log; the README says which estimate each script logs)."""
    bias = (q - returns) / np.maximum(np.abs(returns), 10.0)
    return {"diagnostics/q_bias_mean": float(bias.mean()), "diagnostics/q_bias_std": float(bias.std())}


# ---- end of pasted block: Q bias ----


# ---- pasted block: run (identical in every script) ----
# Everything a training run does besides learning: the flags' checks and the console, checkpoints, and the Run. main
# calls, in this order: Run(args, check_args, inert_flags, package_versions, env_note) before anything is built;
# run.resume() and `with run.start():` once the networks are; `for step in run.steps():` as the loop, with
# run.log_episode, run.metrics |= ..., run.count_update, run.log_metrics, run.evaluation_due and run.log_evaluation
# in it. The block is one unit: what it needs of the script comes in as Run's parameters, and `args` is the
# script's Args dataclass.
class ConfigError(ValueError):
    """A bad command-line value; its message is one sentence for the user."""


def changed_flags(args: "Args", names: tuple[str, ...]) -> list[str]:
    """Those of the fields `names` that are set away from their defaults, as the command line writes them."""
    defaults = type(args)()
    return [f"--{name.replace('_', '-')}" for name in names if getattr(args, name) != getattr(defaults, name)]


def check_range(flag: str, value: float | None, interval: str) -> None:
    """Refuse a number outside `interval`, written as in mathematics: "[0, 1]", "(0, 1]", "(0, inf)", "[0, inf)".
    None (a default chosen later) passes; NaN never does."""
    if value is None:
        return
    low, high = (float(v) for v in interval[1:-1].split(","))
    above = value > low if interval[0] == "(" else value >= low
    below = value < high if interval[-1] == ")" else value <= high
    if not (above and below):
        raise ConfigError(f"{flag} must be in {interval}, got {value}.")


def setup_torch(seed: int, cuda: bool, deterministic: bool) -> torch.device:
    """Seed python, numpy and torch, choose the device and set determinism. cuBLAS is deterministic only when
    CUBLAS_WORKSPACE_CONFIG is set before its first call, so it is set before determinism is switched on; on CUDA
    an op without a deterministic kernel warns instead of raising (warn_only)."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    device = torch.device("cuda" if cuda and torch.cuda.is_available() else "cpu")
    if deterministic:
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    torch.use_deterministic_algorithms(deterministic, warn_only=device.type == "cuda")
    # determinism also fills every new empty tensor with NaN, a check for reads of uninitialized memory that no step
    # makes, at the cost of a pass over each allocation
    torch.utils.deterministic.fill_uninitialized_memory = False
    torch.backends.cudnn.deterministic = deterministic
    torch.backends.cudnn.benchmark = False
    return device


def show_warnings_once() -> None:
    """Each distinct warning once per run, and none of gymnasium's "The environment Humanoid-v4 is out of date": the
    paper ran the MuJoCo v4 tasks, on purpose, and the startup line says so (Run's `about`). Python's "once" filter
    forgets what it showed whenever the filter list changes (lazy imports inside torch add filters), so the messages
    already shown are remembered here."""
    show = getattr(warnings.showwarning, "__wrapped__", warnings.showwarning)  # no stacking over repeated main()s
    shown = set()

    def once(message, category, filename, lineno, file=None, line=None):
        if (str(message), category) not in shown:
            shown.add((str(message), category))
            show(message, category, filename, lineno, file, line)

    once.__wrapped__ = show
    warnings.showwarning = once
    warnings.filterwarnings("once")
    warnings.filterwarnings("ignore", r".*The environment \S+-v4 is out of date", DeprecationWarning)


class Progress:
    """Progress of a long run on the console: a live line on a terminal, a plain line every `every_s` seconds when
    the output is a file (SLURM logs). Each shows step/total, the last episode's return, and the steps per second and
    ETA over the last `window_s` seconds or so (restart() drops the steps before, the warm-up's fast random ones)."""

    def __init__(
        self,
        total: int,
        start: int = 0,
        unit: str = "step",
        every_s: float = 60.0,
        stream=None,
        window_s: float = 120.0,
    ):
        self.stream = stream or sys.stdout
        self.total, self.unit, self.tty, self.window_s = total, unit, self.stream.isatty(), window_s
        self.every_s = 0.5 if self.tty else every_s
        self.marks = [(time.time(), start)]  # (time, step) of the lines shown, back to one at least window_s old
        self.shown = self.marks[0][0]
        self.last_return: float | None = None
        self.warmup_until: int | None = None  # while set, the ETA waits for the updates, which start at this step

    def restart(self, step: int) -> None:
        """Measure the rate from `step` on."""
        self.marks = [(time.time(), step)]

    def step(self, step: int) -> None:
        """Call once per step: it only reads the clock, unless a line is due."""
        now = time.time()
        if now - self.shown >= self.every_s:
            self.shown = now
            self.write(self.line(step, now), end="\r" if self.tty else "\n")

    def line(self, step: int, now: float) -> str:
        while len(self.marks) > 1 and now - self.marks[1][0] >= self.window_s:
            self.marks.pop(0)
        mark_time, mark_step = self.marks[0]
        self.marks.append((now, step))
        sps = (step - mark_step) / max(now - mark_time, 1e-9)
        eta = (self.total - step) / sps if sps > 0 else math.inf
        ret = "-" if self.last_return is None else f"{self.last_return:.1f}"
        if self.warmup_until is not None:
            eta_text = f"after the warm-up (updates start at {self.unit} {self.warmup_until})"
        elif not math.isfinite(eta):
            eta_text = "?"
        else:
            eta_text = time.strftime("%H:%M:%S", time.gmtime(eta)) if eta < 86400 else f"{eta / 86400:.1f} days"
        return (
            f"{self.unit} {step}/{self.total} ({100 * step / self.total:.1f}%)  "
            f"{sps:.1f} {self.unit}s/s  last return {ret}  ETA {eta_text}"
        )

    def write(self, text: str, end: str = "\n") -> None:
        """A line of its own (an evaluation, a message), clearing the live line first."""
        pad = "\r\033[K" if self.tty else ""
        print(pad + text, end=end, file=self.stream, flush=True)


# Checkpoints. A checkpoint is one torch.save file, <run dir>/checkpoints/step_<N>.pt, holding everything the run's
# future depends on: the state dicts of networks, optimizers and replay buffer, plain tensors (log-alpha),
# every RNG state, the loop's counters and clocks, and the run's config. The two newest are kept, so a
# file broken on disk still leaves the one before it.
CHECKPOINT_FORMAT = 3  # bumped whenever the layout or meaning of a checkpoint changes; other formats are refused
RESUMABLE_FLAGS = (
    "total_timesteps",
    "cuda",
    "compile",
    "cudagraphs",  # the same math as eager: floats round differently, as on another device
    "track",
    "wandb_project_name",
    "wandb_entity",
    "capture_video",
    "save_model",
    "eval_freq",
    "eval_episodes",
    "log_freq",
    "checkpoint_freq",
    "checkpoint_buffer",
    "resume",
)  # the flags a resumed run may change: none of them changes what the run learns


def checkpoint_files(directory: str) -> list[str]:
    """The checkpoints in `directory`, oldest first."""
    if not os.path.isdir(directory):
        return []
    names = [n for n in os.listdir(directory) if n.startswith("step_") and n.endswith(".pt")]
    return [os.path.join(directory, n) for n in sorted(names, key=lambda n: int(n[5:-3]))]


def read_checkpoint(path: str) -> dict:
    """Load a checkpoint file (or a run directory's newest one), refusing a missing, corrupt or newer one."""
    if os.path.isdir(path):
        found = checkpoint_files(os.path.join(path, "checkpoints"))
        if not found:
            raise ConfigError(
                f"--resume {path}: the run directory holds no "
                "checkpoints/step_*.pt (was it run with --checkpoint-freq 0?)."
            )
        path = found[-1]
    if not os.path.isfile(path):
        raise ConfigError(f"--resume {path}: no such checkpoint file or run directory.")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)  # pickled RNG states: load only files you trust
    except Exception as e:
        older = [p for p in checkpoint_files(os.path.dirname(path)) if p != path]
        hint = f"; resume from the previous one with --resume {older[-1]}" if older else ""
        raise ConfigError(f"checkpoint {path} is corrupt or truncated ({type(e).__name__}){hint}.") from None
    if not isinstance(ckpt, dict) or "format" not in ckpt:
        raise ConfigError(f"{path} is not a checkpoint written by these scripts.")
    if ckpt["format"] != CHECKPOINT_FORMAT:
        relation = "newer" if ckpt["format"] > CHECKPOINT_FORMAT else "older"
        raise ConfigError(
            f"checkpoint {path} has format {ckpt['format']}, {relation} than this script's {CHECKPOINT_FORMAT}: resume "
            "it with the script version that wrote it."
        )
    if ckpt["script"] != os.path.basename(__file__):
        raise ConfigError(f"checkpoint {path} was written by {ckpt['script']}, not {os.path.basename(__file__)}.")
    ckpt["path"] = path
    return ckpt


def resume_args(args: "Args") -> "tuple[Args, dict | None]":
    """With --resume: the checkpoint and its run's config, updated with the flags given here that differ from
    their defaults; refused if one of them would change the run (anything outside RESUMABLE_FLAGS)."""
    if args.resume is None:
        return args, None
    ckpt = read_checkpoint(args.resume)
    saved, given, defaults = ckpt["config"], asdict(args), asdict(type(args)())
    changed = {k: v for k, v in given.items() if v != defaults[k] and v != saved.get(k)}
    refused = sorted(f"--{k.replace('_', '-')}" for k in changed if k not in RESUMABLE_FLAGS)
    if refused:
        raise ConfigError(
            f"cannot resume {ckpt['path']} with {', '.join(refused)} "
            "changed: that would change the run (on resume only "
            f"{', '.join('--' + k.replace('_', '-') for k in RESUMABLE_FLAGS)} may differ)."
        )
    merged = {k: saved.get(k, v) for k, v in given.items()} | changed | {"resume": ckpt["path"]}
    if "buffer" not in ckpt["objects"]:
        # the replay buffer was not saved: collect --learning-starts steps again before updating
        merged["learning_starts"] = ckpt["step"] + saved["learning_starts"]
        print(
            f"warning: {ckpt['path']} holds no replay buffer (--no-checkpoint-buffer); the resumed run refills it "
            f"and updates again from step {merged['learning_starts']}.",
            file=sys.stderr,
        )
    return type(args)(**merged), ckpt


def checkpoint_run_dir(ckpt: dict) -> str:
    """The run directory a checkpoint belongs to (<run dir>/checkpoints/step_<N>.pt)."""
    return os.path.dirname(os.path.dirname(os.path.abspath(ckpt["path"])))


def rng_state(generators: dict) -> dict:
    return {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_initialized() else [],
        "generators": {
            name: g.get_state() if isinstance(g, np.random.RandomState) else g.bit_generator.state
            for name, g in generators.items()
        },
    }


def set_rng_state(state: dict, generators: dict) -> None:
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if state["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    for name, g in generators.items():
        if isinstance(g, np.random.RandomState):  # dm_control's tasks draw from the legacy generator
            g.set_state(state["generators"][name])
        else:
            g.bit_generator.state = state["generators"][name]


def filled_part(t: torch.Tensor | np.ndarray, n: int) -> torch.Tensor:
    """The first n rows of a replay buffer's array, to save: on the host without a copy (torch.save of a slice
    would write the whole storage), from a GPU as one copy to the host."""
    if isinstance(t, np.ndarray):
        return torch.from_numpy(t[:n])
    return t[:n].cpu() if t.is_cuda else torch.from_numpy(t.numpy()[:n])


def save_checkpoint(run_dir: str, step: int, args: "Args", saved: dict, generators: dict, loop: dict) -> str:
    """Write <run dir>/checkpoints/step_<step>.pt atomically: a temporary file in the same directory,
    fsync, rename. Only then is the oldest of three removed, so a kill at any point loses nothing.

    saved: name -> a module, optimizer or buffer (saved by state_dict()) or a tensor (saved as is);
    generators: name -> numpy Generators or RandomStates besides the global RNGs (the envs', the buffer's);
    loop: counters, clocks and last metrics, returned as they were by restore_checkpoint."""
    directory = os.path.join(run_dir, "checkpoints")
    os.makedirs(directory, exist_ok=True)
    state = {
        "format": CHECKPOINT_FORMAT,
        "script": os.path.basename(__file__),
        "config": asdict(args),
        "step": step,
        "objects": {k: v.detach().clone() if isinstance(v, torch.Tensor) else v.state_dict() for k, v in saved.items()},
        "rng": rng_state(generators),
        "loop": loop,
    }
    path = os.path.join(directory, f"step_{step}.pt")
    tmp = os.path.join(directory, f".step_{step}.pt.tmp")
    with open(tmp, "wb") as f:
        torch.save(state, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fd = os.open(directory, os.O_RDONLY)
    os.fsync(fd)  # the rename itself reaches the disk
    os.close(fd)
    for old in checkpoint_files(directory)[:-2]:
        os.remove(old)
    return path


def restore_checkpoint(ckpt: dict, saved: dict, generators: dict) -> dict:
    """Load a checkpoint into the freshly built objects of `saved` and the RNGs; return its loop state."""
    for name, obj in saved.items():
        if name not in ckpt["objects"]:
            continue  # the buffer of a --no-checkpoint-buffer run
        if isinstance(obj, torch.Tensor):
            with torch.no_grad():
                obj.copy_(ckpt["objects"][name])
        else:
            obj.load_state_dict(ckpt["objects"][name])
    set_rng_state(ckpt["rng"], generators)
    return ckpt["loop"]


def clock_state(start_time: float, update_start: float | None, eval_time: float) -> dict:
    """The time bookkeeping of summary.json as durations, so that a resumed run adds to them."""
    now = time.time()
    return {"wall_time_s": now - start_time, "update_time_s": now - update_start - eval_time if update_start else None}


def restore_clock(clock: dict) -> tuple[float, float | None, float]:
    """(start_time, update_start, eval_time) that continue the durations of clock_state."""
    now = time.time()
    return now - clock["wall_time_s"], None if clock["update_time_s"] is None else now - clock["update_time_s"], 0.0


class StopSignals:
    """SIGTERM (SLURM preemption) and SIGINT (Ctrl-C) only set `received`: the training loop finishes its
    step, writes a checkpoint and stops with status interrupted (exit 130). A second SIGINT stops at once."""

    def __init__(self):
        self.received: str | None = None
        self.previous = {s: signal.signal(s, self._handle) for s in (signal.SIGTERM, signal.SIGINT)}

    def _handle(self, signum, frame):
        if self.received is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.received = signal.Signals(signum).name

    def restore(self) -> None:
        for s, handler in self.previous.items():
            signal.signal(s, handler)


class Run:
    """One training run: its directory (config.json, TensorBoard, checkpoints, summary.json), seeding, resume, the
    console, stop signals, divergence, and when to evaluate and to write checkpoints."""

    def __init__(self, args: "Args", check, inert, versions, about=None):
        """Take a resumed run's flags (--resume), check them, then make the run directory, config.json and the
        TensorBoard writer and seed the RNGs: all before any environment or network exists. From the script:
        check(args) refuses bad flags (ConfigError), inert(args) names the flags given that do nothing with these
        networks, versions() the package versions config.json records, about(args) (optional) a word on the
        environment for the startup line."""
        show_warnings_once()
        self.args, self.ckpt = resume_args(args)
        args, self.resumed = self.args, self.ckpt is not None
        check(args)
        self.inert, self.about = inert, about
        name = f"{args.env_id.replace('/', '-')}__{args.exp_name}__{args.seed}__{int(time.time())}"
        self.dir = checkpoint_run_dir(self.ckpt) if self.ckpt else os.path.join("runs", name)
        if args.track:
            try:
                import wandb
            except ImportError:
                raise ConfigError("--track needs Weights and Biases: pip install wandb.") from None
            name = os.path.basename(self.dir)
            wandb.init(
                project=args.wandb_project_name,
                entity=args.wandb_entity,
                sync_tensorboard=True,
                config=vars(args),
                name=name,
                save_code=True,
            )
        os.makedirs(self.dir, exist_ok=True)
        with open(os.path.join(self.dir, "config.json"), "w") as f:
            json.dump({"script": os.path.basename(__file__), "args": asdict(args), "versions": versions()}, f, indent=2)
        # on resume, TensorBoard drops the events the killed run wrote after its checkpoint
        self.writer = SummaryWriter(self.dir, purge_step=self.ckpt["step"] if self.ckpt else None)
        if not self.ckpt:
            self.writer.add_text(
                "hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in vars(args).items())
            )
        self.device = setup_torch(args.seed, args.cuda, args.torch_deterministic)
        self.video_dir = os.path.join(self.dir, "videos") if args.capture_video else None
        self.summary = {
            "status": "running",
            "steps": 0,
            "updates": 0,
            "final_eval_return": None,
            "best_eval_return": None,
        }
        self.metrics: dict = {}  # the latest value of each loss and diagnostic: main updates it, checkpoints save it
        # a script's own loop counters that checkpoints save (e.g. its next log step)
        self.counters: dict[str, int] = {}
        self.update_start, self.eval_time, self.eval_pending, self.in_step = None, 0.0, False, False

    def resume(self, saved: dict, generators: dict) -> None:
        """Under --resume, load the checkpoint into `saved` (name -> network, optimizer, buffer or tensor) and
        `generators` (numpy RNGs besides the global ones), and go on with its counters, clocks and last losses."""
        if not self.ckpt:
            return
        loop = restore_checkpoint(self.ckpt, saved, generators)
        self.summary, self.metrics = loop["summary"], loop["metrics"]
        self.counters = {k: v for k, v in loop.items() if k not in ("summary", "metrics", "clock", "eval_due")}
        self.start_time, self.update_start, self.eval_time = restore_clock(loop["clock"])
        self.eval_pending = loop.get("eval_due", False)  # an evaluation that a stop signal cut short

    def start(self, saved: dict, generators: dict, unit: str = "step", every: int = 1) -> "Run":
        """Start the clocks, the console and the stop signals; `saved` and `generators` are what each checkpoint saves
        (the replay buffer, named "buffer", unless --no-checkpoint-buffer). A loop step is `every` steps of the run's
        unit (DrQ-v2: a step of the agent is --action-repeat frames). Leaving the `with` block ends the run."""
        self.saved, self.generators, self.unit, self.every = saved, generators, unit, every
        if not self.resumed:
            self.start_time = time.time()
        self.progress = Progress(self.args.total_timesteps, self.summary["steps"], unit)
        self.progress.warmup_until = self.args.learning_starts if self.update_start is None else None
        begun = f"resumed {self.ckpt['path']} at {unit} {self.summary['steps']}" if self.ckpt else f"run {self.dir}"
        inert = self.inert(self.args)  # given, but idle with these networks (a sweep gives every cell the same flags)
        idle = f"; these flags do nothing here: {', '.join(inert)}" if inert else ""
        note = self.about(self.args) if self.about else ""
        about = f"; {note}" if note else ""
        logdir = os.path.dirname(self.dir)
        self.progress.write(f"{begun} on {self.device}{about}; follow it with: tensorboard --logdir {logdir}{idle}")
        self.stop = StopSignals()
        return self

    def __enter__(self) -> "Run":
        return self

    def steps(self):
        """The loop's steps, from the first one not done (0, or a resumed run's next) to the last of --total-timesteps.
        Between two steps: progress on the console, a checkpoint every --checkpoint-freq, and the end of the loop on a
        divergence or a stop signal (after a checkpoint). After the last: a final checkpoint, status completed.
        During a step, summary["steps"] counts it as done (what its logs and evaluation are written at)."""
        args, every, last = self.args, self.every, self.args.total_timesteps // self.every
        if self.summary["status"] != "running":  # the repeated evaluation of a resumed run diverged
            return
        for step in range(self.summary["steps"] // every, last):
            if self.update_start is None and step * every >= args.learning_starts:
                self.update_start = time.time()  # update SPS counts neither the warm-up nor evaluations
                self.progress.restart(step * every)
                self.progress.warmup_until = None
                self.progress.write(
                    f"updates start now: {self.unit} {step * every}; {self.unit}s/s and the ETA count from here"
                )
            self.summary["steps"], self.in_step = (step + 1) * every, True
            yield step
            self.in_step = False
            if self.summary["status"] != "running":  # diverged
                return
            steps = self.summary["steps"]
            self.progress.step(steps)
            stopping = self.stop.received  # read once: a signal arriving now is handled after the next step
            if stopping or (args.checkpoint_freq and steps % args.checkpoint_freq < every and step < last - 1):
                path = self.checkpoint()
            if stopping:
                self.summary["status"] = "interrupted"
                print(f"{stopping}: wrote {path}; continue with --resume {self.dir}", file=sys.stderr, flush=True)
                return
        if args.checkpoint_freq or self.eval_pending:
            self.checkpoint()  # so that a longer --total-timesteps (or the repeated evaluation) can continue the run
        if self.summary["status"] == "running":
            self.summary["status"] = "interrupted" if self.eval_pending else "completed"

    def log_episode(self, step: int, episodic_return: float, length: int) -> None:
        self.writer.add_scalar("charts/episodic_return", episodic_return, step)
        self.writer.add_scalar("charts/episodic_length", length, step)
        self.progress.last_return = float(episodic_return)

    def count_update(self) -> int:
        """One more update (summary.json's count, and update SPS); the count so far."""
        self.summary["updates"] += 1
        return self.summary["updates"]

    def log_metrics(self, step: int, extra: dict | None = None) -> None:
        """Write the latest losses and diagnostics, self.metrics (which main updates and checkpoints save), and `extra`
        (device tensors: this is the loop's only host sync) and charts/SPS at `step`. A value that is not finite ends
        the run as diverged after this step."""
        values = {k: float(v) for k, v in (self.metrics | (extra or {})).items()}
        for k, v in values.items():
            self.writer.add_scalar(k, v, step)
        self.writer.add_scalar("charts/SPS", int(self.summary["steps"] / (time.time() - self.start_time)), step)
        if not all(math.isfinite(v) for v in values.values()):
            self.diverged(self.summary["steps"], "a loss or Q value")

    def evaluation_due(self) -> bool:
        """In the loop: whether this step ends an --eval-freq interval or the run. Before it: whether a resumed run
        repeats an evaluation that a stop signal cut short. When it is due, the evaluation's clock starts."""
        steps, last = self.summary["steps"], self.args.total_timesteps // self.every * self.every
        if self.in_step:
            due = steps % self.args.eval_freq < self.every or steps == last
        else:
            due = self.eval_pending
        due = due and self.summary["status"] == "running"
        if due:
            self.eval_start = time.time()
        return due

    def log_evaluation(self, result: dict[str, float]) -> None:
        """Log an evaluation at the step just done, unless a stop signal cut it short: then nothing is logged and a
        resumed run repeats it. A return that is not finite ends the run as diverged."""
        self.eval_time += (time.time() - self.eval_start) if self.update_start else 0.0
        self.eval_pending = bool(self.stop.received)
        if self.eval_pending:
            return
        steps = self.summary["steps"]
        for k, v in result.items():
            self.writer.add_scalar(k, v, steps - self.every)
        ret = result["eval/episodic_return"]
        if not math.isfinite(ret):
            self.diverged(steps, "the evaluation return")
            return
        self.summary["final_eval_return"] = ret
        self.summary["best_eval_return"] = max(ret, self.summary["best_eval_return"] or -math.inf)
        sps = int(steps / (time.time() - self.start_time))
        self.progress.write(f"{self.unit} {steps}/{self.args.total_timesteps}  eval return {ret:.1f}  SPS {sps}")

    def diverged(self, steps: int, what: str) -> None:
        self.summary["steps"], self.summary["status"] = steps, "diverged"
        print(f"diverged at step {steps}: {what} is not finite", file=sys.stderr)

    def checkpoint(self) -> str:
        saved = {k: v for k, v in self.saved.items() if k != "buffer" or self.args.checkpoint_buffer}
        clock = clock_state(self.start_time, self.update_start, self.eval_time)
        loop = {
            "summary": self.summary,
            "metrics": self.metrics,
            "clock": clock,
            "eval_due": self.eval_pending,
        } | self.counters
        return save_checkpoint(self.dir, self.summary["steps"], self.args, saved, self.generators, loop)

    def __exit__(self, kind, error, traceback) -> bool:
        """Write summary.json and close TensorBoard however the loop ended. A second Ctrl-C (KeyboardInterrupt) ends
        the run here, as interrupted."""
        self.stop.restore()
        if kind is KeyboardInterrupt:
            self.summary["status"] = "interrupted"
            self.summary["steps"] -= self.every if self.in_step else 0  # the step under way is not done
        now = time.time()
        self.summary["wall_time_s"] = now - self.start_time
        update_time = now - self.update_start - self.eval_time if self.update_start else 0.0
        self.summary["update_sps"] = self.summary["updates"] / update_time if update_time > 0 else None
        with open(os.path.join(self.dir, "summary.json"), "w") as f:
            json.dump(self.summary, f, indent=2)
        self.writer.close()
        self.summary["run_dir"] = self.dir
        return kind is KeyboardInterrupt


# ---- end of pasted block: run ----


if __name__ == "__main__":
    cli_args = tyro.cli(Args)
    try:
        result = main(cli_args)
    except ConfigError as e:
        sys.exit(f"error: {e}")
    sys.exit({"completed": 0, "diverged": 3, "interrupted": 130}[result["status"]])
