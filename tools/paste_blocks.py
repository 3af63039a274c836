"""Copy the pasted blocks from one script into the other four, so that a fix to a block is made once:

    python tools/paste_blocks.py                      # every block, from sac_mabn.py
    python tools/paste_blocks.py crossq_mabn.py run   # the run block, from crossq_mabn.py

tests/test_pasted_blocks.py checks that the five copies are identical and that each block runs alone."""

import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = ["ddpg_mabn.py", "sac_mabn.py", "crossq_mabn.py", "drqv2_mabn.py", "sdsac_mabn.py"]
# each block: the pattern of its text, first marker line to last
BLOCKS = {
    "norm layers": r"^# ---- pasted block: norm layers.*?^# ---- end of pasted block ----$",
    "Q bias": r"^# ---- pasted block: Q bias .*?^# ---- end of pasted block: Q bias ----$",
    "run": r"^# ---- pasted block: run \(.*?^# ---- end of pasted block: run ----$",
}


def block(text: str, name: str) -> str:
    """The one copy of block `name` in a script's text."""
    found = re.findall(BLOCKS[name], text, re.M | re.S)
    if len(found) != 1:
        raise ValueError(f"the {name} block must be there exactly once, found {len(found)}")
    return found[0]


def paste(source: str = "sac_mabn.py", names: list[str] | None = None) -> list[str]:
    """Copy the blocks `names` (all by default) of `source` into the other scripts; the scripts changed."""
    text = (ROOT / source).read_text()
    changed = []
    for script in SCRIPTS:
        if script == source:
            continue
        path = ROOT / script
        old = path.read_text()
        new = old
        for name in names or list(BLOCKS):
            new = new.replace(block(new, name), block(text, name))
        if new != old:
            path.write_text(new)
            changed.append(script)
    return changed


if __name__ == "__main__":
    source, *names = sys.argv[1:] or ["sac_mabn.py"]
    print("changed:", ", ".join(paste(source, names)) or "nothing")
