"""A seeded short CPU run of each script in float64, its every logged loss and diagnostic at every log step and its
final evaluation, against the values in tests/golden_runs.json: a reordering, renaming or refactoring of a script must
not change one number a run produces.

Why float64: in float32 another CPU kind rounds some kernels differently (ATen's SIMD path, which
ATEN_CPU_CAPABILITY sets; MKL's and oneDNN's kernels, chosen per CPU model), and a run is chaotic: a 1e-7 difference
at the first update grew to 1e-2 of a tag's scale within these 120 updates (float32 values recorded on an Intel Xeon,
AVX512, against an AMD EPYC, AVX2, natively and under ATEN_CPU_CAPABILITY=default), as large as a small bug's effect.
The scripts compute in torch's default dtype, so these runs set it to float64: rounding starts at 1e-16 and stays
below the float32 resolution of TensorBoard's scalars. Measured on the AMD EPYC (torch 2.13.0 CPU build), natively,
under ATEN_CPU_CAPABILITY=default, and under that with MKL_CBWR=COMPATIBLE and ONEDNN_MAX_CPU_ISA=SSE41: the eight runs
log bit-identical values (a longer drqv2 run, 240 frames at action repeat 2, differed by 2.8e-7 of a tag's scale).

So on the machine kind that recorded the values (torch's version, its CPU capability and the CPU model, stored beside
them) every value must be identical; elsewhere each must agree to TOLERANCE of its tag's scale (the largest |value|
the tag logs): 35x the largest spread measured, and far below the effect of each of these one-line bugs, each made by
hand and seen to fail this file natively (AVX2) and under ATEN_CPU_CAPABILITY=default: a term moved to another
pass, buffer_x dropped in main, a mode letter read from another position, an RNG draw added to acting, a default
changed.

Record (only when a change is meant to change the numbers, and say so in the commit):
    python tests/test_golden_runs.py --record
.ci/run runs this file a second time under ATEN_CPU_CAPABILITY=default, so that CI on any machine also checks the
comparison across kinds."""

import json
import math
import os
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from conftest import ROOT, load_script, scalar_tags  # noqa: E402

GOLDEN = Path(__file__).resolve().parent / "golden_runs.json"
COMMON = {
    "seed": 3,
    "cuda": False,
    "checkpoint_freq": 0,
    "eval_episodes": 1,
    "log_freq": 10,
    "torch_deterministic": True,
}
# a run per script (two for SAC: CleanRL's and the paper's --crossq-style; two for DDPG and CrossQ: with Critic-I in T
# and buffer_x mixing), each passing every update step in a few hundred steps; evaluation only at the end
# (eval_freq = total_timesteps). crossq-TTT-mix was recorded from the pre-redesign crossq_mabn.py of e320b1a.
RUNS = {
    "ddpg": ("ddpg_mabn.py", {"env_id": "Pendulum-v1", "total_timesteps": 160, "learning_starts": 40, "batch_size": 16, "actor_hidden": (16, 16), "critic_hidden": (16, 16), "critic_modes": "ETT", "critic_i_mix_ratio": 0}),
    "ddpg-TTT-mix": ("ddpg_mabn.py", {"env_id": "Pendulum-v1", "total_timesteps": 160, "learning_starts": 40, "batch_size": 16, "actor_hidden": (16,), "critic_hidden": (16,), "critic_modes": "TTT", "critic_i_mix_ratio": 2, "norm_position": "before-linear"}),
    "sac": ("sac_mabn.py", {"env_id": "Pendulum-v1", "total_timesteps": 160, "learning_starts": 40, "batch_size": 16, "actor_hidden": (16, 16), "critic_hidden": (16, 16)}),
    "sac-crossq-style": ("sac_mabn.py", {"env_id": "Pendulum-v1", "total_timesteps": 160, "learning_starts": 40, "batch_size": 16, "actor_hidden": (16,), "critic_hidden": (16,), "crossq_style": True, "norm_position": "before-linear", "adam_beta1": 0.5, "log_std_bounds": (-20.0, 2.0), "log_std_clip": True, "log_prob": "sbx", "policy_frequency": 1}),
    "crossq": ("crossq_mabn.py", {"env_id": "Pendulum-v1", "total_timesteps": 160, "learning_starts": 40, "batch_size": 16, "actor_hidden": (16, 16), "critic_width": 16, "brn_warmup_steps": 60}),
    "crossq-TTT-mix": ("crossq_mabn.py", {"env_id": "Pendulum-v1", "total_timesteps": 160, "learning_starts": 40, "batch_size": 16, "actor_hidden": (16,), "critic_width": 16, "actor_modes": "TE", "critic_modes": "TTT", "critic_i_mix_ratio": 2, "brn_warmup_steps": 60}),
    "drqv2": ("drqv2_mabn.py", {"env_id": "cartpole_swingup", "total_timesteps": 400, "learning_starts": 80, "action_repeat": 8, "batch_size": 8, "feature_dim": 6, "actor_hidden": (8, 8), "critic_hidden": (8, 8), "buffer_size": 1000}),
    "sdsac": ("sdsac_mabn.py", {"env_id": "ALE/Breakout-v5", "total_timesteps": 240, "learning_starts": 80, "batch_size": 8, "actor_hidden": (8,), "critic_hidden": (8,), "update_frequency": 2, "max_episode_frames": 160, "buffer_size": 1000}),
}  # fmt: skip


