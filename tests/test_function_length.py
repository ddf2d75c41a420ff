"""No function in the package is longer than a screen (CONVENTIONS.md: a function does one thing).

A function's length is its lines from ``def`` to its last line, not counting its docstring; a
nested function counts towards its parent too. `experiments/` is exempt (drivers that read top to
bottom), the package is not.
"""

from __future__ import annotations

import ast
import pathlib

PACKAGE = pathlib.Path(__file__).resolve().parents[1] / "depthcache_jax"

#: Lines of code per function at most (a screen).
MAX_LINES = 60


def _docstring_lines(node: ast.AST) -> int:
    body = getattr(node, "body", [])
    if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
        if isinstance(body[0].value.value, str):
            return body[0].end_lineno - body[0].lineno + 1
    return 0


def function_lengths(package: pathlib.Path = PACKAGE) -> dict[str, int]:
    """``"path:line name"`` → lines of code of every function and method under ``package``."""
    lengths = {}
    for path in sorted(package.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                lines = node.end_lineno - node.lineno + 1 - _docstring_lines(node)
                lengths[f"{path.relative_to(package.parent)}:{node.lineno} {node.name}"] = lines
    return lengths


def test_the_length_rule_counts_code_and_not_the_docstring(tmp_path):
    source = 'def f(x):\n    """Doc\n    more doc."""\n    y = x\n    return y\n'
    (tmp_path / "m.py").write_text(source)
    assert function_lengths(tmp_path) == {f"{tmp_path.name}/m.py:1 f": 3}


def test_no_function_is_longer_than_a_screen():
    long = {name: n for name, n in function_lengths().items() if n > MAX_LINES}
    assert not long, f"functions over {MAX_LINES} lines of code (split them): {long}"
