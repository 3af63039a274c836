"""Update-phase speed of sac_mabn.py (or ddpg_mabn.py): no norm vs MA-BN, one and two threads, and CleanRL's SAC.

    python benchmark/speed.py                        # SAC on Hopper-v4 at CleanRL's settings, threads 1 and 2
    python benchmark/speed.py --cleanrl /tmp/cleanrl/cleanrl/sac_continuous_action.py
    python benchmark/speed.py --profile              # where MA-BN's extra time goes, op by op (one thread)
    python benchmark/speed.py --script ddpg_mabn.py --threads 1

CleanRL's script is not part of this repository. Take it, with the buffer module it imports, from a checkout:
    git -C CLEANRL_CHECKOUT archive HEAD cleanrl/sac_continuous_action.py cleanrl_utils/__init__.py \\
        cleanrl_utils/buffers.py | tar -x -C /tmp/cleanrl
and pass the script's path: its grandparent folder goes on sys.path, so that `cleanrl_utils` imports.

Method. Every configuration runs its real training loop in this process (ours through `main`, CleanRL's as its
`__main__`): --learning-starts random steps, then --updates steps that each act, step the environment and update.
Both log `charts/SPS` every 100 steps; at each of those logs the benchmark notes the wall clock and this process's
CPU time, and a run's rate is the steps between its first and last log of the update phase over the time between
them: the same measure for ours and CleanRL's, evaluation excluded. A short discarded run warms up first. Within
each of --repeats rounds every threads setting and configuration runs once, in turn, so that a busy machine slows
all of them alike; the table shows medians over the rounds and each median's ratio to no-norm's at the same
threads. The CPU column (steps per CPU-second of this process) is the steadier one on a shared machine with one
thread; with two it counts both threads' time, spin-waiting included.

--profile runs torch.profiler over the update phase of one run per configuration (one thread) and prints, per
update step, each op's self CPU time under no norm and MA-BN, the ops that differ most first.
"""

import argparse
import contextlib
import importlib.util
import io
import os
import runpy
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

import torch
from torch.utils.tensorboard import SummaryWriter

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = {
    "none": {"actor_norm": "none", "critic_norm": "none"},
    "MA-BN": {},  # the defaults: actor bn TT, critic bn ETT
}
LOG_EVERY = 100  # CleanRL logs charts/SPS every 100 steps; ours runs with --log-freq 100


class Marks:
    """(step, wall time, CPU time) at each charts/SPS log of every SummaryWriter in this process."""

    def __init__(self):
        self.marks: list[tuple[int, float, float]] = []
        self.on_mark = None  # called with the step at each mark (the profiler's start and stop)
        original = SummaryWriter.add_scalar

        def add_scalar(writer, tag, value, step=None, *args, **kwargs):
            if tag == "charts/SPS":
                self.marks.append((int(step), time.perf_counter(), time.process_time()))
                if self.on_mark is not None:
                    self.on_mark(int(step))
            return original(writer, tag, value, step, *args, **kwargs)

        SummaryWriter.add_scalar = add_scalar

    def rates(self, learning_starts: int) -> tuple[float, float]:
        """Steps per wall-second and per CPU-second between the first and the last mark of the update phase."""
        marks = [m for m in self.marks if m[0] > learning_starts]
        if len(marks) < 2:
            raise RuntimeError(f"fewer than two charts/SPS logs after step {learning_starts}: give more --updates")
        (s0, w0, c0), (s1, w1, c1) = marks[0], marks[-1]
        return (s1 - s0) / (w1 - w0), (s1 - s0) / (c1 - c0)


