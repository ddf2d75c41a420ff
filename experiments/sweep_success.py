"""Issue 9's sweeps in one driver: success versus ρ per compressor, DepthCache's r_max and η = 1/W,
and the eq. (4) variants. Every point is one `eval_success.evaluate_tasks` (``vmap(rollout)`` over
``--seeds`` held-out seeds per task, every task of ``--tasks`` in the same compile, the loop
`eval_success` runs).

Sweeps (``--sweeps``, any of):

- ``curve``: every ``--curve-compressors`` baseline at each retention in ``--rhos`` (their kept
  share is a `retention` field), plus ``identity`` at ρ = 1 and DepthCache at its default and at
  each ``--r-max`` (its ρ is measured, not set: the r_max sweep gives DepthCache's points);
- ``r_max``: DepthCache with r_max ∈ ``--r-max`` (r_min clipped to ≤ r_max): success and ρ;
- ``aux``: DepthCache with the wrist view's Merge ratio ``aux_merge_ratio`` ∈ ``--aux-ratios``
  (the curve includes these too: with r_max they are DepthCache's points on the ρ frontier);
- ``floor``: DepthCache with ``rho_floor`` ∈ ``--rho-floors`` and the wrist's Merge cap raised to
  ``--floor-cap``, so that the floor alone sets the episode's ρ (the curve includes these too);
- ``eta``: DepthCache with η = 1/W ∈ ``--etas`` (``merge_window`` W = round(1/η)): success, ρ
  and the chunk-to-chunk action change (`eval_success.chunk_change`);
- ``reinit``: DepthCache with ``reinit_change`` ∈ absolute (the paper), increase, unoccluded:
  re-inits per episode, ρ and success.

Each point is a new compile (the settings are static config fields: they set shapes and loop
structure; the tasks share it), about 40 s for policy_small on an H100, so a GPU command holds a few dozen points:
the driver stops starting new points after ``--budget-s`` and rewrites its files after every point,
so whatever ran comes back.

Writes ``experiments/results/sweep_success_<device>.{json,md}`` and one plot per task,
``sweep_success_<task>_<device>.png`` (success vs ρ; r_max; η), with command, commit, device, date.

Usage::

    python experiments/sweep_success.py --model tiny --seeds 2 --max-steps 20 --sweeps r_max \\
        --r-max 0.3,0.9                                                         # CPU smoke
    JAX_PLATFORMS=cuda python experiments/sweep_success.py --seeds 128 --budget-s 480   # GPU
    python experiments/sweep_success.py --merge a/sweep_success_cpu.json,b/sweep_success_cpu.json \\
        --out merged        # two CPU processes, one sweep each: one table, one plot per task
"""

from __future__ import annotations

from depthcache_jax import xla_flags  # noqa: E402

xla_flags.configure()  # before any JAX computation

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import pathlib  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import eval_success  # noqa: E402
from common import device_tag, run_record, write_results  # noqa: E402

from depthcache_jax import compressors, mappings, progress, rollout, sharding, sim  # noqa: E402
from depthcache_jax.cli import fit_compressor, resolve_loop, shared_checkpoint  # noqa: E402

SWEEPS = ("curve", "r_max", "aux", "floor", "eta", "reinit")
REINIT_CHANGES = ("absolute", "increase", "unoccluded")


@dataclasses.dataclass(frozen=True)
class Point:
    """One evaluation: a sweep, a compressor and its config overrides."""

    sweep: str
    compressor: str
    settings: tuple[tuple[str, object], ...] = ()

    @property
    def label(self) -> str:
        shown = ", ".join(f"{k}={v}" for k, v in self.settings)
        return f"{self.compressor}" + (f" ({shown})" if shown else "")


