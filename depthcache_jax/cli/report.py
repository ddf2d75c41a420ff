"""What the main job prints and writes last: `format_table` (a fixed-width text table), the
tables of both modes, and ``summary.json`` (`write_summary`)."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence

import numpy as np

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


#: The closed loop's table, one row per compressor (`loop_row`); with ``--latency``,
#: `print_loop_table` adds the simulated-time columns.
LOOP_COLUMNS = [
    ("name", "compressor"),
    ("tokens", "tokens/call"),
    ("rho", "rho"),
    ("call", "ms/call"),
    ("model", "model ms"),
    ("compress", "compressor ms"),
    ("read", "count read ms"),
    ("success", "success"),
    ("buckets", "buckets"),
    ("compiles", "model compiles"),
    ("xla", "XLA compiles"),
    ("waste", "padding waste"),
    ("nonfinite", "non-finite tokens"),
    ("warmup", "warmup share"),
    ("steady", "steady primary rho"),
    ("reinits", "re-inits/ep"),
    ("restores", "restores/ep"),
    ("wrist", "wrist Merge share"),
]


def _seconds(value) -> str:
    """``"1.25"`` or ``"-"`` for a missing (None / NaN) number of seconds."""
    return "-" if value is None or not np.isfinite(value) else f"{float(value):.2f}"


def loop_row(name: str, summary: dict) -> dict:
    """One compressor's row of the closed loop's table, from its entry of ``summary.json``."""
    return {
        "name": name,
        "tokens": f"{summary['tokens_model_mean']:.1f}",
        "rho": f"{summary['retention_rho']:.3f}",
        "call": f"{summary['call_ms_median']:.1f}",
        "model": f"{summary['model_ms_median']:.1f}",
        "compress": f"{summary['compress_ms_median']:.2f}",
        "read": f"{summary['read_count_ms_median']:.3f}",
        "success": f"{summary['successes']}/{summary['episodes']}",
        "buckets": ",".join(map(str, summary["buckets_used"])),
        "compiles": summary["model_compiles"],
        "xla": f"{summary['backend_compiles']} ({summary['compile_s']:.0f} s)",
        "waste": f"{summary['padding_waste']:.3f}",
        "nonfinite": summary["nonfinite_tokens"],
        **_stage_cells(summary.get("stages")),
        "wait": f"{summary['sim']['wait_steps_mean']:.1f}",
        "calls": f"{summary['sim']['calls_per_episode'] or float('nan'):.1f}",
        "episode_s": _seconds(np.mean(summary["sim"]["episode_s"] or [np.nan])),
        "recovery": _seconds(summary["sim"]["recovery_s_median"]),
        "jerk": _jerk(summary["sim"].get("boundary_jerk")),
    }


def _jerk(values) -> str:
    """The mean boundary jerk over the episodes that have one ("-": none)."""
    finite = [v for v in values or [] if v is not None]
    return f"{np.mean(finite):.1f}" if finite else "-"


def _stage_cells(stages: dict | None) -> dict:
    """The stage columns (`diagnostics.summarize`); "-" for a compressor without a cycle."""
    if not stages or stages["warmup_share"] + stages["merging_share"] == 0:
        return {key: "-" for key in ("warmup", "steady", "reinits", "restores", "wrist")}
    return {
        "warmup": f"{stages['warmup_share']:.2f}",
        "steady": _seconds(stages["steady_primary_rho"]),
        "reinits": f"{stages['reinits_per_episode']:.2f}",
        "restores": f"{stages['restores_per_episode']:.2f}",
        "wrist": f"{stages['aux_merge_share']:.2f}",
    }


def failed_row(name: str) -> dict:
    """The row of a compressor that failed (its error is printed under the table)."""
    return {"name": name, "tokens": "FAILED", "rho": "-", "success": "-"}


def print_loop_table(rows: Sequence[dict], wait, perturb: bool) -> None:
    """The closed loop's table; with a latency (``wait`` not None) also wait steps, calls,
    simulated seconds and the chunk-boundary jerk per episode, and on a perturbed task the
    recovery time."""
    latency_columns = []
    if wait is not None:
        latency_columns = [("wait", "wait steps/call"), ("calls", "calls/episode")]
        latency_columns += [("episode_s", "sim s/episode"), ("jerk", "boundary jerk m/s³")]
        latency_columns += [("recovery", "recovery s")] if perturb else []
    print(format_table(rows, [*LOOP_COLUMNS, *latency_columns]))


def print_loop_notes(results: dict, failed: dict, total: int, note: str) -> None:
    """Under the table: what the columns measure, each failure, the identity / compressor model
    time ratios and, for random weights, that success means nothing."""
    print(
        "ms are medians over calls after the first (render + encode + compressor + model + "
        "physics); 'model ms' = compact + sample_actions on the chosen bucket; 'model compiles' "
        "= one per bucket; 'XLA compiles' counts every backend compile of the run (pieces shared "
        "with an earlier compressor are not compiled again); 'non-finite tokens' = image tokens "
        "with a NaN or inf the compressor replaced and kept out of merging."
    )
    for name, message in failed.items():
        print(f"FAILED {name}: {message}")
    if "identity" in results:
        reference = results["identity"]["model_ms_median"]
        for name, summary in results.items():
            if name == "identity":
                continue
            ratio = reference / summary["model_ms_median"]
            same = summary["buckets_used"] == [total]
            print(
                f"model time identity / {name}: {ratio:.2f}x"
                + (" (same full-length bucket every call: the difference is noise)" if same else "")
            )
    if note.startswith("RANDOM"):
        print("NOTE: " + note)
