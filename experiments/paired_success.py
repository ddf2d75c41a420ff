"""Seed-by-seed comparison of `eval_success` runs on the same seeds: per task, the seeds one
compressor lost and won against another, and the exact two-sided McNemar test on them.

Two runs with the same ``--seeds`` and ``--seed`` play the same episodes (episode 0 of seed i in
both), so their outcomes pair. A success rate's Wilson interval ignores that pairing. Here the
seeds both compressors succeed on, or both fail on, drop out. Of the k seeds where they differ,
"no difference" means each went either way with chance 1/2, and the p-value is the two-sided
binomial(k, 1/2) tail of the smaller count (McNemar's exact test). A gap of three seeds at 128 a
task, with a success near the ceiling, is then read against the seeds that actually differ.

A column is one compressor of one run: ``DIR``, an `eval_success --out` folder, or a
`sweep_success` JSON file, whose every point is a column named ``compressor:field=value``
(``tome_uniform:retention=0.6``). ``DIR@a+b`` keeps only columns ``a`` and ``b`` of that run. A
name held by two runs is an error, so say which run's to keep, or rename one: ``DIR@depthcache=W05``
keeps column ``depthcache`` as ``W05``. ``--reference`` is compared with every other column;
``--focus`` (optional) with every column too, for "is DepthCache ahead of ToMe" on the same seeds.
``--tasks`` pairs some tasks only (runs of ``eval_success --tasks stack``, say).

Usage::

    python experiments/paired_success.py \\
        --runs experiments/results/heldout_cpu_128/policy_cpu@identity,experiments/results/heldout_cpu_128/policy_cpu_floor \\
        --reference identity --focus depthcache --out experiments/results/heldout_cpu_128/paired/policy_cpu

Writes ``paired_success.{json,md}`` under ``--out``, with command, commit, device and date, and the
command, commit and device of every run it read.
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common import command_seed, eval_success_records, run_record, write_results  # noqa: E402

TASKS = ("pick_place", "stack", "sort", "perturb")


def mcnemar_exact(lost: int, won: int) -> float:
    """The exact two-sided McNemar p-value of ``lost`` against ``won`` discordant pairs:
    ``min(1, 2 · P[X ≤ min(lost, won)])`` for X ~ binomial(lost + won, 1/2); 1 with none.

    >>> round(mcnemar_exact(4, 1), 3)
    0.375
    """
    k = lost + won
    if k == 0:
        return 1.0
    tail = sum(math.comb(k, j) for j in range(min(lost, won) + 1))
    return min(1.0, 2.0 * tail / 2**k)


def paired(reference: list[bool], other: list[bool]) -> dict:
    """``other`` against ``reference`` seed by seed: its successes, the seeds it ``lost`` (the
    reference succeeded, it failed), those it ``won``, and `mcnemar_exact` of the two."""
    if len(reference) != len(other):
        raise ValueError(f"paired: {len(reference)} reference seeds against {len(other)}")
    lost = sum(r and not o for r, o in zip(reference, other))
    won = sum(o and not r for r, o in zip(reference, other))
    return {"successes": sum(other), "lost": lost, "won": won, "p": mcnemar_exact(lost, won)}


def seed_key(record: dict) -> tuple[int, int]:
    """(seeds, seed) of a record: its ``seed`` field, else ``--seed`` in its command (default 0)."""
    seeds = {result["seeds"] for result in record["results"].values()}
    if len(seeds) != 1:
        raise SystemExit(f"{record['command']}: several seed counts {sorted(seeds)}")
    return seeds.pop(), record.get("seed", command_seed(record["command"]))


def sweep_records(path: pathlib.Path, tasks=TASKS) -> dict:
    """A `sweep_success` JSON as per-task records like eval_success's: one result per point,
    named ``compressor:field=value...`` after its settings; ``sources`` names each one's run."""
    sweep = json.loads(path.read_text())
    runs = sweep.get("merged_from") or [sweep]
    records = {}
    for task in tasks:
        record = records[task] = {"command": sweep["command"], "seed": sweep["seed"]}
        record.update(results={}, sources={})
        for point in sweep["tasks"][task]:
            run = runs[point["run"]] if "merged_from" in sweep else sweep
            name = point["compressor"] + "".join(f":{k}={v}" for k, v in point["settings"].items())
            record["results"][name] = point["result"]
            record["sources"][name] = {key: run[key] for key in ("command", "git_commit", "device")}
    return records


