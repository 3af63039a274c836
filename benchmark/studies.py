"""The paper's studies as named grids of runs (script x env x configuration x seed), run locally or on SLURM.

    python benchmark/studies.py --list                                # the studies and their sizes
    python benchmark/studies.py critic-i --dry-run                    # the runs of a study, as commands
    python benchmark/studies.py lqr --scale 0.1 --workers 2           # run them here, 2 processes
    python benchmark/studies.py dmc-norms --slurm --partition gpu --gpus 1 --timeout-min 2880
    python benchmark/plot.py results/lqr                              # curves and the tables

Every run is one call of a script's CLI in its own folder `<out>/<study>/<algo>__<env>__<config>__<seed>/`
(the script writes its usual `runs/<env>__<config>__<seed>__<time>/` there, with `--exp-name <config>`),
next to `study_run.json` (the run's spec) and `stdout.log`. A run whose summary.json says completed (or
diverged: rerunning a seeded run gives the same divergence) is skipped, so an interrupted study goes on
where it stopped; an interrupted run that left a checkpoint (every script writes one every
--checkpoint-freq steps and on SIGTERM) resumes from it with --resume; any other run folder is cleared
and the run starts again. On SLURM a preempted or timed-out job is requeued (submitit's checkpoint
hook on USR2, which SLURM sends --signal-delay-s before the time limit): the script gets SIGTERM, writes its
checkpoint, and the requeued job resumes it; so does a job that SLURM itself requeues (scontrol requeue, a
preemption by requeue: its SIGTERM reaches the script). A job that SLURM ends without a result (scancel, a
node failure, a kill) is reported failed with its SLURM state: the same command again resumes the run.

Local runs and SLURM jobs go through submitit (its local executor here, SLURM there), one job per run,
each with one torch thread (OMP_NUM_THREADS=1; MUJOCO_GL defaults to egl). Locally at most --workers
jobs run at once; on SLURM the runs are one job array and --workers its parallelism, the jobs run this
python (the venv's) on absolute paths (--out and the repository must be on a folder the nodes share), and
the console says when each run's job is pending, running or requeued (from squeue: no accounting database
needed). With --no-wait the command returns once submitted; the same command later watches the queued jobs
(<out>/_submitit/jobs.json remembers them) instead of submitting their runs twice.

Budgets. The paper states no step budgets, so each study uses the reference budget of its algorithm:
DrQ-v2 3.1M frames (DrQ-v2's medium tasks, which the eight DMC tasks are), SAC and CrossQ 1M steps,
SD-SAC 10M agent steps; DDPG 50k steps on Pendulum-v1, 20k on LQR-v0 and 100k on Maze-v0 (our
choices; DDPG converges there well before). Seeds: 5 (the paper's maze figure says 5; the other
figures do not say). --scale multiplies every budget: total steps, random warm-up, evaluation
interval (but no run evaluates more than max(its full-budget count, 10) times), CrossQ's BRN
warm-up and DrQ-v2's exploration schedule. Evaluation episodes are not scaled: for a quick look on
MuJoCo or DMC add e.g. `--set eval-episodes=2`. Per-task settings of the reference code are kept:
DrQ-v2's quadruped_run has a 100k replay buffer (ENV_FLAGS) in every study but buffer-size.

Besides the paper's studies there are a few checks of our own (`--list` shows them apart), with
the budgets they name; they answer questions the paper's figures raise, at a cost a workstation
can pay.

A run's folder remembers its command (study_run.json): rerunning skips the completed ones, and a
folder whose command differs from the study's now (another --scale, --set, or a changed study) is
refused, never silently reused: give another --out or delete the folder.
"""

import argparse
import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DMC3 = ("hopper_hop", "quadruped_run", "quadruped_walk")
DMC8 = (*DMC3, "reacher_easy", "reacher_hard", "acrobot_swingup", "cartpole_swingup_sparse", "reach_duplo")
MUJOCO2 = ("Humanoid-v4", "Walker2d-v4")
ATARI3 = ("ALE/Pong-v5", "ALE/Alien-v5", "ALE/Freeway-v5")
SEEDS = (1, 2, 3, 4, 5)

# (total steps, random warm-up steps, evaluation interval) in each script's own unit (DrQ-v2: frames)
BUDGETS = {
    "drqv2_mabn.py": (3_100_000, 4000, 10_000),
    "sac_mabn.py": (1_000_000, 5000, 10_000),
    "crossq_mabn.py": (1_000_000, 5000, 10_000),
    "sdsac_mabn.py": (10_000_000, 20_000, 50_000),
    "Pendulum-v1": (50_000, 5000, 2500),
    "LQR-v0": (20_000, 1000, 1000),
    "Maze-v0": (100_000, 5000, 2000),
}
# Per-task flags of the reference code, under every study's own flags: DrQ-v2's
# cfgs/task/quadruped_run.yaml sets replay_buffer_size 100000 (the other tasks keep config.yaml's 1M;
# DrQ-v2 counts transitions, our buffer frames: one per transition plus one per episode, 0.2% less).
ENV_FLAGS = {"quadruped_run": {"buffer-size": "100000"}}
# the runs' environment: one torch (OpenMP, MKL) thread each
RUN_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
ORIGIN = {"actor-norm": "none", "critic-norm": "none"}
MA_BN = {"actor-norm": "bn", "critic-norm": "bn", "actor-modes": "TT", "critic-modes": "ETT"}
LN = {"actor-norm": "ln", "critic-norm": "ln"}
# The paper's SAC (Fig. 5 right): the authors' SBX SAC as their CrossQ/train.py runs it with -algo sac and their
# Humanoid_*_SAC.sh scripts; README.md, "The paper's SAC runs", traces every value. Their budget: 5M steps, an
# evaluation every 5M // 300 steps (PAPER_SAC_BUDGET).
PAPER_SAC = {
    "crossq-style": "",
    "actor-norm": "bn",
    "critic-norm": "bn",
    "actor-modes": "TT",
    "critic-modes": "ETT",
    "norm-position": "before-linear",
    "bn-momentum": "0.01",
    "policy-lr": "1e-3",
    "q-lr": "1e-3",
    "adam-beta1": "0.5",
    "policy-frequency": "1",
    "actor-hidden": "256 256",
    "critic-hidden": "256 256",
    "log-std-bounds": "-20 2",
    "log-std-clip": "",
    "log-prob": "sbx",
    "batch-size": "256",
    "buffer-size": "1000000",
    "gamma": "0.99",
    "eval-episodes": "1",
}
PAPER_SAC_BUDGET = (5_000_000, 5000, 16_666)


