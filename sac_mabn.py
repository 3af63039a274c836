# Docs and the paper's recipes: README.md. SAC with Mode-Aware Batch Normalization (MA-BN).
"""SAC (Haarnoja et al., 2018) with Batch Normalization whose train/eval mode is chosen per update step.

The five steps of one update (Wang et al., "An Investigation of Batch Normalization in Off-Policy
Actor-Critic Algorithms", ICLR 2026), in the order they run:
    critic update: Actor-II  actor samples a_{t+1} ~ pi(s_{t+1})          --actor-modes  [1]
                   Critic-III target twin critics on (s_{t+1}, a_{t+1})   --critic-modes [2]
                   Critic-II  twin critics on the buffer's (s_t, a_t)      --critic-modes [1]
    actor update:  Actor-I   actor samples a'_t ~ pi(s_t)                 --actor-modes  [0]
                   Critic-I  min of the twin critics on (s_t, a'_t)       --critic-modes [0]
MA-BN is actor TT, critic ETT. Acting and evaluation always run every network in E mode.

--crossq-style runs the paper's own SAC (the authors' SBX SAC, their default crossq_style): no target critic, so
Critic-III runs on the online twin critics, and when Critic-II and Critic-III are both T they are one joint pass over
[(s_t, a_t); (s_{t+1}, a_{t+1})], normalized with the statistics of both halves. README.md, "The paper's SAC runs",
gives the command with every value of the authors' runs.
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

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import tyro
from torch.utils.tensorboard import SummaryWriter

ActorModes = Literal["TT", "TE", "ET", "EE"]
CriticModes = Literal["TTT", "TTE", "TET", "TEE", "ETT", "ETE", "EET", "EEE"]
NormKind = Literal["none", "bn", "brn", "ln"]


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
    cudagraphs: bool = False
    """with --compile on CUDA: record each whole update step, optimizer step included, as a CUDA graph and replay it"""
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

    env_id: str = "Humanoid-v4"
    """the gymnasium id of a continuous-action (Box) environment"""
    total_timesteps: int = 1_000_000
    """environment steps of the whole run"""
    buffer_size: int = 1_000_000
    """replay buffer capacity (transitions)"""
    gamma: float = 0.99
    """discount factor"""
    tau: float = 0.005
    """target network Polyak coefficient"""
    batch_size: int = 256
    """batch size of the updates"""
    learning_starts: int = 5000
    """steps of uniform random actions before the first update"""
    policy_lr: float = 3e-4
    """learning rate of the actor"""
    q_lr: float = 1e-3
    """learning rate of the critics"""
    optimizer: Literal["adam", "sgd"] = "adam"
    """optimizer of actor and critics (the paper's SGD study is plain SGD); alpha always uses Adam"""
    adam_beta1: float = 0.9
    """Adam's beta1 for actor and critics (the temperature's Adam keeps 0.9)"""
    policy_frequency: int = 2
    """the actor is updated this many times every this many steps (delayed, as in CleanRL)"""
    target_network_frequency: int = 1
    """steps between target network updates"""
    alpha: float = 0.2
    """entropy coefficient when fixed (--no-autotune); --autotune starts from alpha = 1, as CleanRL, and refuses it"""
    autotune: bool = True
    """tune the entropy coefficient towards a target entropy of -|A|"""
    actor_hidden: tuple[int, ...] = (256, 256)
    """hidden layer widths of the actor"""
    critic_hidden: tuple[int, ...] = (256, 256)
    """hidden layer widths of each critic"""
    log_std_bounds: tuple[float, float] = (-5.0, 2.0)
    """the actor's log-std range"""
    log_std_clip: bool = False
    """clip the log-std to --log-std-bounds instead of squashing it into them with a tanh"""
    log_prob: Literal["cleanrl", "sbx"] = "cleanrl"
    """log pi of the action scaled to the env's bounds, tanh correction log(scale (1 - y^2) + 1e-6) (cleanrl); or
    of the tanh output in [-1, 1] with the exact correction (sbx); it sets the entropy the temperature tunes"""
    crossq_style: bool = False
    """no target critic: Critic-III on the online critics, one joint pass with Critic-II when both are T (then
    --tau, --target-network-frequency and --target-norm-stats would do nothing, and are refused)"""

    actor_modes: ActorModes = "TT"
    """BN modes of Actor-I and Actor-II (T = batch statistics, E = running statistics)"""
    critic_modes: CriticModes = "ETT"
    """BN modes of Critic-I, Critic-II and Critic-III"""
    actor_norm: NormKind = "bn"
    """norm layers of the actor; none is the paper's Origin"""
    critic_norm: NormKind = "bn"
    """norm layers of the critics; none is the paper's Origin"""
    norm_position: Literal["after-linear", "before-linear"] = "after-linear"
    """Linear -> Norm -> ReLU (the paper's), or Norm -> Linear -> ReLU with the input normalized too"""
    bn_momentum: float | None = None
    """running-statistics momentum (PyTorch convention); default 0.1 for bn, 0.01 for brn"""
    bn_eps: float | None = None
    """norm epsilon; default 1e-5 for bn, 1e-3 for brn"""
    brn_warmup_steps: int = 100_000
    """training forwards of each BatchRenorm layer that behave as plain BN"""
    brn_rmax: float = 3.0
    """BatchRenorm's clip of r"""
    brn_dmax: float = 5.0
    """BatchRenorm's clip of d"""
    critic_i_mix_ratio: int = 0
    """the paper's buffer_x, ratio 1:x ("augmented the mini-batch with additional state-action pairs" from the
    buffer, x actor samples per buffer sample): Critic-I's batch_size policy rows (s, a') get batch_size // x
    buffer rows (s, a) added, none replaced, that only shape its batch statistics (no gradient, not in the loss);
    0 = off; needs Critic-I in T mode"""
    target_norm_stats: Literal["frozen", "soft", "copy"] = "soft"
    """running statistics of the target critics: never synced (BN-0), Polyak-averaged (BN-soft),
    or copied from the online critics (BN-critic); parameters are always Polyak-averaged"""

    eval_freq: int = 10_000
    """environment steps between deterministic evaluations (and at the end)"""
    eval_episodes: int = 10
    """episodes per evaluation"""
    log_freq: int = 100
    """steps between logged losses, which is also when divergence is checked"""
    checkpoint_freq: int = 100_000
    """environment steps between checkpoints in `<run dir>/checkpoints` (the two newest are kept, and one at the end);
    0 = off. SIGTERM or Ctrl-C finishes the step, writes a checkpoint and exits with status 130"""
    checkpoint_buffer: bool = True
    """save the replay buffer's filled part in checkpoints (without it, a resumed run refills the buffer first)"""
    resume: str | None = None
    """continue a run in its run directory, from a checkpoint file or the directory's newest one (the environment
    restarts from a reset); flags left out take the run's values, and a changed flag that shapes the run is refused"""


def env_generators(env: gym.Env, eval_env: gym.Env) -> dict[str, np.random.Generator]:
    """The numpy Generators of the environments, which a checkpoint saves besides the global RNGs."""
    return {
        "env": env.unwrapped.np_random,
        "action_space": env.action_space.np_random,
        "eval_env": eval_env.unwrapped.np_random,
    }


def make_env(env_id: str, seed: int, video_dir: str | None = None, video_every: int = 1) -> gym.Env:
    env = gym.make(env_id, render_mode="rgb_array" if video_dir else None)
    env.reset(seed=seed)  # seeded before RecordVideo counts episodes, so its episode 0 is a real one
    if video_dir:
        env = gym.wrappers.RecordVideo(env, video_dir, episode_trigger=lambda ep: ep % video_every == 0)
    env = gym.wrappers.RecordEpisodeStatistics(env)
    env.action_space.seed(seed)
    return env


def env_note(args: Args) -> str:
    """The startup line's word on the env's version: the MuJoCo tasks are the v4 ones because the paper ran those
    (README), though gymnasium calls v4 out of date (a warning that show_warnings_once leaves out)."""
    spec = gym.spec(args.env_id)
    if spec.version == 4 and str(spec.entry_point).startswith("gymnasium.envs.mujoco"):
        return (
            f"{args.env_id}: MuJoCo v4, the version the paper ran "
            "(gymnasium's warning that v4 is out of date is not shown)"
        )
    return ""


class Actor(nn.Module):
    """Tanh-squashed Gaussian policy, scaled to the action bounds. By default CleanRL's: log-std tanh-squashed into
    [-5, 2], log pi of the scaled action. The authors' SBX actor clips the log-std to [-20, 2] and takes log pi of the
    tanh output in [-1, 1] (--log-std-bounds -20 2 --log-std-clip --log-prob sbx)."""

    def __init__(
        self,
        env: gym.Env,
        hidden: tuple[int, ...],
        norm: "NormConfig",
        log_std_bounds: tuple[float, float] = (-5.0, 2.0),
        log_std_clip: bool = False,
        log_prob: str = "cleanrl",
    ):
        super().__init__()
        obs_dim, act_dim = math.prod(env.observation_space.shape), math.prod(env.action_space.shape)
        self.net = MLP(obs_dim, hidden, 2 * act_dim, norm)
        high, low = torch.as_tensor(env.action_space.high), torch.as_tensor(env.action_space.low)
        self.register_buffer("action_scale", ((high - low) / 2).to(torch.get_default_dtype()), persistent=False)
        self.register_buffer("action_bias", ((high + low) / 2).to(torch.get_default_dtype()), persistent=False)
        self.log_std_bounds, self.log_std_clip, self.unit_log_prob = log_std_bounds, log_std_clip, log_prob == "sbx"

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.net(obs)[0].chunk(2, dim=-1)
        low, high = self.log_std_bounds
        if self.log_std_clip:
            return mean, log_std.clamp(low, high)
        return mean, low + 0.5 * (high - low) * (torch.tanh(log_std) + 1)

    def sample(self, obs: torch.Tensor, generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """A reparameterized action and its log-probability (with the tanh correction); the noise from `generator`
        when given (the Q-bias estimate's own), else from torch's global RNG (training and acting)."""
        mean, log_std = self(obs)
        if generator is None:
            noise = torch.randn_like(mean)
        else:
            noise = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
        u = mean + log_std.exp() * noise
        y = torch.tanh(u)
        log_prob = -0.5 * noise.square() - log_std - 0.5 * math.log(2 * math.pi)
        if self.unit_log_prob:  # log(1 - tanh(u)^2), written so that it stays finite where tanh saturates
            log_prob = log_prob - 2 * (math.log(2) - u - nn.functional.softplus(-2 * u))
        else:
            log_prob = log_prob - torch.log(self.action_scale * (1 - y.square()) + 1e-6)
        return y * self.action_scale + self.action_bias, log_prob.sum(-1)

    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self(obs)[0]) * self.action_scale + self.action_bias


class TwinCritic(nn.Module):
    """Q1 and Q2 as one ensemble of two MLPs: (s, a) -> [2, B]."""

    def __init__(self, env: gym.Env, hidden: tuple[int, ...], norm: "NormConfig"):
        super().__init__()
        in_dim = math.prod(env.observation_space.shape) + math.prod(env.action_space.shape)
        self.net = MLP(in_dim, hidden, 1, norm, members=2)
        self.critic_i_batch: torch.Tensor | None = None  # the last Critic-I pass's input (s, a), for the Q bias

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([obs, actions], dim=1))[..., 0]

    def critic_i_q(self, obs: torch.Tensor, actions: torch.Tensor, letter: str) -> torch.Tensor:
        """Q_k(s, a) of both critics [2, B] as Critic-I computes them, moving no running statistic: in E
        with the running statistics, in T with the batch statistics of the last Critic-I batch (the Q the
        actor was trained on)."""
        x = torch.cat([obs, actions], dim=1)
        if letter == "T":
            return self.net.with_batch_stats(x, self.critic_i_batch)[..., 0]
        set_mode(self, "E")
        return self.net(x)[..., 0]


