"""Figures and the table of a folder of runs, as the paper shows them.

    python benchmark/plot.py results/lqr                  # -> results/lqr/plots/
    python benchmark/plot.py results --last 10 --out figs  # every study under results/
    python benchmark/plot.py results/lqr-modes --configs critic-TTT critic-EEE --lqr-steps 2000 20000 --out figs
    python benchmark/plot.py results/lqr-modes --groups Origin,critic-EEE critic-ETT,critic-TTT  # two rows of curves

Reads every run directory below the folder (a `config.json`, with `summary.json` and TensorBoard events
next to it), and groups runs by (study, script, env, configuration): the study and configuration come
from the `study_run.json` that benchmark/studies.py writes, else from the folder above `runs/` and the
run's --exp-name. For each study and script it writes:
  <study>__<script>__rewards.png   eval return vs step, mean +- std over seeds, one panel per env
  <study>__<script>__q_bias.png    normalized Q bias, mean and std (DESIGN.md section 6)
  <study>__<script>__a_diff.png    a_mean_diff and a_var_diff: Critic-I's actions against the buffer's
                                   (the paper's appendix C)
  <study>__<script>__sweep.png     a sweep study (batch-size, buffer-size, lr-adam, lr-sgd): the converged
                                   return against the swept value, mean +- std over seeds, one line per series
  <study>__lqr.png                 LQR-v0: Q* error, gain error and eval cost (-return) curves on log axes,
                                   mean and the band from the lowest seed to the highest, a row per
                                   --groups group of configurations (default 4 a row)
  <study>__lqr_landscapes.png      LQR-v0: the Q landscapes in T and E mode next to Q* (white dashed:
                                   optimal action, red: the actor, black dotted: the landscape's greedy
                                   action), appendix F's figures
  <study>__maze.png                Maze-v0: the maze, eval return and coverage of the training episodes
and two tables. `table.md`: the converged return of each configuration (per run the mean of its last
--last evaluations, then mean +- std over seeds), best mean of each row in bold, like the paper's
Table 1. `summary.md`: one row per (env, configuration) with n, the diverged runs, the converged
return, with --train-window STEPS the mean return of the training episodes that ended in each run's
last STEPS steps, and where logged the final (last logged) q_star_error, policy_gain_error (LQR) and
coverage (Maze), each as mean +- std over the runs. Diverged runs stay in: their curve stops with an
x, their converged value is that of their last evaluations, and the cell and legend say how many
diverged. Unfinished runs (still running, or interrupted) are partial curves: they are left out of
every figure and table, and both tables name them, unless --include-unfinished. With --baseline
CONFIG, summary.md ends with a two-sided permutation test of each configuration against that one, per
env and metric (the converged return and each diagnostic), which plot.py also prints: the p-value is the
fraction of the ways to split the pooled runs into two groups of the same sizes whose means differ at least
as much as the observed ones (every split up to 20,000 of them, else 20,000 random ones and the observed
split; scipy.stats.permutation_test). With n runs a side, the smallest p it can give is 2 / C(2n, n): 0.1
for 3 seeds, 0.008 for 5. Beside each p: the 95% confidence interval of the difference of the means (the
configuration's minus the baseline's), a percentile bootstrap over seeds, each side's runs resampled on their
own (scipy.stats.bootstrap, 10,000 resamples, seeded): how large a difference the seeds leave open. With 3-5
runs a side it is too narrow rather than too wide (a bootstrap sees only the values it has). --compare
FOLDER ... adds the runs of other folders to the root's study (figures, tables and tests), e.g. a check's runs
beside the cells it changes:
    python benchmark/plot.py results/lqr-smoothing --compare results/lqr-modes --configs critic-ETT critic-ETT+smooth
"""

import argparse
import ast
import dataclasses
import json
import math
import re
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib
import matplotlib.ticker

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy import stats  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
EVAL = "eval/episodic_return"
TRAIN = "charts/episodic_return"
FINISHED = ("completed", "diverged")
"""the statuses of a run that is done; `running` and `interrupted` runs are partial"""


