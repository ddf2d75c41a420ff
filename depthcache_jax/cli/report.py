"""What the main job prints: `format_table`, a fixed-width text table."""

from __future__ import annotations

from collections.abc import Sequence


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
