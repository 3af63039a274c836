"""Update-phase speed of crossq_mabn.py on Hopper-v4, and how close its matmuls come to the machine's.

    python benchmark/crossq_speed.py                       # critic widths 2048 (CrossQ's) and 256
    python benchmark/crossq_speed.py --widths 2048 --updates 300 --out speed.json
    python benchmark/crossq_speed.py --widths 2048 --updates 60 --brn-warmup-steps 0   # renormalizing from the start

For each critic width it runs `crossq_mabn.main()` at the script's defaults (Hopper-v4, batch 256,
actor [256, 256], BatchRenorm, modes TT/ETT, so the critic's joint pass) for --updates updates after
--learning-starts random steps: each step is one action, one environment step, one critic update and,
every --policy-delay steps, one actor update. The run logs charts/SPS every --log-every steps; at each
log the benchmark notes the wall clock and this process's CPU time, and the update phase's rate is the
steps between its first and last log over the time between them (evaluation excluded). A short
discarded run first warms up the thread pool and the allocator; run directories go to a temporary
folder. BatchRenorm's default warm-up (100k steps) keeps every timed step in its plain-BN phase; give
--brn-warmup-steps 0 to time the renormalizing one.

Before each of --repeats timed runs it times a plain fp32 2048x2048 @ 2048x2048 matmul (torch.mm,
median of --matmul-reps) on the same threads, and reports the achieved update FLOP rate as a fraction
of it, by the wall clock and by CPU time, medians over the repeats. On a shared machine the wall-clock
figures move with the load; the CPU-time ratio (FLOPs per CPU-second, update over matmul) is the
steadier one there, as long as the threads are not spin-waiting (one thread, or OMP_WAIT_POLICY=PASSIVE).

FLOPs are counted analytically from the layer shapes, matmuls only. A Linear layer of an ensemble of E
members, in -> out features, on n rows costs 2*E*n*in*out FLOPs per matmul, and a training pass runs up
to three: forward, weight gradient, input gradient. Per environment step (B = batch size):
    Actor-II                    actor forward on B rows
    Critic-II + Critic-III      critic (E = 2) forward + weight grad + input grad on 2B rows (joint pass)
    every policy_delay steps:   Actor-I  actor forward + weight grad + input grad on B rows
                                Critic-I critic forward + input grad on B rows (no weight gradient:
                                          the actor's backward asks only for the actor's parameters)
    acting                      actor forward on 1 row
The first layer's input gradient is counted too: with norm layers before it (CrossQ's layout) autograd
computes it for the norm's parameters. Norms, ReLU, Adam and the environment are not counted, so the
ratio is a lower bound on how busy the matrix units are.

Threads: on a CPU shared with other jobs, OpenMP's default spin-waiting made the update several times
slower here (2 cores, 2 threads); `OMP_WAIT_POLICY=PASSIVE` (set before Python starts) or `--threads 1`
avoided it. The policy in effect is recorded with the results.
"""

import contextlib
import importlib.util
import io
import json
import os
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import tyro

ROOT = Path(__file__).resolve().parents[1]


@dataclass
class Args:
    widths: tuple[int, ...] = (2048, 256)
    """critic widths to measure (2048 is CrossQ's default)"""
    updates: tuple[int, ...] = ()
    """updates timed at each width: one number per width, or one for all (default 150 at widths >= 1024, else 500)"""
    learning_starts: int = 1000
    """random steps before the first update (not timed)"""
    warmup_updates: int = 5
    """updates of the discarded warm-up run before each timed run"""
    matmul_reps: int = 10
    """timed 2048x2048 matmuls per measurement (median)"""
    repeats: int = 3
    """timed runs per width, each after its own matmul measurement (the table shows medians)"""
    log_every: int = 10
    """charts/SPS log interval of the timed runs (the rate spans their first to last log)"""
    brn_warmup_steps: int | None = None
    """BatchRenorm's warm-up (default: the script's, 100k, so plain BN throughout); 0 renormalizes from the start"""
    threads: int | None = None
    """torch intra-op threads for everything (default: torch's, one per core); on a loaded machine 1 can be faster"""
    out: str | None = None
    """also write the results as JSON here"""