@dataclass
class RunData:
    path: Path
    study: str
    script: str
    env_id: str
    config: str
    seed: int
    status: str
    final_eval_return: float | None
    scalars: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    flags: dict[str, str] = field(default_factory=dict)
    """the study's flags of the run (study_run.json), budgets included"""
    sweep: str | None = None
    """the flag its study sweeps"""
    steps: int | None = None
    """the environment steps it ran (summary.json)"""

    @property
    def diverged(self) -> bool:
        return self.status == "diverged"


def read_scalars(run_dir: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    out = {}
    for tag in acc.Tags()["scalars"]:
        events = acc.Scalars(tag)
        out[tag] = (np.array([e.step for e in events]), np.array([e.value for e in events], dtype=np.float64))
    return out


def load_runs(root: Path) -> list[RunData]:
    runs = []
    for cfg_path in sorted(root.rglob("config.json")):
        run_dir = cfg_path.parent
        config = json.loads(cfg_path.read_text())
        args = config["args"]
        spec_path = run_dir.parent.parent / "study_run.json"
        spec = json.loads(spec_path.read_text()) if spec_path.exists() else {}
        summary_path = run_dir / "summary.json"
        summary = json.loads(summary_path.read_text()) if summary_path.exists() else {"status": "running"}
        runs.append(
            RunData(
                run_dir,
                spec.get("study", run_dir.parent.parent.name),
                config["script"],
                args["env_id"],
                spec.get("config", args["exp_name"]),
                args["seed"],
                summary.get("status", "running"),
                summary.get("final_eval_return"),
                read_scalars(run_dir),
                dict(spec.get("flags", [])),
                spec.get("sweep"),
                summary.get("steps"),
            )
        )
    return runs


def by(runs: list[RunData], *keys: str) -> dict[tuple, list[RunData]]:
    groups: dict[tuple, list[RunData]] = defaultdict(list)
    for run in runs:
        groups[tuple(getattr(run, k) for k in keys)].append(run)
    return dict(groups)


def seed_table(runs: list[RunData], tag: str) -> tuple[np.ndarray, np.ndarray] | None:
    """The runs' values of `tag` at every step any of them logged: (steps, runs x steps), NaN where a run has none."""
    curves = [run.scalars[tag] for run in runs if tag in run.scalars]
    if not curves:
        return None
    steps = np.unique(np.concatenate([s for s, _ in curves]))
    table = np.full((len(curves), len(steps)), np.nan)
    for i, (s, v) in enumerate(curves):
        table[i, np.searchsorted(steps, s)] = v
    return steps, table


def mean_std_curve(runs: list[RunData], tag: str) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Mean and std over the runs at every logged step; a run that stopped early (diverged) counts
    where it has values."""
    table = seed_table(runs, tag)
    if table is None:
        return None
    steps, values = table
    return steps, np.nanmean(values, 0), np.nanstd(values, 0)


def legend_label(config: str, runs: list[RunData], per_point: bool = False) -> str:
    n_div = sum(r.diverged for r in runs)
    seeds = len({r.seed for r in runs}) if per_point else len(runs)
    return f"{config} ({seeds} seeds{f', {n_div} diverged' if n_div else ''})"


def plot_curves(ax, groups: dict[str, list[RunData]], tag: str) -> bool:
    drew = False
    for i, (config, runs) in enumerate(groups.items()):
        curve = mean_std_curve(runs, tag)
        if curve is None:
            continue
        steps, mean, std = curve
        color = f"C{i}"
        ax.plot(steps, mean, color=color, label=legend_label(config, runs))
        ax.fill_between(steps, mean - std, mean + std, color=color, alpha=0.2)
        for run in runs:
            if run.diverged and tag in run.scalars:
                s, v = run.scalars[tag]
                ax.plot(s[-1], v[-1], "x", color=color, markersize=9, mew=2)
        drew = True
    return drew


def panels(n: int, rows: int = 1, width: float = 4.2, height: float = 3.2):
    fig, axes = plt.subplots(rows, n, figsize=(width * n, height * rows), squeeze=False)
    return fig, axes


def reward_figures(runs: list[RunData], out: Path) -> list[Path]:
    written = []
    for (study, script), group in by(runs, "study", "script").items():
        envs = by(group, "env_id")
        stem = f"{study}__{Path(script).stem}"
        fig, axes = panels(len(envs))
        for ax, ((env_id,), env_runs) in zip(axes[0], envs.items(), strict=True):
            plot_curves(ax, {c: r for (c,), r in by(env_runs, "config").items()}, EVAL)
            ax.set(title=env_id, xlabel="step", ylabel="eval return")
            ax.legend(fontsize=7)
        fig.tight_layout()
        written.append(save(fig, out / f"{stem}__rewards.png"))
        for suffix, tags in DIAGNOSTIC_FIGURES.items():
            if not any(tags[0][0] in r.scalars for r in group):
                continue
            fig, axes = panels(len(envs), rows=len(tags))
            for j, ((env_id,), env_runs) in enumerate(envs.items()):
                configs = {c: r for (c,), r in by(env_runs, "config").items()}
                for i, (tag, name) in enumerate(tags):
                    plot_curves(axes[i, j], configs, tag)
                    axes[i, j].set(title=env_id, xlabel="step", ylabel=name)
                axes[0, j].legend(fontsize=7)
            fig.tight_layout()
            written.append(save(fig, out / f"{stem}__{suffix}.png"))
    return written


DIAGNOSTIC_FIGURES = {
    "q_bias": (("diagnostics/q_bias_mean", "Q bias mean"), ("diagnostics/q_bias_std", "Q bias std")),
    "a_diff": (
        ("diagnostics/a_mean_diff", "a_mean_diff = ||E[a_c] - E[a_b]||"),
        ("diagnostics/a_var_diff", "a_var_diff = ||Var(a_c) - Var(a_b)||"),
    ),
}


def series_label(config: str, value: str) -> str:
    """A sweep configuration's series: its label without the swept value and the word before it
    (Critic-I-T-batch128 -> Critic-I-T, MA-BN-lr1e-4 -> MA-BN)."""
    return re.sub(r"-?[A-Za-z_]*$", "", config.removesuffix(value)) if config.endswith(value) else config


def sweep_figures(runs: list[RunData], out: Path, last: int) -> list[Path]:
    """Converged return against the swept flag's value, one line per series, one panel per env."""
    written = []
    for (study, script), group in by([r for r in runs if r.sweep and r.sweep in r.flags], "study", "script").items():
        envs = by(group, "env_id")
        fig, axes = panels(len(envs))
        for ax, ((env_id,), env_runs) in zip(axes[0], envs.items(), strict=True):
            series: dict[str, dict[float, list[RunData]]] = defaultdict(lambda: defaultdict(list))
            ticks = {}
            for run in env_runs:
                value = run.flags[run.sweep]
                ticks[float(value)] = value
                series[series_label(run.config, value)][float(value)].append(run)
            for i, (label, points) in enumerate(series.items()):
                xs = sorted(points)
                values = [[v for r in points[x] if (v := converged(r, last)) is not None] for x in xs]
                means = [np.mean(v) if v else np.nan for v in values]
                stds = [np.std(v) if v else np.nan for v in values]
                every = [r for x in xs for r in points[x]]
                ax.errorbar(
                    xs,
                    means,
                    yerr=stds,
                    marker="o",
                    capsize=3,
                    color=f"C{i}",
                    label=legend_label(label, every, per_point=True),
                )
                for x, runs_at in zip(xs, (points[x] for x in xs), strict=True):
                    if any(r.diverged for r in runs_at):
                        ax.plot(x, means[xs.index(x)], "x", color=f"C{i}", markersize=10, mew=2)
            ax.set_xscale("log")
            ax.set_xticks(sorted(ticks), [ticks[x] for x in sorted(ticks)])
            ax.minorticks_off()
            ax.set(title=env_id, xlabel=group[0].sweep, ylabel=f"eval return, mean of the last {last}")
            ax.legend(fontsize=7)
        fig.tight_layout()
        written.append(save(fig, out / f"{study}__{Path(script).stem}__sweep.png"))
    return written


LQR_CURVES = (
    ("diagnostics/q_star_error", "Q* error ||Q - Q*|| / ||Q*||", 1.0),
    ("diagnostics/policy_gain_error", "gain error |k - k*| / |k*|", 1.0),
    (EVAL, "eval cost = -(eval return)", -1.0),
)
"""the LQR curve panels: tag, title, sign (the return is negative, so its panel shows the cost on the log axis)"""
LQR_ROW = 4
"""configurations per row of the LQR curve figure when --groups does not set the rows"""


def plot_log_curves(ax, groups: dict[str, list[RunData]], tag: str, sign: float, colors: dict[str, str]) -> None:
    """Mean over the runs, and the band from the lowest seed to the highest: on a log axis mean - std is often
    below zero, so a std band would fall off the axis (lqr_all_configs.png's first version)."""
    for config, runs in groups.items():
        table = seed_table(runs, tag)
        if table is None:
            continue
        steps, values = table[0], sign * table[1]
        ax.plot(steps, np.nanmean(values, 0), color=colors[config], label=legend_label(config, runs))
        ax.fill_between(steps, np.nanmin(values, 0), np.nanmax(values, 0), color=colors[config], alpha=0.15, lw=0)
        for run in runs:
            if run.diverged and tag in run.scalars:
                s, v = run.scalars[tag]
                ax.plot(s[-1], sign * v[-1], "x", color=colors[config], markersize=9, mew=2)
    ax.set_yscale("log", nonpositive="mask")
    ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(5))
    ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda x, _: f"{x / 1000:g}k"))


