"""The pasted run-setup block (tested once, on sac_mabn.py: the copies are identical) and the BN reference pass
that the Q bias uses when Critic-I runs in T."""

import io
import os

import numpy as np
import pytest
import torch
from conftest import load_script

sac = load_script("sac_mabn.py")


def test_setup_torch_sets_the_cublas_variable_before_determinism(monkeypatch):
    # bugs caught: use_deterministic_algorithms(True) before CUBLAS_WORKSPACE_CONFIG is set (cuBLAS raises on CUDA),
    # warn_only left off on CUDA, determinism's NaN fill of every new tensor left on (a cost on every allocation)
    seen = {}
    monkeypatch.setattr(torch.utils.deterministic, "fill_uninitialized_memory", True)

    def record(mode, warn_only=False):
        seen.update(mode=mode, warn_only=warn_only, cublas=os.environ.get("CUBLAS_WORKSPACE_CONFIG"))

    monkeypatch.delenv("CUBLAS_WORKSPACE_CONFIG", raising=False)
    monkeypatch.setattr(torch, "use_deterministic_algorithms", record)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    device = sac.setup_torch(3, cuda=True, deterministic=True)
    assert device.type == "cuda"
    assert seen == {"mode": True, "warn_only": True, "cublas": ":4096:8"}
    assert torch.utils.deterministic.fill_uninitialized_memory is False
    assert torch.backends.cudnn.deterministic and not torch.backends.cudnn.benchmark
    assert sac.setup_torch(3, cuda=False, deterministic=True).type == "cpu" and seen["warn_only"] is False
    # seeding: the same seed gives the same draws
    sac.setup_torch(3, cuda=False, deterministic=False)
    a = (np.random.rand(), torch.rand(1).item())
    sac.setup_torch(3, cuda=False, deterministic=False)
    assert a == (np.random.rand(), torch.rand(1).item()) and seen["mode"] is False


@pytest.mark.parametrize(
    "value, interval, ok",
    [
        (1.0, "[0, 1]", True),
        (1.5, "[0, 1]", False),
        (0.0, "(0, 1]", False),
        (0.0, "[0, 1]", True),
        (1.0, "[0, 1)", False),
        (1e9, "(0, inf)", True),
        (-1, "[0, inf)", False),
        (float("nan"), "[0, 1]", False),
        (None, "(0, 1]", True),
    ],
)
def test_check_range(value, interval, ok):
    # bug caught: an open bound treated as closed (or the reverse), NaN let through
    if ok:
        sac.check_range("--x", value, interval)
    else:
        with pytest.raises(sac.ConfigError, match=r"--x must be in .*, got"):
            sac.check_range("--x", value, interval)


def test_discounted_returns_and_q_bias():
    # bugs caught: gamma applied to the wrong step, a reversed return, the bias normalized by the wrong mean
    np.testing.assert_allclose(sac.discounted_returns([1.0, 2.0, 4.0], 0.5), [1 + 0.5 * 2 + 0.25 * 4, 2 + 0.5 * 4, 4])
    q, g = np.array([3.0, 1.0]), np.array([2.0, 2.0])
    bias = (q - g) / (2.0 + 1e-3)
    assert sac.q_bias(q, g) == pytest.approx(
        {"diagnostics/q_bias_mean": bias.mean(), "diagnostics/q_bias_std": bias.std()}
    )


def test_progress_lines_for_a_file_and_a_terminal(monkeypatch):
    # bug caught: no progress at all, a live \r bar written into a log file, or a line per step
    out = io.StringIO()
    clock = iter([0.0, 30.0, 61.0, 62.0, 130.0])
    monkeypatch.setattr(sac.time, "time", lambda: next(clock))
    progress = sac.Progress(1000, stream=out)
    progress.last_return = 12.5
    for step in (10, 20, 30, 40):
        progress.step(step)
    lines = out.getvalue().splitlines()
    assert len(lines) == 2 and "\r" not in out.getvalue()
    assert (
        lines[0].startswith("step 20/1000 (2.0%)")
        and "last return 12.5" in lines[0]
        and "0.3 steps/s" in lines[0]
        and "ETA 00:49:49" in lines[0]
    )

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    tty = Terminal()
    clock = iter([0.0, 1.0, 1.1, 2.0])
    progress = sac.Progress(100, stream=tty)
    for step in (1, 2, 3):
        progress.step(step)
    assert tty.getvalue().count("\r") >= 2 and "\n" not in tty.getvalue()


def eta_seconds(line: str) -> float:
    h, m, s = (int(x) for x in line.rsplit("ETA ", 1)[1].split(":"))
    return 3600 * h + 60 * m + s


