"""The blocks every script pastes (norm layers and networks, the Q bias, the run: checks, console, checkpoints and
Run) are byte-identical, and each runs alone; tools/paste_blocks.py copies them from one script into the others."""

import ast
import builtins
import symtable
import sys

import pytest
from conftest import ROOT, SCRIPTS

sys.path.insert(0, str(ROOT / "tools"))
from paste_blocks import BLOCKS, block  # noqa: E402

LANDMARKS = {
    "norm layers": ("class BatchRenorm", "def set_mode", "class PassTrace"),
    "Q bias": ("def q_bias", "def soft_q_bias"),
    "run": (
        "class ConfigError",
        "def setup_torch",
        "class Progress",
        "def save_checkpoint",
        "class StopSignals",
        "class Run",
    ),
}


@pytest.mark.parametrize("name", BLOCKS)
def test_pasted_blocks_are_identical(name):
    # bug caught: a block edited in one script only (sdsac_mabn.py's soft_q_bias normalizer max(|G|, 10) -> max(|G|, 1))
    blocks = {script: block((ROOT / script).read_text(), name) for script in SCRIPTS}
    differ = [s for s, b in blocks.items() if b != blocks["sac_mabn.py"]]
    assert not differ, (
        f"the {name} block differs from sac_mabn.py's in {differ}: fix it once, then tools/paste_blocks.py"
    )
    for landmark in LANDMARKS[name]:
        assert landmark in blocks["sac_mabn.py"]


def names_from_outside(source: str) -> set[str]:
    """The global names the code of `source` reads: those its module level reads, and those each function and class
    body reads without defining them (symtable's implicit globals)."""
    names, tables = set(), [symtable.symtable(source, "block", "exec")]
    while tables:
        table = tables.pop()
        tables += table.get_children()
        for symbol in table.get_symbols():
            module_level = table.get_type() == "module" and symbol.is_referenced()
            if module_level or (table.get_type() != "module" and symbol.is_global() and symbol.is_referenced()):
                names.add(symbol.get_name())
    return names


@pytest.mark.parametrize("script", SCRIPTS)
@pytest.mark.parametrize("name", BLOCKS)
def test_each_pasted_block_runs_alone_on_the_script_s_imports(name, script):
    # bug caught: a block that reads a name of the script's (NormConfig's `kind: NormKind`, NormKind defined above the
    # block; Run calling check_args, or raising ConfigError defined outside the block), so that a fix to it is not
    # made in the block alone and a copy of it in another codebase does not run
    text = (ROOT / script).read_text()
    imports = [
        ast.get_source_segment(text, n) for n in ast.parse(text).body if isinstance(n, (ast.Import, ast.ImportFrom))
    ]
    source = "\n".join(imports) + "\n\n\n" + block(text, name) + "\n"
    namespace = {"__name__": "pasted_block", "__file__": str(ROOT / script)}  # what every module has
    exec(compile(source, f"<{name} block of {script}>", "exec"), namespace)  # class bodies and signatures run here
    missing = sorted(n for n in names_from_outside(source) if n not in namespace and not hasattr(builtins, n))
    assert not missing, f"the {name} block uses {missing}, defined outside it"