def lqr_rows(configs: list[str], groups: list[list[str]] | None) -> list[list[str]]:
    """The configurations of each row of the LQR curve figure: --groups, else the configurations in order, LQR_ROW a row."""
    if groups:
        return [[c for c in group if c in configs] for group in groups if any(c in configs for c in group)]
    return [configs[i : i + LQR_ROW] for i in range(0, len(configs), LQR_ROW)]


def lqr_figures(
    runs: list[RunData], out: Path, snapshots: list[int] | None, groups: list[list[str]] | None = None
) -> list[Path]:
    """<study>__lqr.png: the curves, a row per group of configurations, each configuration in one color in every row,
    the legend beside its row; <study>__lqr_landscapes.png: a configuration's first seed's landscapes, a row per
    (configuration, snapshot), each map with a labelled colorbar."""
    written = []
    for (study,), group in by([r for r in runs if r.env_id == "LQR-v0"], "study").items():
        configs = {c: sorted(r, key=lambda run: run.seed) for (c,), r in by(group, "config").items()}
        rows = lqr_rows(list(configs), groups)
        shown = list(dict.fromkeys(c for row in rows for c in row))
        colors = {c: f"C{i}" for i, c in enumerate(shown)}
        fig, axes = plt.subplots(
            len(rows),
            len(LQR_CURVES) + 1,
            figsize=(15, 3.3 * len(rows) + 0.4),
            squeeze=False,
            width_ratios=(1, 1, 1, 0.6),
        )
        for i, row in enumerate(rows):
            for col, (tag, name, sign) in enumerate(LQR_CURVES):
                plot_log_curves(axes[i, col], {c: configs[c] for c in row}, tag, sign, colors)
                axes[i, col].set(xlabel="step", title=name)
            # the legend in a panel of its own, so it covers no curve
            axes[i, -1].legend(*axes[i, 0].get_legend_handles_labels(), loc="center left", fontsize=9, frameon=False)
            axes[i, -1].axis("off")
        fig.suptitle(f"{study}: mean over seeds, band from the lowest seed to the highest", fontsize=11)
        fig.tight_layout()
        written.append(save(fig, out / f"{study}__lqr.png"))
        landscapes = []
        for config in shown:
            first = configs[config][0]
            files = {int(p.stem.rsplit("_", 1)[1]): p for p in first.path.glob("lqr_landscape_*.npz")}
            picked = (
                [s for s in snapshots if s in files] if snapshots else sorted({min(files), max(files)}) if files else []
            )
            landscapes += [(f"{config}, seed {first.seed}, step {s}", np.load(files[s])) for s in picked]
        if landscapes:
            written.append(save(landscape_figure(landscapes), out / f"{study}__lqr_landscapes.png"))
    return written


