"""Issue 28's plots from `eval_success` results in the loop where the world keeps going.

- ``times``: per task, the distribution of the simulated time to completion (``sort``, every
  task) or of the push → grasp recovery (``perturb``) per row, over the successful seeds, with
  its median and p90 marked: the paper's "22.1 s instead of 28.6 s" as a distribution;
- ``sweep``: success and the median completion time against the latency, one line per
  compressor and mode (rows ``name@X ms`` of `eval_success --latency-mode sync|async`).

Usage::

    cd experiments/results/latency_cpu
    python ../../plot_latency.py times eval_success_sort_cpu.json eval_success_perturb_cpu.json
    python ../../plot_latency.py sweep sync/eval_success_perturb_cpu.json \\
        async/eval_success_perturb_cpu.json --out .

Writes ``latency_times_<task>.png`` (one per file) or ``latency_sweep_<task>.png``.
"""

from __future__ import annotations

import argparse
import json
import pathlib

import numpy as np


def finite(values) -> np.ndarray:
    """The seeds that reached the event (None / NaN dropped)."""
    return np.array([v for v in values if v is not None and np.isfinite(v)], float)


def row_times(result: dict) -> dict[str, np.ndarray]:
    """``{row: seconds}``: recovery times on ``perturb`` (push → grasp), completion elsewhere."""
    key = "recovery_s_all" if result["task"] == "perturb" else "completion_s_all"
    return {name: finite(r.get(key) or []) for name, r in result["results"].items()}


def sweep_points(results: list[dict]) -> dict[tuple[str, str], list[tuple[float, float, float]]]:
    """``{(compressor, mode): [(ms, success rate, median completion s), ...]}`` sorted by ms,
    over every ``name@X ms`` row of the given `eval_success` results (one task each); a row run
    with ``--set`` overrides is its own line, ``name (field=value)``."""
    lines: dict[tuple[str, str], list] = {}
    for result in results:
        for name, r in result["results"].items():
            if "latency_ms" not in r:
                continue
            median = r.get("completion_s_median")
            point = (r["latency_ms"], r["success_rate"], np.nan if median is None else median)
            settings = ", ".join(f"{k}={v}" for k, v in (r.get("overrides") or {}).items())
            label = name.split("@")[0] + (f" ({settings})" if settings else "")
            lines.setdefault((label, _mode(result, r)), []).append(point)
    return {key: sorted(points) for key, points in lines.items()}


def _mode(result: dict, row: dict) -> str:
    """The row's latency mode; ``rtc β=X`` for RTC with its guidance cap (from the row, or from
    the run's ``--rtc-beta`` in files written before rows recorded it; 5 is the default)."""
    mode = row["latency_mode"]
    if mode != "rtc":
        return mode
    beta = row.get("rtc_max_guidance_weight")
    if beta is None:
        words = result.get("command", "").split()
        beta = float(words[words.index("--rtc-beta") + 1]) if "--rtc-beta" in words else 5.0
    return f"rtc β={beta:g}"


def plot_times(result: dict, path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    times = row_times(result)
    what = "push → grasp (s)" if result["task"] == "perturb" else "time to success (s)"
    fig, ax = plt.subplots(figsize=(max(6, 1.3 * len(times)), 4.2))
    names = list(times)
    ax.boxplot([times[n] if times[n].size else [np.nan] for n in names], whis=(10, 90))
    for i, name in enumerate(names, start=1):
        values = times[name]
        if values.size:
            p90 = np.percentile(values, 90)
            ax.annotate(f"{np.median(values):.2f} / {p90:.2f}", (i, p90), fontsize=7, ha="center")
    ax.set_xticks(range(1, len(names) + 1), names, rotation=30, ha="right", fontsize=7)
    ax.set(ylabel=f"simulated {what}", title=f"{result['task']}: median / p90 (whiskers p10–p90)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_sweep(results: list[dict], path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.2))
    for (name, mode), points in sorted(sweep_points(results).items()):
        ms, success, median = zip(*points, strict=True)
        style = {"sync": "-", "async": ":"}.get(mode, "--")
        left.plot(ms, success, style, marker="o", label=f"{name} ({mode})")
        right.plot(ms, median, style, marker="o", label=f"{name} ({mode})")
    task = results[0]["task"]
    left.set(xlabel="latency per model call (ms)", ylabel="success", title=f"{task}: success")
    right.set(xlabel="latency per model call (ms)", ylabel="median time to success (sim s)")
    right.set_title(f"{task}: completion")
    left.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> list[pathlib.Path]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("kind", choices=("times", "sweep"))
    parser.add_argument("results", nargs="+", help="eval_success JSON files")
    parser.add_argument("--out", default=".")
    args = parser.parse_args(argv)
    results = [json.loads(pathlib.Path(p).read_text()) for p in args.results]
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    if args.kind == "times":
        for result in results:
            written.append(out / f"latency_times_{result['task']}.png")
            plot_times(result, written[-1])
    else:
        tasks = {r["task"] for r in results}
        if len(tasks) != 1:
            parser.error(f"sweep: give one task's files (got {sorted(tasks)})")
        written.append(out / f"latency_sweep_{tasks.pop()}.png")
        plot_sweep(results, written[-1])
    for path in written:
        print(f"wrote {path}")
    return written


if __name__ == "__main__":
    main()
