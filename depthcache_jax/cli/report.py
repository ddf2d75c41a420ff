"""What the main job prints and writes last: `format_table` (a fixed-width text table), the
tables of both modes, and ``summary.json`` (`write_summary`)."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence

#: The per-step table of ``--synthetic``: ``(record key, header)``.
SYNTHETIC_STEP_COLUMNS = [
    ("step", "step"),
    ("tokens", "tokens"),
    ("rho", "rho"),
    ("ms", "ms/step"),
    ("phase", "phase"),
    ("wrist", "wrist"),
    ("protected", "protected"),
    ("carrying", "carrying"),
    ("restore", "restore"),
    ("reinit", "re-init"),
]

#: The one-row summary table of ``--synthetic``.
SYNTHETIC_SUMMARY_COLUMNS = [
    ("tokens", "mean tokens"),
    ("rho", "rho"),
    ("rho_w", "rho after warmup"),
    ("ms", "compressor ms/step (median)"),
    ("compile", "compile s"),
    ("restores", "restores"),
    ("reinits", "re-inits"),
]


def format_table(rows: Sequence[dict], columns: Sequence[tuple[str, str]]) -> str:
    """A fixed-width text table; ``columns`` are ``(key, header)`` pairs, values pre-formatted."""
    cells = [[str(row.get(key, "")) for key, _ in columns] for row in rows]
    widths = [
        max(len(header), *(len(c[i]) for c in cells)) if cells else len(header)
        for i, (_, header) in enumerate(columns)
    ]
    lines = ["  ".join(h.rjust(w) for (_, h), w in zip(columns, widths, strict=True))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(c.rjust(w) for c, w in zip(cell, widths, strict=True)) for cell in cells]
    return "\n".join(lines)


def write_summary(out: str, summary: dict) -> None:
    """Writes ``<out>/summary.json`` and prints every file written (``summary["files"]`` first)."""
    path = os.path.join(out, "summary.json")
    with open(path, "w") as handle:
        json.dump(summary, handle, indent=2)
    print("wrote " + ", ".join(summary["files"].values()) + f", {path}")


def print_synthetic_steps(records: Sequence[dict], every: int) -> None:
    """The per-step table of ``--synthetic``: every ``every``-th step, the last, and each step
    with a restore or a re-initialization."""
    last = len(records) - 1
    shown = [
        r
        for t, r in enumerate(records)
        if t % max(every, 1) == 0 or t == last or r["restore"] or r["reinit"]
    ]
    rows = [
        {
            **record,
            "rho": f"{record['rho']:.3f}",
            "ms": f"{record['ms']:.2f}",
            "restore": "yes" if record["restore"] else "",
            "reinit": "yes" if record["reinit"] else "",
            "carrying": "yes" if record["carrying"] else "",
        }
        for record in shown
    ]
    print(format_table(rows, SYNTHETIC_STEP_COLUMNS))


def print_synthetic_summary(summary: dict) -> None:
    """The one-row summary of ``--synthetic``: mean tokens, ρ, median ms, compile s, counters."""
    row = {
        "tokens": f"{summary['tokens_mean']:.1f}",
        "rho": f"{summary['retention_rho']:.3f}",
        "rho_w": f"{summary['retention_rho_after_warmup']:.3f}",
        "ms": f"{summary['compressor_ms_median']:.2f}",
        "compile": f"{summary['compile_s']:.1f}",
        "restores": summary["restores"],
        "reinits": summary["reinits"],
    }
    print(format_table([row], SYNTHETIC_SUMMARY_COLUMNS))
