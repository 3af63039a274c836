# Docs and the paper's recipes: README.md. DrQ-v2 from pixels with Mode-Aware Batch Normalization (MA-BN).
"""DrQ-v2 (Yarats et al., 2021) on the DeepMind Control Suite from pixels, with Batch Normalization whose
train/eval mode is chosen per update step.

The five steps of one update (Wang et al., "An Investigation of Batch Normalization in Off-Policy
Actor-Critic Algorithms", ICLR 2026), in the order they run, after the encoder (always T) has embedded
the randomly shifted s_t (with gradient) and s_{t+1} (without):
    critic update: Actor-II  a_{t+1} = mu(s_{t+1}) + clip(N(0, std^2), -c, c)   --actor-modes  [1]
                   Critic-III target twin critics on (s_{t+1}, a_{t+1})       --critic-modes [2]
                   Critic-II  twin critics on the buffer's (s_t, a_t); the encoder learns from this loss
                                                                              --critic-modes [1]
    actor update:  Actor-I   a'_t = mu(s_t) + clip(N(0, std^2), -c, c), s_t's features detached
                                                                              --actor-modes  [0]
                   Critic-I  min of the twin critics on (s_t, a'_t)           --critic-modes [0]
MA-BN is actor TT, critic ETT. Acting and evaluation always run every network in E mode.
Time is counted in frames, as DrQ-v2 does: one agent step is --action-repeat (2) frames.
"""

import copy
import json
import math
import os
import random
import re
import signal
import sys
import time
import warnings
from collections import deque
from dataclasses import asdict, dataclass
from importlib.metadata import version
from typing import Literal, NamedTuple

import imageio
import numpy as np
import torch
import torch.nn as nn
import tyro
from torch.utils.tensorboard import SummaryWriter

# dm_control picks its OpenGL backend when it is imported; on a headless Linux machine only EGL (or
# OSMesa) can render, so EGL is the default unless the user chose a backend.
if sys.platform.startswith("linux"):
    os.environ.setdefault("MUJOCO_GL", "egl")

ActorModes = Literal["TT", "TE", "ET", "EE"]
CriticModes = Literal["TTT", "TTE", "TET", "TEE", "ETT", "ETE", "EET", "EEE"]
NormKind = Literal["none", "bn", "brn", "ln"]
IMAGE_SIZE = 84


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
    """compile the encoder's pass and each update step's passes and loss into a torch.compile graph each (the first
    updates wait for it)"""
    track: bool = False
    """log to Weights and Biases as well (needs `pip install wandb`)"""
    wandb_project_name: str = "ma-bn"
    """the wandb project"""
    wandb_entity: str | None = None
    """the wandb entity (team)"""
    capture_video: bool = False
    """save the first episode of each evaluation, as the agent sees it (84x84), to `<run dir>/videos`"""
    save_model: bool = False
    """save the networks' state dicts to `<run dir>/model.pt` at the end"""

    env_id: str = "hopper_hop"
    """a DeepMind Control Suite task as domain_task (hopper_hop, quadruped_run, cartpole_swingup_sparse, ...) or
    reach_duplo"""
    total_timesteps: int = 3_100_000
    """FRAMES of the whole run, as DrQ-v2 counts them (one agent step is --action-repeat frames); 3.1M is DrQ-v2's
    medium tasks"""
    buffer_size: int = 1_000_000
    """replay buffer capacity in frames: one per transition, plus one per episode for its first observation"""
    gamma: float = 0.99
    """discount factor (per agent step)"""
    tau: float = 0.01
    """target critic Polyak coefficient"""
    batch_size: int = 256
    """batch size of the updates"""
    learning_starts: int = 4000
    """frames of uniform random actions before the first update (DrQ-v2's num_seed_frames)"""
    policy_lr: float = 1e-4
    """learning rate of the actor"""
    q_lr: float = 1e-4
    """learning rate of the critics and of the encoder, which learns from the critic loss"""
    optimizer: Literal["adam", "sgd"] = "adam"
    """optimizer of encoder, actor and critics (the paper's SGD study is plain SGD)"""
    update_every_steps: int = 2
    """agent steps between updates"""
    n_step: int = 3
    """length of the n-step return (cut short at an episode's end)"""
    frame_stack: int = 3
    """frames stacked into one observation"""
    action_repeat: int = 2
    """frames each action is repeated for; rewards are summed over them"""
    stddev_schedule: str = "linear(1.0,0.1,500000)"
    """exploration std over agent steps, as DrQ-v2 writes it: a constant, linear(init,final,steps) or
    step_linear(init,final1,steps1,final2,steps2)"""
    stddev_clip: float = 0.3
    """clip of the target-smoothing and actor-update noise (Actor-II, Actor-I)"""
    feature_dim: int = 50
    """output width of the actor's and critic's trunks (Linear -> LayerNorm -> Tanh)"""
    actor_hidden: tuple[int, ...] = (1024, 1024)
    """hidden layer widths of the actor's policy head"""
    critic_hidden: tuple[int, ...] = (1024, 1024)
    """hidden layer widths of each Q head"""

    actor_modes: ActorModes = "TT"
    """BN modes of Actor-I and Actor-II (T = batch statistics, E = running statistics)"""
    critic_modes: CriticModes = "ETT"
    """BN modes of Critic-I, Critic-II and Critic-III"""
    actor_norm: NormKind = "bn"
    """norm layers of the actor's policy head; none is the paper's Origin"""
    critic_norm: NormKind = "bn"
    """norm layers of the Q heads; none is the paper's Origin"""
    encoder_norm: Literal["none", "bn"] = "none"
    """BatchNorm2d after each conv of the encoder (not in DrQ-v2 or the paper); the encoder is always in T mode during
    updates"""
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
    buffer, x actor samples per buffer sample): Critic-I's batch_size policy rows (s, a') get batch_size // x
    buffer rows (s, a) added, none replaced, that only shape its batch statistics (no gradient, not in the loss);
    0 = off; needs Critic-I in T mode"""
    target_norm_stats: Literal["frozen", "soft", "copy"] = "soft"
    """running statistics of the target critics: never synced (BN-0), Polyak-averaged (BN-soft),
    or copied from the online critics (BN-critic); parameters are always Polyak-averaged"""

    eval_freq: int = 10_000
    """frames between deterministic evaluations (and at the end)"""
    eval_episodes: int = 10
    """episodes per evaluation"""
    log_freq: int = 1000
    """frames between logged losses, which is also when divergence is checked"""
    checkpoint_freq: int = 250_000
    """frames between checkpoints in `<run dir>/checkpoints` (the two newest are kept, and one at the end); 0 = off.
    SIGTERM or Ctrl-C finishes the step, writes a checkpoint and exits with status 130"""
    checkpoint_buffer: bool = True
    """save the replay buffer's filled part in checkpoints (without it, a resumed run refills the buffer first)"""
    resume: str | None = None
    """continue a run in its run directory, from a checkpoint file or the directory's newest one (the environment
    restarts from a reset); flags left out take the run's values, and a changed flag that shapes the run is refused"""