@dataclass(frozen=True)
class Grid:
    """One script on some envs, every configuration (label -> flags) on each."""

    script: str
    envs: tuple[str, ...]
    configs: dict[str, dict[str, str]]
    budget: tuple[int, int, int] | None = None
    """(total steps, random warm-up, evaluation interval) instead of BUDGETS'"""


@dataclass(frozen=True)
class Study:
    paper: str
    """the figure or table of the paper it reproduces (or, for a check, the question it answers)"""
    grids: tuple[Grid, ...]
    seeds: tuple[int, ...] = SEEDS
    sweep: str | None = None
    """the flag a sweep study varies (its configurations are <series>-<name><value>): plot.py draws
    the converged return against it"""
    check: bool = False
    """one of our checks, not a figure of the paper"""


@dataclass(frozen=True)
class Run:
    study: str
    config: str
    script: str
    env_id: str
    seed: int
    flags: tuple[tuple[str, str], ...]  # budgets included, after --scale
    sweep: str | None = None  # the study's swept flag, for plot.py

    @property
    def name(self) -> str:
        return f"{self.script.removesuffix('_mabn.py')}__{self.env_id.replace('/', '-')}__{self.config}__{self.seed}"

    def argv(self) -> list[str]:
        args = [self.script, "--env-id", self.env_id, "--seed", str(self.seed), "--exp-name", self.config]
        for flag, value in self.flags:
            args += [f"--{flag}", *value.split()]  # a tuple flag's values are space-separated
        return args


def per_mode(letter_flags: dict[str, dict[str, str]], **extra: str) -> dict[str, dict[str, str]]:
    return {label: flags | extra for label, flags in letter_flags.items()}


CRITIC_I = {"Critic-I-T": {"critic-modes": "TTT"}, "Critic-I-E": {"critic-modes": "ETT"}}
ACTOR = {
    "TT": {"actor-modes": "TT"},
    "TE": {"actor-modes": "TE"},
    "ET": {"actor-modes": "ET"},
    "Origin": {"actor-norm": "none"},
}
ADAM_LRS = ("1e-4", "3e-4", "1e-3", "3e-3")
SGD_LRS = ("1e-3", "3e-3", "1e-2", "3e-2", "1e-1")
NORMS = {"MA-BN": MA_BN, "LN": LN, "Origin": ORIGIN}
CROSSQ_CRITIC_I = CRITIC_I | {"Critic-I-mixdata": {"critic-modes": "TTT", "critic-i-mix-ratio": "1"}}
LQR_GAMMA = "0.9"


def lr_grid(optimizer: str, lrs: tuple[str, ...]) -> dict[str, dict[str, str]]:
    return {
        f"{norm}-lr{lr}": flags | {"optimizer": optimizer, "policy-lr": lr, "q-lr": lr}
        for norm, flags in NORMS.items()
        for lr in lrs
    }