def landscape_figure(rows: list[tuple[str, dict]]):
    fig = plt.figure(figsize=(17, 3.5 * len(rows) + 0.5), layout="constrained")
    for sub, (label, z) in zip(np.atleast_1d(fig.subfigures(len(rows), 1)), rows, strict=True):
        sub.suptitle(label, fontsize=11, fontweight="bold")
        axes = sub.subplots(1, 4)
        extent = (z["s"].min(), z["s"].max(), z["a"].min(), z["a"].max())
        # each landscape on its own color scale (a critic can be offset from Q* by far more than
        # Q*'s range); the dotted line is its greedy action argmax_a Q(s, a), what the actor climbs to
        for ax, (key, name) in zip(
            axes, (("q_train", "critic, T mode"), ("q_eval", "critic, E mode"), ("q_star", "Q*")), strict=False
        ):
            im = ax.imshow(z[key].T, origin="lower", extent=extent, aspect="auto", cmap="viridis")
            sub.colorbar(im, ax=ax, label="Q*(s, a)" if key == "q_star" else "Q(s, a)")
            ax.plot(z["policy_s"], z["optimal_a"], "w--", lw=1)
            ax.plot(z["policy_s"], z["a"][0, z[key].argmax(1)], "k:", lw=1.5)
            ax.plot(z["policy_s"], z["policy_a"], "r-", lw=1)
            ax.set(title=name, xlabel="s", ylabel="a")
        axes[3].plot(z["policy_s"], z["optimal_a"], "k--")
        axes[3].plot(z["policy_s"], z["policy_a"], "r-")
        axes[3].set(title="policy", xlabel="s", ylabel="a")
    handles = [
        plt.Line2D([], [], color="0.45", ls="--", label="optimal action -K s (white on the maps)"),
        plt.Line2D([], [], color="r", label="the actor (E mode)"),
        plt.Line2D([], [], color="k", ls=":", lw=1.5, label="the map's greedy action argmax_a Q"),
    ]
    fig.legend(handles=handles, loc="outside lower center", ncol=3, fontsize=10, frameon=False)
    return fig


