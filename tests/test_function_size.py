"""No function in the package is over about 120 lines (issue 33): a long function is cut along
its seams into named helpers. The ones still over it are named here, with the reason."""

from __future__ import annotations

import ast
from pathlib import Path

import neuralpuppet

ROOT = Path(neuralpuppet.__file__).parent
LIMIT = 120
#: module:function -> why it is still longer
STILL_LONG = {
    "cli/animate.py:run": "a command being written as this was (not yet cut)",
}


def test_no_function_is_over_the_limit():
    long = {}
    for path in ROOT.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                key = f"{path.relative_to(ROOT).as_posix()}:{node.name}"
                if n > LIMIT and key not in STILL_LONG:
                    long[key] = n
    assert not long, long
