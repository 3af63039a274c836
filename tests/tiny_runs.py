"""Tiny runs of each script's real main, in this process, and a fingerprint of what a run leaves behind: every
logged scalar, the final state dicts of what a checkpoint holds (networks, optimizers with their hyperparameters,
replay buffer, temperature), the files written, the console, and what main handed to the environments, Weights and
Biases and torch.compile. A run takes 20 to 50 ms, so a test can afford one per flag (test_flags.py).

The environments are stand-ins where the real ones cost seconds or need a renderer: a 3-step Box task registered
with gymnasium for the MLP scripts (their real make_env builds it), PixelEnv (DrQ-v2) and make_env (SD-SAC) replaced
by fakes with random frames that record what main built them with. wandb is a stand-in module that records what
wandb.init was given, and torch.compile returns the function it is given (its call is what is recorded)."""

import hashlib
import re
import runpy
import sys
import types
from collections import deque

import gymnasium as gym
import numpy as np
import pytest
import torch
import tyro
from conftest import ROOT, load_script

MODULES = {
    name: load_script(name)
    for name in ("ddpg_mabn.py", "sac_mabn.py", "crossq_mabn.py", "drqv2_mabn.py", "sdsac_mabn.py")
}
MAKE_ENV = {name: m.make_env for name, m in MODULES.items() if hasattr(m, "make_env")}  # before any stand-in


