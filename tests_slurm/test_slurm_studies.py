"""benchmark/studies.py --slurm against a real SLURM cluster (issue 26): a small study as one job array, and
each fault a cluster brings (submitit's USR2 sent by hand, scontrol requeue, a hard kill, a time limit), each
ending with every run completed and nothing lost.

Run them all with `tests_slurm/run` (it brings up the one-node cluster of benchmark/slurm_local.sh, runs this
module and takes the cluster down again if it started it). `pytest tests` does not collect them; without a
cluster that answers `sinfo` they are skipped, or fail where SLURM_TESTS_REQUIRED=1 (as tests_slurm/run sets).

One study of four runs (pendulum-critic-i, Critic-I T and E x seeds 1, 2, --scale 0.08: 4000 steps, tiny
networks) takes every fault of its own: T/1 gets USR2 while it updates, T/2 `scontrol requeue`, E/1
SIGKILL to its step (then the study command runs again), E/2 none (it is compared with the local executor's run).
A study of one run is submitted with --no-wait and watched by the same command; another hits a 2-minute
--timeout-min. About 5 minutes on 2 cores.
"""

import os
import re
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from conftest import read_json, run_cli, scalar_tags  # noqa: E402


def default_partition() -> str | None:
    try:
        listing = subprocess.run(["sinfo", "-h", "-o", "%P"], capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return None
    names = listing.stdout.split() if listing.returncode == 0 else []
    return next((n[:-1] for n in names if n.endswith("*")), names[0] if names else None)


PARTITION = default_partition()
if PARTITION is None:
    if os.environ.get("SLURM_TESTS_REQUIRED"):
        raise RuntimeError("no SLURM cluster answers `sinfo`: start one with benchmark/slurm_local.sh up")
    pytestmark = pytest.mark.skip(reason="no SLURM cluster answers `sinfo` (tests_slurm/run starts one)")

STUDY = "pendulum-critic-i"
TINY = {"actor-hidden": "32 32", "critic-hidden": "32 32", "batch-size": "32", "eval-episodes": "1", "log-freq": "100"}
SCALE, TOTAL = "0.08", 4000  # pendulum-critic-i's 50k steps x 0.08; warm-up 400 steps, an evaluation every 400
RUN = {
    config_seed: f"{STUDY}/ddpg__Pendulum-v1__{config_seed}"
    for config_seed in ("Critic-I-T__1", "Critic-I-T__2", "Critic-I-E__1", "Critic-I-E__2")
}
PREEMPTED, REQUEUED, KILLED, UNTOUCHED = RUN.values()


def study_cli(
    out: Path, configs: list[str], seeds: list[str], scale: str, extra: dict[str, str], *flags: str
) -> list[str]:
    cli = [sys.executable, str(ROOT / "benchmark" / "studies.py"), STUDY, "--configs", *configs, "--seeds", *seeds]
    cli += ["--scale", scale, "--out", out.name, *flags]  # run in out.parent: --out as a user types it
    return cli + [arg for flag, value in (TINY | extra).items() for arg in ("--set", f"{flag}={value}")]


def env() -> dict[str, str]:
    return dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), PYTHONWARNINGS="ignore")


def slurm(*command: str) -> None:
    subprocess.run(command, check=True, timeout=30)


def squeue_ids() -> set[str]:
    listing = subprocess.run(
        ["squeue", "--me", "-h", "-r", "-t", "all", "-O", "JobArrayID:64"], capture_output=True, text=True, timeout=30
    )
    return set(listing.stdout.split())


def job_ids(out: Path) -> dict[str, str]:
    path = out / "_submitit" / "jobs.json"
    return read_json(path) if path.exists() else {}


def cancel_left(out: Path) -> None:
    """Cancel what a study of this test left queued or running (when an assertion stopped the test mid-way)."""
    if arrays := sorted({job_id.split("_")[0] for job_id in job_ids(out).values()}):
        subprocess.run(["scancel", *arrays], capture_output=True, timeout=30)


def checkpoint_steps(folder: Path) -> list[int]:
    return sorted(int(p.stem.split("_")[1]) for p in folder.glob("runs/*/checkpoints/step_*.pt"))


class Study:
    """The study command running in the background, with squeue watched meanwhile."""

    def __init__(self, cli: list[str], out: Path, log: Path):
        self.out, self.log, self.seen = out, log, set()
        self.proc = subprocess.Popen(cli, stdout=log.open("w"), stderr=subprocess.STDOUT, env=env(), cwd=out.parent)

    def wait_for(self, what: str, condition, timeout_s: float):
        deadline = time.time() + timeout_s
        while time.time() < deadline:
            self.seen |= squeue_ids()
            if value := condition():
                return value
            assert self.proc.poll() is None, f"the study ended before {what}:\n{self.log.read_text()}"
            time.sleep(0.5)
        raise AssertionError(f"no {what} after {timeout_s} s:\n{self.log.read_text()}")

    def job(self, key: str) -> str:
        return self.wait_for(f"job of {key}", lambda: job_ids(self.out).get(key), 60)

    def finish(self, timeout_s: float) -> tuple[int, str]:
        self.wait_for("end of the study", lambda: self.proc.poll() is not None, timeout_s)
        return self.proc.returncode, self.log.read_text()