class PixelEnv:
    """DrQ-v2's pixel pipeline: each action repeated `action_repeat` times (rewards summed, discounts
    multiplied), actions in [-1, 1] rescaled to the task's bounds, one 84x84 frame rendered per agent
    step (camera 2 for quadruped, 0 otherwise; reach_duplo's own front_close camera) and the last
    `frame_stack` frames stacked channel-first; a new episode's stack repeats its first frame."""

    def __init__(self, env_id: str, seed: int, frame_stack: int, action_repeat: int):
        suite, manipulation = import_dm_control()
        domain, task = dmc_tasks()[env_id]
        # self.random: the RNG that draws the episodes, which a checkpoint saves; a composer task (reach_duplo) has no
        # task.random, its episodes are drawn from the environment's random_state
        if domain == "manipulation":
            self.env, self.camera = manipulation.load(task, seed=seed), None
            self.random: np.random.RandomState = self.env.random_state
        else:
            self.env = suite.load(domain, task, task_kwargs={"random": seed}, visualize_reward=False)
            self.camera = 2 if domain == "quadruped" else 0
            self.random = self.env.task.random
        spec = self.env.action_spec()
        self.low, self.high = spec.minimum.astype(np.float64), spec.maximum.astype(np.float64)
        self.act_dim = int(np.prod(spec.shape))
        self.action_repeat = action_repeat
        self.frames: deque[np.ndarray] = deque(maxlen=frame_stack)
        self.obs_shape = (3 * frame_stack, IMAGE_SIZE, IMAGE_SIZE)

    def _frame(self, time_step) -> np.ndarray:
        if self.camera is None:
            pixels = time_step.observation["front_close"][0]
        else:
            pixels = self.env.physics.render(IMAGE_SIZE, IMAGE_SIZE, camera_id=self.camera)
        return np.ascontiguousarray(pixels.transpose(2, 0, 1))

    def reset(self) -> np.ndarray:
        frame = self._frame(self.env.reset())
        for _ in range(self.frames.maxlen):
            self.frames.append(frame)
        return np.concatenate(self.frames)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, float, bool]:
        """One agent step: (stacked obs, summed reward, product of discounts, episode over)."""
        action = self.low + (np.asarray(action, dtype=np.float64) + 1.0) * 0.5 * (self.high - self.low)
        reward, discount = 0.0, 1.0
        for _ in range(self.action_repeat):
            time_step = self.env.step(action)
            reward += (time_step.reward or 0.0) * discount
            discount *= time_step.discount
            if time_step.last():
                break
        self.frames.append(self._frame(time_step))
        return np.concatenate(self.frames), reward, discount, time_step.last()

    @property
    def frame(self) -> np.ndarray:
        return self.frames[-1]

    def close(self) -> None:
        self.env.close()


def env_generators(env: PixelEnv, eval_env: PixelEnv, rb: "FrameReplayBuffer") -> dict:
    """The RNGs a checkpoint saves besides the global ones: the dm_control tasks' and the buffer's."""
    return {"env": env.random, "eval_env": eval_env.random, "buffer": rb.rng}


@torch.no_grad()
def weight_init(module: nn.Module) -> None:
    """DrQ-v2's initialization: orthogonal weights (ReLU gain for convs), zero biases; each member of an
    ensemble is initialized as its own Linear would be."""
    if isinstance(module, nn.Linear):
        nn.init.orthogonal_(module.weight)
        module.bias.zero_()
    elif isinstance(module, nn.Conv2d):
        nn.init.orthogonal_(module.weight, nn.init.calculate_gain("relu"))
        module.bias.zero_()
    elif isinstance(module, EnsembleLinear):
        for weight in module.weight:
            nn.init.orthogonal_(weight)
        module.bias.zero_()


def random_shift(obs: torch.Tensor, pad: int = 4) -> torch.Tensor:
    """DrQ-v2's augmentation: replicate-pad by `pad` pixels, then crop back at a random integer offset per
    sample, in [0, 2 * pad] along each axis. DrQ-v2 takes the same crops with grid_sample; gathering
    clamped indices of the unpadded image is the same operation, exact, and works on uint8."""
    n, _, h, w = obs.shape
    shift = torch.randint(0, 2 * pad + 1, (2, n, 1), device=obs.device) - pad
    rows = (shift[0] + torch.arange(h, device=obs.device)).clamp(0, h - 1)[:, :, None]
    cols = (shift[1] + torch.arange(w, device=obs.device)).clamp(0, w - 1)[:, None, :]
    return obs[torch.arange(n, device=obs.device)[:, None, None], :, rows, cols].permute(0, 3, 1, 2)