class Batch(NamedTuple):
    obs: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    next_obs: torch.Tensor
    terminations: torch.Tensor


class ReplayBuffer:
    """A ring buffer of transitions on the training device; sampling never leaves the device."""

    def __init__(self, size: int, obs_dim: int, act_dim: int, device: torch.device):
        self.size, self.pos, self.full, self.device = size, 0, False, device
        self.obs = torch.empty(size, obs_dim, device=device)
        self.next_obs = torch.empty(size, obs_dim, device=device)
        self.actions = torch.empty(size, act_dim, device=device)
        self.rewards = torch.empty(size, device=device)
        self.terminations = torch.empty(size, device=device)

    def __len__(self) -> int:
        return self.size if self.full else self.pos

    def add(self, obs: np.ndarray, action: np.ndarray, reward: float, next_obs: np.ndarray, terminated: bool) -> None:
        i = self.pos
        self.obs[i] = torch.as_tensor(obs.ravel())
        self.next_obs[i] = torch.as_tensor(next_obs.ravel())
        self.actions[i] = torch.as_tensor(action.ravel())
        self.rewards[i] = float(reward)
        self.terminations[i] = float(terminated)
        self.pos = (i + 1) % self.size
        self.full = self.full or self.pos == 0

    def state_dict(self) -> dict:
        """The filled part only."""
        fields = ("obs", "next_obs", "actions", "rewards", "terminations")
        return {"pos": self.pos, "full": self.full} | {k: filled_part(getattr(self, k), len(self)) for k in fields}

    def load_state_dict(self, state: dict) -> None:
        self.pos, self.full = state["pos"], state["full"]
        for k in ("obs", "next_obs", "actions", "rewards", "terminations"):
            getattr(self, k)[: len(state[k])] = state[k]

    def sample(self, n: int) -> Batch:
        idx = torch.randint(len(self), (n,), device=self.device)
        return Batch(self.obs[idx], self.actions[idx], self.rewards[idx], self.next_obs[idx], self.terminations[idx])


