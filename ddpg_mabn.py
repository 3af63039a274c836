# Docs and the paper's recipes: README.md. DDPG with Mode-Aware Batch Normalization (MA-BN).
"""DDPG (Lillicrap et al., 2016) with Batch Normalization whose train/eval mode is chosen per update step.

The five steps of one update (Wang et al., "An Investigation of Batch Normalization in Off-Policy
Actor-Critic Algorithms", ICLR 2026), in the order they run:
    critic update: Actor-II  target actor a_{t+1} = mu'(s_{t+1})           --actor-modes  [1]
                   Critic-III target critic on (s_{t+1}, a_{t+1})         --critic-modes [2]
                   Critic-II  critic on the buffer's (s_t, a_t)            --critic-modes [1]
    actor update:  Actor-I   actor a'_t = mu(s_t)                        --actor-modes  [0]
                   Critic-I  critic on (s_t, a'_t)                       --critic-modes [0]
MA-BN is actor TT, critic ETT. Acting and evaluation always run every network in E mode.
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

    env_id: str = "Hopper-v4"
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
    learning_starts: int = 25_000
    """steps of uniform random actions before the first update"""
    learning_rate: float = 3e-4
    """learning rate of actor and critic"""
    optimizer: Literal["adam", "sgd"] = "adam"
    """optimizer of actor and critic (the paper's SGD study is plain SGD)"""
    exploration_noise: float = 0.1
    """std of the Gaussian exploration noise, in units of the action scale"""
    target_policy_noise: float = 0.0
    """std of TD3's target policy smoothing noise on Actor-II's action, in units of the action scale; 0 is DDPG. Not
    in the paper: our check of Critic-III in T on a deterministic action (docs/small-scale/README.md)"""
    target_noise_clip: float = 0.5
    """TD3's clip of the target policy smoothing noise, in units of the action scale"""
    policy_frequency: int = 2
    """steps between actor updates (the targets are updated with the actor, as in CleanRL)"""
    actor_hidden: tuple[int, ...] = (256, 256)
    """hidden layer widths of the actor"""
    critic_hidden: tuple[int, ...] = (256, 256)
    """hidden layer widths of the critic"""

    actor_modes: ActorModes = "TT"
    """BN modes of Actor-I and Actor-II (T = batch statistics, E = running statistics)"""
    critic_modes: CriticModes = "ETT"
    """BN modes of Critic-I, Critic-II and Critic-III"""
    actor_norm: NormKind = "bn"
    """norm layers of the actor; none is the paper's Origin"""
    critic_norm: NormKind = "bn"
    """norm layers of the critic; none is the paper's Origin"""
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
    """running statistics of the target actor and critic: never synced (BN-0), Polyak-averaged
    (BN-soft), or copied from the online networks (BN-critic); parameters are always Polyak-averaged"""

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
    """Deterministic policy mu(s), tanh-squashed to the action bounds."""

    def __init__(self, env: gym.Env, hidden: tuple[int, ...], norm: "NormConfig"):
        super().__init__()
        obs_dim, act_dim = math.prod(env.observation_space.shape), math.prod(env.action_space.shape)
        self.net = MLP(obs_dim, hidden, act_dim, norm)
        high, low = torch.as_tensor(env.action_space.high), torch.as_tensor(env.action_space.low)
        self.register_buffer("action_scale", ((high - low) / 2).to(torch.get_default_dtype()), persistent=False)
        self.register_buffer("action_bias", ((high + low) / 2).to(torch.get_default_dtype()), persistent=False)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(obs)[0]) * self.action_scale + self.action_bias