STUDIES: dict[str, Study] = {
    "critic-i": Study(
        "Fig. 1 (reward, Q-bias mean and std): Critic-I T vs E vs Origin, DrQ-v2",
        (Grid("drqv2_mabn.py", DMC3, CRITIC_I | {"Origin": ORIGIN}),),
    ),
    "batch-size": Study(
        "Fig. 2 top: converged reward vs batch size, Critic-I T and E, DrQ-v2",
        (
            Grid(
                "drqv2_mabn.py",
                DMC3,
                {
                    f"{m}-batch{b}": f | {"batch-size": b}
                    for m, f in CRITIC_I.items()
                    for b in ("128", "256", "512", "1024")
                },
            ),
        ),
        sweep="batch-size",
    ),
    "buffer-size": Study(
        "Fig. 2 bottom: converged reward vs buffer size, Critic-I T and E, DrQ-v2",
        (
            Grid(
                "drqv2_mabn.py",
                DMC3,
                {
                    f"{m}-buffer{n}": f | {"buffer-size": n}
                    for m, f in CRITIC_I.items()
                    for n in ("100000", "250000", "500000", "1000000")
                },
            ),
        ),
        sweep="buffer-size",
    ),
    "buffer-mix": Study(
        "Fig. 3 and appendix C (curves, a_mean/var_diff, Q bias): Critic-I T with buffer_x mixing, DrQ-v2",
        (
            Grid(
                "drqv2_mabn.py",
                DMC3,
                CRITIC_I
                | {f"Critic-I-T-buffer_{x}": {"critic-modes": "TTT", "critic-i-mix-ratio": x} for x in ("8", "4", "2")},
            ),
        ),
    ),
    "critic-iii": Study(
        "Fig. 4: ETT vs ETE + BN-0 / BN-soft / BN-critic, actor without BN, DrQ-v2",
        (
            Grid(
                "drqv2_mabn.py",
                DMC3,
                per_mode(
                    {
                        "ETT": {"critic-modes": "ETT"},
                        "ETE+BN-0": {"critic-modes": "ETE", "target-norm-stats": "frozen"},
                        "ETE+BN-soft": {"critic-modes": "ETE", "target-norm-stats": "soft"},
                        "ETE+BN-critic": {"critic-modes": "ETE", "target-norm-stats": "copy"},
                    },
                    **{"actor-norm": "none"},
                ),
            ),
        ),
    ),
    # the paper's text isolates the actor by disabling BN in the critic (DrQ-v2, SAC); the authors' SAC scripts
    # (Humanoid_*_SAC.sh) keep the critic's BN on (-bn 1 -bn_mode bn, critic ETT): the SAC cells follow the scripts,
    # with the text's critic without norm as the named variant "<modes>+critic-none". For CrossQ the appendix only
    # varies the actor's BRN modes, so its critic keeps BRN (ETT)
    "actor": Study(
        "Fig. 5 (DrQ-v2 on DMC, SAC on MuJoCo) and appendix G (CrossQ): actor TT / TE / ET / Origin",
        (
            Grid("drqv2_mabn.py", DMC3, per_mode(ACTOR, **{"critic-norm": "none"})),
            Grid(
                "sac_mabn.py",
                MUJOCO2,
                {label: PAPER_SAC | flags for label, flags in ACTOR.items()}
                | {
                    f"{label}+critic-none": PAPER_SAC | flags | {"critic-norm": "none"}
                    for label, flags in ACTOR.items()
                },
                budget=PAPER_SAC_BUDGET,
            ),
            Grid("crossq_mabn.py", MUJOCO2, ACTOR),
        ),
    ),
    "dmc-norms": Study(
        "Fig. 6: MA-BN vs LN vs Origin on eight DMC tasks, DrQ-v2",
        (Grid("drqv2_mabn.py", DMC8, NORMS),),
    ),
    "maze": Study(
        "Fig. 7: maze test reward and coverage, DDPG Origin vs MA-BN",
        (Grid("ddpg_mabn.py", ("Maze-v0",), {"Origin": ORIGIN, "MA-BN": MA_BN}),),
    ),
    "lr-adam": Study(
        "Fig. 8 left: converged reward vs Adam learning rate, MA-BN / LN / Origin, DrQ-v2",
        (Grid("drqv2_mabn.py", DMC3, lr_grid("adam", ADAM_LRS)),),
        sweep="q-lr",
    ),
    "lr-sgd": Study(
        "Fig. 8 right: converged reward vs SGD learning rate, MA-BN / LN / Origin, DrQ-v2",
        (Grid("drqv2_mabn.py", DMC3, lr_grid("sgd", SGD_LRS)),),
        sweep="q-lr",
    ),
    # the appendix does not say where DDPG's BN sits on Pendulum; we use before-linear for the whole table
    "bn-before-linear": Study(
        "Table 1 (appendix A): Critic-I T vs E with BN before the linear layer, DrQ-v2 on DMC and DDPG on Pendulum",
        (
            Grid("drqv2_mabn.py", DMC3, per_mode(CRITIC_I, **{"norm-position": "before-linear"})),
            Grid("ddpg_mabn.py", ("Pendulum-v1",), per_mode(CRITIC_I, **{"norm-position": "before-linear"})),
        ),
    ),
    # the authors' appendix-D scripts (CrossQ/scripts/*_TET.sh, *_TEE.sh, *_TET_mixdata.sh: update_mode
    # TETTT, TEETT, TETTT with mix_data) run the actor in TE, CrossQ's own choice
    "crossq-critic-i": Study(
        "Appendix D: CrossQ Critic-I T / E / mixdata (half-buffer statistics, buffer_1), actor TE",
        (Grid("crossq_mabn.py", MUJOCO2, per_mode(CROSSQ_CRITIC_I, **{"actor-modes": "TE"})),),
    ),
    "sdsac-critic-i": Study(
        "Appendix E: SD-SAC Critic-I T vs E on Atari",
        (Grid("sdsac_mabn.py", ATARI3, CRITIC_I),),
    ),
    "lqr": Study(
        "Appendix F (toy LQR): DDPG critic TTT vs ETT (and Origin), Q landscapes in T and E mode vs Q*",
        # gamma 0.9 (the paper gives none): Q stays in a range a small critic fits, and over a 50-step episode the
        # discounted return of most states is close to the infinite-horizon one that Q* describes
        (
            Grid(
                "ddpg_mabn.py",
                ("LQR-v0",),
                per_mode(
                    {"TTT": {"critic-modes": "TTT"}, "ETT": {"critic-modes": "ETT"}, "Origin": ORIGIN}, gamma=LQR_GAMMA
                ),
            ),
        ),
    ),
    # ---- our checks (not figures of the paper): cheaper grids for the questions the figures raise ----
    "lqr-modes": Study(
        "LQR, 20k steps: Origin, actor-only BN, critic-only BN in TTT / ETT / ETE (BN-0, soft, critic) / EEE, MA-BN",
        (
            Grid(
                "ddpg_mabn.py",
                ("LQR-v0",),
                per_mode(
                    {"Origin": ORIGIN, "actor-BN": {"actor-norm": "bn", "critic-norm": "none"}}
                    | per_mode(
                        {
                            "critic-TTT": {"critic-modes": "TTT"},
                            "critic-ETT": {"critic-modes": "ETT"},
                            "critic-ETE+BN-0": {"critic-modes": "ETE", "target-norm-stats": "frozen"},
                            "critic-ETE+BN-soft": {"critic-modes": "ETE", "target-norm-stats": "soft"},
                            "critic-ETE+BN-critic": {"critic-modes": "ETE", "target-norm-stats": "copy"},
                            "critic-EEE": {"critic-modes": "EEE"},
                        },
                        **{"actor-norm": "none", "critic-norm": "bn"},
                    )
                    | {"MA-BN": MA_BN},
                    gamma=LQR_GAMMA,
                ),
            ),
        ),
        check=True,
    ),
    # DDPG's Critic-III action is deterministic, SAC's, CrossQ's and DrQ-v2's are not: TD3's target smoothing on it
    "lqr-smoothing": Study(
        "LQR, 20k steps: lqr-modes' critic-only ETT and TTT, MA-BN and Origin with TD3's target smoothing on Critic-III",
        (
            Grid(
                "ddpg_mabn.py",
                ("LQR-v0",),
                per_mode(
                    {
                        "critic-ETT+smooth": {"actor-norm": "none", "critic-norm": "bn", "critic-modes": "ETT"},
                        "critic-TTT+smooth": {"actor-norm": "none", "critic-norm": "bn", "critic-modes": "TTT"},
                        "MA-BN+smooth": MA_BN,
                        "Origin+smooth": ORIGIN,
                    },
                    gamma=LQR_GAMMA,
                    **{"target-policy-noise": "0.2", "target-noise-clip": "0.5"},
                ),
            ),
        ),
        check=True,
    ),
    "maze-modes": Study(
        "Maze, 30k steps: Origin vs MA-BN (critic ETT), and MA-BN's critic in ETE and EEE; reward and coverage",
        (
            Grid(
                "ddpg_mabn.py",
                ("Maze-v0",),
                {"Origin": ORIGIN, "MA-BN": MA_BN}
                | {f"MA-BN-critic-{m}": MA_BN | {"critic-modes": m} for m in ("ETE", "EEE")},
                budget=(30_000, 5000, 1000),
            ),
        ),
        check=True,
    ),
    # maze-modes' MA-BN split by network: which one's BN gives MA-BN's maze result
    "maze-networks": Study(
        "Maze, 30k steps: BN in the actor only (TT) and in the critic only (ETT)",
        (
            Grid(
                "ddpg_mabn.py",
                ("Maze-v0",),
                {
                    "actor-BN": MA_BN | {"critic-norm": "none"},
                    "critic-BN": MA_BN | {"actor-norm": "none"},
                },
                budget=(30_000, 5000, 1000),
            ),
        ),
        check=True,
    ),
    # the same Pendulum budget as bn-before-linear's (50k steps), plus Origin
    "pendulum-critic-i": Study(
        "DDPG Pendulum-v1, BN before the linear layer: Critic-I E vs T, and Origin",
        (
            Grid(
                "ddpg_mabn.py",
                ("Pendulum-v1",),
                per_mode(CRITIC_I, **{"norm-position": "before-linear"}) | {"Origin": ORIGIN},
            ),
        ),
        check=True,
    ),
    # pendulum-critic-i's T with buffer_x mixing in Critic-I (Fig. 3's test, on DDPG): does it close T's gap to E?
    "pendulum-buffer-mix": Study(
        "DDPG Pendulum-v1, BN before the linear layer: Critic-I T with buffer_x mixing (x = 1, 2, 4, 8), beside T and E",
        (
            Grid(
                "ddpg_mabn.py",
                ("Pendulum-v1",),
                per_mode(
                    CRITIC_I
                    | {
                        f"Critic-I-T-buffer_{x}": {"critic-modes": "TTT", "critic-i-mix-ratio": x}
                        for x in ("1", "2", "4", "8")
                    },
                    **{"norm-position": "before-linear"},
                ),
            ),
        ),
        check=True,
    ),
    # the paper's SAC (Fig. 5 right: "in MuJoCo, ET performs best, while TT remains comparable to the baseline") at a
    # budget 2 CPU cores can pay; 5 evaluation episodes instead of the authors' 1, for less noisy curves
    "sac-actor-walker": Study(
        "SAC Walker2d-v4, the authors' settings (sac_mabn.py --crossq-style), 15k steps: actor TT / TE / ET / Origin",
        (
            Grid(
                "sac_mabn.py",
                ("Walker2d-v4",),
                {label: PAPER_SAC | flags | {"eval-episodes": "5"} for label, flags in ACTOR.items()},
                budget=(15_000, 5000, 1000),
            ),
        ),
        seeds=(1, 2, 3),
        check=True,
    ),
    "sac-hopper": Study(
        "SAC Hopper-v4, 30k steps: MA-BN vs LN vs Origin",
        (Grid("sac_mabn.py", ("Hopper-v4",), NORMS, budget=(30_000, 5000, 1000)),),
        check=True,
    ),
    # the BRN warm-up stays CrossQ's 100k updates of each network (critic updates, actor updates), so in 30k steps
    # the BRN layers act as BatchNorm throughout
    "crossq-hopper": Study(
        "CrossQ Hopper-v4, critic width 256, 30k steps: Critic-I T / E / mixdata, actor TE",
        (
            Grid(
                "crossq_mabn.py",
                ("Hopper-v4",),
                per_mode(CROSSQ_CRITIC_I, **{"actor-modes": "TE", "critic-width": "256"}),
                budget=(30_000, 5000, 1000),
            ),
        ),
        check=True,
    ),
}