def make_optimizer(params, args: Args, lr: float) -> torch.optim.Optimizer:
    if args.optimizer == "sgd":
        return torch.optim.SGD(params, lr=lr, foreach=True)
    # a step recorded in a CUDA graph (--cudagraphs) keeps its step counts on the device: capturable
    capturable = args.cudagraphs and torch.cuda.is_available()
    return torch.optim.Adam(params, lr=lr, betas=(args.adam_beta1, 0.999), fused=True, capturable=capturable)


def norm_config(args: Args, kind: NormKind) -> "NormConfig":
    return NormConfig(
        kind, args.norm_position, args.bn_momentum, args.bn_eps, args.brn_warmup_steps, args.brn_rmax, args.brn_dmax
    )


class Nets(NamedTuple):
    actor: Actor
    qf: TwinCritic  # the twin critics Q1, Q2
    qf_target: TwinCritic | None  # None under --crossq-style: Critic-III runs on qf


class Temperature(NamedTuple):
    log_alpha: torch.Tensor  # what the temperature loss trains
    alpha: torch.Tensor  # exp(log_alpha), a device tensor refreshed after each temperature step
    target_entropy: float


class Optimizers(NamedTuple):
    actor: torch.optim.Optimizer
    qf: torch.optim.Optimizer
    alpha: torch.optim.Optimizer | None  # None without --autotune