def test_progress_eta_follows_the_recent_rate_not_the_warm_up(monkeypatch):
    # bugs caught: steps per second (and so the ETA) averaged since the start, the warm-up's fast random steps in it
    # (Humanoid: 00:24:56 early on, 06:37:45 at 3 minutes, where 22 hours are left); restart() that keeps the steps
    # before it; a rate since the restart that never forgets a slower or faster phase; an ETA from the warm-up's
    # random steps while no update has run
    out, now = io.StringIO(), [0.0]
    monkeypatch.setattr(sac.time, "time", lambda: now[0])
    progress = sac.Progress(1_000_000, stream=out, every_s=5.0)
    progress.warmup_until = 5000
    lines, rate = {}, {}
    for t in range(1, 481):  # 470 random steps per second until step 5000, then 12.7 updates per second, from 180 s 25
        now[0] = float(t)
        rate[t] = 12.7 if t <= 180 else 25.0
        step = 470 * t if 470 * t < 5000 else 5000 + round(12.7 * (min(t, 180) - 5000 / 470) + 25.0 * max(t - 180, 0))
        if step >= 5000 and progress.warmup_until is not None:  # what the run does when updates start
            now[0] = 5000 / 470
            progress.restart(5000)
            progress.warmup_until, now[0] = None, float(t)
        progress.step(step)
        lines[t] = (out.getvalue().splitlines() or [""])[-1]
    assert lines[5].endswith("ETA after the warm-up (updates start at step 5000)")
    for t in (60, 180, 480):
        truth = (1_000_000 - int(lines[t].split()[1].split("/")[0])) / rate[t]
        assert eta_seconds(lines[t]) == pytest.approx(truth, rel=0.02), (t, lines[t])


def test_the_console_says_when_updates_start(tmp_path, monkeypatch, capsys):
    # bugs caught: no line when the updates start (the steps per second then fall, from about 470 to 12 on Humanoid,
    # without a word), a line per update, a line at another step than --learning-starts; the warm-up's progress lines
    # with an ETA from its random steps; the rate not restarted when the updates start
    restarts = []

    class EveryStep(sac.Progress):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self.every_s = 0.0

        def restart(self, step):
            restarts.append(step)
            super().restart(step)

    monkeypatch.setattr(sac, "Progress", EveryStep)
    monkeypatch.chdir(tmp_path)
    tiny = dict(
        env_id="Pendulum-v1", batch_size=8, actor_hidden=(8,), critic_hidden=(8,), eval_freq=1000, eval_episodes=1
    )
    assert (
        sac.main(sac.Args(**tiny, total_timesteps=30, learning_starts=20, checkpoint_freq=0))["status"] == "completed"
    )
    out = capsys.readouterr().out.splitlines()
    assert [line for line in out if line.startswith("updates")] == [
        "updates start now: step 20; steps/s and the ETA count from here"
    ]
    progress = {
        int(line.split()[1].split("/")[0]): line for line in out if line.startswith("step ") and " ETA " in line
    }
    assert sorted(progress) == list(range(1, 31))
    assert all(progress[s].endswith("ETA after the warm-up (updates start at step 20)") for s in range(1, 21))
    assert not any("warm-up" in progress[s] for s in range(21, 31)) and restarts == [20]


def test_a_second_ctrl_c_mid_step_ends_the_run_with_its_summary(tmp_path, monkeypatch):
    # bugs caught: the KeyboardInterrupt of a second Ctrl-C escaping main (no summary.json, a traceback), the run not
    # marked interrupted, or the step under way counted as done
    make_env = sac.make_env

    def interrupted_at_step_25(*args, **kwargs):
        env, steps = make_env(*args, **kwargs), []

        def step(action, real=env.step):
            steps.append(None)
            if len(steps) == 25:
                raise KeyboardInterrupt
            return real(action)

        env.step = step
        return env

    monkeypatch.setattr(sac, "make_env", interrupted_at_step_25)
    monkeypatch.chdir(tmp_path)
    tiny = dict(
        env_id="Pendulum-v1", batch_size=8, actor_hidden=(8,), critic_hidden=(8,), eval_freq=1000, eval_episodes=1
    )
    summary = sac.main(sac.Args(**tiny, total_timesteps=40, learning_starts=20, checkpoint_freq=0))
    assert summary["status"] == "interrupted" and summary["steps"] == 24 and summary["updates"] == 4
    assert sac.json.loads((tmp_path / summary["run_dir"] / "summary.json").read_text())["steps"] == 24


@pytest.mark.parametrize(
    "kind, position", [("bn", "after-linear"), ("bn", "before-linear"), ("brn", "after-linear"), ("ln", "after-linear")]
)
def test_with_batch_stats_is_the_t_pass_of_the_reference_batch(kind, position):
    # bugs caught: Q bias normalized with the evaluation states' own statistics (the old deepcopy-in-T), or with
    # the running ones, or a reference pass that moves running statistics
    torch.manual_seed(0)
    mlp = sac.MLP(3, (16, 16), 1, sac.NormConfig(kind, position, brn_warmup_steps=2), members=2)
    mlp.train()
    for _ in range(4):  # BatchRenorm past its warm-up
        mlp(torch.randn(32, 3) * 2 + 1)
    reference, states = torch.randn(32, 3), torch.randn(7, 3) * 3
    before = [b.clone() for b in mlp.buffers()]
    expected_reference = mlp(reference).detach()  # the real T pass (it moves the statistics: restore them)
    for b, saved in zip(mlp.buffers(), before, strict=True):
        b.copy_(saved)
    both = mlp.with_batch_stats(torch.cat([reference, states]), reference)
    torch.testing.assert_close(both[:, :32], expected_reference, atol=1e-5, rtol=1e-4)
    assert all(torch.equal(b, saved) for b, saved in zip(mlp.buffers(), before, strict=True))
    # each state is normalized with the reference's statistics, not its batch's: it does not depend on the others
    alone = mlp.with_batch_stats(states[:1], reference)
    torch.testing.assert_close(alone, both[:, 32:33], atol=1e-5, rtol=1e-4)
    if kind in ("bn", "brn"):
        own = mlp.with_batch_stats(states, states)
        assert not torch.allclose(own, both[:, 32:], atol=1e-3)