class TinyTask(gym.Env):
    """A 3-step episode (then truncated) of a noisy linear system in [-1, 1]^obs_dim with actions in [-2, 2]^act_dim
    and a quadratic cost; renders a black 16x16 frame (for --capture-video)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, obs_dim: int = 3, act_dim: int = 1, render_mode: str | None = None):
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (obs_dim,), np.float32)
        self.action_space = gym.spaces.Box(-2.0, 2.0, (act_dim,), np.float32)
        self.render_mode = render_mode

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.t, self.state = 0, self.np_random.uniform(-1, 1, self.observation_space.shape).astype(np.float32)
        return self.state.copy(), {}

    def step(self, action):
        action = np.asarray(action, dtype=np.float32)
        reward = float(-np.square(self.state).sum() - 0.1 * np.square(action).sum())
        noise = self.np_random.uniform(-0.1, 0.1, self.state.shape)
        self.state = np.clip(0.8 * self.state + 0.2 * action.mean() + noise, -1, 1).astype(np.float32)
        self.t += 1
        return self.state.copy(), reward, False, self.t == 3, {}

    def render(self):
        return np.zeros((16, 16, 3), np.uint8)


for _id, _kwargs in (("FlagTiny-v0", {}), ("FlagTiny2-v0", {"obs_dim": 2, "act_dim": 2})):
    if _id not in gym.registry:
        gym.register(_id, entry_point=TinyTask, kwargs=_kwargs)


class FakePixelEnv:
    """drqv2_mabn.py's PixelEnv interface on random 16x16 frames (3 * frame_stack channels, no rendering): episodes of
    4 agent steps, the last a truncation (discount 1); the reward depends on the action. `made` records what main
    built each env with."""

    made: list = []

    def __init__(self, env_id: str, seed: int, frame_stack: int, action_repeat: int):
        FakePixelEnv.made.append((env_id, seed, frame_stack, action_repeat))
        self.random = np.random.RandomState(seed)
        self.obs_shape, self.act_dim, self.action_repeat = (3 * frame_stack, 16, 16), 2, action_repeat
        self.frames: deque = deque(maxlen=frame_stack)

    def _frame(self) -> np.ndarray:
        return self.random.randint(0, 256, (3, 16, 16), dtype=np.uint8)

    def reset(self) -> np.ndarray:
        self.t, frame = 0, self._frame()
        for _ in range(self.frames.maxlen):
            self.frames.append(frame)
        return np.concatenate(self.frames)

    def step(self, action: np.ndarray):
        self.t += 1
        self.frames.append(self._frame())
        reward = float(self.action_repeat * (1.0 - np.square(action).mean()))
        return np.concatenate(self.frames), reward, 1.0, self.t == 4

    @property
    def frame(self) -> np.ndarray:
        return self.frames[-1]

    def close(self) -> None:
        pass


class FakeAtari(gym.Env):
    """sdsac_mabn.py's make_env result in miniature: stacks of 4 random 36x36 frames (the smallest the Nature-DQN
    convolutions take), 3 actions, episodes of 3 steps (terminated in training, truncated in evaluation)."""

    observation_space = gym.spaces.Box(0, 255, (4, 36, 36), np.uint8)
    action_space = gym.spaces.Discrete(3)

    def __init__(self, train: bool):
        self.train, self.game_over = train, True

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self.np_random.integers(0, 256, (4, 36, 36), dtype=np.uint8), {}

    def step(self, action):
        self.t += 1
        obs = self.np_random.integers(0, 256, (4, 36, 36), dtype=np.uint8)
        end = self.t == 3
        return obs, float(action == 1), end and self.train, end and not self.train, {}


def fake_atari_env(made: list):
    """A make_env for sdsac_mabn.py that builds FakeAtari and records in `made` what it was given."""

    def make_env(env_id, seed, train, max_frames, video_dir=None, video_every=1):
        made.append((env_id, seed, train, max_frames, video_dir is not None, video_every))
        env = gym.wrappers.RecordEpisodeStatistics(FakeAtari(train))
        env.action_space.seed(seed)
        return env

    return make_env


# the tiny configuration of each script: a few updates after a short warm-up, and one evaluation at the end
TINY = {
    "ddpg_mabn.py": dict(
        env_id="FlagTiny-v0", total_timesteps=4, learning_starts=2, batch_size=2, buffer_size=3, actor_hidden=(4,), critic_hidden=(4,)
    ),
    "sac_mabn.py": dict(
        env_id="FlagTiny-v0", total_timesteps=4, learning_starts=2, batch_size=2, buffer_size=3, actor_hidden=(4,), critic_hidden=(4,)
    ),
    "crossq_mabn.py": dict(
        env_id="FlagTiny-v0", total_timesteps=5, learning_starts=2, batch_size=2, buffer_size=3, actor_hidden=(4,), critic_width=4
    ),
    "drqv2_mabn.py": dict(
        env_id="cartpole_swingup", total_timesteps=18, learning_starts=6, batch_size=2, buffer_size=8, feature_dim=3, actor_hidden=(4,), critic_hidden=(4,)
    ),
    "sdsac_mabn.py": dict(
        env_id="ALE/Pong-v5", total_timesteps=9, learning_starts=3, update_frequency=2, batch_size=2, buffer_size=9, actor_hidden=(4,), critic_hidden=(4,)
    ),
}  # fmt: skip
COMMON = dict(eval_freq=1000, eval_episodes=1, log_freq=1, checkpoint_freq=0)


class Differs(Exception):
    """Raised where a run already differs from its reference (what it built, a logged value): the rest of the run is
    not needed to tell them apart."""


class Writer:
    """SummaryWriter's part that the run block uses, keeping the scalars (the hyperparameters text lists every flag,
    so it is no effect of one). With `expected` (the reference's scalars) set, the first one that differs stops the
    run."""

    expected: list | None = None

    def __init__(self, log_dir: str, purge_step: int | None = None):
        self.scalars: list[tuple[str, int, float]] = []
        Writer.last = self

    def add_scalar(self, tag: str, value, step: int) -> None:
        if tag == "charts/SPS":  # the clock's
            return
        self.scalars.append((tag, int(step), float(value)))
        n, expected = len(self.scalars), Writer.expected
        if expected is not None and (n > len(expected) or expected[n - 1] != self.scalars[-1]):
            raise Differs(f"scalar {n}: {self.scalars[-1]}")

    def add_text(self, tag: str, text: str) -> None:
        pass

    def close(self) -> None:
        pass


def digest(x) -> str:
    """A short hash of nested containers of tensors, arrays and plain values (exact: every bit counts)."""
    h = hashlib.sha1()

    def feed(v):
        if isinstance(v, torch.Tensor):
            v = v.detach().cpu()
            h.update(f"T{tuple(v.shape)}{v.dtype}".encode())
            h.update(v.reshape(-1).view(torch.uint8).numpy().tobytes())
        elif isinstance(v, np.ndarray):
            h.update(f"A{v.shape}{v.dtype}".encode())
            h.update(np.ascontiguousarray(v).tobytes())
        elif isinstance(v, dict):
            for k in sorted(v, key=str):
                h.update(f"K{k}".encode())
                feed(v[k])
        elif isinstance(v, (list, tuple)):
            h.update(f"L{len(v)}".encode())
            for item in v:
                feed(item)
        else:
            h.update(repr(v).encode())

    feed(x)
    return h.hexdigest()[:12]


def state_of(obj) -> str:
    """What a checkpoint would save of one object (an optimizer's hyperparameters are in its param_groups)."""
    return digest(obj.detach() if isinstance(obj, torch.Tensor) else obj.state_dict())


def timeless(value):
    """A run directory's name (or a string holding one) with its time stamp masked."""
    return re.sub(r"__\d{9,}", "__<time>", value) if isinstance(value, str) else value


def console(text: str) -> list[str]:
    """The script's own lines, with what depends on the clock (the run directory's time stamp, SPS, ETA) masked;
    Python's warnings are left out (each is shown once per process, so only the first run of a process shows it)."""
    keep = []
    for line in text.splitlines():
        if "Warning:" in line or line.startswith("  "):
            continue
        keep.append(re.sub(r"(SPS|ETA) \S+", r"\1 <t>", timeless(line)))
    return keep


def install(monkeypatch, tmp_path, script: str, namespace: dict | None = None) -> dict:
    """Put the stand-ins into the script's globals (its module's, or `namespace`, the globals of the script run as
    __main__) for runs in tmp_path; return the record they fill."""
    target = vars(MODULES[script]) if namespace is None else namespace
    record = {"made": [], "wandb": [], "compiled": 0, "videos": []}
    tmp_path.mkdir(parents=True, exist_ok=True)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setitem(target, "SummaryWriter", Writer)
    monkeypatch.setitem(target, "package_versions", lambda: {})  # config.json's versions: 20 ms, no flag's effect
    wandb = types.ModuleType("wandb")
    # config lists every flag; the run's name ends with the clock's time stamp
    wandb.init = lambda **kw: record["wandb"].append({k: timeless(v) for k, v in kw.items() if k != "config"})
    monkeypatch.setitem(sys.modules, "wandb", wandb)

    def compile(fn, **kwargs):
        record["compiled"] += 1
        return fn

    monkeypatch.setattr(torch, "compile", compile)
    if "SOFT_Q_BIAS_STATES" in target:
        # the soft Q-bias estimate on 4 states (tested in full elsewhere)
        monkeypatch.setitem(target, "SOFT_Q_BIAS_STATES", 4)
    if script == "drqv2_mabn.py":
        monkeypatch.setattr(FakePixelEnv, "made", record["made"])
        monkeypatch.setitem(target, "PixelEnv", FakePixelEnv)
        monkeypatch.setitem(target, "check_rendering", lambda: None)  # an EGL context per run; test_drqv2.py checks it
        # the video's frames, not the file (ffmpeg: a tenth of a second; test_drqv2.py writes one)
        monkeypatch.setattr(
            target["imageio"], "mimsave", lambda path, frames, **kw: record["videos"].append((path, len(frames)))
        )
    elif script == "sdsac_mabn.py":
        monkeypatch.setitem(target, "make_env", fake_atari_env(record["made"]))
    else:
        real = target["make_env"] if namespace is not None else MAKE_ENV[script]

        def make_env(env_id, seed, video_dir=None, video_every=1):
            record["made"].append((env_id, seed, video_dir is not None, video_every))
            return real(env_id, seed)  # no video written (a tenth of a second; test_sac_terms.py writes one)

        monkeypatch.setitem(target, "make_env", make_env)
    return record


def tiny_args(script: str, **flags):
    m = MODULES[script]
    return m.Args(**TINY[script] | COMMON | flags)


def run(
    script: str, monkeypatch, tmp_path, capsys, built: dict | None = None, reference: dict | None = None, **flags
) -> dict:
    """One tiny run of `script` with `flags` over TINY and COMMON: its fingerprint, or {"refused": message}. "setup" is
    the part fixed when training starts (what main built, and handed to the environments, wandb and torch.compile).
    Where the run differs from `reference` at its setup or at a logged value it stops there, its fingerprint
    {"differs": where} (and "setup"). `built`, when given, is
    filled with what main built as soon as it has (the objects a checkpoint holds, by name, and the Run under "run"),
    so that a stand-in can read them during the run."""
    m = MODULES[script]
    record = install(monkeypatch, tmp_path, script)
    real_start = m.Run.start
    saved = {} if built is None else built
    fingerprint = {}

    def start(self, objects, generators, *args, **kwargs):
        saved.update(objects, run=self)
        state = {name: state_of(obj) for name, obj in objects.items()}
        fingerprint["setup"] = digest([state, record, torch.are_deterministic_algorithms_enabled()])
        if reference is not None and fingerprint["setup"] != reference["setup"]:
            raise Differs("setup")
        return real_start(self, objects, generators, *args, **kwargs)

    monkeypatch.setattr(m.Run, "start", start)
    monkeypatch.setattr(Writer, "expected", None if reference is None else reference["scalars"])
    capsys.readouterr()
    try:
        summary = m.main(tiny_args(script, **flags))
    except m.ConfigError as e:
        return {"refused": str(e)}
    except Differs as e:
        return fingerprint | {"differs": str(e)}
    finally:
        monkeypatch.setattr(m.Run, "start", real_start)
        monkeypatch.setattr(Writer, "expected", None)
    run_dir = tmp_path / summary["run_dir"]
    out = capsys.readouterr()
    files = {}
    for path in sorted(p for p in run_dir.rglob("*") if p.is_file()):
        name = str(path.relative_to(run_dir))
        if path.suffix == ".pt":  # a checkpoint: what it holds; model.pt: its state dicts
            content = torch.load(path, weights_only=False)
            files[name] = sorted(content["objects"]) if "objects" in content else digest(content)
        elif name not in ("config.json", "summary.json"):  # config.json lists every flag
            files[name] = path.stat().st_size
    return fingerprint | {
        "scalars": Writer.last.scalars,
        "summary": {k: v for k, v in summary.items() if k not in ("wall_time_s", "update_sps", "run_dir")},
        "run_dir": timeless(summary["run_dir"]),
        "objects": {name: state_of(obj) for name, obj in saved.items() if name != "run"},
        "files": files,
        "console": console(out.out) + console(out.err),
        "made": record["made"],
        "wandb": record["wandb"],
        "compiled": record["compiled"],
        "videos": [(timeless(path), n) for path, n in record["videos"]],
        "deterministic": torch.are_deterministic_algorithms_enabled(),
    }


def run_as_main(script: str, monkeypatch, tmp_path, patch=None, **flags) -> int:
    """`python <script>` with `flags` over TINY and COMMON, in this process (a new one would import torch again, for
    seconds): the script's code runs as __main__, and its tyro.cli call, once every name of the script is defined,
    puts the stand-ins and `patch(namespace)` into its globals and returns the Args. The exit status."""

    def cli(args_class):
        namespace = sys.modules[args_class.__module__].__dict__  # the script's globals while it runs as __main__
        install(monkeypatch, tmp_path, script, namespace)
        if patch is not None:
            patch(namespace)
        return args_class(**TINY[script] | COMMON | flags)

    monkeypatch.setattr(tyro, "cli", cli)
    with pytest.raises(SystemExit) as exit:
        runpy.run_path(str(ROOT / script), run_name="__main__")
    return exit.value.code


def differences(a: dict, b: dict) -> list[str]:
    """The parts of two fingerprints that differ."""
    return sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