def maze_layout() -> tuple[str, ...]:
    """MAZE_LAYOUT from ddpg_mabn.py's source (no torch import for a picture)."""
    tree = ast.parse((REPO / "ddpg_mabn.py").read_text())
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "MAZE_LAYOUT" for t in node.targets):
            return ast.literal_eval(node.value)
    raise LookupError("MAZE_LAYOUT not found in ddpg_mabn.py")


def maze_figures(runs: list[RunData], out: Path) -> list[Path]:
    written = []
    for (study,), group in by([r for r in runs if r.env_id == "Maze-v0"], "study").items():
        configs = {c: r for (c,), r in by(group, "config").items()}
        fig, axes = panels(3)
        colors = {
            "#": (0.25, 0.25, 0.25),
            "X": (0.85, 0.25, 0.25),
            "G": (0.25, 0.7, 0.25),
            "S": (0.25, 0.4, 0.85),
            ".": (1, 1, 1),
        }
        layout = maze_layout()
        axes[0, 0].imshow([[colors[c] for c in row] for row in layout], extent=(0, len(layout[0]), 0, len(layout)))
        axes[0, 0].set(title="Maze-v0 (S start, G goal, red death zone)", xticks=[], yticks=[])
        for ax, tag, name in (
            (axes[0, 1], EVAL, "eval return"),
            (axes[0, 2], "diagnostics/coverage", "coverage of free cells"),
        ):
            plot_curves(ax, configs, tag)
            ax.set(xlabel="step", ylabel=name, title=name)
            ax.legend(fontsize=7)
        fig.tight_layout()
        written.append(save(fig, out / f"{study}__maze.png"))
    return written


def converged(run: RunData, last: int) -> float | None:
    if EVAL not in run.scalars:
        return None
    return float(np.mean(run.scalars[EVAL][1][-last:]))


