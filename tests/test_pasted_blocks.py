"""The blocks every script pastes (norm layers and networks, the Q bias, checkpoints, run setup, the run) are
byte-identical; tools/paste_blocks.py copies them from one script into the others."""

import sys

import pytest
from conftest import ROOT, SCRIPTS

sys.path.insert(0, str(ROOT / "tools"))
from paste_blocks import BLOCKS, block  # noqa: E402

LANDMARKS = {
    "norm layers": ("class BatchRenorm", "def set_mode", "class PassTrace"),
    "Q bias": ("def q_bias", "def soft_q_bias"),
    "checkpoints": ("def save_checkpoint", "class StopSignals"),
    "run setup": ("def setup_torch", "class Progress"),
    "run": ("class Run", "def steps"),
}


@pytest.mark.parametrize("name", BLOCKS)
def test_pasted_blocks_are_identical(name):
    # bug caught: a block edited in one script only (sdsac_mabn.py's soft_q_bias normalizer max(|G|, 10) -> max(|G|, 1))
    blocks = {script: block((ROOT / script).read_text(), name) for script in SCRIPTS}
    differ = [s for s, b in blocks.items() if b != blocks["sac_mabn.py"]]
    assert not differ, f"the {name} block differs from sac_mabn.py's in {differ}: fix it once, then tools/paste_blocks.py"
    for landmark in LANDMARKS[name]:
        assert landmark in blocks["sac_mabn.py"]