def critic_gradients(data: Batch, nets: Nets, alpha: torch.Tensor, args: Args) -> dict[str, torch.Tensor]:
    """The critic update's passes (Actor-II, Critic-III, Critic-II), its loss and the loss's gradients."""
    actor, qf, qf_target = nets
    with torch.no_grad():
        # Actor-II: the current policy's next action
        set_mode(actor, args.actor_modes[1], "Actor-II")
        next_actions, next_log_pi = actor.sample(data.next_obs)
    if qf_target is None and args.critic_modes[1:] == "TT":
        # Critic-II and Critic-III as one T pass over [(s_t, a_t); (s_{t+1}, a_{t+1})] (CrossQ's joint pass): both
        # halves are normalized with the statistics of the whole batch, and the running statistics move once
        set_mode(qf, "T", "Critic-II+III")
        q_both = qf(torch.cat([data.obs, data.next_obs]), torch.cat([data.actions, next_actions]))
        q, q_next = q_both[:, : len(data.obs)], q_both[:, len(data.obs) :].detach()
    else:
        with torch.no_grad():
            # Critic-III: the target critics (the online ones under --crossq-style) on (s_{t+1}, a_{t+1})
            critic_iii = qf if qf_target is None else qf_target
            set_mode(critic_iii, args.critic_modes[2], "Critic-III")
            q_next = critic_iii(data.next_obs, next_actions)
        # Critic-II: both critics regress on the buffer's (s_t, a_t)
        set_mode(qf, args.critic_modes[1], "Critic-II")
        q = qf(data.obs, data.actions)
    # soft target y = r + gamma * (1 - done) * (min_k Q_k(s', a') - alpha log pi)
    target = data.rewards + args.gamma * (1 - data.terminations) * (q_next.min(0).values - alpha * next_log_pi)
    qf_loss = (q - target).square().mean(1).sum()
    qf_loss.backward(inputs=list(qf.parameters()))
    # losses/qf_loss is the summed loss that is minimized (CleanRL logs half of it), qf_values the mean over
    # both critics
    return {"losses/qf_loss": qf_loss.detach(), "losses/qf_values": q.detach().mean()}