def table(runs: list[RunData], last: int) -> str:
    """Markdown: per study and script, rows = envs, columns = configurations."""
    lines = [
        f"Converged eval return: per run the mean of its last {last} "
        "evaluations, then mean +- std over seeds (population std)."
    ]
    lines.append(
        "Bold: the best mean of the row. † k/n: k of the n runs diverged (their last evaluations are included).\n"
    )
    for (study, script), group in by(runs, "study", "script").items():
        configs = list(dict.fromkeys(r.config for r in group))
        lines += [f"### {study}: {script}\n", "| env | " + " | ".join(configs) + " |", "|---|" + "---|" * len(configs)]
        for (env_id,), env_runs in by(group, "env_id").items():
            cells, means = [], []
            for config in configs:
                cell_runs = [r for r in env_runs if r.config == config]
                values = [v for r in cell_runs if (v := converged(r, last)) is not None]
                means.append(float(np.mean(values)) if values else -math.inf)
                cells.append((values, sum(r.diverged for r in cell_runs), len(cell_runs)))
            best = int(np.argmax(means))
            row = []
            for i, (values, n_div, n) in enumerate(cells):
                text = f"{np.mean(values):.2f} ± {np.std(values):.2f}" if values else "n/a"
                text = f"**{text}**" if i == best and values else text
                row.append(
                    text
                    + (f" † {n_div}/{n}" if n_div else "")
                    + (f" ({len(values)}/{n} evaluated)" if len(values) < n else "")
                )
            lines.append(f"| {env_id} | " + " | ".join(row) + " |")
        lines.append("")
    return "\n".join(lines)


# the final (last logged) value of these diagnostics goes into summary.md where a study logs them
FINAL_METRICS = {
    "diagnostics/q_star_error": "q_star_error",
    "diagnostics/policy_gain_error": "policy_gain_error",
    "diagnostics/coverage": "coverage",
}


def final(run: RunData, tag: str) -> float | None:
    return float(run.scalars[tag][1][-1]) if tag in run.scalars and len(run.scalars[tag][1]) else None


def mean_std(values: list[float], n: int, digits: str) -> str:
    if not values:
        return "n/a"
    return f"{np.mean(values):{digits}} ± {np.std(values):{digits}}" + (
        f" ({len(values)} of {n})" if len(values) < n else ""
    )


def natural(text: str) -> list:
    """Sort key with numbers by value: batch128 before batch1024."""
    return [
        (0, float(t), "") if re.fullmatch(r"\d+(\.\d+)?(e-?\d+)?", t) else (1, 0.0, t)
        for t in re.split(r"(\d+(?:\.\d+)?(?:e-?\d+)?)", text)
        if t
    ]


def train_return(run: RunData, window: int) -> float | None:
    """The mean return of the training episodes that ended in the run's last `window` steps."""
    if TRAIN not in run.scalars or run.steps is None:
        return None
    steps, values = run.scalars[TRAIN]
    recent = values[steps >= run.steps - window]
    return float(recent.mean()) if len(recent) else None


def metrics(last: int, train_window: int | None) -> dict[str, tuple[Callable[[RunData], float | None], str]]:
    """summary.md's per-run values: column name -> (the value of a run, its format)."""
    columns = {"eval return": (lambda r: converged(r, last), ".2f")}
    if train_window:
        columns[f"train return, last {train_window} steps"] = (lambda r: train_return(r, train_window), ".2f")
    return columns | {name: (lambda r, t=tag: final(r, t), ".3g") for tag, name in FINAL_METRICS.items()}


def summary(runs: list[RunData], last: int, train_window: int | None = None) -> str:
    """Markdown: per study and script, one row per (env, configuration)."""
    lines = [
        "Per configuration: n runs, how many diverged, the converged "
        f"eval return (per run the mean of its last {last} evaluations), "
        + (
            f"the mean return of the training episodes that ended in the last {train_window} steps, "
            if train_window
            else ""
        )
        + "and the final (last logged) value of each diagnostic below; mean ± std over the runs (population std), "
        "'(k of n)' where only k runs have the value. Diverged runs are included.\n"
    ]
    for (study, script), group in by(runs, "study", "script").items():
        # the eval return has a column even where no run has evaluated yet
        values = {
            name: m
            for name, m in metrics(last, train_window).items()
            if name == "eval return" or any(m[0](r) is not None for r in group)
        }
        columns = ["env", "config", "n", "diverged", *values]
        lines += [f"### {study}: {script}\n", "| " + " | ".join(columns) + " |", "|---" * len(columns) + "|"]
        cells = by(group, "env_id", "config")
        envs = list(dict.fromkeys(env_id for env_id, _ in cells))
        for env_id, config in sorted(cells, key=lambda key: (envs.index(key[0]), natural(key[1]))):
            cell = cells[(env_id, config)]
            n = len(cell)
            row = [env_id, config, str(n), str(sum(r.diverged for r in cell))]
            row += [
                mean_std([v for r in cell if (v := value(r)) is not None], n, digits)
                for value, digits in values.values()
            ]
            lines.append("| " + " | ".join(row) + " |")
        lines.append("")
    return "\n".join(lines)