def budget_flags(script: str, env_id: str, scale: float, budget: tuple[int, int, int] | None = None) -> dict[str, str]:
    total, warmup, eval_freq = budget or BUDGETS.get(env_id) or BUDGETS[script]
    total_s = max(int(total * scale), 2)
    warmup_s = min(int(warmup * scale), total_s - 1)
    flags = {
        "total-timesteps": str(total_s),
        "learning-starts": str(warmup_s),
        "eval-freq": str(max(int(eval_freq * scale), min(eval_freq, total_s // 10), 1)),
    }
    if script == "crossq_mabn.py":  # CrossQ's 100k updates of each network, scaled with the run: the same share of it
        flags["brn-warmup-steps"] = str(int(100_000 * scale))
    if script == "drqv2_mabn.py":
        flags["stddev-schedule"] = f"linear(1.0,0.1,{max(int(500_000 * scale), 1)})"
    return flags


def expand(
    name: str, scale: float = 1.0, seeds: tuple[int, ...] | None = None, overrides: dict[str, str] | None = None
) -> list[Run]:
    """The runs of a study. `overrides` (flag -> value) go to every run, after the study's own flags."""
    study = STUDIES[name]
    runs = []
    for grid in study.grids:
        for env_id in grid.envs:
            for config, flags in grid.configs.items():
                merged = (
                    budget_flags(grid.script, env_id, scale, grid.budget)
                    | ENV_FLAGS.get(env_id, {})
                    | flags
                    | (overrides or {})
                )
                for seed in seeds or study.seeds:
                    runs.append(Run(name, config, grid.script, env_id, seed, tuple(merged.items()), study.sweep))
    return runs


def run_folder(out: Path, run: Run) -> Path:
    return Path(out) / run.study / run.name


def finished_status(folder: Path) -> str | None:
    """completed or diverged when the run is done, else None."""
    for path in Path(folder).glob("runs/*/summary.json"):
        status = json.loads(path.read_text()).get("status")
        if status in ("completed", "diverged"):
            return status
    return None


def other_command(folder: Path, run: Run) -> list[str] | None:
    """The command an existing run folder was made for, when it is not this run's."""
    spec = Path(folder) / "study_run.json"
    if spec.exists() and (argv := json.loads(spec.read_text()).get("argv")) != run.argv():
        return argv
    return None


def shell_command(run: Run) -> str:
    return " ".join(f"{k}={v}" for k, v in RUN_ENV.items()) + f" python {shlex.join(run.argv())}"


def resumable_run_dir(folder: Path) -> Path | None:
    """The run directory of an unfinished attempt that left a checkpoint, if any."""
    for run_dir in sorted(Path(folder).glob("runs/*")):
        if any((run_dir / "checkpoints").glob("step_*.pt")):
            return run_dir
    return None


# submitit's preemption and time-limit signal, which SLURM sends to every process of the job's step (the script too)
PREEMPT_SIGNAL = getattr(signal, "SIG" + os.environ.get("SUBMITIT_PREEMPT_SIGNAL", "USR2"))


def ignore_preempt_signal() -> None:
    """In the script's process before it starts: SLURM's USR2 would kill it (the default action); submitit's
    handler in the job's own process answers it by sending the script SIGTERM, which it handles."""
    signal.signal(PREEMPT_SIGNAL, signal.SIG_IGN)


def exited(proc: subprocess.Popen) -> bool:
    """Whether the process has ended, without reaping it: a signal handler may run while Popen.wait() holds the
    lock that Popen.wait(timeout) and poll() need."""
    if proc.returncode is not None:
        return True
    try:
        return os.waitid(os.P_PID, proc.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT) is not None
    except ChildProcessError:  # reaped meanwhile
        return True


class Execute:
    """One run (a submitit job): the script's CLI in the run's folder, resumed from the checkpoint of an
    earlier attempt if there is one; returns its final status. On SLURM preemption or timeout submitit calls
    checkpoint(): the script gets SIGTERM, writes its checkpoint and exits, and the job is requeued. When SLURM
    itself stops the script (scontrol requeue, a preemption by requeue, scancel, the time limit) the job returns
    nothing: the requeued job gives the run's status, or the study reports the job's SLURM state."""

    def __init__(self, grace_s: float = 60):
        self.grace_s = grace_s  # how long checkpoint() waits for the script's checkpoint
        self.proc: subprocess.Popen | None = None

    def __call__(self, run: Run, out: str) -> str:
        folder = run_folder(Path(out), run)
        if status := finished_status(folder):
            return f"skipped ({status})"
        resume = resumable_run_dir(folder)
        if resume is None:
            shutil.rmtree(folder, ignore_errors=True)  # an attempt that left no checkpoint starts again
            folder.mkdir(parents=True)
            (folder / "study_run.json").write_text(json.dumps(asdict(run) | {"argv": run.argv()}, indent=2))
        env = os.environ | RUN_ENV | {"MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
        argv = run.argv() + (["--resume", str(resume.relative_to(folder))] if resume else [])
        slurm = os.environ.get("SUBMITIT_EXECUTOR") == "slurm"
        print(
            f"{run.study}/{run.name}: {'resuming ' + str(resume) if resume else 'starting'} in {folder}",
            file=sys.stderr,
            flush=True,
        )
        with open(folder / "stdout.log", "a") as log:
            self.proc = subprocess.Popen(
                [sys.executable, str(REPO / argv[0]), *argv[1:]],
                cwd=folder,
                stdout=log,
                stderr=subprocess.STDOUT,
                env=env,
                preexec_fn=ignore_preempt_signal if slurm else None,
            )
            rc = self.proc.wait()
        if status := finished_status(folder):
            return status
        if slurm and (rc == 130 or rc < 0):  # stopped by a signal from SLURM, which is ending this job
            print(
                f"the script stopped (exit {rc}): SLURM is ending this job; no result from it",
                file=sys.stderr,
                flush=True,
            )
            raise SystemExit(rc if rc > 0 else 128 - rc)
        return f"failed (exit {rc}, see {folder / 'stdout.log'})"

    def checkpoint(self, run: Run, out: str):
        import submitit

        if self.proc is not None and not exited(self.proc):
            self.proc.send_signal(signal.SIGTERM)  # the script finishes its step and writes a checkpoint
            deadline = time.time() + self.grace_s
            while not exited(self.proc) and time.time() < deadline:
                time.sleep(0.1)
            # a script still running here is killed by SLURM; the requeued job resumes from the previous checkpoint
        return submitit.helpers.DelayedSubmission(Execute(self.grace_s), run, out)


@dataclass
class Cluster:
    slurm: bool = False
    workers: int = 1
    partition: str | None = None
    gpus: int = 0
    cpus: int = 1
    mem_gb: int | None = None
    timeout_min: int = 7 * 24 * 60
    signal_delay_s: int = 90
    """SLURM: USR2 comes this long before the time limit (submitit's default; SLURM may send it up to a minute
    earlier): the script's checkpoint must be written in it"""


# SLURM: how many times a run's job may hit its time limit and be requeued (submitit's default is 3): each time
# the run goes on from its checkpoint, so the limit only stops a run that makes no progress
MAX_TIMEOUTS = 20


def make_executor(out: Path, cluster: Cluster):
    import submitit

    folder, kind = out / "_submitit" / "%j", "slurm" if cluster.slurm else "local"
    executor = submitit.AutoExecutor(
        folder=folder, cluster=kind, **({"slurm_max_num_timeout": MAX_TIMEOUTS} if cluster.slurm else {})
    )
    params = {
        "timeout_min": cluster.timeout_min,
        "gpus_per_node": cluster.gpus,
        "cpus_per_task": cluster.cpus,
        "name": "ma-bn",
    }
    if cluster.mem_gb:
        params["mem_gb"] = cluster.mem_gb
    if cluster.slurm:
        params |= {
            "slurm_array_parallelism": cluster.workers,
            "slurm_signal_delay_s": cluster.signal_delay_s,
            "slurm_additional_parameters": {"requeue": True},  # requeueable also where the cluster's JobRequeue=0
        } | ({"slurm_partition": cluster.partition} if cluster.partition else {})
    executor.update_parameters(**params)
    return executor


# seconds between two looks at the jobs: a local job's done() polls its process, a SLURM job's an squeue call
LOCAL_POLL_S, SLURM_POLL_S = 0.2, 10.0
# a SLURM job that squeue says ended (or no longer lists) may take this long to show its result on a shared folder
RESULT_GRACE_S = 30.0
# the states of a SLURM job that may still run the script (the others are ends: COMPLETED, FAILED, CANCELLED, TIMEOUT, ...)
SLURM_ACTIVE = frozenset(
    {"PENDING", "RUNNING", "COMPLETING", "CONFIGURING", "REQUEUED", "REQUEUE_HOLD", "REQUEUE_FED", "PREEMPTED"}
    | {"SUSPENDED", "STOPPED", "SIGNALING", "STAGE_OUT", "RESIZING", "RESV_DEL_HOLD"}
)


def job_status(job) -> str:
    try:
        return job.result()
    except Exception as e:  # a job that crashed outside the script (e.g. killed by SLURM)
        text = str(e)
        if "failed during processing with trace" in text:  # submitit's FailedJobError: the trace's last line says why
            text = [line for line in text.split("-" * 22)[1].splitlines() if line.strip()][-1]
        return f"failed ({type(e).__name__}: {text.splitlines()[0] if text else ''})"


def squeue_states() -> dict[str, tuple[str, int, str]] | None:
    """This user's jobs that SLURM lists: job id (an array task's <array>_<task>) -> (state, restart count,
    reason); None when squeue does not answer (slurmctld restarting, say). squeue, not sacct: clusters without
    an accounting database have no sacct."""
    fields = "JobArrayID:64,State:24,RestartCnt:8,Reason:200"
    try:
        listing = subprocess.run(
            ["squeue", "--me", "-h", "-r", "-t", "all", "-O", fields], capture_output=True, text=True, timeout=60
        )
    except (OSError, subprocess.SubprocessError):
        return None
    if listing.returncode:
        return None
    states = {}
    for line in listing.stdout.splitlines():
        if len(words := line.split(None, 3)) >= 3 and words[2].isdigit():
            states[words[0]] = (words[1], int(words[2]), words[3].strip() if len(words) > 3 else "")
    return states


def recorded_jobs(out: Path) -> dict[str, str]:
    """Each run's last SLURM job (run key -> job id), so that the study command run again while they are queued
    watches them instead of submitting the runs twice."""
    path = out / "_submitit" / "jobs.json"
    return json.loads(path.read_text()) if path.exists() else {}


def record_jobs(out: Path, jobs: dict[str, str]) -> None:
    path = out / "_submitit" / "jobs.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.with_suffix(".tmp").write_text(json.dumps(recorded_jobs(out) | jobs, indent=1))
    path.with_suffix(".tmp").replace(path)


def queued_jobs(out: Path, keys: list[str], states: dict[str, tuple[str, int, str]]) -> dict[str, str]:
    """The runs among `keys` whose recorded job SLURM still runs or will run: run key -> job id."""
    known = recorded_jobs(out)
    return {key: known[key] for key in keys if key in known and states.get(known[key], ("",))[0] in SLURM_ACTIVE}


class SlurmWatch:
    """The study's SLURM jobs: says when a run's job is pending, running or requeued (squeue's restart count
    grew), and which runs ended: with the job's result, or, when SLURM ended the job without one (scancel, a
    time limit without requeue, a node failure), failed with the state squeue last gave."""

    def __init__(self, jobs: dict[str, object]):
        self.jobs = dict(jobs)  # run key -> submitit job, for the runs not ended
        self.shown: dict[str, tuple[str, int]] = {}  # run key -> (state, restarts) last printed
        self.without_result: dict[str, tuple[float, str]] = {}  # run key -> (since when, state) ended, no result yet

    def poll(self) -> dict[str, str]:
        """The runs that ended since the last poll: run key -> status."""
        states, ended = squeue_states(), {}
        for key, job in self.jobs.items():
            if job.paths.result_pickle.exists():
                ended[key] = job_status(job)
            elif states is not None:
                state, restarts, reason = states.get(job.job_id, ("GONE", 0, ""))  # GONE: no longer listed
                if state in SLURM_ACTIVE:
                    self.without_result.pop(key, None)
                    self.show(key, job.job_id, state, restarts, reason)
                    continue
                since, state = self.without_result.setdefault(key, (time.time(), state))
                if time.time() - since >= RESULT_GRACE_S:
                    ended[key] = (
                        f"failed (SLURM job {job.job_id} ended {state} without a result; see {job.paths.stderr})"
                    )
        for key in ended:
            del self.jobs[key]
        return ended

    def show(self, key: str, job_id: str, state: str, restarts: int, reason: str) -> None:
        before = self.shown.get(key, (None, 0))
        if state == "COMPLETING" or (state, restarts) == before:  # COMPLETING: between running and the end or a requeue
            return
        self.shown[key] = (state, restarts)
        label = state.lower().replace("_", " ")
        if restarts > before[1] and not state.startswith("REQUEUE"):
            label = f"requeued, {label}"
        detail = (
            f"job {job_id}"
            + (f", restart {restarts}" if restarts else "")
            + (f"; {reason}" if state == "PENDING" and reason != "None" else "")
        )
        print(f"{key}: {label} ({detail})", flush=True)


def submit(runs: list[Run], out: Path, cluster: Cluster, wait: bool = True) -> dict[str, str]:
    """Run (locally, at most cluster.workers at once) or submit (SLURM, one job array) the unfinished runs;
    returns "<study>/<run name>" -> status (SLURM without wait: the job id). Each run's status is printed as it
    ends, so a long study shows its finished runs (and failures, with their logs) long before its end; on SLURM
    also when its job is pending, running or requeued."""
    out = Path(out).resolve()  # the jobs run elsewhere: every path they get is absolute
    results = {
        f"{run.study}/{run.name}": f"skipped ({s})" for run in runs if (s := finished_status(run_folder(out, run)))
    }
    pending = [run for run in runs if f"{run.study}/{run.name}" not in results]
    if not pending:
        return results
    if __name__ != "__main__" and __name__ in sys.modules:  # imported: ship this module's code with the jobs
        import cloudpickle

        cloudpickle.register_pickle_by_value(sys.modules[__name__])
    if cluster.slurm:
        return results | submit_slurm(pending, out, cluster, wait)
    executor = make_executor(out, cluster)
    ended = {}

    def still_running(jobs: list) -> list:
        for run, job in jobs:
            if job.done():
                key = f"{run.study}/{run.name}"
                ended[key] = job_status(job)
                print(f"{key}: {ended[key]}", flush=True)
        return [(run, job) for run, job in jobs if f"{run.study}/{run.name}" not in ended]

    running = []
    for run in pending:
        while len(running) >= cluster.workers:
            time.sleep(LOCAL_POLL_S)
            running = still_running(running)
        running.append((run, executor.submit(Execute(), run, str(out))))
        print(f"{run.study}/{run.name}: started", flush=True)
    while running := still_running(running):
        time.sleep(LOCAL_POLL_S)
    return results | {f"{run.study}/{run.name}": ended[f"{run.study}/{run.name}"] for run in pending}


def submit_slurm(pending: list[Run], out: Path, cluster: Cluster, wait: bool) -> dict[str, str]:
    """The unfinished runs as one job array (runs whose job is still queued or running are watched, not
    submitted again); with wait, until every job has ended."""
    import submitit

    keys = {f"{run.study}/{run.name}": run for run in pending}
    queued = queued_jobs(out, list(keys), squeue_states() or {})
    jobs = {key: submitit.SlurmJob(folder=out / "_submitit" / "%j", job_id=job_id) for key, job_id in queued.items()}
    for key, job_id in queued.items():
        print(f"{key}: already submitted (job {job_id}), not submitted again", flush=True)
    if to_submit := [run for key, run in keys.items() if key not in queued]:
        executor, grace_s = make_executor(out, cluster), max(cluster.signal_delay_s - 10, 5)
        with executor.batch():
            submitted = [
                (f"{run.study}/{run.name}", executor.submit(Execute(grace_s), run, str(out))) for run in to_submit
            ]
        record_jobs(out, {key: job.job_id for key, job in submitted})
        for key, job in submitted:
            print(f"{key}: submitted (job {job.job_id})", flush=True)
        jobs |= dict(submitted)
    if not wait:
        return {key: f"submitted (job {job.job_id})" for key, job in jobs.items()}
    watch, ended = SlurmWatch(jobs), {}
    while watch.jobs:
        for key, status in watch.poll().items():
            ended[key] = status
            print(f"{key}: {status}", flush=True)
        if watch.jobs:
            time.sleep(SLURM_POLL_S)
    return {key: ended[key] for key in keys}


def parse_overrides(items: list[str]) -> dict[str, str]:
    overrides = {}
    for item in items:
        flag, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"error: --set takes flag=value (e.g. --set actor-hidden='64 64'), got {item!r}.")
        overrides[flag.removeprefix("--")] = value
    return overrides


def main(argv: list[str] | None = None) -> dict[str, str]:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "study", nargs="*", help=f"the studies to run, one pool of workers for all: {', '.join(STUDIES)}"
    )
    parser.add_argument("--list", action="store_true", help="list the studies and their number of runs")
    parser.add_argument("--dry-run", action="store_true", help="print the runs' folders and commands; run nothing")
    parser.add_argument("--out", type=Path, default=Path("results"), help="output folder (one subfolder per study)")
    parser.add_argument(
        "--scale", type=float, default=1.0, help="multiply every step budget (e.g. 0.01 for a quick look)"
    )
    parser.add_argument("--seeds", type=int, nargs="+", help="seeds (default 1 2 3 4 5)")
    parser.add_argument("--envs", nargs="+", help="only these env ids of the study")
    parser.add_argument("--configs", nargs="+", help="only these configurations of the study")
    parser.add_argument(
        "--set", dest="overrides", action="append", default=[], help="flag=value added to every run (repeatable)"
    )
    parser.add_argument(
        "--workers", type=int, default=1, help="runs at once (locally: processes; SLURM: array parallelism)"
    )
    parser.add_argument("--slurm", action="store_true", help="submit to SLURM through submitit instead of running here")
    parser.add_argument("--partition", help="SLURM partition")
    parser.add_argument(
        "--gpus",
        type=int,
        default=0,
        help="GPUs per run (locally: 0 hides every GPU from the runs, 1 lets each see GPU 0)",
    )
    parser.add_argument("--cpus", type=int, default=1, help="CPUs per run")
    parser.add_argument("--mem-gb", type=int, help="memory per run")
    parser.add_argument(
        "--timeout-min", type=int, default=7 * 24 * 60, help="time limit per run, minutes (SLURM: per job)"
    )
    parser.add_argument(
        "--signal-delay-s",
        type=int,
        default=90,
        help="SLURM: USR2 comes this many seconds before the time limit; the run checkpoints and its job is requeued",
    )
    parser.add_argument(
        "--no-wait",
        action="store_true",
        help="SLURM: return after submitting (the same command later watches the queued jobs)",
    )
    args = parser.parse_args(argv)
    if args.list:
        for check in (False, True):
            print("Our checks (not figures of the paper):" if check else "The paper's studies:")
            for name, study in STUDIES.items():
                if study.check == check:
                    print(f"  {name:18s} {len(expand(name)):4d} runs  {study.paper}")
        return {}
    if not args.study:
        parser.error("name a study (--list shows them)")
    if unknown := [name for name in args.study if name not in STUDIES]:
        parser.error(f"unknown study {', '.join(unknown)}; the studies are {', '.join(STUDIES)}")
    if args.workers < 1 or args.scale <= 0:
        parser.error("--workers and --scale must be positive")
    overrides, seeds = parse_overrides(args.overrides), tuple(args.seeds) if args.seeds else None
    runs = [run for name in args.study for run in expand(name, args.scale, seeds, overrides)]
    runs = [
        r for r in runs if (not args.envs or r.env_id in args.envs) and (not args.configs or r.config in args.configs)
    ]
    if not runs:
        parser.error("no run matches --envs / --configs")
    stale = [(run, argv) for run in runs if (argv := other_command(run_folder(args.out, run), run))]
    if args.dry_run:
        for run in runs:
            folder = run_folder(args.out, run)
            status = (
                "made by another command: refused"
                if other_command(folder, run)
                else finished_status(folder) or "to run"
            )
            print(f"{folder}  [{status}]\n    {shell_command(run)}")
        print(
            f"{len(runs)} runs"
            + (f", {len(stale)} refused (their folders hold another command's runs)" if stale else "")
        )
        return {}
    if stale:
        run, argv = stale[0]
        parser.error(
            f"{len(stale)} run folders hold runs of another command, e.g. {run_folder(args.out, run)} was made by "
            f"`{shlex.join(argv)}`, not `{shlex.join(run.argv())}`; use another --out or delete those folders."
        )
    cluster = Cluster(
        args.slurm,
        args.workers,
        args.partition,
        args.gpus,
        args.cpus,
        args.mem_gb,
        args.timeout_min,
        args.signal_delay_s,
    )
    results = submit(runs, args.out, cluster, wait=not args.no_wait)
    failed = [name for name, status in results.items() if status.startswith("failed")]
    skipped = sum(status.startswith("skipped") for status in results.values())
    print(
        f"{len(results)} runs: {skipped} already done (skipped), {len(results) - skipped - len(failed)} run or submitted, {len(failed)} failed"
    )
    return results


if __name__ == "__main__":
    sys.exit(1 if any(s.startswith("failed") for s in main().values()) else 0)