@dataclass
class Faults:
    out: Path
    first: tuple[int, str]  # the study command's exit status and console
    again: tuple[int, str]  # the same command run again
    jobs: dict[str, str]  # run key -> job id, as first submitted
    seen: set[str]  # every job id squeue listed meanwhile
    killed_at: int  # the newest checkpoint of the killed run when it was killed
    local: Path  # the untouched run's folder as the local executor leaves it


@pytest.fixture(scope="module")
def faults(tmp_path_factory) -> Faults:
    base = tmp_path_factory.mktemp("slurm")
    out, checkpoints = base / "results", {"checkpoint-freq": "500"}
    cli = study_cli(
        out,
        ["Critic-I-T", "Critic-I-E"],
        ["1", "2"],
        SCALE,
        checkpoints,
        "--slurm",
        "--partition",
        PARTITION,
        "--workers",
        "2",
    )
    study = Study(cli, out, base / "first.log")
    try:
        jobs = {key: study.job(key) for key in RUN.values()}

        def updating(key: str, past: int):  # the run's folder holds a checkpoint after the warm-up: it is updating
            return lambda: any(step >= past for step in checkpoint_steps(out / key))

        # the array task's step (.0): `scancel --signal=USR2 <array>_<task>` on SLURM 22.05, while tasks of the
        # array are still pending, answers "Job is in transitional state, retrying" and sends USR2 again every few
        # seconds for about 45 s
        study.wait_for(f"updates in {PREEMPTED}", updating(PREEMPTED, 1000), 120)
        slurm("scancel", "--signal=USR2", f"{jobs[PREEMPTED]}.0")
        study.wait_for(f"updates in {REQUEUED}", updating(REQUEUED, 1000), 120)
        slurm("scontrol", "requeue", jobs[REQUEUED])
        study.wait_for(f"updates in {KILLED}", updating(KILLED, 1500), 180)
        # SIGKILL to the job's step, at once: on SLURM 22.05 `scancel -s KILL <job>` cancels the job as plain
        # scancel does (SIGTERM, KillWait, SIGKILL), and the script writes its checkpoint on the SIGTERM
        slurm("scancel", "--signal=KILL", f"{jobs[KILLED]}.0")
        first = study.finish(300)
        killed_at = checkpoint_steps(out / KILLED)[-1]
        again = subprocess.run(cli, capture_output=True, text=True, env=env(), cwd=base, timeout=300)
    finally:
        study.proc.kill()
        cancel_left(out)
    seen = study.seen

    local_out = base / "local"
    local_cli = study_cli(local_out, ["Critic-I-E"], ["2"], SCALE, checkpoints, "--workers", "1")
    local = subprocess.run(local_cli, capture_output=True, text=True, env=env(), cwd=base, timeout=300)
    assert local.returncode == 0, local.stdout + local.stderr
    return Faults(
        out, first, (again.returncode, again.stdout + again.stderr), jobs, seen, killed_at, local_out / UNTOUCHED
    )


def lines_of(console: str, key: str) -> list[str]:
    return [line.removeprefix(f"{key}: ") for line in console.splitlines() if line.startswith(f"{key}: ")]