class Critic(nn.Module):
    """Q(s, a) -> [B]."""

    def __init__(self, env: gym.Env, hidden: tuple[int, ...], norm: "NormConfig"):
        super().__init__()
        in_dim = math.prod(env.observation_space.shape) + math.prod(env.action_space.shape)
        self.net = MLP(in_dim, hidden, 1, norm)
        self.critic_i_batch: torch.Tensor | None = None  # the last Critic-I pass's input (s, a), for the Q bias

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([obs, actions], dim=1))[0, :, 0]

    def critic_i_q(self, obs: torch.Tensor, actions: torch.Tensor, letter: str) -> torch.Tensor:
        """Q(s, a) as Critic-I computes it, moving no running statistic: in E with the running statistics, in T
        with the batch statistics of the last Critic-I batch (the Q the actor was trained on)."""
        x = torch.cat([obs, actions], dim=1)
        if letter == "T":
            return self.net.with_batch_stats(x, self.critic_i_batch)[0, :, 0]
        set_mode(self, "E")
        return self.net(x)[0, :, 0]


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
    return torch.optim.Adam(params, lr=lr, fused=True, capturable=args.cudagraphs and torch.cuda.is_available())


def norm_config(args: Args, kind: NormKind) -> "NormConfig":
    return NormConfig(
        kind, args.norm_position, args.bn_momentum, args.bn_eps, args.brn_warmup_steps, args.brn_rmax, args.brn_dmax
    )


class Nets(NamedTuple):
    actor: Actor
    actor_target: Actor  # Actor-II's network
    qf: Critic
    qf_target: Critic  # Critic-III's network


class Optimizers(NamedTuple):
    actor: torch.optim.Optimizer
    qf: torch.optim.Optimizer


def smoothed(actions: torch.Tensor, actor: Actor, args: Args) -> torch.Tensor:
    """TD3's target policy smoothing (Fujimoto et al., 2018, eq. 14): clipped Gaussian noise on the target action, kept
    in the action bounds. DDPG has none: its Critic-III batch (s', mu'(s')) then lies on the graph of mu', and BN in T
    normalizes it with that degenerate batch's statistics (docs/small-scale/README.md, LQR)."""
    noise = (torch.randn_like(actions) * args.target_policy_noise).clamp(
        -args.target_noise_clip, args.target_noise_clip
    )
    low, high = actor.action_bias - actor.action_scale, actor.action_bias + actor.action_scale
    return torch.maximum(torch.minimum(actions + noise * actor.action_scale, high), low)


def critic_gradients(data: Batch, nets: Nets, args: Args) -> dict[str, torch.Tensor]:
    """The critic update's passes (Actor-II, Critic-III, Critic-II), its loss and the loss's gradients."""
    qf, qf_target = nets.qf, nets.qf_target
    with torch.no_grad():
        # Actor-II: the target actor's next action
        set_mode(nets.actor_target, args.actor_modes[1], "Actor-II")
        next_actions = nets.actor_target(data.next_obs)
        if args.target_policy_noise > 0:
            next_actions = smoothed(next_actions, nets.actor_target, args)
        # Critic-III: y = r + gamma * (1 - done) * Q_target(s', mu'(s'))
        set_mode(qf_target, args.critic_modes[2], "Critic-III")
        target = data.rewards + args.gamma * (1 - data.terminations) * qf_target(data.next_obs, next_actions)
    # Critic-II: regress on the buffer's (s_t, a_t)
    set_mode(qf, args.critic_modes[1], "Critic-II")
    q = qf(data.obs, data.actions)
    qf_loss = (q - target).square().mean()
    qf_loss.backward(inputs=list(qf.parameters()))
    return {"losses/qf_loss": qf_loss.detach(), "losses/qf_values": q.detach().mean()}


def actor_gradients(data: Batch, buffer_x: Batch | None, nets: Nets, args: Args) -> dict[str, torch.Tensor]:
    """The actor update's passes (Actor-I, Critic-I), its loss and the loss's gradients."""
    actor, qf = nets.actor, nets.qf
    # Actor-I: a'_t = mu(s_t)
    set_mode(actor, args.actor_modes[0], "Actor-I")
    pi = actor(data.obs)
    # Critic-I: Q(s_t, a'_t); with buffer_x the batch also holds buffer pairs that only shape the
    # batch statistics. Only the actor's parameters get gradients (backward(inputs=...)), so
    # autograd skips the critic's weight gradients.
    set_mode(qf, args.critic_modes[0], "Critic-I")
    obs, actions = data.obs, pi
    if buffer_x is not None:
        obs, actions = torch.cat([obs, buffer_x.obs]), torch.cat([pi, buffer_x.actions])
    actor_loss = -qf(obs, actions)[: len(pi)].mean()
    qf.critic_i_batch = torch.cat([obs, actions.detach()], dim=1)
    actor_loss.backward(inputs=list(actor.parameters()))
    return {
        "losses/actor_loss": actor_loss.detach(),
        # the paper's a_c: every action Critic-I's batch statistics are computed from (mixed-in rows included)
        "diagnostics/a_mean_diff": torch.linalg.vector_norm(actions.detach().mean(0) - data.actions.mean(0)),
        "diagnostics/a_var_diff": torch.linalg.vector_norm(actions.detach().var(0) - data.actions.var(0)),
    }