class Encoder(nn.Module):
    """DrQ-v2's encoder: obs / 255 - 0.5, then 4 convs of 32 channels (3x3, strides 2, 1, 1, 1) with ReLU.
    With --encoder-norm bn a BatchNorm2d follows each conv."""

    def __init__(self, obs_shape: tuple[int, int, int], norm: str = "none"):
        super().__init__()
        layers: list[nn.Module] = []
        channels = obs_shape[0]
        for stride in (2, 1, 1, 1):
            layers.append(nn.Conv2d(channels, 32, 3, stride=stride))
            if norm == "bn":
                layers.append(nn.BatchNorm2d(32))
            layers.append(nn.ReLU())
            channels = 32
        self.convnet = nn.Sequential(*layers)
        side = (obs_shape[1] - 3) // 2 + 1 - 6
        self.repr_dim = 32 * side * side
        self.apply(weight_init)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.convnet(obs.to(torch.get_default_dtype()) / 255.0 - 0.5).flatten(1)


def trunk(repr_dim: int, feature_dim: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(repr_dim, feature_dim), nn.LayerNorm(feature_dim), nn.Tanh())


class Actor(nn.Module):
    """Deterministic policy mu(s) = tanh(policy(trunk(h))); exploration noise is added outside."""

    def __init__(self, repr_dim: int, act_dim: int, feature_dim: int, hidden: tuple[int, ...], norm: "NormConfig"):
        super().__init__()
        self.trunk = trunk(repr_dim, feature_dim)
        self.policy = MLP(feature_dim, hidden, act_dim, norm)
        self.apply(weight_init)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.policy(self.trunk(h))[0])


