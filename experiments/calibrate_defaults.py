"""Calibrates the DepthCache defaults the paper leaves open, on calibration seeds only (issue 35).

The objective is the paper's own operating points, never our success rate:

1. without the wrist pipeline (``depthcache_no_aux``), the primary view's steady state (after
   warmup and the eq. (2) ramp) near Table III's total ρ of 0.88, i.e. a steady *primary* ρ near
   2·0.88 − 1 = 0.76 (the wrist passes through), with an episode-mean total ρ ≤ 0.94;
2. with the wrist pipeline (``depthcache``), an episode-mean total ρ near Table I's 0.68: of the
   wrist settings within 0.02 of it, the one with the highest success on the calibration seeds
   (`choose_wrist`; the operating point is the objective, success only tells apart the ways to
   reach it);
3. re-initializations only where the scene really changes (``perturb``'s push, a placed cube).

Stage 3 (``--split``) asks whether the paper's split of the reduction between the views is the
one to keep. Table III's 0.88 without the wrist pipeline fixes how much the primary view takes, and
with it how hard the wrist must be merged to reach 0.68. Stage 3's points move reduction from the
wrist to the primary view through the two gap values that set the split, ``r_min`` and
``aux_merge_ratio``, and past them ``r_max`` (the paper's 0.7 unless a point gives it). Objective 2
alone then chooses among them and the stage-2 choice, by the same rule (`choose_wrist`). Its choice is reported as
``chosen_split``, apart from ``chosen``: it gives up objective 1, so it is not a default. A fourth
value of a point sets ``rho_floor`` (the episode's running ρ that the wrist's Merge count holds).
``--choose DIR,...`` applies the same rule to `eval_success` runs on the calibration seeds (probes
with more seeds a task than the stage's), running nothing.

Stage 0 (``--compare``, run last) compares the ways of keeping the robot's own arm out of
eq. (3) and eq. (4) at the current defaults, without the wrist pipeline (`COMPARE`: the paper's literal detectors, robot
self-filtering with and without ``robot_split``, eq. (4)'s ``increase`` / ``unoccluded`` variants,
restoring only the moving patches); it informs the switches and is not an objective.
Stage 1 picks ``r_min`` (the near region's eq. (1) ratio) for objective 1 from a grid; stage 2
then picks the wrist pipeline's ``aux_merge_ratio`` (its Merge-state share) and motion
thresholds (``aux_motion_low`` / ``aux_motion_high``) for objective 2. Each point runs
`eval_success` over every task on the calibration seeds ``split(key(--seed))`` (default 7), which
no evaluation table uses (they use ``--seed 0``). The chosen values, every point's numbers and
the command are written to ``experiments/results/calibration/calibrate_defaults.{json,md}``.

Usage (this CPU, ~4 min a point)::

    python experiments/calibrate_defaults.py --seeds 16 --chunk 16 --compare
    # later points only, reusing an earlier run's:
    python experiments/calibrate_defaults.py --resume earlier/calibrate_defaults.json ...
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))

import eval_success  # noqa: E402
from common import command_seed, eval_success_records  # noqa: E402

#: Table III's total ρ without the wrist pipeline, and Table I's with it.
TARGET_NO_AUX = 0.88
TARGET_FULL = 0.68
#: Stage 2's points within this of TARGET_FULL reach the operating point (choose_wrist).
RHO_BAND = 0.02
TASKS = "pick_place,stack,sort,perturb"
#: Stage 0: (label, overrides of depthcache_no_aux).
COMPARE = (
    ("paper (no self-filter)", {"robot_filter": False}),
    ("self-filter + split", {"robot_filter": True, "robot_split": True}),
    ("self-filter, no split", {"robot_filter": True, "robot_split": False}),
    ("eq. (4) increase", {"robot_filter": False, "reinit_change": "increase"}),
    ("eq. (4) unoccluded", {"robot_filter": False, "reinit_change": "unoccluded"}),
    ("restore moving only", {"robot_filter": False, "restore_scope": "moving"}),
    ("self-filter + restore moving", {"robot_filter": True, "restore_scope": "moving"}),
)


def run_point(name: str, settings: dict, args) -> dict:
    """`eval_success` of one compressor at ``settings`` on every task; the per-task numbers."""
    argv = ["--tasks", TASKS, "--seeds", str(args.seeds), "--seed", str(args.seed)]
    argv += ["--compressors", name, "--out", str(args.out / "points")]
    argv += ["--chunk", str(args.chunk)] if args.chunk else []
    for key, value in settings.items():
        argv += ["--set", f"{key}={value}"]
    per_task = eval_success.main(argv)
    rows = {task: r["results"][name] for task, r in per_task.items()}
    return {
        "compressor": name,
        "settings": settings,
        "rho": {t: r["retention_rho"] for t, r in rows.items()},
        "success": {t: r["success_rate"] for t, r in rows.items()},
        "stages": {t: r["stages"] for t, r in rows.items()},
    }


def mean(values) -> float:
    values = [v for v in values if v is not None]
    return sum(values) / len(values) if values else float("nan")


def steady_total(point: dict) -> float:
    """Total steady ρ without the wrist pipeline: (steady primary ρ + 1) / 2, over the tasks."""
    return (mean(s["steady_primary_rho"] for s in point["stages"].values()) + 1.0) / 2.0


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=16)
    parser.add_argument("--seed", type=int, default=7, help="calibration seeds: split(key(seed))")
    parser.add_argument("--chunk", type=int, default=16, help="0: eval_success's default")
    parser.add_argument("--compare", action="store_true", help="also run stage 0 (last)")
    parser.add_argument("--r-min", default="0.1,0.25,0.4")
    parser.add_argument(
        "--wrist",
        default="0.6:0.15:0.3,0.75:0.15:0.3,0.75:0.3:0.5,0.75:0.5:0.8",
        help="stage 2 points aux_merge_ratio:aux_motion_low:aux_motion_high[:slow][:protect],... "
        "(slow: aux_full_when_slow; protect: aux_protect)",
    )
    parser.add_argument(
        "--split",
        default="",
        help="stage 3 points r_min:aux_merge_ratio[:r_max[:rho_floor]],... (the wrist's stage-2 "
        "thresholds and switches kept; r_max the paper's 0.7 and no rho_floor unless given); "
        "empty: no stage 3",
    )
    parser.add_argument(
        "--choose",
        default="",
        metavar="DIR,...",
        help="run nothing: the rule's choice (`choose_wrist`) among eval_success runs, each DIR one "
        "compressor on every task of the calibration seeds (e.g. probes with more seeds a task)",
    )
    parser.add_argument(
        "--target-rho",
        type=float,
        default=TARGET_FULL,
        help="--choose's operating point (Table I's 0.68; e.g. 0.6 for a frontier point below it)",
    )
    parser.add_argument(
        "--resume",
        action="append",
        default=[],
        help="an earlier calibrate_defaults.json: its points of the same seeds are reused",
    )
    parser.add_argument("--out", default=str(ROOT / "experiments" / "results" / "calibration"))
    args = parser.parse_args(argv)
    if not 0.0 < args.target_rho <= 1.0:
        parser.error(f"--target-rho: expected a ρ in (0, 1], got {args.target_rho}")
    if args.choose:
        points = [eval_point(pathlib.Path(d)) for d in args.choose.split(",")]
        chosen = choose_wrist(points, args.target_rho)
        print(json.dumps({"chosen": chosen["directory"], "settings": chosen["settings"]}))
        return chosen
    if args.seed == 0:
        parser.error("--seed 0 gives the evaluation seeds; calibrate on others")
    args.out = pathlib.Path(args.out)
    os.makedirs(args.out / "points", exist_ok=True)
    done = earlier_points(args)
    result = {
        **eval_success.run_record("calibrate_defaults", __file__, argv),
        "seed": args.seed,
        "seeds_per_task": args.seeds,
        "resumed_from": args.resume,
        "stage0": [],
        "stage1": [],
        "stage2": [],
        "stage3": [],
        "chosen": {},
    }
    stem = args.out / "calibrate_defaults"

    def measure(stage, name, settings, label=None):
        key = json.dumps([name, settings], sort_keys=True)
        point = done.get(key) or run_point(name, settings, args)
        result[stage].append(point | ({"label": label} if label else {}))
        write(stem, result)  # after every point: a run cut short keeps what it measured

    for r in args.r_min.split(","):
        measure("stage1", "depthcache_no_aux", {"r_min": float(r)})
    best = min(result["stage1"], key=lambda p: abs(steady_total(p) - TARGET_NO_AUX))
    r_min = result["chosen"]["r_min"] = best["settings"]["r_min"]
    for item in args.wrist.split(",") if args.wrist else ():
        ratio, low, high, *flags = item.split(":")
        ratio, low, high = float(ratio), float(low), float(high)
        settings = {"r_min": r_min, "aux_merge_ratio": ratio}
        if (low, high) != (0.15, 0.3):  # the defaults: keep the earlier points' settings
            settings |= {"aux_motion_low": low, "aux_motion_high": high}
        unknown = set(flags) - {"slow", "protect"}
        if unknown:
            parser.error(f"--wrist {item!r}: unknown flag(s) {sorted(unknown)}")
        if "slow" in flags:
            settings["aux_full_when_slow"] = True
        if "protect" in flags:
            settings["aux_protect"] = True
        measure("stage2", "depthcache", settings)
    if result["stage2"]:
        chosen = choose_wrist(result["stage2"])
        result["chosen"] |= {k: v for k, v in chosen["settings"].items() if k != "r_min"}
    write(stem, result)
    if args.split:
        split_stage(result, args.split, measure)
        write(stem, result)
    for label, settings in COMPARE if args.compare else ():
        measure("stage0", "depthcache_no_aux", settings, label)
    return result


def split_stage(result: dict, spec: str, measure) -> None:
    """Stage 3: each ``r_min:aux_merge_ratio[:r_max]`` point of ``spec`` with the rest of stage
    2's choice, then `choose_wrist` over them and stage 2's chosen point
    (``result["chosen_split"]``)."""
    base = dict(result["chosen"])
    for item in spec.split(","):
        values = [float(v) for v in item.split(":")]
        if len(values) not in (2, 3, 4):
            raise ValueError(
                f"--split point {item!r}: expected r_min:aux_merge_ratio[:r_max[:rho_floor]]"
            )
        settings = dict(zip(("r_min", "aux_merge_ratio", "r_max", "rho_floor"), values))
        measure("stage3", "depthcache", base | settings)
    paper = [p for p in result["stage2"] if p["settings"] == base]
    chosen = choose_wrist(result["stage3"] + paper)
    result["chosen_split"] = chosen["settings"]


def choose_wrist(points: list[dict], target: float = TARGET_FULL) -> dict:
    """Stage 2's choice: among the points whose mean ρ is within `RHO_BAND` of ``target`` (Table
    I's 0.68 unless given), the one with the highest mean success on the calibration seeds (the
    wrist settings that reach the operating point, differing only in how; never the evaluation
    seeds); the closest to ``target`` when none is within the band."""
    gap = lambda p: abs(mean(p["rho"].values()) - target)  # noqa: E731
    near = [p for p in points if gap(p) <= RHO_BAND]
    if not near:
        return min(points, key=gap)
    return max(near, key=lambda p: (mean(p["success"].values()), -gap(p)))


def eval_point(directory: pathlib.Path) -> dict:
    """One `eval_success` run's point (its one compressor on every task of ``TASKS``), read from
    its per-task JSON files; refuses evaluation seeds and runs of another shape."""
    rows, settings = {}, None
    for task, run in eval_success_records(directory, TASKS.split(","), "--choose").items():
        if command_seed(run["command"]) == 0:
            raise SystemExit(f"--choose {directory}: {task} ran on the evaluation seeds")
        (name, row), *others = run["results"].items()
        if others:
            raise SystemExit(f"--choose {directory}: {task} holds several compressors")
        rows[task], settings = row, row.get("overrides", {})
    return {
        "directory": str(directory),
        "compressor": name,
        "settings": settings,
        "rho": {t: r["retention_rho"] for t, r in rows.items()},
        "success": {t: r["success_rate"] for t, r in rows.items()},
    }


def earlier_points(args) -> dict:
    """The points of ``--resume`` files measured on the same seeds, by (compressor, settings)."""
    done = {}
    for path in args.resume:
        with open(path) as f:
            earlier = json.load(f)
        if (earlier["seed"], earlier["seeds_per_task"]) != (args.seed, args.seeds):
            raise SystemExit(f"--resume {path}: other seeds than --seed/--seeds")
        for stage in ("stage0", "stage1", "stage2", "stage3"):
            for point in earlier.get(stage, []):  # older files have no stage 3
                record = {k: v for k, v in point.items() if k != "label"}
                record.setdefault(
                    "measured_by", earlier["command"]
                )  # the first run that measured it
                done[json.dumps([point["compressor"], point["settings"]], sort_keys=True)] = record
    return done


def write(stem: pathlib.Path, result: dict) -> None:
    """The JSON record and a markdown table of every point."""
    with open(f"{stem}.json", "w") as f:
        json.dump(result, f, indent=1)
    lines = [
        "# calibrate_defaults",
        "",
        f"- command: `{result['command']}`",
        f"- git commit: `{result['git_commit']}`",
        f"- device: {result.get('device', 'cpu')}; date: {result['date']}",
        f"- calibration seeds: split(key({result['seed']})), {result['seeds_per_task']} per task",
        f"- chosen: {result['chosen']}",
        f"- chosen split (stage 3, not a default): {result.get('chosen_split', '-')}",
        "",
        "| compressor | settings | mean ρ | steady total ρ (no wrist) | warmup | wrist Merge | "
        "re-inits/ep (pick_place, stack, sort, perturb) | restores/ep | success (calibration "
        "seeds) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for point in result["stage0"] + result["stage1"] + result["stage2"] + result.get("stage3", []):
        stages = point["stages"].values()
        reinits = ", ".join(f"{s['reinits_per_episode']:.2f}" for s in stages)
        lines.append(
            f"| {point.get('label', point['compressor'])} | {point['settings']} | {mean(point['rho'].values()):.3f} | "
            f"{steady_total(point):.3f} | {mean(s['warmup_share'] for s in stages):.2f} | "
            f"{mean(s['aux_merge_share'] for s in stages):.2f} | "
            f"{reinits} | {mean(s['restores_per_episode'] for s in stages):.2f} | "
            + ", ".join(f"{v:.2f}" for v in point["success"].values())
            + " |"
        )
    with open(f"{stem}.md", "w") as f:
        f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