def plan(
    sweeps,
    rhos,
    r_maxes,
    etas,
    curve_compressors,
    r_min: float | None = None,
    aux_ratios=(),
    depthcache: str = "depthcache",
    references: bool = True,
    floors=(),
    floor_cap: float = 0.9,
) -> list[Point]:
    """The points of ``sweeps`` in run order, each evaluated once (a point two sweeps share, e.g.
    DepthCache at an r_max of the curve, is listed under the first). DepthCache's points use the
    registered compressor ``depthcache`` (e.g. ``depthcache_balanced``, a preset). An r_max point
    keeps ``r_min`` (default: that compressor's) clipped to at most r_max. ``references=False``
    leaves identity and DepthCache's own point out of the curve (a run that splits the curve
    over processes measures them once).

    >>> [p.label for p in plan(["eta"], [], [], [0.5, 1.0], [])]
    ['depthcache (merge_window=2)', 'depthcache (merge_window=1)']
    >>> [p.label for p in plan(["r_max"], [], [0.6], [], [], depthcache="depthcache_balanced")]
    ['depthcache_balanced (r_max=0.6, r_min=0.6)']
    """
    points: list[Point] = []
    r_min = compressors.get(depthcache).config.r_min if r_min is None else r_min

    def add(point: Point):
        if all((p.compressor, p.settings) != (point.compressor, point.settings) for p in points):
            points.append(point)

    for sweep in sweeps:
        if sweep not in SWEEPS:
            raise SystemExit(f"--sweeps: unknown sweep {sweep!r}; known: {SWEEPS}")
        if sweep == "curve" and references:
            add(Point("curve", "identity"))
            add(Point("curve", depthcache))
        if sweep == "curve":
            for name in curve_compressors:
                for rho in rhos:
                    add(Point("curve", name, (("retention", float(rho)),)))
        if sweep in ("curve", "r_max"):
            for r_max in r_maxes:
                settings = (("r_max", float(r_max)), ("r_min", min(r_min, float(r_max))))
                add(Point("r_max", depthcache, settings))
        if sweep in ("curve", "aux"):
            for ratio in aux_ratios:
                add(Point("aux", depthcache, (("aux_merge_ratio", float(ratio)),)))
        if sweep in ("curve", "floor"):
            for floor in floors:
                settings = (("aux_merge_ratio", float(floor_cap)), ("rho_floor", float(floor)))
                add(Point("floor", depthcache, settings))
        if sweep == "eta":
            for eta in etas:
                add(Point("eta", depthcache, (("merge_window", max(1, round(1.0 / eta))),)))
        if sweep == "reinit":
            for change in REINIT_CHANGES:
                add(Point("reinit", depthcache, (("reinit_change", change),)))
    return points


def loop_config(base, model, point: Point, execute: int):
    """The `LoopConfig` of ``point`` on ``base``'s task (its overrides applied to the compressor)."""
    compressor = compressors.get(point.compressor)
    fields = {f.name for f in dataclasses.fields(compressor.config)}
    unknown = sorted(k for k, _ in point.settings if k not in fields)
    if unknown:
        raise ValueError(f"{point.label}: {unknown} are not fields of {point.compressor}'s config")
    settings = dict(point.settings)
    # FastV's default layer 2 does not exist in a 2-layer model (policy_cpu): clipped, as the
    # main job does, unless the point sets it.
    compressor, _ = fit_compressor(compressor.replace(**settings), model, settings)
    return rollout.make_loop_config(base.task, model, compressor, execute=execute)