def load(script: str):
    spec = importlib.util.spec_from_file_location(script[:-3], ROOT / script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def run_ours(module, opts, flags: dict, updates: int) -> None:
    args = module.Args(
        env_id=opts.env_id,
        learning_starts=opts.learning_starts,
        total_timesteps=opts.learning_starts + updates,
        eval_freq=10**9,  # one evaluation, at the end, after the last mark
        eval_episodes=1,
        log_freq=LOG_EVERY,
        cuda=False,
        **flags,
    )
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        summary = module.main(args)
    if summary["status"] != "completed":
        raise RuntimeError(f"{flags or 'MA-BN'} ended {summary['status']}")


def run_cleanrl(path: str, opts, updates: int) -> None:
    sys.path.insert(0, str(Path(path).resolve().parents[1]))  # its cleanrl_utils
    sys.argv = [
        path,
        "--env-id",
        opts.env_id,
        "--seed",
        "1",
        "--no-cuda",
        "--learning-starts",
        str(opts.learning_starts),
    ]
    # its updates start after learning_starts
    sys.argv += ["--total-timesteps", str(opts.learning_starts + updates + 1)]
    try:
        with (
            contextlib.redirect_stdout(io.StringIO()),
            contextlib.redirect_stderr(io.StringIO()),
            warnings.catch_warnings(),
        ):
            warnings.simplefilter("ignore")
            runpy.run_path(path, run_name="__main__")
    finally:
        sys.path.pop(0)


def measure(name: str, module, opts, marks: Marks, updates: int) -> tuple[float, float]:
    marks.marks.clear()
    if name == "CleanRL":
        run_cleanrl(opts.cleanrl, opts, updates)
    else:
        run_ours(module, opts, CONFIGS[name], updates)
    return marks.rates(opts.learning_starts)


def profile(module, opts, marks: Marks) -> None:
    """Each op's self CPU time per update step over one run's update phase, no norm vs MA-BN."""
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile

    torch.set_num_threads(1)
    per_step: dict[str, dict[str, float]] = {}
    for name in CONFIGS:
        prof, window = torch_profile(activities=[ProfilerActivity.CPU]), []

        def on_mark(step, prof=prof, window=window):  # from the first log of the update phase to the next
            if step > opts.learning_starts and len(window) < 2:
                (prof.stop if window else prof.start)()
                window.append(step)

        marks.on_mark = on_mark
        measure(name, module, opts, marks, opts.updates)
        marks.on_mark = None
        steps = window[1] - window[0]
        per_step[name] = {e.key: e.self_cpu_time_total / 1e3 / steps for e in prof.key_averages()}
    none, bn = per_step["none"], per_step["MA-BN"]
    ops = sorted(set(none) | set(bn), key=lambda k: -abs(bn.get(k, 0) - none.get(k, 0)))
    print(f"\nself CPU ms per update step, {opts.script} on {opts.env_id}, one thread (profiler overhead included)")
    print(f"{'op':<60} {'none':>8} {'MA-BN':>8} {'diff':>8}")
    for op in ops[: opts.profile_rows]:
        print(f"{op[:60]:<60} {none.get(op, 0):8.3f} {bn.get(op, 0):8.3f} {bn.get(op, 0) - none.get(op, 0):+8.3f}")
    print(
        f"{'total':<60} {sum(none.values()):8.2f} {sum(bn.values()):8.2f} {sum(bn.values()) - sum(none.values()):+8.2f}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--script", default="sac_mabn.py")
    parser.add_argument("--env-id", default="Hopper-v4")
    parser.add_argument("--learning-starts", type=int, default=1000)
    parser.add_argument(
        "--updates", type=int, default=300, help="update steps per run (the rate spans all but the first ~100)"
    )
    parser.add_argument("--repeats", type=int, default=3, help="rounds; the table shows the medians")
    parser.add_argument(
        "--threads", type=int, nargs="+", default=[1, 2], help="torch intra-op threads, each setting in every round"
    )
    parser.add_argument("--cleanrl", help="path of CleanRL's sac_continuous_action.py, measured beside ours")
    parser.add_argument("--profile", action="store_true", help="print the op-by-op profile instead of the table")
    parser.add_argument("--profile-rows", type=int, default=25)
    opts = parser.parse_args()
    if opts.updates < 2 * LOG_EVERY:
        sys.exit(
            f"error: --updates must be at least {2 * LOG_EVERY}, so that the update phase has two charts/SPS logs."
        )
    warnings.filterwarnings("ignore")
    os.environ.setdefault("MUJOCO_GL", "egl")
    module = load(opts.script)
    marks = Marks()
    names = [*CONFIGS, *(["CleanRL"] if opts.cleanrl else [])]
    results = {(t, name): [] for t in opts.threads for name in names}
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        cwd = os.getcwd()
        os.chdir(tmp)  # run directories (ours and CleanRL's) go here
        try:
            if opts.profile:
                profile(module, opts, marks)
                return
            torch.set_num_threads(opts.threads[0])
            measure("none", module, opts, marks, 2 * LOG_EVERY)  # warm-up, discarded
            for _ in range(opts.repeats):
                for threads in opts.threads:
                    torch.set_num_threads(threads)
                    for name in names:
                        results[(threads, name)].append(measure(name, module, opts, marks, opts.updates))
        finally:
            os.chdir(cwd)
    print(
        f"\n{opts.script} on {opts.env_id}: {opts.updates} update steps after {opts.learning_starts} random ones, "
        f"{opts.repeats} rounds; load average (1 min) {load_before:.1f} before, {os.getloadavg()[0]:.1f} after; "
        f"OMP_WAIT_POLICY {os.environ.get('OMP_WAIT_POLICY', 'unset')}"
    )
    print(
        f"{'threads':>7} {'config':>8} {'steps/s':>8} {'vs none':>8} {'spread':>13} {'steps/CPU-s':>12} {'vs none':>8}"
    )
    for threads in opts.threads:
        base_wall = statistics.median(w for w, _ in results[(threads, "none")])
        base_cpu = statistics.median(c for _, c in results[(threads, "none")])
        for name in names:
            wall = [w for w, _ in results[(threads, name)]]
            cpu = statistics.median(c for _, c in results[(threads, name)])
            med = statistics.median(wall)
            spread = f"{min(wall):.1f}-{max(wall):.1f}"
            print(
                f"{threads:>7} {name:>8} {med:8.1f} {med / base_wall:8.2f} "
                f"{spread:>13} {cpu:12.1f} {cpu / base_cpu:8.2f}"
            )
        if opts.cleanrl:
            clean_wall = statistics.median(w for w, _ in results[(threads, "CleanRL")])
            clean_cpu = statistics.median(c for _, c in results[(threads, "CleanRL")])
            print(
                f"{'':>7} no norm is {base_wall / clean_wall:.2f}x "
                f"CleanRL's SAC (wall), {base_cpu / clean_cpu:.2f}x (CPU)"
            )
    sys.stdout.flush()


if __name__ == "__main__":
    main()
