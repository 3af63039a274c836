"""Shared helpers: import a script as a module, run it through its CLI, read its TensorBoard tags."""

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torch import nn

ROOT = Path(__file__).resolve().parents[1]
if os.environ.get("PYTEST_XDIST_WORKER"):  # `pytest -n 2`: one thread per worker, so that two workers share two cores
    torch.set_num_threads(1)
SCRIPTS = ["ddpg_mabn.py", "sac_mabn.py", "crossq_mabn.py", "drqv2_mabn.py", "sdsac_mabn.py"]
# DESIGN.md section 6: the tags every run writes (plus losses/alpha where there is an alpha)
SECTION_6_TAGS = frozenset(
    {
        "charts/episodic_return",
        "charts/episodic_length",
        "charts/SPS",
        "eval/episodic_return",
        "losses/qf_loss",
        "losses/actor_loss",
        "losses/qf_values",
        "diagnostics/a_mean_diff",
        "diagnostics/a_var_diff",
        "diagnostics/q_bias_mean",
        "diagnostics/q_bias_std",
    }
)


def load_script(name: str):
    """Import `name` (e.g. "sac_mabn.py") from the repository root as a fresh module."""
    spec = importlib.util.spec_from_file_location(name[:-3], ROOT / name)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def run_cli(script: str, *flags: str, cwd: Path, timeout: float = 600) -> subprocess.CompletedProcess:
    # one thread: tiny networks gain nothing from two, and OpenMP spin-waits collapse on a busy machine
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), PYTHONWARNINGS="ignore", OMP_NUM_THREADS="1")
    return subprocess.run(
        [sys.executable, str(ROOT / script), *flags], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout
    )


def only_run_dir(cwd: Path) -> Path:
    runs = list((cwd / "runs").iterdir())
    assert len(runs) == 1, runs
    return runs[0]


def scalar_tags(run_dir: Path) -> dict[str, list[tuple[int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def read_json(path: Path) -> dict:
    return json.loads(path.read_text())


def mlp_by_hand(mlp: nn.Module, x: torch.Tensor, mode: str, reference_rows: int | None = None) -> torch.Tensor:
    """The script's MLP written out, [members, N, out]: per member x @ W.T + b and ReLU, and each batch norm as
    (h - mean) / sqrt(var + eps) * weight + bias with, in T, the biased statistics of the batch (of its first
    `reference_rows` rows when given) and, in E, the running ones. Nothing moves; gradients flow as in a T pass."""
    n = len(x) if reference_rows is None else reference_rows
    h = [x for _ in range(mlp.members)]
    for layer in mlp.net:
        kind = type(layer).__name__
        if kind == "EnsembleLinear":
            h = [v @ layer.weight[e].T + layer.bias[e, :, 0] for e, v in enumerate(h)]
        elif kind == "ReLU":
            h = [torch.relu(v) for v in h]
        elif kind != "Identity":  # (--*-norm none)
            assert kind == "MemberBatchNorm", kind
            out = []
            for e, v in enumerate(h):
                part = slice(e * v.shape[1], (e + 1) * v.shape[1])  # member e's features
                if mode == "T":
                    mean, var = v[:n].mean(0), v[:n].var(0, unbiased=False)
                else:
                    mean, var = layer.running_mean[part], layer.running_var[part]
                out.append((v - mean) / torch.sqrt(var + layer.eps) * layer.weight[part] + layer.bias[part])
            h = out
    return torch.stack(h)


@pytest.fixture(autouse=True)
def _headless_gl_one_thread(monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", os.environ.get("MUJOCO_GL", "egl"))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