def render(result: dict) -> list[str]:
    """The markdown page: provenance, then one table per task (every point it ran)."""
    lines = [
        "# Success sweeps: ρ curves, r_max, η = 1/W, eq. (4) variants",
        "",
        f"- command: `{result['command']}`",
        f"- git commit: `{result['git_commit']}`",
        f"- device: {result['device']} ({result['platform']}), jax {result['jax_version']}",
        f"- date: {result['date']}",
        f"- policy: {result['policy']}; {result['weights']}",
        f"- {result['seeds']} held-out seeds per point (`split(key({result['seed']}))`), "
        f"{result['execute']} actions executed per call",
        *(
            f"- merged run {i}: `{run['command']}` at `{run['git_commit']}` on {run['device']}, "
            f"{run['date']}"
            for i, run in enumerate(result.get("merged_from", []))
        ),
        "",
        "Success over episode 0 of every seed, 95 % Wilson interval; chunk Δ: mean |a| change "
        "between consecutive chunks' overlap; re-inits: eq. (4) firings per episode.",
    ]
    for task, rows in result["tasks"].items():
        lines += [
            "",
            f"## {task}",
            "",
            "| sweep | compressor | settings | success | 95 % CI | tokens/call | ρ | chunk Δ | "
            "re-inits/ep | compile s |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for row in rows:
            r = row["result"]
            settings = ", ".join(f"{k}={v}" for k, v in row["settings"].items()) or "default"
            low, high = r["success_ci95"]
            lines.append(
                f"| {row['sweep']} | {row['compressor']} | {settings} | "
                f"{r['successes']}/{r['seeds']} ({r['success_rate']:.2f}) | "
                f"[{low:.2f}, {high:.2f}] | {r['tokens_per_call_mean']:.1f} | "
                f"{r['retention_rho']:.3f} | {r['chunk_change']:.3f} | "
                f"{r['reinits_per_episode']:.2f} | {r['compile_s']:.1f} |"
            )
    if result.get("not_run"):
        lines += ["", "Not run (out of --budget-s): " + "; ".join(result["not_run"])]
    return lines


def plot(task: str, rows: list[dict], path: pathlib.Path) -> None:
    """Success vs ρ (every compressor), and DepthCache's r_max and η sweeps, side by side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    by_name: dict[str, list] = {}
    for row in rows:
        if row["sweep"] in ("curve", "r_max", "aux"):
            r = row["result"]
            # DepthCache's two frontiers apart: r_max moves the primary view, the ratio the wrist
            name = row["compressor"] + (f" ({row['sweep']})" if row["sweep"] != "curve" else "")
            by_name.setdefault(name, []).append((r["retention_rho"], r["success_rate"]))
    for name, pts in sorted(by_name.items()):
        pts.sort()
        axes[0].plot(*zip(*pts, strict=True), marker="o", label=name)
    axes[0].set(xlabel="retention ρ (measured)", ylabel="success", title=f"{task}: success vs ρ")
    axes[0].invert_xaxis()
    axes[0].legend(fontsize=8)
    for ax, sweep, key, xlabel in (
        (axes[1], "r_max", "r_max", "r_max"),
        (axes[2], "eta", "merge_window", "η = 1/W"),
    ):
        pts = sorted(
            (
                row["settings"][key] if sweep == "r_max" else 1.0 / row["settings"][key],
                row["result"],
            )
            for row in rows
            if row["sweep"] == sweep
        )
        if not pts:
            ax.set_title(f"{sweep}: not run")
            continue
        xs = [x for x, _ in pts]
        ax.plot(xs, [r["success_rate"] for _, r in pts], marker="o", label="success")
        other = "retention_rho" if sweep == "r_max" else "chunk_change"
        twin = ax.twinx()
        twin.plot(xs, [r[other] for _, r in pts], marker="s", color="tab:red", label=other)
        twin.set_ylabel("ρ" if sweep == "r_max" else "chunk Δ (mean |a|)", color="tab:red")
        ax.set(xlabel=xlabel, ylabel="success", title=f"{task}: DepthCache {xlabel} sweep")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def merge(paths, argv=None) -> dict:
    """One result from the JSON files of several runs (e.g. two CPU processes, one sweep each):
    every run's rows per task in the order given, each row keeping its run's command, commit and
    date (``run``); the merged record's own provenance is this call's."""
    runs = [json.loads(pathlib.Path(path).read_text()) for path in paths]
    fields = ("seeds", "seed", "policy", "weights", "execute")
    differ = [f for f in fields if len({json.dumps(r.get(f)) for r in runs}) > 1]
    if differ:
        raise SystemExit(f"--merge: the runs differ in {differ}; merge only like with like")
    result = {
        **run_record("sweep_success", __file__, argv),
        **{f: runs[0].get(f) for f in fields},
        "merged_from": [
            {k: r[k] for k in ("command", "git_commit", "date", "device")} for r in runs
        ],
        "tasks": {},
        "not_run": [label for r in runs for label in r["not_run"]],
    }
    for index, run in enumerate(runs):
        for task, rows in run["tasks"].items():
            result["tasks"].setdefault(task, []).extend(dict(row, run=index) for row in rows)
    return result


def write_merged(result: dict, out: pathlib.Path) -> dict:
    """``sweep_success_merged.{json,md}`` and one plot per task under ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    for task, rows in result["tasks"].items():
        plot(task, rows, out / f"sweep_success_{task}_merged.png")
    write_results(str(out / "sweep_success_merged"), result, render(result))
    return result


def main(argv=None, evaluate_tasks=eval_success.evaluate_tasks) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default="pick_place,perturb")
    parser.add_argument("--sweeps", default=",".join(SWEEPS))
    parser.add_argument("--rhos", default="1.0,0.9,0.8,0.7,0.6,0.5,0.4,0.3")
    parser.add_argument("--r-max", default="0.3,0.5,0.7,0.9")
    parser.add_argument("--aux-ratios", default="0.3,0.45,0.75,0.9")
    parser.add_argument("--rho-floors", default="", help="e.g. 0.8,0.6,0.5 (none by default)")
    parser.add_argument("--floor-cap", type=float, default=0.9)
    parser.add_argument("--etas", default="0.05,0.1,0.2,0.5,1.0")
    parser.add_argument("--curve-compressors", default="tome_uniform,random,pool2x2,fastv")
    parser.add_argument(
        "--depthcache",
        default="depthcache",
        choices=[n for n in compressors.names() if n.startswith("depthcache")],
        help="the DepthCache compressor of DepthCache's points (e.g. depthcache_balanced)",
    )
    parser.add_argument(
        "--no-references",
        action="store_true",
        help="the curve without identity and DepthCache's own point (measured by another run)",
    )
    parser.add_argument("--seeds", type=int, default=128)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--model", default="policy_cpu", choices=("policy_cpu", "policy_small", "tiny")
    )
    parser.add_argument("--checkpoint", default=None)
    parser.add_argument("--execute", type=int, default=None)
    parser.add_argument("--max-steps", type=int, default=None)
    parser.add_argument("--sim-resolution", type=int, default=None)
    parser.add_argument(
        "--chunk",
        type=int,
        default=None,
        help="environments per vmap (default: all tasks' seeds / all devices, rounded up; on "
        "XLA:CPU at most 32, where the vmapped MJX step deadlocks at 48)",
    )
    parser.add_argument("--budget-s", type=float, default=float("inf"))
    parser.add_argument(
        "--merge", default=None, metavar="A.json,B.json", help="merge runs' results, run nothing"
    )
    parser.add_argument("--out", default=str(ROOT / "experiments" / "results"))
    args = parser.parse_args(argv)
    try:  # on XLA:CPU at most sharding.CPU_MAX_CHUNK: the vmapped MJX step deadlocks above
        args.chunk = (
            None if args.chunk is None else sharding.check_chunk(args.chunk, flag="--chunk")
        )
    except ValueError as error:
        parser.error(str(error))
    if args.merge:
        return write_merged(merge(args.merge.split(","), argv), pathlib.Path(args.out))
    floats = lambda text: [float(x) for x in text.split(",") if x.strip()]  # noqa: E731
    names = lambda text: [x.strip() for x in text.split(",") if x.strip()]  # noqa: E731
    points = plan(
        names(args.sweeps),
        floats(args.rhos),
        floats(args.r_max),
        floats(args.etas),
        names(args.curve_compressors),
        aux_ratios=floats(args.aux_ratios),
        depthcache=args.depthcache,
        references=not args.no_references,
        floors=floats(args.rho_floors),
        floor_cap=args.floor_cap,
    )
    start = time.perf_counter()
    device = jax.devices()[0]
    result = {
        **run_record("sweep_success", __file__, argv),
        "seeds": args.seeds,
        "seed": args.seed,
        "tasks": {},
        "not_run": [],
    }
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = out / f"sweep_success_{device_tag(device)}"
    tasks = names(args.tasks)
    args.task, args.compressors = tasks[0], "identity"
    if args.checkpoint is None:
        shared_checkpoint(args.model, tasks)
    model, params, note, _, base = resolve_loop(args)
    result.update(policy=model.name, weights=note, execute=args.execute)
    sims = [sim.make(t, resolution=base.task.resolution, max_steps=args.max_steps) for t in tasks]
    # One unit per point; each compiled call has its own bar over its chunks (rollout_seeds).
    for point in progress.track(points, "sweep_success", unit="point", watchdog=None):
        if time.perf_counter() - start > args.budget_s:
            result["not_run"].append(point.label)
            continue
        mappings.release_if_near_limit()  # every point compiles anew (depthcache_jax.mappings)
        cfg = loop_config(base, model, point, args.execute)
        together = evaluate_tasks(cfg, params, sims, args.seeds, args.seed, chunk=args.chunk)
        for task in tasks:
            r = together[task]
            rows = result["tasks"].setdefault(task, [])
            rows.append(
                {
                    "sweep": point.sweep,
                    "compressor": point.compressor,
                    "settings": dict(point.settings),
                    "result": r,
                }
            )
            print(
                f"{task} {point.sweep:>6s} {point.label:>40s}: success "
                f"{r['successes']}/{r['seeds']}, rho {r['retention_rho']:.3f}, chunk change "
                f"{r['chunk_change']:.3f}, re-inits {r['reinits_per_episode']:.2f}",
                flush=True,
            )
            plot(task, rows, out / f"sweep_success_{task}_{device_tag(device)}.png")
        write_results(str(stem), result, render(result))
    write_results(str(stem), result, render(result))
    return result


if __name__ == "__main__":
    main()
