"""The one-read targets of each script: a reader meets the update rule first (the critic update's passes and loss
begin before line 420) and a `main` that fits a screen and a half (at most 100 lines)."""

import ast

import pytest
from conftest import ROOT, SCRIPTS


@pytest.mark.parametrize("script", SCRIPTS)
def test_the_update_rule_comes_first_and_main_fits_a_screen_and_a_half(script):
    # bug caught: a helper of 30 lines put back above the update (drqv2_mabn.py's schedule before critic_loss), or a
    # block of 5 lines written out in main again (sdsac_mabn.py's replay-buffer line instead of rb.describe())
    functions = {
        node.name: node for node in ast.parse((ROOT / script).read_text()).body if isinstance(node, ast.FunctionDef)
    }
    update = functions.get("critic_gradients") or functions["critic_loss"]
    start = update.body[0].lineno  # its first line after the signature
    assert start < 420, f"{script}: the critic update starts at line {start}"
    main = functions["main"]
    assert main.end_lineno - main.lineno + 1 <= 100, f"{script}: main is {main.end_lineno - main.lineno + 1} lines"