def test_show_warnings_once_survives_a_filter_change(monkeypatch):
    # bug caught: a plain filterwarnings("once"), which forgets what it showed when torch's lazy imports add a filter
    # (gymnasium's v4 deprecation warning then shows twice)
    import warnings

    shown = []
    with warnings.catch_warnings():
        warnings.resetwarnings()
        monkeypatch.setattr(warnings, "showwarning", lambda message, *args, **kwargs: shown.append(str(message)))
        sac.show_warnings_once()
        warnings.warn("env X is out of date", DeprecationWarning, stacklevel=1)
        warnings.filterwarnings("ignore", message="unrelated")  # what a lazy import does
        warnings.warn("env X is out of date", DeprecationWarning, stacklevel=1)
        warnings.warn("another warning", UserWarning, stacklevel=1)
    assert shown == ["env X is out of date", "another warning"]


@pytest.mark.parametrize("script", ["ddpg_mabn.py", "sac_mabn.py", "crossq_mabn.py"])
def test_the_paper_s_v4_tasks_start_without_gymnasium_s_warning_and_say_why_v4(script, monkeypatch):
    # bugs caught: show_warnings_once without its ignore filter for gymnasium's "out of date" warning (or with it
    # inserted before the "once" filter, which then wins), env_note not naming v4 as the paper's version
    import warnings

    m = sac if script == "sac_mabn.py" else load_script(script)
    shown = []
    with warnings.catch_warnings():
        warnings.resetwarnings()
        monkeypatch.setattr(warnings, "showwarning", lambda message, *args, **kwargs: shown.append(str(message)))
        m.show_warnings_once()
        m.make_env("Hopper-v4", 0).close()
        warnings.warn("The environment Hopper-v3 is gone", DeprecationWarning, stacklevel=1)  # others still show
    assert shown == ["The environment Hopper-v3 is gone"]
    assert m.env_note(m.Args(env_id="Humanoid-v4")).startswith("Humanoid-v4: MuJoCo v4, the version the paper ran")
    assert m.env_note(m.Args(env_id="Humanoid-v5")) == m.env_note(m.Args(env_id="Pendulum-v1")) == ""


@pytest.mark.parametrize(
    "script, env_id, modes",
    [
        ("sac_mabn.py", "Pendulum-v1", "EE"),
        ("crossq_mabn.py", "Pendulum-v1", "EE"),
        ("drqv2_mabn.py", "cartpole_swingup", "EE"),
        ("sdsac_mabn.py", "ALE/Pong-v5", "EE"),
        ("ddpg_mabn.py", "Pendulum-v1", "ET"),
    ],
)
def test_actor_modes_that_never_move_the_actor_statistics_warn(script, env_id, modes, monkeypatch, capsys):
    # bug caught: the warning removed (acting would silently run on the actor's initial running statistics)
    module = load_script(script)

    class Built(Exception):
        pass

    def stop_here(*args, **kwargs):
        raise Built

    monkeypatch.setattr(module.os, "makedirs", stop_here)  # the first thing main does after its checks
    for actor_modes, warns in ((modes, True), ("TT", False)):
        with pytest.raises(Built):
            module.main(module.Args(env_id=env_id, actor_modes=actor_modes))
        assert ("no pass updates" in capsys.readouterr().err) == warns


def test_track_without_wandb_is_refused_before_the_run_directory(tmp_path, monkeypatch):
    # bug caught: the wandb import tried after the run directory and config.json were written
    import builtins

    real_import = builtins.__import__

    def no_wandb(name, *args, **kwargs):
        if name == "wandb":
            raise ImportError(name)
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_wandb)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(sac.ConfigError, match="--track needs Weights and Biases"):
        sac.main(sac.Args(env_id="Pendulum-v1", track=True))
    assert not (tmp_path / "runs").exists()


def test_the_startup_line_carries_the_script_s_word_on_the_env(monkeypatch, tmp_path, capsys):
    # bug caught: Run.start leaving `about` out of the startup line
    import tiny_runs

    monkeypatch.setattr(tiny_runs.MODULES["sac_mabn.py"], "env_note", lambda args: f"{args.env_id}: a word on it")
    console = tiny_runs.run("sac_mabn.py", monkeypatch, tmp_path, capsys)["console"]
    assert console[0].startswith(
        "run runs/FlagTiny-v0__sac_mabn__1__<time> on cpu; FlagTiny-v0: a word on it; follow it with"
    )