def actor_gradients(
    data: Batch, buffer_x: Batch | None, nets: Nets, temperature: Temperature, args: Args
) -> dict[str, torch.Tensor]:
    """The actor update's passes (Actor-I, Critic-I), the actor and temperature losses and their gradients."""
    actor, qf = nets.actor, nets.qf
    log_alpha, alpha, target_entropy = temperature
    # Actor-I: a'_t ~ pi(s_t), reparameterized
    set_mode(actor, args.actor_modes[0], "Actor-I")
    pi, log_pi = actor.sample(data.obs)
    # Critic-I: min_k Q_k(s_t, a'_t); with buffer_x the batch also holds buffer pairs that only
    # shape the batch statistics. Only the actor's parameters get gradients (backward(inputs=...)),
    # so autograd skips the critic's weight gradients.
    set_mode(qf, args.critic_modes[0], "Critic-I")
    obs, actions = data.obs, pi
    if buffer_x is not None:
        obs, actions = torch.cat([obs, buffer_x.obs]), torch.cat([pi, buffer_x.actions])
    q_pi = qf(obs, actions)[:, : len(pi)].min(0).values
    qf.critic_i_batch = torch.cat([obs, actions.detach()], dim=1)
    actor_loss = (alpha * log_pi - q_pi).mean()
    metrics = {
        "losses/actor_loss": actor_loss.detach(),
        # the paper's a_c: every action Critic-I's batch statistics are computed from (mixed-in rows included)
        "diagnostics/a_mean_diff": torch.linalg.vector_norm(actions.detach().mean(0) - data.actions.mean(0)),
        "diagnostics/a_var_diff": torch.linalg.vector_norm(actions.detach().var(0) - data.actions.var(0)),
    }
    if not args.autotune:
        actor_loss.backward(inputs=list(actor.parameters()))
        return metrics
    # the temperature loss reuses Actor-I's log-probabilities (detached): no second actor pass, which would move
    # the actor's running statistics again (CleanRL draws fresh ones from the updated actor). The two losses share
    # no parameter, so one backward of their sum gives each its own gradients.
    alpha_loss = -(log_alpha.exp() * (log_pi.detach() + target_entropy)).mean()
    (actor_loss + alpha_loss).backward(inputs=[*actor.parameters(), log_alpha])
    return metrics | {"losses/alpha_loss": alpha_loss.detach()}