def update_steps(nets: Nets, optimizers: Optimizers, args: Args, backend: str = "inductor"):
    """The two update steps main calls, update_critic(data) and update_actor(data, buffer_x): each zeroes the
    gradients, computes them and steps its optimizer. The one place where --compile and --cudagraphs act: under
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
        metrics = critic_grads(data, nets, args)
        optimizers.qf.step()
        return metrics

    def update_actor(data: Batch, buffer_x: Batch | None) -> dict[str, torch.Tensor]:
        optimizers.actor.zero_grad(set_to_none=True)
        metrics = actor_grads(data, buffer_x, nets, args)
        optimizers.actor.step()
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
    actor: Actor, qf: Critic, env: gym.Env, args: Args, device: torch.device, stop: "StopSignals | None" = None
) -> dict[str, float]:
    """Deterministic episodes (no exploration noise), every network in E mode; then the normalized Q bias over
    their (s, a), with Q as Critic-I computes it. A stop signal ends the evaluation at the next episode's end."""
    set_mode(actor, "E")
    episode_returns, all_obs, all_actions, all_g = [], [], [], []
    for _ in range(args.eval_episodes):
        obs, _ = env.reset()
        rewards, done = [], False
        while not done:
            action = actor(torch.as_tensor(obs, dtype=torch.get_default_dtype(), device=device)[None])[0].cpu().numpy()
            all_obs.append(obs.ravel())
            all_actions.append(action)
            obs, reward, terminated, truncated, _ = env.step(action)
            rewards.append(float(reward))
            done = terminated or truncated
        episode_returns.append(sum(rewards))
        all_g.append(discounted_returns(rewards, args.gamma))
        if stop is not None and stop.received:
            break
    metrics = {"eval/episodic_return": float(np.mean(episode_returns))}
    if args.critic_modes[0] == "E" or qf.critic_i_batch is not None:  # in T, Critic-I must have run once
        obs = torch.as_tensor(np.asarray(all_obs), dtype=torch.get_default_dtype(), device=device)
        actions = torch.as_tensor(np.asarray(all_actions), dtype=torch.get_default_dtype(), device=device)
        metrics |= q_bias(qf.critic_i_q(obs, actions, args.critic_modes[0]).cpu().numpy(), np.concatenate(all_g))
    return metrics


LQR_GRID = 41  # points per axis of the (s, a) grid over [-1, 1]^2 (initial states x the action range)