def load_run(spec: str, tasks=TASKS) -> tuple[str, dict]:
    """``PATH[@a[=alias]+b]`` → (PATH, {task: record}) with only the named compressors, renamed
    where an alias is given; PATH is an eval_success folder (`common.eval_success_records`) or a
    sweep_success ``.json`` (`sweep_records`)."""
    path, _, names = spec.partition("@")
    if path.endswith(".json"):
        records = sweep_records(pathlib.Path(path), tasks)
    else:
        records = eval_success_records(pathlib.Path(path), tasks, "--runs")
    kept = dict(item.partition("=")[::2] for item in names.split("+")) if names else {}
    for task, record in records.items() if names else ():
        missing = set(kept) - set(record["results"])
        if missing:
            raise SystemExit(
                f"--runs {spec}: {task} has no {sorted(missing)}; it has {sorted(record['results'])}"
            )
        record["results"] = {alias or n: record["results"][n] for n, alias in kept.items()}
        sources = record.get("sources", {})  # a sweep's per-point runs follow their new names
        sources.update({alias: sources[n] for n, alias in kept.items() if alias and n in sources})
    return path, records


def outcomes(result: dict, where: str) -> list[bool]:
    """Per seed, whether episode 0 succeeded: a completion time is recorded exactly then
    (checked against the file's own ``successes``)."""
    success = [c is not None for c in result["completion_s_all"]]
    if sum(success) != result["successes"]:
        raise SystemExit(
            f"{where}: completion_s_all has {sum(success)} successes, "
            f"successes says {result['successes']}"
        )
    return success


def columns(specs: list[str], tasks=TASKS) -> dict:
    """name → {task: [bool] per seed, "source": its run}; every column on the same seeds."""
    table, keys = {}, set()
    for spec in specs:
        directory, records = load_run(spec, tasks)
        for task, record in records.items():
            keys.add(seed_key(record))
            for name, result in record["results"].items():
                if name in table and table[name]["source"]["dir"] != directory:
                    raise SystemExit(
                        f"--runs: {name!r} is in {table[name]['source']['dir']} and "
                        f"{directory}; keep one with DIR@name"
                    )
                column = table.setdefault(name, {"source": source(directory, record, name)})
                column[task] = outcomes(result, f"{directory} {task} {name}")
    if len(keys) != 1:
        raise SystemExit(f"--runs: the runs are on different (seeds, seed): {sorted(keys)}")
    return table


def source(directory: str, record: dict, name: str) -> dict:
    """Where column ``name`` came from: its file or folder, command, commit and device."""
    keys = ("command", "git_commit", "device")
    run = record.get("sources", {}).get(name) or {key: record[key] for key in keys}
    return {"dir": directory, **run}


def compare(table: dict, against: str, tasks=TASKS) -> dict:
    """Every other column against column ``against``, per task: `paired`."""
    if against not in table:
        raise SystemExit(f"no column {against!r}; the columns are {sorted(table)}")
    return {
        name: {task: paired(table[against][task], column[task]) for task in tasks}
        for name, column in table.items()
        if name != against
    }


def markdown(record: dict) -> list[str]:
    """The result's tables, one per comparison."""
    lines = ["# Paired success: seed by seed, on the same seeds", ""]
    lines += [f"- {key}: `{record[key]}`" for key in ("command", "git_commit", "device", "date")]
    lines += [
        f"- column `{name}`: `{src['command']}` at `{src['git_commit']}` on {src['device']}"
        for name, src in record["sources"].items()
    ]
    lines += [
        "",
        "Each cell: successes of the seeds (−lost / +won against the reference, exact "
        "two-sided McNemar p over the seeds that differ).",
        "",
    ]
    for against, rows in record["comparisons"].items():
        lines += [
            f"## Against `{against}`",
            "",
            "| column | " + " | ".join(record["tasks"]) + " |",
            "|---|" + "---|" * len(record["tasks"]),
        ]
        for name, cells in rows.items():
            text = [
                f"{c['successes']} (−{c['lost']}/+{c['won']}, p {c['p']:.2g})"
                for c in (cells[task] for task in record["tasks"])
            ]
            lines.append(f"| {name} | " + " | ".join(text) + " |")
        lines.append("")
    return lines


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--runs", required=True, help="DIR[@name[=alias]+...],... (eval_success --out)"
    )
    parser.add_argument("--reference", default="identity")
    parser.add_argument("--focus", default=None, help="a second column to compare with all")
    parser.add_argument("--tasks", default=",".join(TASKS), help="comma-separated (default all)")
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    tasks = tuple(args.tasks.split(","))
    if set(tasks) - set(TASKS):
        parser.error(f"--tasks: {sorted(set(tasks) - set(TASKS))} not among {TASKS}")
    table = columns(args.runs.split(","), tasks)
    against = [args.reference] + ([args.focus] if args.focus else [])
    record = run_record("paired_success", __file__, argv)
    record["tasks"] = list(tasks)
    record["sources"] = {name: column["source"] for name, column in table.items()}
    record["comparisons"] = {name: compare(table, name, tasks) for name in against}
    write_results(str(pathlib.Path(args.out) / "paired_success"), record, markdown(record))
    return record


if __name__ == "__main__":
    main()