def update_steps(nets: Nets, optimizers: Optimizers, temperature: Temperature, args: Args, backend: str = "inductor"):
    """The two update steps main calls, update_critic(data) and update_actor(data, buffer_x): each zeroes the
    gradients, computes them and steps its optimizers. The one place where --compile and --cudagraphs act: under
    --compile each step's gradients function is one torch.compile graph, and the optimizers step eagerly around it
    (dynamo cannot trace them without a graph break); under --cudagraphs each whole step is a CUDA graph, recorded on
    its tenth call and replayed after that. backend: torch.compile's (the tests compile with lighter ones)."""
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

    if args.cudagraphs:
        from tensordict.nn import CudaGraphModule

        # recorded once every graph its calls need is compiled (the first calls may compile up to three per step), and
        # after BatchRenorm's warm-up switch, whose recorded branch a replay repeats
        warmup = 10 + (args.brn_warmup_steps if "brn" in (args.actor_norm, args.critic_norm) else 0)
        update_critic, update_actor = (
            CudaGraphModule(update_critic, warmup=warmup),
            CudaGraphModule(update_actor, warmup=warmup),
        )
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
    actor: Actor, env: gym.Env, episodes: int, device: torch.device, stop: "StopSignals | None" = None
) -> dict[str, float]:
    """Deterministic episodes, every network in E mode: their mean return. A stop signal ends the evaluation at the
    next episode's end. (The Q bias is estimate_soft_q_bias's, on episodes of its own.)"""
    set_mode(actor, "E")
    episode_returns = []
    for _ in range(episodes):
        obs, _ = env.reset()
        ret, done = 0.0, False
        while not done:
            action = (
                actor.deterministic(torch.as_tensor(obs, dtype=torch.get_default_dtype(), device=device)[None])[0]
                .cpu()
                .numpy()
            )
            obs, reward, terminated, truncated, _ = env.step(action)
            ret += float(reward)
            done = terminated or truncated
        episode_returns.append(ret)
        if stop is not None and stop.received:
            break
    return {"eval/episodic_return": float(np.mean(episode_returns))}


@torch.no_grad()
def estimate_soft_q_bias(
    actor: Actor,
    qf: TwinCritic,
    env: gym.Env,
    alpha: float,
    step: int,
    args: Args,
    device: torch.device,
    stop: "StopSignals | None" = None,
) -> dict[str, float]:
    """REDQ's Q bias of the soft critic at an evaluation, with the authors' returns (soft_returns' same_step: r_t paired
    with a_t's own bonus, as their port; REDQ's G_t holds a_{t+1}'s on): stochastic episodes on an env
    of its own, the actor in E as in acting, until SOFT_Q_BIAS_STATES states; the bonus -alpha log pi with the current
    alpha (as theirs); Q the mean over both critics (REDQ's) as Critic-I computes it (E: running statistics; T: the last
    Critic-I batch's; the authors' callback always runs the critic in eval mode). The env steps each action in its
    own units, where the authors' callback steps the raw tanh sample in [-1, 1] (README). The env's reset and the
    actions' noise are seeded from (--seed, step): the estimate draws no training random number, and a resumed run
    (which repeats a cut evaluation) gets the same numbers without a checkpoint holding its RNGs. {} while Critic-I is
    T and has not run yet, or after a stop signal, which also ends it at the next episode's end (the evaluation is
    then discarded)."""
    if (args.critic_modes[0] == "T" and qf.critic_i_batch is None) or (stop is not None and stop.received):
        return {}
    env_seed, noise_seed = (int(s) for s in np.random.SeedSequence([args.seed, step]).generate_state(2))
    generator = torch.Generator(device).manual_seed(noise_seed)
    set_mode(actor, "E")
    all_obs, all_actions, all_g, n = [], [], [], 0
    while n < SOFT_Q_BIAS_STATES:
        obs, _ = env.reset(seed=env_seed if n == 0 else None)
        rewards, log_pis, done = [], [], False
        while not done:
            action, log_pi = actor.sample(
                torch.as_tensor(obs, dtype=torch.get_default_dtype(), device=device)[None], generator
            )
            if len(rewards) < SOFT_Q_BIAS_CUTOFF:
                all_obs.append(obs.ravel())
                all_actions.append(action[0])
            obs, reward, terminated, truncated, _ = env.step(action[0].cpu().numpy())
            rewards.append(float(reward))
            log_pis.append(log_pi)
            done = terminated or truncated
        bonuses = (-alpha * torch.cat(log_pis)).cpu().numpy()
        all_g.append(soft_returns(rewards, bonuses, args.gamma, same_step=True)[:SOFT_Q_BIAS_CUTOFF])
        n += len(all_g[-1])
        if stop is not None and stop.received:
            return {}
    obs = torch.as_tensor(np.asarray(all_obs), dtype=torch.get_default_dtype(), device=device)
    q = qf.critic_i_q(obs, torch.stack(all_actions), args.critic_modes[0]).mean(0)
    return soft_q_bias(q.cpu().numpy(), np.concatenate(all_g))