@torch.no_grad()
def toy_diagnostics(
    env: gym.Env, actor: Actor, qf: Critic, args: Args, device: torch.device, run_dir: str, step: int
) -> dict[str, float]:
    """Maze-v0: the training episodes' coverage. LQR-v0: the critic against Q* = lqr_q_star on the grid,
    as ||Q - Q*||_2 / ||Q*||_2 with Q in Critic-I's mode, and the learned gain (least-squares slope of
    the E-mode action over the grid's states) against -K, as |k - (-K)| / K; the landscapes of both
    modes go to lqr_landscape_<step>.npz. No running statistic moves."""
    if args.env_id == "Maze-v0":
        return {"diagnostics/coverage": env.unwrapped.coverage()}
    if args.env_id != "LQR-v0" or qf.critic_i_batch is None:  # nothing to draw before the first actor update
        return {}
    axis = np.linspace(-1.0, 1.0, LQR_GRID)
    s, a = np.meshgrid(axis, axis, indexing="ij")  # [s index, a index]
    q_star = lqr_q_star(s, a, args.gamma)
    grid_s = torch.as_tensor(s.reshape(-1, 1), dtype=torch.get_default_dtype(), device=device)
    grid_a = torch.as_tensor(a.reshape(-1, 1), dtype=torch.get_default_dtype(), device=device)
    # The T landscape is the paper's appendix's (Fig. "vis_epoch"): the grid normalized with the batch statistics
    # of the last real Critic-I pass (buffer states, Actor-I's actions, the buffer_x rows), the T-mode estimate
    # that the policy's batch skews and that the actor climbs under Critic-I T; never the grid's own statistics.
    # The E landscape uses the running statistics.
    q_t = qf.critic_i_q(grid_s, grid_a, "T").reshape(s.shape).cpu().numpy()
    q_e = qf.critic_i_q(grid_s, grid_a, "E").reshape(s.shape).cpu().numpy()
    set_mode(actor, "E")
    pi = actor(torch.as_tensor(axis[:, None], dtype=torch.get_default_dtype(), device=device))[:, 0].cpu().numpy()
    gain, K = float(axis @ pi / (axis @ axis)), lqr_solution(args.gamma)["K"]
    grids = {
        "s": s,
        "a": a,
        "q_train": q_t,
        "q_eval": q_e,
        "q_star": q_star,
        "policy_s": axis,
        "policy_a": pi,
        "optimal_a": -K * axis,
    }
    np.savez(os.path.join(run_dir, f"lqr_landscape_{step}.npz"), step=step, **grids)
    q = q_t if args.critic_modes[0] == "T" else q_e
    return {
        "diagnostics/q_star_error": float(np.linalg.norm(q - q_star) / np.linalg.norm(q_star)),
        "diagnostics/policy_gain_error": abs(gain + K) / K,
    }