def machine() -> dict[str, str]:
    """What decides the rounding: torch's version, its SIMD path and the CPU model (MKL picks kernels per model). A
    virtual machine may name only the vendor ("AMD EPYC"), so the CPU family and model numbers count too."""
    info = Path("/proc/cpuinfo").read_text().splitlines() if Path("/proc/cpuinfo").exists() else []
    field = {k.strip(): v.strip() for k, _, v in (line.partition(":") for line in info[::-1] if ":" in line)}
    model = f"{field.get('model name', '?')} (family {field.get('cpu family', '?')}, model {field.get('model', '?')})"
    return {"cpu_capability": torch.backends.cpu.get_cpu_capability(), "torch": torch.__version__, "cpu_model": model}


TOLERANCE = 1e-5  # of a tag's scale, on another machine kind (module docstring)


def run_values(name: str, directory: Path) -> dict[str, list[list[float]]]:
    """Every loss and diagnostic at every logged step and the evaluations, [[step, value], ...] per tag, of a float64
    run on one thread."""
    script, flags = RUNS[name]
    m = load_script(script)
    cwd, threads, dtype = os.getcwd(), torch.get_num_threads(), torch.get_default_dtype()
    torch.set_num_threads(1)
    torch.set_default_dtype(torch.float64)
    os.makedirs(directory, exist_ok=True)
    os.chdir(directory)
    try:
        summary = m.main(m.Args(**COMMON | flags | {"exp_name": name, "eval_freq": flags["total_timesteps"]}))
    finally:
        os.chdir(cwd)
        torch.set_num_threads(threads)
        torch.set_default_dtype(dtype)
    assert summary["status"] == "completed"
    tags = scalar_tags(directory / summary["run_dir"])
    keep = ("losses/", "diagnostics/", "eval/")
    return {tag: [[s, v] for s, v in values] for tag, values in sorted(tags.items()) if tag.startswith(keep)}


@pytest.mark.parametrize("name", RUNS)
def test_a_seeded_run_gives_the_recorded_numbers(name, tmp_path):
    # bugs caught: any change of what a run computes or draws: a term moved to another pass, a mode letter read from
    # another position, an RNG draw added, removed or reordered (acting, sampling, augmentation, evaluation), a default
    # changed, a step taken in another order. (A refactoring that keeps every number passes.)
    golden = json.loads(GOLDEN.read_text())
    want, got = golden["runs"][name], run_values(name, tmp_path)
    assert set(got) == set(want), f"{name}: other tags than recorded"
    assert any(tag.startswith("losses/") and len(v) >= 8 for tag, v in got.items()), "too few log steps to compare"
    same_machine = golden["machine"] == machine()
    for tag, values in want.items():
        assert [s for s, _ in got[tag]] == [s for s, _ in values], f"{name} {tag}: other log steps"
        scale = max((abs(w) for _, w in values if math.isfinite(w)), default=0.0)
        for (step, v), (_, w) in zip(got[tag], values, strict=True):
            if math.isnan(w):
                assert math.isnan(v), f"{name} {tag} at step {step}: {v}, recorded NaN"
            elif same_machine:
                assert v == w, f"{name} {tag} at step {step}: {v} != recorded {w}"
            else:
                assert abs(v - w) <= TOLERANCE * scale, (
                    f"{name} {tag} at step {step}: {v} vs recorded {w} (scale {scale})"
                )


if __name__ == "__main__":
    if sys.argv[1:] != ["--record"]:
        sys.exit(__doc__)
    import tempfile

    os.environ.setdefault("MUJOCO_GL", "egl")
    with tempfile.TemporaryDirectory() as tmp:
        runs = {name: run_values(name, Path(tmp) / name) for name in RUNS}
    GOLDEN.write_text(
        json.dumps({"machine": machine(), "dtype": "float64", "root": str(ROOT.name), "runs": runs}, indent=1) + "\n"
    )
    print(f"wrote {GOLDEN} ({len(runs)} runs)")