def load_crossq():
    spec = importlib.util.spec_from_file_location("crossq_mabn", ROOT / "crossq_mabn.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def load_speed():
    spec = importlib.util.spec_from_file_location("speed", ROOT / "benchmark" / "speed.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def matmul_gflops(reps: int, n: int = 2048) -> tuple[float, float]:
    """GFLOP/s of a plain n x n matmul, by the wall clock and per CPU-second of this process (medians)."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    for _ in range(3):
        torch.mm(a, b)
    wall, cpu = [], []
    for _ in range(reps):
        t, c = time.perf_counter(), time.process_time()
        torch.mm(a, b)
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return 2 * n**3 / statistics.median(wall) / 1e9, 2 * n**3 / statistics.median(cpu) / 1e9


def linear_shapes(net: torch.nn.Module, layer_type: type) -> list[tuple[int, int, int]]:
    """(members, in, out) of every EnsembleLinear layer, in order."""
    return [tuple(m.weight.shape[i] for i in (0, 2, 1)) for m in net.modules() if isinstance(m, layer_type)]


def flops_per_step(cq, actor, qf, args) -> float:
    """Matmul FLOPs of one environment step of the update phase (see the module docstring)."""

    def cost(net, rows: int, matmuls: int) -> float:
        return sum(2 * e * rows * d_in * d_out * matmuls for e, d_in, d_out in linear_shapes(net, cq.EnsembleLinear))

    b = args.batch_size
    critic = cost(qf, 2 * b, 3) if args.critic_modes[1:] == "TT" else cost(qf, b, 1) + cost(qf, b, 3)
    mix = b // args.critic_i_mix_ratio if args.critic_i_mix_ratio else 0
    actor_update = cost(actor, b, 3) + cost(qf, b + mix, 2)
    return cost(actor, b, 1) + critic + actor_update / args.policy_delay + cost(actor, 1, 1)


def run(cq, width: int, updates: int, bench: Args) -> dict:
    warmup = {} if bench.brn_warmup_steps is None else {"brn_warmup_steps": bench.brn_warmup_steps}
    args = cq.Args(
        env_id="Hopper-v4",
        critic_width=width,
        learning_starts=bench.learning_starts,
        total_timesteps=bench.learning_starts + updates,
        eval_freq=10**9,  # one evaluation, at the end (after the last log)
        eval_episodes=1,
        log_freq=bench.log_every,
        exp_name=f"speed_w{width}",
        **warmup,
    )
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        summary = cq.main(args)
    assert summary["status"] == "completed", summary
    return {"args": args, "update_sps": summary["update_sps"], "updates": summary["updates"]}


def main(bench: Args) -> list[dict]:
    if not bench.updates:
        bench.updates = tuple(150 if w >= 1024 else 500 for w in bench.widths)
    elif len(bench.updates) == 1:
        bench.updates *= len(bench.widths)
    if len(bench.updates) != len(bench.widths):
        sys.exit(
            "error: --updates needs one number per width "
            f"({len(bench.widths)}) or one for all, got {len(bench.updates)}."
        )
    if min(bench.updates) < 2 * bench.log_every:
        sys.exit(
            f"error: each --updates must be at least 2 * --log-every ({2 * bench.log_every}): the rate spans two logs."
        )
    if bench.threads is not None:
        torch.set_num_threads(bench.threads)
    cq, marks = load_crossq(), load_speed().Marks()
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        cwd = os.getcwd()
        os.chdir(tmp)
        try:
            for width, updates in zip(bench.widths, bench.updates, strict=True):
                run(cq, width, bench.warmup_updates, bench)
                rounds = []
                for _ in range(bench.repeats):
                    load, (mm_wall, mm_cpu) = os.getloadavg()[0], matmul_gflops(bench.matmul_reps)
                    marks.marks.clear()
                    timed = run(cq, width, updates, bench)
                    rounds.append((*marks.rates(bench.learning_starts), mm_wall, mm_cpu, load, os.getloadavg()[0]))
                env = cq.gym.make("Hopper-v4")
                args = timed["args"]
                actor = cq.Actor(env, args.actor_hidden, cq.norm_config(args, args.actor_norm))
                qf = cq.TwinCritic(env, width, cq.norm_config(args, args.critic_norm))
                env.close()
                flops = flops_per_step(cq, actor, qf, args)
                sps, sps_cpu, mm_wall, mm_cpu = (statistics.median(r[i] for r in rounds) for i in range(4))
                results.append(
                    {
                        "critic_width": width,
                        "updates": timed["updates"],
                        "brn_warmup_steps": args.brn_warmup_steps,
                        "update_sps": sps,
                        "update_sps_rounds": [r[0] for r in rounds],
                        "steps_per_cpu_second": sps_cpu,
                        "gflop_per_step": flops / 1e9,
                        "achieved_gflops": flops * sps / 1e9,
                        "matmul_2048_gflops": mm_wall,
                        "ratio_to_matmul": flops * sps / 1e9 / mm_wall,
                        "ratio_to_matmul_rounds": [flops * r[0] / 1e9 / r[2] for r in rounds],
                        "ratio_to_matmul_cpu_time": flops * sps_cpu / 1e9 / mm_cpu,
                        "load_avg_1min_before_after": [(r[4], r[5]) for r in rounds],
                        "threads": torch.get_num_threads(),
                        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "unset"),
                    }
                )
        finally:
            os.chdir(cwd)
    print(
        f"threads {torch.get_num_threads()}, OMP_WAIT_POLICY {os.environ.get('OMP_WAIT_POLICY', 'unset')}, "
        f"{bench.repeats} rounds (medians)"
    )
    header = f"{'width':>6} {'updates':>8} {'steps/s':>9} {'GFLOP/step':>11} {'GFLOP/s':>9} {'mm GFLOP/s':>11} {'ratio':>6} {'CPU-time ratio':>15}  load 1-min"
    print(header)
    for r in results:
        load = " ".join(f"{a:.1f}/{b:.1f}" for a, b in r["load_avg_1min_before_after"])
        print(
            f"{r['critic_width']:>6} {r['updates']:>8} {r['update_sps']:>9.2f} "
            f"{r['gflop_per_step']:>11.2f} {r['achieved_gflops']:>9.1f} "
            f"{r['matmul_2048_gflops']:>11.1f} {r['ratio_to_matmul']:>6.2f} "
            f"{r['ratio_to_matmul_cpu_time']:>15.2f}  {load}"
        )
    if bench.out:
        Path(bench.out).write_text(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main(tyro.cli(Args))
