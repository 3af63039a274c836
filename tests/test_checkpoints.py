"""Checkpoints and exact resume, for every script: a training killed with SIGTERM mid-way writes a checkpoint
and exits 130; the checkpoint loaded into a fresh process and written again is bit for bit the same (networks,
optimizers, norm buffers, RNGs, replay buffer, counters); the resumed run completes in the same run directory
with its TensorBoard steps monotone and without duplicates or gaps; broken, newer or mismatched checkpoints
are refused in one sentence."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import ROOT, load_script, scalar_tags

# per script: tiny flags (warm-up 100 steps or frames), total steps, checkpoint interval, log interval
TINY_MLP = "--learning-starts 100 --batch-size 8 --actor-hidden 8 8 --critic-hidden 8 8 --buffer-size 5000"
CASES = {
    "ddpg_mabn.py": (f"--env-id Pendulum-v1 {TINY_MLP}", 600, 200, 50),
    "sac_mabn.py": (f"--env-id Hopper-v4 {TINY_MLP}", 600, 200, 50),
    "crossq_mabn.py": (
        "--env-id Hopper-v4 --learning-starts 100 --batch-size 8 --actor-hidden 8 8 --critic-width 16 --buffer-size 5000 --brn-warmup-steps 150",
        600,
        200,
        50,
    ),
    "drqv2_mabn.py": (
        "--env-id cartpole_swingup --action-repeat 8 --learning-starts 160 --batch-size 4 --feature-dim 4 --actor-hidden 8 8"
        " --critic-hidden 8 8 --buffer-size 3000",
        800,
        240,
        40,
    ),
    "sdsac_mabn.py": (
        "--learning-starts 100 --batch-size 4 --buffer-size 2000 --actor-hidden 8 --critic-hidden 8 --update-frequency 4"
        " --max-episode-frames 1000",
        600,
        200,
        40,
    ),
}


def train_until_sigterm(script: str, flags: list[str], tmp_path) -> subprocess.Popen:
    """Start a training through the CLI and send it SIGTERM once its first periodic checkpoint exists."""
    env = os.environ | {"MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / script), *flags],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.time() + 600  # a guard against a hang only: a slow or busy machine may take minutes
    while not list(tmp_path.glob("runs/*/checkpoints/step_*.pt")) and proc.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    proc.send_signal(signal.SIGTERM)
    proc.stdout_text, proc.stderr_text = proc.communicate(timeout=600)
    return proc


def assert_same(a, b, where: str = "") -> None:
    """Bit-for-bit equality of nested checkpoint contents."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and a.shape == b.shape, where
        assert torch.equal(a, b), where
    elif isinstance(a, np.ndarray):
        assert np.array_equal(a, b), where
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), (where, a.keys() ^ b.keys())
        for k in a:
            assert_same(a[k], b[k], f"{where}/{k}")
    elif isinstance(a, list | tuple):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{where}[{i}]")
    else:
        assert a == b, (where, a, b)


