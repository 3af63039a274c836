"""--compile against eager on a CPU: update steps per second of SAC, DDPG and CrossQ, and what compiling costs.

    python benchmark/compile_speed.py                        # one thread, Hopper-v4 sizes, the scripts' defaults
    python benchmark/compile_speed.py --scripts sac --rounds 10 --threads 2

Each script's update steps are built as its main builds them (benchmark/gpu_speed.py's make_update: the script's
networks, optimizers and update_steps, with inductor for --compile) at Hopper-v4's observation and action sizes and the
script's default widths and batch size (CrossQ: critic width 2048, and BatchRenorm past its warm-up, as for most of a
run), on random batches. One update is one environment step's worth: the critic step, the actor steps due, the target
update. The first --warmup updates of the compiled loop compile; their time less that of as many warm updates is the
compile time (a cold inductor cache: a fresh one in a temporary folder, unless --warm-cache). Then eager and compiled
alternate for --rounds rounds of --updates updates each, so that a busy machine slows both alike: the table gives each
one's median updates per second, and the compiled/eager ratio per round as median [min, max], both by the wall clock and
by the process's CPU time (which a busy machine disturbs less); "pays after": the updates whose saved time (eager median
and median wall ratio) repays the compile time.
"""

import argparse
import os
import statistics
import sys
import tempfile
import time
import warnings

import torch
from gpu_speed import make_update

HOPPER = (11, 3)


def run(update, pool, start: int, n: int) -> tuple[float, float]:
    wall, cpu = time.perf_counter(), time.process_time()
    for step in range(start, start + n):
        update(step, pool[step % len(pool)])
    return time.perf_counter() - wall, time.process_time() - cpu


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scripts", nargs="+", default=["sac", "ddpg", "crossq"], choices=("sac", "ddpg", "crossq"))
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--warmup", type=int, default=8, help="updates that compile (timed as the compile time)")
    parser.add_argument("--updates", type=int, default=20, help="updates per round and variant")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument(
        "--warm-cache", action="store_true", help="keep inductor's on-disk cache (compile times then are a rerun's)"
    )
    opts = parser.parse_args(argv)
    if not opts.warm_cache:
        os.environ["TORCHINDUCTOR_CACHE_DIR"] = tempfile.mkdtemp(prefix="inductor-")
    torch.set_num_threads(opts.threads)
    warnings.filterwarnings("ignore")
    device, rows = torch.device("cpu"), []
    for name in opts.scripts:
        torch.manual_seed(0)
        torch._dynamo.reset()
        eager, batch = make_update(name, "eager", device, dims=HOPPER)
        compiled, _ = make_update(name, "compiled", device, dims=HOPPER)
        g = torch.Generator().manual_seed(1)
        pool = [batch(g) for _ in range(8)]
        warm_wall, _ = run(compiled, pool, 0, opts.warmup)
        run(eager, pool, 0, opts.warmup)
        walls, cpus = {"eager": [], "compiled": []}, {"eager": [], "compiled": []}
        for r in range(opts.rounds):
            for variant, update in (
                (("eager", eager), ("compiled", compiled)) if r % 2 == 0 else (("compiled", compiled), ("eager", eager))
            ):
                wall, cpu = run(update, pool, opts.warmup + r * opts.updates, opts.updates)
                walls[variant].append(opts.updates / wall)
                cpus[variant].append(opts.updates / cpu)
        sps = {v: statistics.median(x) for v, x in walls.items()}
        wall_ratio = [c / e for e, c in zip(walls["eager"], walls["compiled"], strict=True)]
        cpu_ratio = [c / e for e, c in zip(cpus["eager"], cpus["compiled"], strict=True)]
        compile_s = max(warm_wall - opts.warmup / sps["compiled"], 0.0)
        rows.append((name, sps["eager"], sps["compiled"], wall_ratio, cpu_ratio, compile_s))
        print(f"  {name}: done", file=sys.stderr, flush=True)
    load = os.getloadavg()
    print(
        f"\n--compile vs eager on the CPU ({opts.threads} thread{'s' if opts.threads > 1 else ''}), torch "
        f"{torch.__version__}, Hopper-v4 sizes"
    )
    print(
        f"{opts.rounds} alternating rounds of {opts.updates} updates; "
        f"load average {load[0]:.1f} {load[1]:.1f} {load[2]:.1f} at the end"
    )
    print(
        f"{'script':<8}{'eager upd/s':>12}{'compiled upd/s':>16}{'wall ratio [min, max]':>24}{'CPU ratio [min, max]':>24}{'compile s':>11}{'pays after':>12}"
    )
    for name, e, c, wr, cr, cs in rows:
        # seconds saved per update, from the per-round ratio (robust to load)
        gain = (1 - 1 / statistics.median(wr)) / e
        pays = f"{cs / gain:,.0f} upd" if gain > 0 else "never"
        span = lambda x: f"{statistics.median(x):.2f} [{min(x):.2f}, {max(x):.2f}]"  # noqa: E731
        print(f"{name:<8}{e:12.1f}{c:16.1f}{span(wr):>24}{span(cr):>24}{cs:11.1f}{pays:>12}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