def main(args: Args) -> dict:
    """Train; return the run's summary (also written to `<run dir>/summary.json`)."""
    run = Run(args, check_args, inert_flags, package_versions, env_note)  # the run block: --resume, checks, seeding
    args, device = run.args, run.device  # under --resume the resumed run's flags

    env = make_env(args.env_id, args.seed)
    # the evaluation env is seeded seed + 10_000, apart from training's (README, "Kept as the archived runs had it")
    eval_env = make_env(args.env_id, args.seed + 10_000, run.video_dir, args.eval_episodes)

    actor = Actor(env, args.actor_hidden, norm_config(args, args.actor_norm)).to(device)
    qf = Critic(env, args.critic_hidden, norm_config(args, args.critic_norm)).to(device)
    nets = Nets(actor, copy.deepcopy(actor).requires_grad_(False), qf, copy.deepcopy(qf).requires_grad_(False))
    optimizers = Optimizers(
        actor=make_optimizer(actor.parameters(), args, args.learning_rate),
        qf=make_optimizer(qf.parameters(), args, args.learning_rate),
    )
    noise_std = actor.action_scale * args.exploration_noise
    low, high = (
        torch.as_tensor(env.action_space.low, device=device),
        torch.as_tensor(env.action_space.high, device=device),
    )
    rb = ReplayBuffer(
        args.buffer_size, math.prod(env.observation_space.shape), math.prod(env.action_space.shape), device
    )
    update_critic, update_actor = update_steps(nets, optimizers, args)  # eager, --compile or --cudagraphs

    # what a checkpoint holds
    saved = {"actor": actor, "actor_target": nets.actor_target, "qf": qf, "qf_target": nets.qf_target}
    saved |= {"q_optimizer": optimizers.qf, "actor_optimizer": optimizers.actor, "buffer": rb}
    saved |= {"maze": env.unwrapped} if args.env_id == "Maze-v0" else {}  # its visited grid, for the coverage
    run.resume(saved, env_generators(env, eval_env))  # under --resume: all of it as the checkpoint saved it
    # a resumed env's RNG goes on as saved; its episode restarts
    obs, _ = env.reset(seed=None if run.resumed else args.seed)

    def evaluation() -> dict[str, float]:
        result = evaluate(actor, qf, eval_env, args, device, run.stop)
        if run.stop.received:  # cut short: the run discards it, so no landscape is written either
            return result
        return result | toy_diagnostics(env, actor, qf, args, device, run.dir, run.summary["steps"])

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
                    action = actor(torch.as_tensor(obs, dtype=torch.get_default_dtype(), device=device)[None])[0]
                    action = torch.clamp(action + noise_std * torch.randn_like(action), low, high)
                action = action.cpu().numpy()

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
                    buffer_x = (
                        rb.sample(args.batch_size // args.critic_i_mix_ratio) if args.critic_i_mix_ratio else None
                    )
                    run.metrics |= update_actor(data, buffer_x)
                    update_target(actor, nets.actor_target, args.tau, args.target_norm_stats)
                    update_target(qf, nets.qf_target, args.tau, args.target_norm_stats)
                run.count_update()
                if global_step % args.log_freq == 0 or global_step == args.total_timesteps - 1:
                    run.log_metrics(global_step)

            if run.evaluation_due():  # every --eval-freq steps, and after the last
                run.log_evaluation(evaluation())

    if args.save_model:
        torch.save({k: net.state_dict() for k, net in nets._asdict().items()}, os.path.join(run.dir, "model.pt"))
    env.close()
    eval_env.close()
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
        ("--learning-rate", args.learning_rate, "(0, inf)"),
        ("--exploration-noise", args.exploration_noise, "[0, inf)"),
        ("--target-policy-noise", args.target_policy_noise, "[0, inf)"),
        ("--target-noise-clip", args.target_noise_clip, "[0, inf)"),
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
            args.target_policy_noise == 0,
            ("target_noise_clip",),
            "--target-policy-noise 0 (DDPG) adds no target smoothing noise",
            "give --target-policy-noise > 0 for TD3's smoothing",
        ),
    ):
        given = changed_flags(args, names) if off and args.resume is None else []
        if given:
            raise ConfigError(f"{why}, so {' and '.join(given)} would do nothing: {fix}.")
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
    # The online actor's running statistics move only in Actor-I's T pass: Actor-II runs the target actor (its T pass
    # moves the target's statistics, which --target-norm-stats then averages, overwrites or keeps) and acting runs in E.
    if args.actor_modes[0] == "E" and args.actor_norm in ("bn", "brn"):
        print(
            f"warning: with --actor-modes {args.actor_modes} no pass "
            "updates the online actor's running statistics (Actor-I "
            "runs in E and Actor-II is the target actor), so acting "
            "and evaluation normalize with their initial values.",
            file=sys.stderr,
        )


def inert_flags(args: Args) -> list[str]:
    """The flags given that these networks leave idle, each with why: the startup line names them. They are not
    refused, as a study that sweeps the norms gives every cell the same flags (benchmark/studies.py's actor study
    gives --bn-momentum to its Origin+critic-none cell)."""
    norms = {args.actor_norm, args.critic_norm}
    idle = {}
    if not norms & {"bn", "brn"}:
        idle["no bn or brn layer"] = ("bn_momentum", "bn_eps", "target_norm_stats")
    if "brn" not in norms:
        idle["no brn layer"] = ("brn_warmup_steps", "brn_rmax", "brn_dmax")
    if norms == {"none"}:
        idle["no norm layer"] = ("norm_position",)
    if args.actor_norm not in ("bn", "brn"):
        idle["no bn or brn layer in the actor"] = ("actor_modes",)
    if args.critic_norm not in ("bn", "brn"):
        idle["no bn or brn layer in the critic"] = ("critic_modes",)
    return [f"{flag} ({why})" for why, names in idle.items() for flag in changed_flags(args, names)]


def package_versions() -> dict[str, str]:
    return {name: version(name) for name in ("torch", "gymnasium", "mujoco", "numpy", "tyro", "tensorboard")}