def mean_difference(a: np.ndarray, b: np.ndarray, axis: int = -1) -> np.ndarray:
    return np.mean(a, axis=axis) - np.mean(b, axis=axis)


def abs_mean_difference(a: np.ndarray, b: np.ndarray, axis: int = -1) -> np.ndarray:
    return np.abs(mean_difference(a, b, axis))


def permutation_p(a: list[float], b: list[float], max_splits: int = 20_000) -> float:
    """Two-sided permutation test of mean(a) - mean(b) (see the module docstring): |difference| as the statistic,
    so that unequal sides count the splits as the docstring says (scipy's own two-sided doubles the smaller tail)."""
    exact = math.comb(len(a) + len(b), len(a)) <= max_splits
    result = stats.permutation_test(
        (a, b),
        abs_mean_difference,
        vectorized=True,
        n_resamples=np.inf if exact else max_splits,
        alternative="greater",
        rng=np.random.default_rng(0),
    )
    return float(result.pvalue)


def bootstrap_ci(a: list[float], b: list[float], level: float = 0.95, draws: int = 10_000) -> tuple[float, float]:
    """The percentile bootstrap interval of mean(a) - mean(b), a's and b's runs resampled apart (module docstring);
    NaN where a side has one run (nothing to resample)."""
    if min(len(a), len(b)) < 2:
        return math.nan, math.nan
    result = stats.bootstrap(
        (a, b),
        mean_difference,
        vectorized=True,
        n_resamples=draws,
        confidence_level=level,
        method="percentile",
        rng=np.random.default_rng(0),
    )
    return float(result.confidence_interval.low), float(result.confidence_interval.high)


def tests_against(runs: list[RunData], last: int, baseline: str, train_window: int | None = None) -> str:
    """Markdown: per study, script and env, each configuration against the baseline's runs, per metric: the
    permutation p-value and the bootstrap interval of the difference of the means."""
    lines = [
        f"\n### Permutation tests against {baseline}\n",
        "Two-sided p-value of the difference of the means, and its 95% bootstrap confidence interval "
        f"(the configuration's mean minus {baseline}'s; module docstring); n = runs per side.\n",
    ]
    values = {name: (value, digits) for name, (value, digits) in metrics(last, train_window).items()}
    for (study, script, env_id), group in by(runs, "study", "script", "env_id").items():
        cells = by(group, "config")
        if (baseline,) not in cells:
            continue
        names = [m for m in values if all(values[m][0](r) is not None for r in group)]
        lines += [
            f"{study}: {script}, {env_id}\n",
            "| config | n | " + " | ".join(f"p, {m} | 95% CI, {m}" for m in names) + " |",
            "|---" * (2 * len(names) + 2) + "|",
        ]
        base = cells[(baseline,)]
        for (config,), cell in sorted(cells.items(), key=lambda item: natural(item[0][0])):
            if config == baseline:
                continue
            columns = []
            for m in names:
                value, digits = values[m]
                a, b = [value(r) for r in cell], [value(r) for r in base]
                low, high = bootstrap_ci(a, b)
                ci = "n/a" if math.isnan(low) else f"[{low:{digits}}, {high:{digits}}]"
                columns += [f"{permutation_p(a, b):.3g}", ci]
            lines.append(f"| {config} | {len(cell)} vs {len(base)} | " + " | ".join(columns) + " |")
        lines.append("")
    return "\n".join(lines)