def assert_completed_once(folder: Path, total: int) -> dict:
    """The run completed with its full step count, and each TensorBoard step came once (a resumed run's writer
    drops what the stopped one wrote after its checkpoint): the losses at every --log-freq step of the updates
    and at the last, the evaluations at the end of each --eval-freq interval, no step of a tag twice."""
    (run_dir,) = (folder / "runs").iterdir()
    summary = read_json(run_dir / "summary.json")
    assert summary["status"] == "completed" and summary["steps"] == total, summary
    tags, config = scalar_tags(run_dir), read_json(run_dir / "config.json")["args"]
    for tag, points in tags.items():
        steps = [s for s, _ in points]
        assert steps == sorted(set(steps)), f"{tag}: a step twice or out of order: {steps}"
    log_freq, starts, eval_freq = config["log_freq"], config["learning_starts"], config["eval_freq"]
    first = -(-starts // log_freq) * log_freq
    assert [s for s, _ in tags["losses/qf_loss"]] == sorted({*range(first, total, log_freq), total - 1})
    assert [s for s, _ in tags["eval/episodic_return"]] == sorted({*range(eval_freq - 1, total, eval_freq), total - 1})
    return summary


def stop_and_resume(folder: Path) -> int:
    """The step at which the run's script got SIGTERM, wrote a checkpoint, and the next attempt resumed it."""
    log = (folder / "stdout.log").read_text()
    (written,) = re.findall(r"SIGTERM: wrote \S*checkpoints/step_(\d+)\.pt", log)
    (resumed,) = re.findall(r"resumed \S*checkpoints/step_(\d+)\.pt at step (\d+)", log)
    assert resumed == (written, written), log
    return int(written)


def test_study_runs_as_array_tasks_and_leaves_what_the_local_executor_leaves(faults):
    # bug caught: the jobs given the study's --out as typed (relative): they run in SLURM's working directory,
    # write their runs elsewhere, and the study never sees a summary (the E/2 run is not where the local one is)
    arrays = {job_id.split("_")[0] for job_id in faults.jobs.values()}
    assert len(arrays) == 1 and sorted(job_id.split("_")[1] for job_id in faults.jobs.values()) == ["0", "1", "2", "3"]
    assert set(faults.jobs.values()) <= faults.seen  # each run an array task that squeue listed
    _, console = faults.first
    for key, job_id in faults.jobs.items():
        assert lines_of(console, key)[0] == f"submitted (job {job_id})"
    # the console names the states it saw at its looks every SLURM_POLL_S (10 s): a job shorter than that may
    # show no running line of its own, but some of the four do
    said = [line for key in faults.jobs for line in lines_of(console, key)]
    assert any(line.startswith("pending (job ") for line in said) and any(
        line.startswith("running (job ") for line in said
    ), said
    slurm_run, local_run = faults.out / UNTOUCHED, faults.local

    def layout(folder: Path) -> list[str]:
        names = [str(p.relative_to(folder)) for p in folder.rglob("*")]
        return sorted(re.sub(r"__\d{6,}|tfevents\.[^/]*", "<time>", name) for name in names)

    assert layout(slurm_run) == layout(local_run) and "study_run.json" in layout(slurm_run)
    assert read_json(slurm_run / "study_run.json") == read_json(local_run / "study_run.json")
    timing = ("wall_time_s", "update_sps")
    summaries = [
        {k: v for k, v in read_json(next(f.glob("runs/*/summary.json"))).items() if k not in timing}
        for f in (slurm_run, local_run)
    ]
    assert summaries[0] == summaries[1]  # the same run, to the last digit of its returns
    assert lines_of(console, UNTOUCHED)[-1] == "completed"
    assert_completed_once(slurm_run, TOTAL)


def test_usr2_while_updating_checkpoints_requeues_and_resumes(faults):
    # bug caught: the script's process left with USR2's default action (no ignore_preempt_signal): SLURM's USR2
    # reaches every process of the step and kills it before submitit's handler asks it for a checkpoint
    _, console = faults.first
    said = lines_of(console, PREEMPTED)
    assert any(line.startswith("requeued, ") and "restart 1" in line for line in said) and said[-1] == "completed", said
    job_log = next((faults.out / "_submitit").glob(f"{faults.jobs[PREEMPTED]}/*_log.out")).read_text()
    assert "Caught signal SIGUSR2" in job_log and "this job is preempted" in job_log
    assert 1000 <= stop_and_resume(faults.out / PREEMPTED) < TOTAL
    assert_completed_once(faults.out / PREEMPTED, TOTAL)


def test_scontrol_requeue_of_a_running_job_resumes_it(faults):
    # bug caught: the job returning "failed (exit 130)" when SLURM's SIGTERM stopped the script: the study reports
    # a requeued run failed and stops watching it
    _, console = faults.first
    said = lines_of(console, REQUEUED)
    assert any(line.startswith("requeued, ") and "restart 1" in line for line in said) and said[-1] == "completed", said
    assert 1000 <= stop_and_resume(faults.out / REQUEUED) < TOTAL
    assert_completed_once(faults.out / REQUEUED, TOTAL)


def test_a_hard_kill_fails_the_run_and_the_study_run_again_resumes_it(faults):
    # bug caught: a job that SLURM ended without a result still taken for queued (queued_jobs ignoring its state):
    # the study run again watches the dead job, and reports the run failed again instead of submitting it
    code, console = faults.first
    said = lines_of(console, KILLED)
    assert code == 1 and re.fullmatch(r"failed \(SLURM job \S+ ended FAILED without a result; see \S+\)", said[-1]), (
        said
    )
    assert "4 runs: 0 already done (skipped), 3 run or submitted, 1 failed" in console
    code, console = faults.again
    assert code == 0 and "4 runs: 3 already done (skipped), 1 run or submitted, 0 failed" in console, console
    assert lines_of(console, KILLED)[0].startswith("submitted (job ") and lines_of(console, KILLED)[-1] == "completed"
    log = (faults.out / KILLED / "stdout.log").read_text()
    assert f"checkpoints/step_{faults.killed_at}.pt at step {faults.killed_at}" in log  # its newest checkpoint
    assert "SIGTERM" not in log  # killed at once: no checkpoint at the kill
    assert_completed_once(faults.out / KILLED, TOTAL)


def test_no_wait_returns_once_submitted_and_the_same_command_watches_the_queued_job(tmp_path):
    # bug caught: the study command run again while its jobs are queued submitting their runs again (queued_jobs
    # not asked): two jobs write one run folder
    out = tmp_path / "results"
    cli = study_cli(out, ["Origin"], ["2"], SCALE, {}, "--slurm", "--partition", PARTITION)
    try:
        started = time.time()
        submitted = subprocess.run(
            [*cli, "--no-wait"], capture_output=True, text=True, env=env(), cwd=tmp_path, timeout=120
        )
        returned_s = time.time() - started
        watched = subprocess.run(cli, capture_output=True, text=True, env=env(), cwd=tmp_path, timeout=300)
    finally:
        cancel_left(out)
    key = f"{STUDY}/ddpg__Pendulum-v1__Origin__2"
    (job_id,) = job_ids(out).values()
    assert submitted.returncode == 0 and lines_of(submitted.stdout, key) == [f"submitted (job {job_id})"], (
        submitted.stdout
    )
    assert returned_s < 30  # the run takes longer than that in its job
    said = lines_of(watched.stdout, key)
    assert watched.returncode == 0 and said[0] == f"already submitted (job {job_id}), not submitted again", (
        watched.stdout
    )
    assert said[-1] == "completed" and [p.name for p in (out / "_submitit").iterdir() if p.is_dir()] == [job_id]
    assert_completed_once(out / key, TOTAL)


def steps_per_second(tmp_path: Path) -> float:
    """This machine's speed now for the time-limit run's updates, from a short run of the same script and flags."""
    flags = [arg for flag, value in TINY.items() for arg in (f"--{flag}", *value.split())]
    flags += ["--env-id", "Pendulum-v1", "--actor-norm", "none", "--critic-norm", "none", "--total-timesteps", "3000"]
    flags += ["--learning-starts", "500", "--eval-freq", "3000"]
    tmp_path.mkdir()
    done = run_cli("ddpg_mabn.py", *flags, cwd=tmp_path, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    (summary,) = tmp_path.glob("runs/*/summary.json")
    return read_json(summary)["update_sps"]


def test_a_job_that_hits_its_time_limit_is_requeued_and_resumes(tmp_path):
    # bug caught: the time limit's USR2 killing the script (no ignore_preempt_signal): without a periodic
    # checkpoint (--checkpoint-freq past the run's end) the requeued job starts the run again from step 0
    # USR2 comes 60 s before the 2-minute limit (here 10 to 15 s earlier still); the run is sized to about 90 s of
    # steps at this machine's speed now (shared cores: 180 to 600 steps/s here), so that it comes while it updates
    scale = min(max(round(steps_per_second(tmp_path / "speed") * 90 / 5000) / 10, 0.4), 2.0)  # of 50k steps
    out = tmp_path / "results"
    cli = study_cli(
        out, ["Origin"], ["1"], f"{scale:g}", {"checkpoint-freq": "100000"}, "--slurm", "--partition", PARTITION
    )
    cli += ["--timeout-min", "2", "--signal-delay-s", "60"]
    try:
        done = subprocess.run(cli, capture_output=True, text=True, env=env(), cwd=tmp_path, timeout=600)
    finally:
        cancel_left(out)
    key = f"{STUDY}/ddpg__Pendulum-v1__Origin__1"
    said = lines_of(done.stdout, key)
    assert done.returncode == 0 and said[-1] == "completed", done.stdout + done.stderr
    assert any(line.startswith("requeued, ") for line in said), said
    job_log = "".join(p.read_text() for p in (out / "_submitit").glob("*/*_log.out"))
    assert "this job is timed-out" in job_log
    stopped = [int(s) for s in re.findall(r"SIGTERM: wrote \S*step_(\d+)\.pt", (out / key / "stdout.log").read_text())]
    resumed = [
        int(s) for s in re.findall(r"resumed \S*step_(\d+)\.pt at step \d+", (out / key / "stdout.log").read_text())
    ]
    assert stopped and resumed == stopped and stopped[0] > 1000, (stopped, resumed)
    (config,) = (out / key).glob("runs/*/config.json")
    assert_completed_once(out / key, read_json(config)["args"]["total_timesteps"])