def main(args: Args) -> dict:
    """Train; return the run's summary (also written to `<run dir>/summary.json`)."""
    run = Run(args, check_args, inert_flags, package_versions, env_note)  # the run block: --resume, checks, seeding
    args, device = run.args, run.device  # under --resume the resumed run's flags

    env = make_env(args.env_id, args.seed)
    # the evaluation env is seeded seed + 10_000, apart from training's (README, "Kept as the archived runs had it")
    eval_env = make_env(args.env_id, args.seed + 10_000, run.video_dir, args.eval_episodes)
    bias_env = make_env(args.env_id, args.seed + 20_000)  # the Q-bias estimate's episodes (reseeded at each evaluation)

    actor_norm, critic_norm = norm_config(args, args.actor_norm), norm_config(args, args.critic_norm)
    actor = Actor(env, args.actor_hidden, actor_norm, args.log_std_bounds, args.log_std_clip, args.log_prob).to(device)
    qf = TwinCritic(env, args.critic_hidden, critic_norm).to(device)
    qf_target = None if args.crossq_style else copy.deepcopy(qf).requires_grad_(False)
    nets = Nets(actor, qf, qf_target)
    # CleanRL's tuned temperature starts at log alpha = 0 (alpha = 1); --alpha is the fixed value without --autotune
    log_alpha = torch.tensor(0.0 if args.autotune else math.log(args.alpha), device=device, requires_grad=True)
    obs_dim, act_dim = math.prod(env.observation_space.shape), math.prod(env.action_space.shape)
    temperature = Temperature(log_alpha, log_alpha.detach().exp(), target_entropy=-float(act_dim))
    capturable = args.cudagraphs and torch.cuda.is_available()  # see make_optimizer
    optimizers = Optimizers(
        actor=make_optimizer(actor.parameters(), args, args.policy_lr),
        qf=make_optimizer(qf.parameters(), args, args.q_lr),
        alpha=torch.optim.Adam([log_alpha], lr=args.q_lr, capturable=capturable) if args.autotune else None,
    )
    rb = ReplayBuffer(args.buffer_size, obs_dim, act_dim, device)
    update_critic, update_actor = update_steps(nets, optimizers, temperature, args)  # eager, --compile or --cudagraphs

    # what a checkpoint holds
    saved = {"actor": actor, "qf": qf, "q_optimizer": optimizers.qf, "actor_optimizer": optimizers.actor}
    saved |= {"qf_target": qf_target} if qf_target is not None else {}
    saved |= {"log_alpha": log_alpha, "alpha": temperature.alpha}
    saved |= {"alpha_optimizer": optimizers.alpha} if args.autotune else {}
    saved |= {"buffer": rb}
    run.resume(saved, env_generators(env, eval_env))  # under --resume: all of it as the checkpoint saved it
    # a resumed env's RNG goes on as saved; its episode restarts
    obs, _ = env.reset(seed=None if run.resumed else args.seed)

    def evaluation() -> dict[str, float]:
        result = evaluate(actor, eval_env, args.eval_episodes, device, run.stop)
        alpha = temperature.alpha.item()
        return result | estimate_soft_q_bias(actor, qf, bias_env, alpha, run.summary["steps"], args, device, run.stop)

    with run.start(saved, env_generators(env, eval_env)):
        if run.evaluation_due():  # a resumed run first repeats an evaluation that a stop signal cut short
            run.log_evaluation(evaluation())
        for global_step in run.steps():
            # ALGO LOGIC: acting (acting never updates running statistics)
            if global_step < args.learning_starts:
                action = env.action_space.sample()
            else:
                set_mode(actor, "E")
                with torch.no_grad():
                    action, _ = actor.sample(torch.as_tensor(obs, dtype=torch.get_default_dtype(), device=device)[None])
                action = action[0].cpu().numpy()

            next_obs, reward, terminated, truncated, info = env.step(action)
            if "episode" in info:
                run.log_episode(global_step, info["episode"]["r"], info["episode"]["l"])
            # a truncated step stores its real next observation and bootstraps through it
            rb.add(obs, action, reward, next_obs, terminated)
            obs = env.reset()[0] if terminated or truncated else next_obs

            # ALGO LOGIC: training (from step learning_starts on; CleanRL's `>` starts one step later)
            if global_step >= args.learning_starts:
                data = rb.sample(args.batch_size)
                run.metrics |= update_critic(data)
                if global_step % args.policy_frequency == 0:
                    for _ in range(args.policy_frequency):
                        buffer_x = (
                            rb.sample(args.batch_size // args.critic_i_mix_ratio) if args.critic_i_mix_ratio else None
                        )
                        run.metrics |= update_actor(data, buffer_x)
                if qf_target is not None and global_step % args.target_network_frequency == 0:
                    update_target(qf, qf_target, args.tau, args.target_norm_stats)
                run.count_update()
                if global_step % args.log_freq == 0 or global_step == args.total_timesteps - 1:
                    run.log_metrics(global_step, {"losses/alpha": temperature.alpha})

            if run.evaluation_due():  # every --eval-freq steps, and after the last
                run.log_evaluation(evaluation())

    if args.save_model:
        model = {"actor": actor.state_dict(), "qf": qf.state_dict(), "log_alpha": log_alpha.detach()}
        torch.save(
            model | ({"qf_target": qf_target.state_dict()} if qf_target is not None else {}),
            os.path.join(run.dir, "model.pt"),
        )
    for e in (env, eval_env, bias_env):
        e.close()
    return run.summary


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
        ("--buffer-size", args.buffer_size),
        ("--eval-freq", args.eval_freq),
        ("--eval-episodes", args.eval_episodes),
        ("--log-freq", args.log_freq),
        ("--policy-frequency", args.policy_frequency),
        ("--target-network-frequency", args.target_network_frequency),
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
        ("--adam-beta1", args.adam_beta1, "[0, 1)"),
        ("--alpha", args.alpha, "(0, inf)"),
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
            args.optimizer == "sgd",
            ("adam_beta1",),
            "--optimizer sgd trains the actor and critics without Adam",
            "use it with --optimizer adam",
        ),
        (
            args.autotune,
            ("alpha",),
            "--autotune starts the entropy coefficient at 1 and tunes it",
            "give --no-autotune for a fixed coefficient",
        ),
        (
            args.crossq_style,
            ("tau", "target_network_frequency", "target_norm_stats"),
            "--crossq-style has no target critic",
            "use these flags without --crossq-style",
        ),
    ):
        given = changed_flags(args, names) if off and args.resume is None else []
        if given:
            raise ConfigError(f"{why}, so {' and '.join(given)} would do nothing: {fix}.")
    low, high = args.log_std_bounds
    if not -math.inf < low < high < math.inf:
        raise ConfigError(f"--log-std-bounds must be two finite numbers, low < high, got {low} {high}.")
    widths = [("--actor-hidden", w) for w in args.actor_hidden] + [("--critic-hidden", w) for w in args.critic_hidden]
    for flag, width in widths:
        if width < 1:
            raise ConfigError(f"{flag} widths must be positive, got {width}.")
    if args.env_id not in gym.registry:
        raise ConfigError(
            f"unknown --env-id {args.env_id!r}; gymnasium.pprint_registry() "
            "lists the valid ids (e.g. Hopper-v4, Humanoid-v4)."
        )
    probe = gym.make(args.env_id)
    space = probe.action_space
    probe.close()
    if not isinstance(space, gym.spaces.Box):
        raise ConfigError(
            f"{args.env_id} has a {type(space).__name__} action space; this script needs continuous (Box) actions (for "
            "discrete actions, sdsac_mabn.py trains on Atari games: --env-id ALE/<Game>-v5)."
        )
    if args.cudagraphs and not args.compile:
        raise ConfigError("--cudagraphs replays the compiled update steps: give --compile too.")
    if args.cudagraphs and not (args.cuda and torch.cuda.is_available()):
        raise ConfigError(
            "--cudagraphs records CUDA graphs and needs a CUDA device (none is available, or --no-cuda was given)."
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
    return {name: version(name) for name in ("torch", "gymnasium", "mujoco", "numpy", "tyro", "tensorboard")}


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