def unfinished_note(unfinished: list[RunData], included: bool) -> str:
    """The line both tables end with when some runs have no final status yet."""
    if not unfinished:
        return ""
    names = ", ".join(f"{r.study}/{r.config}/seed {r.seed} ({r.status})" for r in unfinished)
    verb = "included (partial curves)" if included else "left out"
    return f"\n{len(unfinished)} unfinished run(s) {verb}: {names}\n"


def save(fig, path: Path) -> Path:
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> list[Path]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("root", type=Path, help="a folder of runs (searched recursively)")
    parser.add_argument("--out", type=Path, help="where the figures and table.md go (default <root>/plots)")
    parser.add_argument(
        "--last", type=int, default=5, help="evaluations at the end of a run that make its converged return"
    )
    parser.add_argument(
        "--configs", nargs="+", help="only these configurations (e.g. the LQR landscapes of two of them)"
    )
    parser.add_argument(
        "--include-unfinished", action="store_true", help="also plot and count runs that are running or interrupted"
    )
    parser.add_argument(
        "--lqr-steps", type=int, nargs="+", help="LQR landscape snapshots (steps); default the first and the last"
    )
    parser.add_argument(
        "--train-window",
        type=int,
        help="add the mean return of the training episodes of each run's last STEPS steps to summary.md",
    )
    parser.add_argument(
        "--baseline",
        help="a configuration to test every other one against (permutation tests, bootstrap intervals: summary.md)",
    )
    parser.add_argument(
        "--compare",
        type=Path,
        nargs="+",
        help="more folders of runs, shown and tested as runs of the root's study (e.g. the cells a check is compared with)",
    )
    parser.add_argument(
        "--groups",
        nargs="+",
        help=f"LQR curve figure: a row per group, each a comma-separated list of configurations (default {LQR_ROW} a row)",
    )
    args = parser.parse_args(argv)
    runs = [r for r in load_runs(args.root) if not args.configs or r.config in args.configs]
    if not runs:
        parser.error(
            f"no run (config.json) under {args.root}"
            + (f" of configurations {', '.join(args.configs)}" if args.configs else "")
        )
    if args.compare:
        studies = {r.study for r in runs}
        if len(studies) > 1:
            parser.error(f"--compare needs a root of one study; {args.root} holds {', '.join(sorted(studies))}")
        # the compared runs join the root's study, so they share its figures and its permutation tests
        runs += [
            dataclasses.replace(r, study=runs[0].study)
            for folder in args.compare
            for r in load_runs(folder)
            if not args.configs or r.config in args.configs
        ]
        keys = [(r.script, r.env_id, r.config, r.seed) for r in runs]
        if twice := sorted({k for k in keys if keys.count(k) > 1}):
            parser.error(f"--compare: runs of the same configuration and seed in two folders: {twice}")
    groups = [g.split(",") for g in args.groups] if args.groups else None
    if groups and (unknown := [c for g in groups for c in g if c not in {r.config for r in runs}]):
        parser.error(f"--groups: no run of {', '.join(unknown)}")
    unfinished = [r for r in runs if r.status not in FINISHED]
    if not args.include_unfinished:
        runs = [r for r in runs if r.status in FINISHED]
        if not runs:
            parser.error(
                f"every run under {args.root} is unfinished (running "
                "or interrupted); add --include-unfinished to plot them"
            )
    note = unfinished_note(unfinished, included=args.include_unfinished)
    if note:
        print(note)
    out = args.out or args.root / "plots"
    out.mkdir(parents=True, exist_ok=True)
    written = (
        reward_figures(runs, out)
        + sweep_figures(runs, out, args.last)
        + lqr_figures(runs, out, args.lqr_steps, groups)
        + maze_figures(runs, out)
    )
    (out / "table.md").write_text(table(runs, args.last) + note)
    tests = tests_against(runs, args.last, args.baseline, args.train_window) if args.baseline else ""
    if tests:
        print(tests)
    (out / "summary.md").write_text(summary(runs, args.last, args.train_window) + tests + note)
    written += [out / "table.md", out / "summary.md"]
    for path in written:
        print(path)
    return written


if __name__ == "__main__":
    main()
