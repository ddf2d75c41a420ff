"""``--set FIELD=VALUE`` parsing, shared by the main job's CLI and the server's CLI.

It sits below both, so neither CLI imports the other for it: the values go on to
``compressors.get(name, **overrides)`` (``Compressor.replace``), which names an unknown field.
"""

from __future__ import annotations

import ast
from collections.abc import Sequence


def parse_overrides(items: Sequence[str]) -> dict:
    """``["edge_threshold=0.3", ...]`` → ``{"edge_threshold": 0.3}`` (values are Python literals)."""
    overrides = {}
    for item in items:
        field, sep, value = item.partition("=")
        if not sep or not field.strip():
            raise SystemExit(f"--set expects FIELD=VALUE, got {item!r}")
        try:
            overrides[field.strip()] = ast.literal_eval(value.strip())
        except (ValueError, SyntaxError):
            overrides[field.strip()] = value.strip()
    return overrides
