"""The blocks every script pastes (norm layers and networks, checkpoints, run setup) are byte-identical."""

import re

import pytest
from conftest import ROOT, SCRIPTS

BLOCKS = {
    "norm layers": (r"^# ---- pasted block: norm layers.*?^# ---- end of pasted block ----$", "class BatchRenorm", "def set_mode"),
    "checkpoints": (
        r"^# ---- pasted block: checkpoints .*?^# ---- end of pasted block: checkpoints ----$",
        "def save_checkpoint",
        "class StopSignals",
    ),
    "run setup": (
        r"^# ---- pasted block: run setup .*?^# ---- end of pasted block: run setup and console ----$",
        "def setup_torch",
        "class Progress",
    ),
    "run": (r"^# ---- pasted block: run \(.*?^# ---- end of pasted block: run ----$", "class Run", "def steps"),
}
# the scripts that carry each block where not all five do yet (issue 19: the run block is ported script by script)
CARRIERS = {"run": ["sac_mabn.py", "crossq_mabn.py", "ddpg_mabn.py", "drqv2_mabn.py", "sdsac_mabn.py"]}


@pytest.mark.parametrize("name", BLOCKS)
def test_pasted_blocks_are_identical(name):
    pattern, *landmarks = BLOCKS[name]
    blocks = {}
    for script in CARRIERS.get(name, SCRIPTS):
        found = re.findall(pattern, (ROOT / script).read_text(), re.M | re.S)
        assert len(found) == 1, f"{script} must hold the {name} block exactly once"
        blocks[script] = found[0]
    differ = [s for s, b in blocks.items() if b != blocks["sac_mabn.py"]]
    assert not differ, f"the {name} block differs from sac_mabn.py's in {differ}: fix it in every script"
    for landmark in landmarks:
        assert landmark in blocks["sac_mabn.py"]
