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
hook): the script gets SIGTERM, writes its checkpoint, and the requeued job resumes it.

Local runs and SLURM jobs go through submitit (its local executor here, SLURM there), one job per run,
each with one torch thread (OMP_NUM_THREADS=1; MUJOCO_GL defaults to egl). Locally at most --workers
jobs run at once; on SLURM --workers is the job array's parallelism.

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
        "LQR, 20k steps: lqr-modes' critic-only ETT and TTT, MA-BN "
        "and Origin with TD3's target smoothing on Critic-III",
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
        "DDPG Pendulum-v1, BN before the linear layer: Critic-I "
        "T with buffer_x mixing (x = 1, 2, 4, 8), beside T and E",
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


class Execute:
    """One run (a submitit job): the script's CLI in the run's folder, resumed from the checkpoint of an
    earlier attempt if there is one; returns its final status. On SLURM preemption or timeout submitit calls
    checkpoint(): the script gets SIGTERM, writes its checkpoint and exits, and the job is requeued."""

    def __init__(self):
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
        with open(folder / "stdout.log", "a") as log:
            self.proc = subprocess.Popen(
                [sys.executable, str(REPO / argv[0]), *argv[1:]],
                cwd=folder,
                stdout=log,
                stderr=subprocess.STDOUT,
                env=env,
            )
            rc = self.proc.wait()
        return finished_status(folder) or f"failed (exit {rc}, see {folder / 'stdout.log'})"

    def checkpoint(self, run: Run, out: str):
        import submitit

        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)  # the script finishes its step and writes a checkpoint
            try:
                self.proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                pass  # SLURM kills it; the requeued job resumes from the previous checkpoint
        return submitit.helpers.DelayedSubmission(Execute(), run, out)


@dataclass
class Cluster:
    slurm: bool = False
    workers: int = 1
    partition: str | None = None
    gpus: int = 0
    cpus: int = 1
    mem_gb: int | None = None
    timeout_min: int = 7 * 24 * 60


def make_executor(out: Path, cluster: Cluster):
    import submitit

    executor = submitit.AutoExecutor(folder=out / "_submitit" / "%j", cluster="slurm" if cluster.slurm else "local")
    params = {
        "timeout_min": cluster.timeout_min,
        "gpus_per_node": cluster.gpus,
        "cpus_per_task": cluster.cpus,
        "name": "ma-bn",
    }
    if cluster.mem_gb:
        params["mem_gb"] = cluster.mem_gb
    if cluster.slurm:
        params |= {"slurm_array_parallelism": cluster.workers} | (
            {"slurm_partition": cluster.partition} if cluster.partition else {}
        )
    executor.update_parameters(**params)
    return executor


# seconds between two looks at the jobs: a local job's done() polls its process, a SLURM job's stats a shared folder
LOCAL_POLL_S, SLURM_POLL_S = 0.2, 10.0


def job_status(job) -> str:
    try:
        return job.result()
    except Exception as e:  # a job that crashed outside the script (e.g. killed by SLURM)
        return f"failed ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})"


def submit(runs: list[Run], out: Path, cluster: Cluster, wait: bool = True) -> dict[str, str]:
    """Run (locally, at most cluster.workers at once) or submit (SLURM) the unfinished runs; returns
    "<study>/<run name>" -> status (SLURM without wait: the job id). Each run's status is printed as it
    ends, so a long study shows its finished runs (and failures, with their logs) long before its end."""
    results = {
        f"{run.study}/{run.name}": f"skipped ({s})" for run in runs if (s := finished_status(run_folder(out, run)))
    }
    pending = [run for run in runs if f"{run.study}/{run.name}" not in results]
    if not pending:
        return results
    if __name__ != "__main__" and __name__ in sys.modules:  # imported: ship this module's code with the jobs
        import cloudpickle

        cloudpickle.register_pickle_by_value(sys.modules[__name__])
    executor = make_executor(out, cluster)
    ended = {}

    def still_running(jobs: list) -> list:
        for run, job in jobs:
            if job.done():
                key = f"{run.study}/{run.name}"
                ended[key] = job_status(job)
                print(f"{key}: {ended[key]}", flush=True)
        return [(run, job) for run, job in jobs if f"{run.study}/{run.name}" not in ended]

    if cluster.slurm:
        poll_s = SLURM_POLL_S
        with executor.batch():
            running = [(run, executor.submit(Execute(), run, str(out))) for run in pending]
        if not wait:
            return results | {f"{run.study}/{run.name}": f"submitted (job {job.job_id})" for run, job in running}
    else:
        poll_s, running = LOCAL_POLL_S, []
        for run in pending:
            while len(running) >= cluster.workers:
                time.sleep(poll_s)
                running = still_running(running)
            running.append((run, executor.submit(Execute(), run, str(out))))
            print(f"{run.study}/{run.name}: started", flush=True)
    while running := still_running(running):
        time.sleep(poll_s)
    return results | {f"{run.study}/{run.name}": ended[f"{run.study}/{run.name}"] for run in pending}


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
    parser.add_argument("--timeout-min", type=int, default=7 * 24 * 60, help="time limit per run, minutes")
    parser.add_argument("--no-wait", action="store_true", help="SLURM: return after submitting")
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
    cluster = Cluster(args.slurm, args.workers, args.partition, args.gpus, args.cpus, args.mem_gb, args.timeout_min)
    results = submit(runs, args.out, cluster, wait=not args.no_wait)
    failed = [name for name, status in results.items() if status.startswith("failed")]
    skipped = sum(status.startswith("skipped") for status in results.values())
    print(
        f"{len(results)} runs: {skipped} already done (skipped), {len(results) - skipped - len(failed)} run or "
        f"submitted, {len(failed)} failed"
    )
    return results


if __name__ == "__main__":
    sys.exit(1 if any(s.startswith("failed") for s in main().values()) else 0)