# ---- toy environments of the paper: LQR-v0 (appendix, toy example) and Maze-v0 (Sec. 4.2) ----
# Registered with gymnasium at import so that `--env-id LQR-v0` / `--env-id Maze-v0` select them.
# Their diagnostics (toy_diagnostics, after evaluate) run only for these ids.
class LQREnv(gym.Env):
    """Scalar LQR s' = A s + B a, reward -(Q s^2 + R a^2); the discount is the agent's --gamma.

    A = 0.9, B = 1, Q = R = 1, s_0 ~ U[-1, 1], a in [-1, 1] (clipped), 50 steps per episode (a
    truncation: the agent bootstraps through it, so it learns the infinite-horizon Q*). The analytic
    solution (lqr_solution) takes the agent's --gamma, so the two always agree. With --gamma 0.99,
    P = 1.482 and the optimal gain K = 0.535 (a* = -K s); with 0.9 (benchmark/studies.py's lqr),
    P = 1.460 and K = 0.511. From the initial states the optimal action is then at most 0.54, about
    half the bound, and the closed loop s' = (A - B K) s only shrinks it. As A < 1 with bounded
    actions, every policy keeps |s| <= 10.
    """

    A, B, Q, R = 0.9, 1.0, 1.0, 1.0
    s0_high, a_high, s_high = 1.0, 1.0, 10.0

    def __init__(self, render_mode: str | None = None):
        self.render_mode = render_mode
        self.observation_space = gym.spaces.Box(-self.s_high, self.s_high, (1,), np.float32)
        self.action_space = gym.spaces.Box(-self.a_high, self.a_high, (1,), np.float32)
        self.s = 0.0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.s = float(self.np_random.uniform(-self.s0_high, self.s0_high))
        return np.array([self.s], np.float32), {}

    def step(self, action):
        a = float(np.clip(np.asarray(action, np.float64).ravel()[0], -self.a_high, self.a_high))
        reward = -(self.Q * self.s**2 + self.R * a**2)
        self.s = self.A * self.s + self.B * a
        return np.array([self.s], np.float32), reward, False, False, {}


def lqr_solution(
    gamma: float, A: float = LQREnv.A, B: float = LQREnv.B, Q: float = LQREnv.Q, R: float = LQREnv.R
) -> dict[str, float]:
    """The appendix's Riccati solution. In cost terms V(s) = P s^2 with gamma B^2 P^2 + (R (1 - gamma A^2)
    - gamma Q B^2) P - Q R = 0, and the cost-to-go of (s, a) is Q_s s^2 + R_a a^2 + 2 N s a with
    Q_s = Q + gamma A^2 P, R_a = R + gamma B^2 P, N = gamma A B P. Our reward is minus the cost, so
    Q*(s, a) = -(Q_s s^2 + R_a a^2 + 2 N s a) (the paper's sign) and a* = -(N / R_a) s = -K s."""
    qa, qb, qc = gamma * B**2, R * (1 - gamma * A**2) - gamma * Q * B**2, -Q * R
    P = (-qb + math.sqrt(qb**2 - 4 * qa * qc)) / (2 * qa)
    Q_s, R_a, N = Q + gamma * A**2 * P, R + gamma * B**2 * P, gamma * A * B * P
    return {"P": P, "Q_s": Q_s, "R_a": R_a, "N": N, "K": N / R_a}


def lqr_q_star(s: np.ndarray, a: np.ndarray, gamma: float) -> np.ndarray:
    sol = lqr_solution(gamma)
    return -(sol["Q_s"] * s**2 + sol["R_a"] * a**2 + 2 * sol["N"] * s * a)


# '#' wall, 'X' death zone, 'S' start, 'G' goal, '.' free; the top string is the row y = 9. Reward
# shaping by progress towards the goal leads greedily to a dead end under the wall at y = 3 (right)
# or to the left region whose only way to the goal crosses the death zone; the way is the gap at x = 5.
MAZE_LAYOUT = (
    "......#..G",
    "......#...",
    "..##..#...",
    "......#...",
    ".....XX...",
    "..#.......",
    "#####.####",
    "..........",
    "..........",
    "S.........",
)