@pytest.mark.parametrize("script", list(CASES))
def test_sigterm_checkpoint_roundtrip_resume_and_refusals(script, tmp_path, monkeypatch, request):
    flags, total, freq, log_freq = CASES[script]
    flags = [
        *flags.split(),
        "--total-timesteps",
        str(total),
        "--checkpoint-freq",
        str(freq),
        "--log-freq",
        str(log_freq),
    ]
    flags += ["--eval-freq", str(10 * total), "--eval-episodes", "1"]

    # SIGTERM mid-way: a checkpoint, status interrupted, exit 130
    proc = train_until_sigterm(script, flags, tmp_path)
    assert proc.returncode == 130, proc.stderr_text[-3000:]
    (run_dir,) = (tmp_path / "runs").iterdir()
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "interrupted" and freq <= summary["steps"] < total
    assert (
        f"SIGTERM: wrote {os.path.join('runs', run_dir.name, 'checkpoints', 'step_' + str(summary['steps']) + '.pt')}"
        in proc.stderr_text
    )
    module = load_script(script)
    ckpts = module.checkpoint_files(str(run_dir / "checkpoints"))
    stopped = ckpts[-1]
    assert stopped.endswith(f"step_{summary['steps']}.pt") and len(ckpts) == 2

    # a fresh process loads it and, running no step, writes it again: everything is bit for bit the same
    monkeypatch.chdir(tmp_path)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny networks on shared cores: one thread is several times faster
    request.addfinalizer(lambda: torch.set_num_threads(threads))
    before = torch.load(stopped, weights_only=False)
    again = module.main(module.Args(resume=stopped, total_timesteps=before["step"]))
    assert again["status"] == "completed" and again["steps"] == before["step"]
    after = torch.load(stopped, weights_only=False)
    assert {"buffer", "actor"} <= before["objects"].keys()
    buffer, buffer_after = before["objects"].pop("buffer"), after["objects"].pop("buffer")
    if "written" in buffer:
        # frame buffers store the resumed env's reset frame at once, and SD-SAC's ends the interrupted
        # episode as a truncation: the saved slots are unchanged but for that mark
        n = buffer["written"]
        assert buffer_after["written"] == n + 1
        if "ends" in buffer:
            assert buffer_after["ends"][n - 2] == 1
            buffer_after["ends"][n - 2] = buffer["ends"][n - 2]
        buffer = {k: v for k, v in buffer.items() if isinstance(v, torch.Tensor)}
        buffer_after = {k: buffer_after[k][:n] for k in buffer}
    assert_same(buffer, buffer_after, "buffer")
    assert_same(before["objects"], after["objects"], "objects")
    assert_same(before["loop"]["summary"], after["loop"]["summary"], "summary")
    assert_same(before["loop"]["metrics"], after["loop"]["metrics"], "metrics")
    rng_before, rng_after = before["rng"], after["rng"]
    del rng_before["generators"]["env"], rng_after["generators"]["env"]  # the env restarted from a reset
    assert_same(rng_before, rng_after, "rng")
    assert after["config"] | {"total_timesteps": total, "resume": None} == before["config"]

    # resume from the run directory: it completes there, with TensorBoard steps continuing
    done = module.main(module.Args(resume=str(run_dir), total_timesteps=total))
    assert done["status"] == "completed" and done["steps"] == total and done["run_dir"] == str(run_dir)
    assert json.loads((run_dir / "summary.json").read_text())["status"] == "completed"
    steps = [s for s, _ in scalar_tags(run_dir)["charts/SPS"]]
    assert steps == sorted(set(steps)) and steps[-1] >= total - log_freq, steps
    assert len(set(np.diff(steps[:-1]))) == 1, steps  # evenly spaced: no gap, no duplicate

    # a truncated checkpoint is refused, naming the previous one, which still loads
    previous, newest = module.checkpoint_files(str(run_dir / "checkpoints"))
    data = Path(newest).read_bytes()
    Path(newest).write_bytes(data[: len(data) // 2])
    for path in (newest, str(run_dir)):
        with pytest.raises(module.ConfigError, match=f"corrupt or truncated .*--resume {previous}"):
            module.main(module.Args(resume=path, total_timesteps=total))
    assert module.read_checkpoint(previous)["step"] == int(previous.rsplit("_", 1)[1][:-3])

    # flags that change the run are named; newer formats, other scripts and missing files are refused
    with pytest.raises(module.ConfigError, match=r"with --actor-hidden, --env-id changed"):
        module.main(module.Args(resume=previous, env_id="Other-v0", actor_hidden=(3,)))
    ckpt = torch.load(previous, weights_only=False)
    torch.save(ckpt | {"format": module.CHECKPOINT_FORMAT + 1}, tmp_path / "newer.pt")
    with pytest.raises(module.ConfigError, match="newer than this script's"):
        module.read_checkpoint(str(tmp_path / "newer.pt"))
    # bug caught: a checkpoint of an older format (other contents, e.g. CrossQ's env-unit actions) resumed silently
    torch.save(ckpt | {"format": module.CHECKPOINT_FORMAT - 1}, tmp_path / "older.pt")
    with pytest.raises(module.ConfigError, match="older than this script's"):
        module.read_checkpoint(str(tmp_path / "older.pt"))
    torch.save(ckpt | {"script": "other_mabn.py"}, tmp_path / "other.pt")
    with pytest.raises(module.ConfigError, match="written by other_mabn.py"):
        module.read_checkpoint(str(tmp_path / "other.pt"))
    with pytest.raises(module.ConfigError, match="no such checkpoint"):
        module.read_checkpoint(str(tmp_path / "missing.pt"))


def test_no_checkpoint_buffer_resumes_and_refills(tmp_path, monkeypatch, capsys, request):
    module = load_script("sac_mabn.py")
    monkeypatch.chdir(tmp_path)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    request.addfinalizer(lambda: torch.set_num_threads(threads))
    tiny = dict(
        env_id="Pendulum-v1",
        learning_starts=100,
        batch_size=8,
        actor_hidden=(8, 8),
        critic_hidden=(8, 8),
        buffer_size=5000,
    )
    tiny |= dict(eval_freq=10_000, eval_episodes=1, log_freq=50)
    first = module.main(module.Args(**tiny, total_timesteps=300, checkpoint_freq=200, checkpoint_buffer=False))
    last = module.checkpoint_files(os.path.join(first["run_dir"], "checkpoints"))[-1]
    assert last.endswith("step_300.pt") and "buffer" not in torch.load(last, weights_only=False)["objects"]
    done = module.main(module.Args(resume=first["run_dir"], total_timesteps=600))
    assert "holds no replay buffer" in capsys.readouterr().err
    # the resumed run collects --learning-starts 100 steps again: updates at steps 400..599 only
    assert done["status"] == "completed" and done["updates"] == first["updates"] + 200 == 400


def test_batchrenorm_warmup_counter_survives_a_checkpoint():
    module = load_script("crossq_mabn.py")
    online = module.BatchRenorm(4, momentum=0.01, eps=1e-3, warmup_steps=3, rmax=3.0, dmax=5.0)
    for _ in range(5):
        online(torch.randn(1, 4, 8))
    restored = module.BatchRenorm(4, momentum=0.01, eps=1e-3, warmup_steps=3, rmax=3.0, dmax=5.0)
    restored.load_state_dict(online.state_dict())
    assert restored.host_steps == online.host_steps == int(restored.num_batches_tracked) == 5
    x = torch.randn(1, 4, 8)
    assert torch.equal(online(x), restored(x))  # both past the warmup: the renormalizing branch


def test_studies_runner_resumes_a_preempted_run(tmp_path):
    """benchmark/studies.py: submitit's checkpoint hook (SLURM preemption or timeout) sends the script SIGTERM and
    requeues the run; the requeued job resumes it from its checkpoint instead of starting again."""
    import importlib.util
    import threading

    spec = importlib.util.spec_from_file_location("studies", ROOT / "benchmark" / "studies.py")
    studies = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(studies)
    flags = {
        "total-timesteps": "1500",
        "learning-starts": "100",
        "checkpoint-freq": "200",
        "batch-size": "8",
        "buffer-size": "5000",
    }
    flags |= {
        "actor-hidden": "8 8",
        "critic-hidden": "8 8",
        "eval-freq": "30000",
        "eval-episodes": "1",
        "log-freq": "50",
    }
    run = studies.Run("t", "tiny", "ddpg_mabn.py", "Pendulum-v1", 1, tuple(flags.items()))
    job, status = studies.Execute(), []
    thread = threading.Thread(target=lambda: status.append(job(run, str(tmp_path))))
    thread.start()
    folder = studies.run_folder(tmp_path, run)
    deadline = time.time() + 600  # a guard against a hang only: a slow or busy machine may take minutes
    while not list(folder.glob("runs/*/checkpoints/step_*.pt")) and thread.is_alive() and time.time() < deadline:
        time.sleep(0.02)
    requeued = job.checkpoint(run, str(tmp_path))
    thread.join(60)
    assert job.proc.returncode == 130 and status[0].startswith("failed (exit 130")
    assert isinstance(requeued.function, studies.Execute) and requeued.args == (run, str(tmp_path))
    assert requeued.function(*requeued.args) == "completed"
    (run_dir,) = (folder / "runs").iterdir()
    assert json.loads((run_dir / "summary.json").read_text())["steps"] == 1500
    assert "resumed runs/" in (folder / "stdout.log").read_text()