class Critic(nn.Module):
    """Q1 and Q2 over one trunk, as DrQ-v2: (h, a) -> [2, B]; the heads are one ensemble of two MLPs, and the
    trunk (Linear -> LayerNorm -> Tanh) has no batch norm, so only the heads' modes matter."""

    def __init__(self, repr_dim: int, act_dim: int, feature_dim: int, hidden: tuple[int, ...], norm: "NormConfig"):
        super().__init__()
        self.trunk = trunk(repr_dim, feature_dim)
        self.heads = MLP(feature_dim + act_dim, hidden, 1, norm, members=2)
        self.apply(weight_init)
        self.critic_i_batch: torch.Tensor | None = None  # the heads' input in the last Critic-I pass, for the Q bias

    def forward(self, h: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.heads_q(self.head_input(h, actions))

    def head_input(self, h: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """[trunk(h), a], the input of the Q heads."""
        return torch.cat([self.trunk(h), actions], dim=1)

    def heads_q(self, x: torch.Tensor) -> torch.Tensor:
        return self.heads(x)[..., 0]

    def critic_i_q(self, x: torch.Tensor, letter: str) -> torch.Tensor:
        """min_k Q_k from the heads' input x as Critic-I computes it, moving no running statistic: in E with the running
        statistics, in T with the batch statistics of the last Critic-I batch (the Q the actor was trained on)."""
        if letter == "T":
            return self.heads.with_batch_stats(x, self.critic_i_batch)[..., 0].min(0).values
        set_mode(self, "E")
        return self.heads_q(x).min(0).values


def noisy_action(mu: torch.Tensor, std: float, clip: float | None) -> torch.Tensor:
    """DrQ-v2's TruncatedNormal sample: mu + N(0, std^2) noise (clipped to [-clip, clip] in updates),
    then clamped into (-1, 1) with a straight-through gradient."""
    noise = torch.randn_like(mu) * std
    if clip is not None:
        noise = noise.clamp(-clip, clip)
    x = mu + noise
    return x - x.detach() + x.detach().clamp(-1.0 + 1e-6, 1.0 - 1e-6)


def norm_config(args: Args, kind: NormKind) -> "NormConfig":
    return NormConfig(
        kind, args.norm_position, args.bn_momentum, args.bn_eps, args.brn_warmup_steps, args.brn_rmax, args.brn_dmax
    )


class Nets(NamedTuple):
    encoder: Encoder  # always T in updates, E when acting and evaluating
    actor: Actor
    critic: Critic  # the twin Q heads over one trunk
    critic_target: Critic  # Critic-III's


def make_nets(obs_shape: tuple[int, int, int], act_dim: int, args: Args, device: torch.device) -> Nets:
    encoder = Encoder(obs_shape, args.encoder_norm).to(device)
    actor = Actor(
        encoder.repr_dim, act_dim, args.feature_dim, args.actor_hidden, norm_config(args, args.actor_norm)
    ).to(device)
    critic = Critic(
        encoder.repr_dim, act_dim, args.feature_dim, args.critic_hidden, norm_config(args, args.critic_norm)
    ).to(device)
    critic_target = copy.deepcopy(critic)
    critic_target.requires_grad_(False)
    return Nets(encoder, actor, critic, critic_target)


class Batch(NamedTuple):
    """Transitions as FrameReplayBuffer (below main) gathers them."""

    obs: torch.Tensor  # uint8 [B, 3 * frame_stack, H, W]
    actions: torch.Tensor
    rewards: torch.Tensor  # n-step discounted reward sum
    discounts: torch.Tensor  # product of gamma * env discount over the window: the bootstrap weight
    next_obs: torch.Tensor


def make_optimizer(params, args: Args, lr: float) -> torch.optim.Optimizer:
    if args.optimizer == "sgd":
        return torch.optim.SGD(params, lr=lr)
    return torch.optim.Adam(params, lr=lr)


class Optimizers(NamedTuple):
    encoder: torch.optim.Optimizer  # stepped with the critic: the critic loss trains the encoder
    actor: torch.optim.Optimizer
    critic: torch.optim.Optimizer


def encode(encoder: Encoder, data: Batch) -> tuple[torch.Tensor, torch.Tensor]:
    """Random shifts, then the encoder in T mode (as DrQ-v2 trains it): s_t with gradient (the critic
    loss trains the encoder), s_{t+1} without."""
    set_mode(encoder, "T", "encoder")
    h = encoder(random_shift(data.obs))
    with torch.no_grad():
        next_h = encoder(random_shift(data.next_obs))
    return h, next_h


def critic_loss(
    h: torch.Tensor, next_h: torch.Tensor, data: Batch, nets: Nets, std: float, args: Args
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The critic update's passes (Actor-II, Critic-III, Critic-II) on the encoder's features, and its loss."""
    with torch.no_grad():
        # Actor-II: target-policy smoothing, a_{t+1} = mu(s_{t+1}) + clipped noise
        set_mode(nets.actor, args.actor_modes[1], "Actor-II")
        next_actions = noisy_action(nets.actor(next_h), std, args.stddev_clip)
        # Critic-III: y = sum_k gamma^k r_{t+k} + gamma^n min_k Q_target_k(s_{t+n}, a_{t+n})
        set_mode(nets.critic_target, args.critic_modes[2], "Critic-III")
        next_q = nets.critic_target(next_h, next_actions).min(0).values
        target = data.rewards + data.discounts * next_q
    # Critic-II: both critics regress on the buffer's (s_t, a_t); the encoder learns from this loss
    set_mode(nets.critic, args.critic_modes[1], "Critic-II")
    q = nets.critic(h, data.actions)
    loss = (q - target).square().mean(1).sum()
    return loss, {"losses/qf_loss": loss.detach(), "losses/qf_values": q.detach().mean()}


def actor_loss(
    h: torch.Tensor, data: Batch, buffer_x: Batch | None, nets: Nets, std: float, args: Args
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The actor update's passes (Actor-I, Critic-I) on s_t's features (detached), and its loss."""
    # Actor-I: a'_t = mu(s_t) + clipped noise
    set_mode(nets.actor, args.actor_modes[0], "Actor-I")
    pi = noisy_action(nets.actor(h), std, args.stddev_clip)
    # Critic-I: min_k Q_k(s_t, a'_t); with buffer_x the batch also holds buffer pairs that only shape the
    # batch statistics, their features taken with the encoder in E so that no encoder statistic moves.
    # Critic parameters get no gradient from the actor's loss (update_actor turns their requires_grad off).
    obs, actions = h, pi
    if buffer_x is not None:
        set_mode(nets.encoder, "E", "buffer_x encoder")
        with torch.no_grad():
            buffer_x_h = nets.encoder(random_shift(buffer_x.obs))
        obs, actions = torch.cat([h, buffer_x_h]), torch.cat([pi, buffer_x.actions])
    set_mode(nets.critic, args.critic_modes[0], "Critic-I")
    x = nets.critic.head_input(obs, actions)
    q_pi = nets.critic.heads_q(x)[:, : len(pi)].min(0).values
    nets.critic.critic_i_batch = x.detach()
    loss = -q_pi.mean()
    return loss, {
        "losses/actor_loss": loss.detach(),
        # the paper's a_c: every action Critic-I's batch statistics are computed from (mixed-in rows included)
        "diagnostics/a_mean_diff": torch.linalg.vector_norm(actions.detach().mean(0) - data.actions.mean(0)),
        "diagnostics/a_var_diff": torch.linalg.vector_norm(actions.detach().var(0) - data.actions.var(0)),
    }


def update_steps(nets: Nets, optimizers: Optimizers, args: Args, backend: str = "inductor"):
    """The two update steps main calls: update_critic(data, std) -> (h, metrics) encodes the batch and steps critic
    and encoder; update_actor(h, data, buffer_x, std) -> metrics steps the actor on h, s_t's features detached (DrQ-v2
    trains the encoder through the critic only). The one place where --compile acts: the encoder's pass and each
    step's passes and loss are then a torch.compile graph each, and the backward (which reaches the encoder through h)
    and the optimizer steps run eagerly around them. backend: torch.compile's (the tests compile with a lighter one)."""
    encoder_pass, critic_passes, actor_passes = encode, critic_loss, actor_loss
    if args.compile:
        encoder_pass, critic_passes, actor_passes = (
            compile_graph(f, backend) for f in (encode, critic_loss, actor_loss)
        )

    def update_critic(data: Batch, std: float) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        h, next_h = encoder_pass(nets.encoder, data)
        loss, metrics = critic_passes(h, next_h, data, nets, std, args)
        optimizers.critic.zero_grad(set_to_none=True)
        optimizers.encoder.zero_grad(set_to_none=True)
        loss.backward()
        optimizers.critic.step()
        optimizers.encoder.step()
        return h.detach(), metrics

    def update_actor(h: torch.Tensor, data: Batch, buffer_x: Batch | None, std: float) -> dict[str, torch.Tensor]:
        # Critic-I's weights get no gradient (set outside the graph: dynamo cannot trace it)
        nets.critic.requires_grad_(False)
        loss, metrics = actor_passes(h, data, buffer_x, nets, std, args)
        nets.critic.requires_grad_(True)
        optimizers.actor.zero_grad(set_to_none=True)
        loss.backward()
        optimizers.actor.step()
        return metrics

    return show_first_update(nets, update_critic, update_actor, compiled=args.compile)


def compile_graph(fn, backend: str = "inductor"):
    """`fn` under torch.compile as --compile runs it: one graph, or an error (fullgraph), with BatchRenorm's
    host-side count of training forwards read as an integer input rather than a constant to recompile on."""
    # inductor draws random numbers as eager does (fallback_random), so that a compiled run reproduces the eager one
    options = {"fallback_random": True} if backend == "inductor" else None
    compiled = torch.compile(fn, fullgraph=True, backend=backend, options=options)
    return torch._dynamo.config.patch(allow_unspec_int_on_nn_module=True)(compiled)


def schedule(spec: str, step: int) -> float:
    """DrQ-v2's schedule strings: a constant, linear(init,final,duration), or
    step_linear(init,final1,duration1,final2,duration2), evaluated at agent step `step`. A ValueError for anything
    else, for a negative std or a duration that is not positive."""
    spec = spec.replace(" ", "")
    try:
        value = float(spec)
    except ValueError:
        pass
    else:
        if not value >= 0:
            raise ValueError(spec)
        return value
    if match := re.fullmatch(r"linear\((.+),(.+),(.+)\)", spec):
        init, final, duration = (float(g) for g in match.groups())
        if not (init >= 0 and final >= 0 and duration > 0):
            raise ValueError(spec)
        mix = min(max(step / duration, 0.0), 1.0)
        return (1.0 - mix) * init + mix * final
    if match := re.fullmatch(r"step_linear\((.+),(.+),(.+),(.+),(.+)\)", spec):
        init, final1, duration1, final2, duration2 = (float(g) for g in match.groups())
        if not (init >= 0 and final1 >= 0 and final2 >= 0 and duration1 > 0 and duration2 > 0):
            raise ValueError(spec)
        if step <= duration1:
            mix = min(max(step / duration1, 0.0), 1.0)
            return (1.0 - mix) * init + mix * final1
        mix = min(max((step - duration1) / duration2, 0.0), 1.0)
        return (1.0 - mix) * final1 + mix * final2
    raise ValueError(spec)


def obs_tensor(obs: np.ndarray, device: torch.device) -> torch.Tensor:
    return torch.from_numpy(obs).to(device)[None]


@torch.no_grad()
def evaluate(
    nets: Nets,
    env: PixelEnv,
    args: Args,
    device: torch.device,
    stop: "StopSignals | None" = None,
    video_path: str | None = None,
) -> dict[str, float]:
    """Deterministic episodes (the mean action), every network in E mode; then the normalized Q bias over every
    state of the episodes, with Q as Critic-I computes it. A stop signal ends the evaluation at the next episode's end.

    The critic sees each s_t randomly shifted, as the authors' cal_est_bias feeds it (self.aug before the encoder):
    it is trained only on shifted frames, so Q(shifted s_t, a_t) is the Q it learned; the action is the one taken
    on the unshifted s_t. The encoder runs in E (no statistic moves) where the authors leave it in train mode."""
    set_mode(nets.encoder, "E")
    set_mode(nets.actor, "E")
    episode_returns, head_inputs, all_g, video = [], [], [], []
    for episode in range(args.eval_episodes):
        obs = env.reset()
        observations, actions, rewards, done = [], [], [], False
        while not done:
            if video_path and episode == 0:
                video.append(env.frame.transpose(1, 2, 0))
            observations.append(obs_tensor(obs, device))
            actions.append(nets.actor(nets.encoder(observations[-1])))
            obs, reward, _, done = env.step(actions[-1][0].cpu().numpy())
            rewards.append(reward)
        episode_returns.append(sum(rewards))
        all_g.append(discounted_returns(rewards, args.gamma))
        for o, a in zip(torch.cat(observations).split(256), torch.cat(actions).split(256), strict=True):
            head_inputs.append(nets.critic.head_input(nets.encoder(random_shift(o)), a))
        if stop is not None and stop.received:
            break
    if video:
        imageio.mimsave(video_path, video, fps=30, macro_block_size=1)
    metrics = {"eval/episodic_return": float(np.mean(episode_returns))}
    if args.critic_modes[0] == "E" or nets.critic.critic_i_batch is not None:  # in T, Critic-I must have run once
        q = nets.critic.critic_i_q(torch.cat(head_inputs), args.critic_modes[0])
        metrics |= q_bias(q.cpu().numpy(), np.concatenate(all_g))
    return metrics


def main(args: Args) -> dict:
    """Train; return the run's summary (also written to `<run dir>/summary.json`)."""
    run = Run(args, check_args, inert_flags, package_versions)  # the run block: --resume, checks, seeding
    args, device = run.args, run.device  # under --resume the resumed run's flags

    env = PixelEnv(args.env_id, args.seed, args.frame_stack, args.action_repeat)
    # the evaluation env is seeded seed + 10_000, apart from training's (README, "Kept as the archived runs had it")
    eval_env = PixelEnv(args.env_id, args.seed + 10_000, args.frame_stack, args.action_repeat)
    if run.video_dir:
        os.makedirs(run.video_dir, exist_ok=True)

    nets = make_nets(env.obs_shape, env.act_dim, args, device)
    optimizers = Optimizers(
        encoder=make_optimizer(nets.encoder.parameters(), args, args.q_lr),
        actor=make_optimizer(nets.actor.parameters(), args, args.policy_lr),
        critic=make_optimizer(nets.critic.parameters(), args, args.q_lr),
    )
    frame_shape = (3, *env.obs_shape[1:])
    storage = buffer_device(args.buffer_size * math.prod(frame_shape), device)  # frames on the GPU when they fit there
    rb = FrameReplayBuffer(
        args.buffer_size, frame_shape, env.act_dim, args.frame_stack, args.n_step, args.gamma, args.seed, storage
    )
    update_critic, update_actor = update_steps(nets, optimizers, args)  # eager or --compile

    # what a checkpoint holds
    saved = nets._asdict() | {f"{name}_optimizer": optimizer for name, optimizer in optimizers._asdict().items()}
    saved |= {"buffer": rb}
    run.counters["next_log"] = 0  # the first frame whose update logs its losses (a resumed run reads the saved one)
    run.resume(saved, env_generators(env, eval_env, rb))  # under --resume: all of it as the checkpoint saved it
    obs = env.reset()  # a resumed env's RNG goes on as saved; its episode restarts
    rb.add_first(env.frame)
    episode_return, episode_frames = 0.0, 0
    agent_steps, seed_steps = args.total_timesteps // args.action_repeat, args.learning_starts // args.action_repeat

    def evaluation() -> dict[str, float]:
        video_path = os.path.join(run.video_dir, f"eval_{run.summary['steps']}.mp4") if run.video_dir else None
        return evaluate(nets, eval_env, args, device, run.stop, video_path)

    # a loop step is one agent step, --action-repeat frames; the run counts frames, as DrQ-v2 does
    with run.start(saved, env_generators(env, eval_env, rb), unit="frame", every=args.action_repeat):
        run.progress.write(describe_memory(rb))
        if run.evaluation_due():  # a resumed run first repeats an evaluation that a stop signal cut short
            run.log_evaluation(evaluation())
        for step in run.steps():
            frames = step * args.action_repeat
            std = schedule(args.stddev_schedule, step)  # DrQ-v2 reads its schedules in agent steps, not frames
            # acting (acting never updates running statistics)
            if step < seed_steps:
                action = np.random.uniform(-1.0, 1.0, env.act_dim).astype(np.float32)
            else:
                set_mode(nets.encoder, "E")
                set_mode(nets.actor, "E")
                with torch.no_grad():
                    action = noisy_action(nets.actor(nets.encoder(obs_tensor(obs, device))), std, None)[0].cpu().numpy()

            obs, reward, discount, last = env.step(action)
            rb.add(env.frame, action, reward, discount, last)
            episode_return += reward
            episode_frames += args.action_repeat
            if last:
                run.log_episode(frames, episode_return, episode_frames)
                obs = env.reset()
                rb.add_first(env.frame)
                episode_return, episode_frames = 0.0, 0

            # training: every --update-every-steps agent steps once the seed frames are collected
            if step >= seed_steps and step % args.update_every_steps == 0:
                data = rb.sample(args.batch_size, device)
                buffer_x = (
                    rb.sample(args.batch_size // args.critic_i_mix_ratio, device) if args.critic_i_mix_ratio else None
                )
                # h: s_t's features (detached), which the actor step reuses
                h, critic_metrics = update_critic(data, std)
                run.metrics |= critic_metrics | update_actor(h, data, buffer_x, std)
                update_target(nets.critic, nets.critic_target, args.tau, args.target_norm_stats)
                run.count_update()
                if frames >= run.counters["next_log"] or step + args.update_every_steps >= agent_steps:
                    run.counters["next_log"] = frames + args.log_freq
                    run.log_metrics(frames, {"charts/stddev": std})

            if run.evaluation_due():  # every --eval-freq frames, and after the last
                run.log_evaluation(evaluation())

    if args.save_model:
        torch.save({name: net.state_dict() for name, net in nets._asdict().items()}, os.path.join(run.dir, "model.pt"))
    env.close()
    eval_env.close()
    return run.summary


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


class FrameReplayBuffer:
    """Each frame stored once, as uint8, in a ring of `capacity` slots; frame stacks and n-step targets
    are rebuilt by index at sampling time, never across an episode boundary.

    Slot of frame j (a running count of frames written) is j % capacity. Frame j is either the first of
    its episode (a reset) or the result of transition j, whose action, reward and env discount are kept
    in the same slot. Transition j starts from the stack ending at frame j - 1 and spans up to n steps,
    cut short where its episode ends: an env discount of 0 (termination) stops the bootstrap, a time
    limit (truncation, how every DMC episode ends) bootstraps from the real last frame. Transitions of
    the episode still being collected are sampled only once their whole n-step window is written.

    Where it departs from DrQ-v2's replay_buffer.py (README.md says more): an episode's last n - 1 transitions
    are trained on, their windows cut short (DrQ-v2 samples full windows only); a termination stops the bootstrap
    (DrQ-v2 stores `discount or 1.0`; of the tasks only lqr terminates); and the episode being collected is sampled as
    soon as each window is written, as a ring of frames has no episode files to wait for (DrQ-v2 stores an episode
    when it ends).

    The frames are a uint8 tensor on `storage` (the training GPU when they fit there, see buffer_device; else host
    memory); the rest (about 0.3% of the bytes) stays in numpy on the host, where sampling and the index arithmetic
    run as above. A batch is then one copy of frame indices to the frames' device and one gather there; from host
    memory to a GPU, the gather writes into pinned memory and the copy does not block.
    """

    def __init__(
        self,
        capacity: int,
        frame_shape: tuple[int, ...],
        act_dim: int,
        frame_stack: int,
        n_step: int,
        gamma: float,
        seed: int,
        storage: torch.device | None = None,
    ):
        self.capacity, self.frame_stack, self.n_step, self.gamma = capacity, frame_stack, n_step, gamma
        self.frames = torch.empty(
            (capacity, *frame_shape), dtype=torch.uint8, device="cpu" if storage is None else storage
        )
        self.actions = np.zeros((capacity, act_dim), dtype=np.float32)
        self.rewards = np.zeros(capacity, dtype=np.float32)
        self.env_discounts = np.ones(capacity, dtype=np.float32)
        self.episode_start = np.zeros(capacity, dtype=np.int64)  # frame count of the slot's episode's first frame
        self.written = 0  # frames written so far; the next frame's count
        self.open_episode = -1  # first frame of the episode still being collected, -1 if none
        self.rng = np.random.default_rng(seed)

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self.frames, self.actions, self.rewards, self.env_discounts, self.episode_start))

    def _write(self, frame: np.ndarray, action: np.ndarray, reward: float, discount: float, start: int) -> None:
        i = self.written % self.capacity
        self.frames[i].copy_(torch.as_tensor(frame), non_blocking=True)  # to a GPU: staged by the driver, no wait
        self.actions[i] = action
        self.rewards[i] = reward
        self.env_discounts[i] = discount
        self.episode_start[i] = start
        self.written += 1

    def add_first(self, frame: np.ndarray) -> None:
        """The first frame of a new episode (the reset observation)."""
        self.open_episode = self.written
        self._write(frame, 0.0, 0.0, 1.0, self.written)

    def add(self, frame: np.ndarray, action: np.ndarray, reward: float, discount: float, last: bool) -> None:
        """One transition: the action taken, its reward and env discount, and the frame it led to."""
        self._write(frame, action, reward, discount, self.open_episode)
        if last:
            self.open_episode = -1

    def valid(self, j: np.ndarray) -> np.ndarray:
        """Which transitions j (frame counts) can be sampled."""
        oldest = max(0, self.written - self.capacity)
        in_ring = (j >= oldest) & (j < self.written)
        start = self.episode_start[j % self.capacity]
        ok = in_ring & (start != j)
        ok &= np.maximum(start, j - self.frame_stack) >= oldest  # the stack of s_t is still in the ring
        open_window = (start == self.open_episode) & (j + self.n_step - 1 >= self.written)
        return ok & ~open_window

    def _stack(self, end: np.ndarray, start: np.ndarray) -> np.ndarray:
        """The slots [len(end), frame_stack] of the stacks ending at frame counts `end`, repeating the episode's first
        frame."""
        offsets = np.arange(self.frame_stack - 1, -1, -1)
        return np.maximum(end[:, None] - offsets, start[:, None]) % self.capacity

    def indices(self, j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The host's part of gathering valid transitions j: the frame slots [2, len(j), frame_stack] of their obs and
        next-obs stacks, and [len(j), act_dim + 2] float32 rows of (action, n-step reward, bootstrap discount)."""
        slots = j % self.capacity
        start = self.episode_start[slots]
        reward = np.zeros(len(j), dtype=np.float32)
        discount = np.ones(len(j), dtype=np.float32)
        last = j.copy()
        alive = np.ones(len(j), dtype=bool)
        for k in range(self.n_step):
            step = j + k
            if k > 0:
                alive &= (step < self.written) & (self.episode_start[step % self.capacity] == start)
            s = step % self.capacity
            reward += np.where(alive, discount * self.rewards[s], 0.0).astype(np.float32)
            discount = np.where(alive, discount * self.env_discounts[s] * self.gamma, discount).astype(np.float32)
            last = np.where(alive, step, last)
        frame_slots = np.stack([self._stack(j - 1, start), self._stack(last, start)])
        return frame_slots, np.concatenate([self.actions[slots], reward[:, None], discount[:, None]], 1)

    def gather(self, j: np.ndarray, device: torch.device | None = None) -> Batch:
        """(obs, action, n-step reward, bootstrap discount, next obs) of valid transitions j, on `device` (default:
        the frames' device). No step waits for the device."""
        device = self.frames.device if device is None else device
        frame_slots, values = self.indices(j)
        idx = to_device(torch.from_numpy(frame_slots.reshape(-1)), self.frames.device)
        pinned = self.frames.device.type == "cpu" and device.type == "cuda"  # a host gather bound for a GPU
        stacks = torch.empty(
            (len(idx), *self.frames.shape[1:]), dtype=torch.uint8, device=self.frames.device, pin_memory=pinned
        )
        torch.index_select(self.frames, 0, idx, out=stacks)
        obs, next_obs = stacks.to(device, non_blocking=True).view(2, len(j), -1, *self.frames.shape[2:])
        values = to_device(torch.from_numpy(values).to(torch.get_default_dtype()), device)
        act_dim = self.actions.shape[1]
        return Batch(obs, values[:, :act_dim], values[:, act_dim], values[:, act_dim + 1], next_obs)

    def state_dict(self) -> dict:
        """The written slots only, as tensors (torch.save writes those without pickling), and the counters;
        the sampling RNG is saved with the other RNGs."""
        n = min(self.written, self.capacity)
        arrays = ("frames", "actions", "rewards", "env_discounts", "episode_start")
        return {k: filled_part(getattr(self, k), n) for k in arrays} | {
            "written": self.written,
            "open_episode": self.open_episode,
        }

    def load_state_dict(self, state: dict) -> None:
        self.written, self.open_episode = state["written"], state["open_episode"]
        self.frames[: len(state["frames"])] = state["frames"]
        for k in ("actions", "rewards", "env_discounts", "episode_start"):
            getattr(self, k)[: len(state[k])] = state[k].numpy()

    def sample(self, n: int, device: torch.device) -> Batch:
        """n transitions drawn uniformly from the valid ones (rejection sampling over the ring)."""
        oldest = max(0, self.written - self.capacity)
        j = self.rng.integers(oldest, self.written, n)
        for _ in range(100):
            bad = ~self.valid(j)
            if not bad.any():
                break
            j[bad] = self.rng.integers(oldest, self.written, int(bad.sum()))
        else:
            raise RuntimeError("the replay buffer holds too few complete transitions to sample from")
        return self.gather(j, device)


def describe_memory(rb: FrameReplayBuffer) -> str:
    frame_bytes = rb.frames[0].nbytes
    per_slot = rb.nbytes / rb.capacity
    on_host = rb.frames.device.type == "cpu"
    where = "in host memory, committed as the buffer fills" if on_host else f"on {rb.frames.device}, allocated at once"
    return (
        f"replay buffer: {rb.capacity} frames x {per_slot:.0f} B = {rb.nbytes / 2**30:.2f} GiB at capacity "
        f"({per_slot / frame_bytes:.3f}x one {'x'.join(map(str, rb.frames.shape[1:]))} "
        f"uint8 frame per slot; frames {where})"
    )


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
    if args.encoder_norm not in ("none", "bn"):
        raise ConfigError(f"--encoder-norm must be none or bn, got {args.encoder_norm!r}.")
    batch_norms = {"bn", "brn"} & {args.actor_norm, args.critic_norm, args.encoder_norm}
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
    for flag, value in (
        ("--total-timesteps", args.total_timesteps),
        ("--eval-freq", args.eval_freq),
        ("--eval-episodes", args.eval_episodes),
        ("--log-freq", args.log_freq),
        ("--update-every-steps", args.update_every_steps),
        ("--n-step", args.n_step),
        ("--frame-stack", args.frame_stack),
        ("--action-repeat", args.action_repeat),
        ("--feature-dim", args.feature_dim),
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
        ("--stddev-clip", args.stddev_clip, "[0, inf)"),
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
    ):
        given = changed_flags(args, names) if off and args.resume is None else []
        if given:
            raise ConfigError(f"{why}, so {' and '.join(given)} would do nothing: {fix}.")
    widths = [("--actor-hidden", w) for w in args.actor_hidden] + [("--critic-hidden", w) for w in args.critic_hidden]
    for flag, width in widths:
        if width < 1:
            raise ConfigError(f"{flag} widths must be positive, got {width}.")
    if args.learning_starts >= args.total_timesteps:
        raise ConfigError(
            f"--learning-starts {args.learning_starts} must be below --total-timesteps {args.total_timesteps} (both in "
            "frames), or no update would ever run."
        )
    if args.learning_starts // args.action_repeat < args.n_step:
        raise ConfigError(
            f"--learning-starts {args.learning_starts} frames are {args.learning_starts // args.action_repeat} agent "
            f"steps, fewer than --n-step {args.n_step}: no complete n-step window exists at the first update."
        )
    if args.buffer_size <= args.frame_stack + args.n_step:
        raise ConfigError(
            f"--buffer-size {args.buffer_size} cannot hold one frame stack and n-step window; use more than "
            f"--frame-stack + --n-step = {args.frame_stack + args.n_step} frames."
        )
    try:
        schedule(args.stddev_schedule, 0)
    except ValueError:
        raise ConfigError(
            f"--stddev-schedule {args.stddev_schedule!r} is not a DrQ-v2 schedule: use a number, "
            "linear(init,final,steps) or step_linear(init,final1,steps1,final2,steps2), with stds >= 0 and steps > 0."
        ) from None
    # the frames alone, for as many slots as this run can fill (DMC episodes are hundreds of agent steps,
    # each adding one first frame)
    needed = min(args.buffer_size, int(1.01 * (args.total_timesteps // args.action_repeat)) + 1) * 3 * IMAGE_SIZE**2
    if "SC_PHYS_PAGES" in getattr(os, "sysconf_names", {}):
        physical = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        if needed > 0.9 * physical:
            raise ConfigError(
                f"--buffer-size {args.buffer_size} needs {needed / 2**30:.1f} GiB of frames but this machine has "
                f"{physical / 2**30:.1f} GiB of memory; lower --buffer-size."
            )
    tasks = dmc_tasks()
    if args.env_id not in tasks:
        raise ConfigError(f"unknown --env-id {args.env_id!r}; valid ids are {', '.join(sorted(tasks))}.")
    check_rendering()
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
    if not norms & {"bn", "brn"}:  # the encoder's BatchNorm2d (--encoder-norm bn) keeps PyTorch's momentum and eps
        idle["no bn or brn layer in the heads"] = ("bn_momentum", "bn_eps")
    if "brn" not in norms:
        idle["no brn layer"] = ("brn_warmup_steps", "brn_rmax", "brn_dmax")
    if norms == {"none"}:
        idle["no norm layer"] = ("norm_position",)
    if args.actor_norm not in ("bn", "brn"):
        idle["no bn or brn layer in the actor"] = ("actor_modes",)
    if args.critic_norm not in ("bn", "brn"):
        idle["no bn or brn layer in the critics"] = ("critic_modes", "target_norm_stats")
    return [f"{flag} ({why})" for why, names in idle.items() for flag in changed_flags(args, names)]


def import_dm_control():
    """mujoco and dm_control load their OpenGL backend at import, so a missing one fails here; they are
    imported here rather than at the top so that the failure gets its one sentence."""
    try:
        from dm_control import manipulation, suite
    except (ImportError, OSError, RuntimeError, AttributeError) as e:
        raise ConfigError(GL_HELP.format(error=f"{type(e).__name__}: {e}")) from e
    return suite, manipulation


def dmc_tasks() -> dict[str, tuple[str, str]]:
    """--env-id -> (domain, task): every suite task as domain_task (suite.ALL_TASKS, as DrQ-v2 accepts: the
    BENCHMARKING set plus the extra quadruped, dog, ... tasks; ball_in_cup_catch also as DrQ-v2's cup_catch),
    and the manipulation task reach_duplo (dm_control's reach_duplo_vision)."""
    suite, _ = import_dm_control()
    tasks = {f"{domain}_{task}": (domain, task) for domain, task in suite.ALL_TASKS}
    tasks["cup_catch"] = ("ball_in_cup", "catch")
    tasks["reach_duplo"] = ("manipulation", "reach_duplo_vision")
    return tasks


GL_HELP = (
    "no OpenGL backend could render ({error}): on a headless Linux machine set MUJOCO_GL=egl "
    "(system package libegl1, with a GPU driver or Mesa) or MUJOCO_GL=osmesa (system package libosmesa6)."
)


def check_rendering() -> None:
    """A backend that imports may still fail to render (no display, no EGL device): render an empty world."""
    import mujoco
    from dm_control.mujoco import Physics

    try:
        Physics.from_xml_string("<mujoco/>").render(8, 8)
    except (OSError, RuntimeError, AttributeError, mujoco.FatalError) as e:
        raise ConfigError(GL_HELP.format(error=f"{type(e).__name__}: {e}")) from e


def package_versions() -> dict[str, str]:
    return {name: version(name) for name in ("torch", "dm_control", "mujoco", "numpy", "tyro", "tensorboard")}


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