class MazeEnv(gym.Env):
    """A continuous 2-D maze on MAZE_LAYOUT (1 unit per cell): the action is a velocity in [-1, 1]^2,
    moving at most 0.5 units per axis and step; a move into a wall or out of the map is undone on
    that axis (x first, then y), so no step can cut a corner or tunnel. The observation is the
    position scaled to [-1, 1]^2. Reward: progress (previous minus new distance to the goal's center),
    +10 on entering the goal cell, -10 on entering a death-zone cell; both end the episode, and the
    time limit (200 steps) truncates it. The start is the S cell's center +- 0.25.

    `coverage()` is the fraction of free (non-wall) cells of a 0.5-unit grid visited by this instance
    since it was made, over all its episodes (steps move at most one grid cell, so none is skipped);
    the visited grid goes into checkpoints (state_dict), so the count survives --resume."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}
    max_speed, goal_reward, death_penalty, coverage_res = 0.5, 10.0, -10.0, 2

    def __init__(self, render_mode: str | None = None):
        self.render_mode = render_mode
        cells = np.array([list(row) for row in MAZE_LAYOUT[::-1]])  # [y, x], y = 0 at the bottom
        self.height, self.width = cells.shape
        self.wall, self.death, self.goal_cell = cells == "#", cells == "X", cells == "G"
        self.start = np.argwhere(cells == "S")[0][::-1] + 0.5
        self.goal = np.argwhere(self.goal_cell)[0][::-1] + 0.5
        self.size = np.array([self.width, self.height], np.float64)
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        fine = np.kron(~self.wall, np.ones((self.coverage_res, self.coverage_res), bool))
        self.free_fine, self.visited = fine, np.zeros_like(fine)
        self.pos = self.start.copy()

    def _obs(self) -> np.ndarray:
        return (2 * self.pos / self.size - 1).astype(np.float32)

    def _cell(self, pos: np.ndarray) -> tuple[int, int]:
        return int(pos[1]), int(pos[0])

    def _blocked(self, pos: np.ndarray) -> bool:
        return not (0 <= pos[0] < self.width and 0 <= pos[1] < self.height) or bool(self.wall[self._cell(pos)])

    def _visit(self) -> None:
        x, y = (self.pos * self.coverage_res).astype(int)
        self.visited[y, x] = True

    def coverage(self) -> float:
        return float(self.visited.sum() / self.free_fine.sum())

    def state_dict(self) -> dict:
        """The visited grid: a checkpoint saves it, so that a resumed run's coverage goes on from where it was."""
        return {"visited": torch.from_numpy(self.visited.copy())}

    def load_state_dict(self, state: dict) -> None:
        self.visited[:] = state["visited"].numpy()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.pos = self.start + self.np_random.uniform(-0.25, 0.25, 2)
        self._visit()
        return self._obs(), {}

    def step(self, action):
        move = np.clip(np.asarray(action, np.float64).ravel(), -1.0, 1.0) * self.max_speed
        dist = np.linalg.norm(self.pos - self.goal)
        for axis in (0, 1):
            new = self.pos.copy()
            new[axis] += move[axis]
            if not self._blocked(new):
                self.pos = new
        self._visit()
        new_dist = np.linalg.norm(self.pos - self.goal)
        reward, cell = float(dist - new_dist), self._cell(self.pos)
        terminated = bool(self.death[cell] or self.goal_cell[cell])
        reward += self.death_penalty if self.death[cell] else self.goal_reward if self.goal_cell[cell] else 0.0
        return self._obs(), reward, terminated, False, {}

    def render(self) -> np.ndarray:
        px = 16
        image = np.full((self.height, self.width, 3), 255, np.uint8)
        image[self.wall], image[self.death], image[self.goal_cell] = (60, 60, 60), (220, 60, 60), (60, 180, 60)
        image = np.kron(image[::-1], np.ones((px, px, 1), np.uint8))
        x, y = (self.pos * px).astype(int)
        image[max(self.height * px - y - 3, 0) : self.height * px - y + 3, max(x - 3, 0) : x + 3] = (40, 80, 220)
        return image


for _toy_id, _toy_env, _toy_steps in (("LQR-v0", LQREnv, 50), ("Maze-v0", MazeEnv, 200)):
    if _toy_id not in gym.registry:  # importing the script twice (tests) must not re-register
        gym.register(id=_toy_id, entry_point=_toy_env, max_episode_steps=_toy_steps)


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
