"""The success sweep at several device counts: episodes per second and scaling efficiency.

For every device count of ``--device-counts`` (default 1, 2, 4, 8, those JAX has) and every task of
``--tasks`` (default all), runs `eval_success` (``--devices N``, the same seeds and chunk for every
N, every compressor by default), which writes its own result files, then writes
``experiments/results/eval_scaling_<device>.{json,md}``: per task and compressor the episodes per
second at each N, the scaling efficiency ``eps(N) / (N · eps(1))`` and whether the successes and
tokens agree across N (they must: every N runs the same per-device program, see
`depthcache_jax.sharding`).

Usage (item 4 of issue 13, on one machine with 8 GPUs; compiles once per compressor, task and N):
  JAX_PLATFORMS=cuda python experiments/eval_scaling.py --seeds 512
  XLA_FLAGS=--xla_force_host_platform_device_count=2 python experiments/eval_scaling.py \\
      --model tiny --sim-resolution 16 --max-steps 10 --seeds 4 --tasks pick_place \\
      --compressors identity --device-counts 1,2                            # CPU smoke run
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys

from depthcache_jax import xla_flags  # noqa: E402

xla_flags.configure()  # before any JAX computation

import jax  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))

import eval_success  # noqa: E402
from common import device_tag, run_record, write_results  # noqa: E402

from depthcache_jax import compressors, sim  # noqa: E402

#: What must not change with the device count.
SAME = ("successes", "tokens_per_call_mean")


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device-counts", default=None, help="default: 1,2,4,8 up to all")
    parser.add_argument("--tasks", default=",".join(sim.TASK_NAMES))
    parser.add_argument("--compressors", default=",".join(compressors.names()))
    parser.add_argument("--seeds", type=int, default=512)
    parser.add_argument("--out", default=str(ROOT / "experiments" / "results"))
    args, passed = parser.parse_known_args(argv)  # the rest goes to eval_success as it is
    available = jax.device_count()
    if args.device_counts is None:
        counts = [n for n in (1, 2, 4, 8) if n <= available]
    else:
        counts = [int(n) for n in args.device_counts.split(",") if n.strip()]
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    sweep = {}
    for task in tasks:
        for count in counts:
            flags = ["--task", task, "--compressors", args.compressors, "--seeds", str(args.seeds)]
            flags += ["--devices", str(count), "--out", args.out, *passed]
            print(f"== {task} on {count} device(s)", flush=True)
            sweep[task, count] = eval_success.main(flags)["results"]
    rows = {}
    for task in tasks:
        for name in sweep[task, counts[0]]:
            runs = {n: sweep[task, n][name] for n in counts}
            base = runs[counts[0]]["episodes_per_s"] / counts[0]
            rows[f"{task}/{name}"] = {
                "task": task,
                "compressor": name,
                "successes": runs[counts[0]]["successes"],
                "seeds": args.seeds,
                "episodes_per_s": {n: r["episodes_per_s"] for n, r in runs.items()},
                "efficiency": {n: r["episodes_per_s"] / (n * base) for n, r in runs.items()},
                "same_across_devices": all(
                    r[key] == runs[counts[0]][key] for r in runs.values() for key in SAME
                ),
            }
    device = jax.devices()[0]
    result = {
        **run_record("eval_scaling", __file__, argv),
        "device_counts": counts,
        "rows": rows,
    }
    tag = device_tag(device)
    stem = os.path.join(args.out, f"eval_scaling_{tag}")
    eps = " | ".join(f"eps {n}" for n in counts)
    eff = " | ".join(f"eff {n}" for n in counts)
    lines = [
        f"# eval_scaling on {device.device_kind}",
        "",
        f"- command: `{result['command']}`",
        f"- git commit: `{result['git_commit']}`",
        f"- date: {result['date']}, jax {jax.__version__}",
        "- eps N: episodes per second on N devices (run time only, compiles excluded); eff N: "
        f"eps N / (N · eps {counts[0]} / {counts[0]}), 1.00 = linear; same: successes and tokens "
        "equal for every N",
        "",
        f"| task | compressor | success | {eps} | {eff} | same |",
        "|---|---|---|" + "---|" * (2 * len(counts)) + "---|",
    ]
    for row in rows.values():
        lines.append(
            f"| {row['task']} | {row['compressor']} | {row['successes']}/{row['seeds']} | "
            + " | ".join(f"{row['episodes_per_s'][n]:.2f}" for n in counts)
            + " | "
            + " | ".join(f"{row['efficiency'][n]:.2f}" for n in counts)
            + f" | {'yes' if row['same_across_devices'] else 'NO'} |"
        )
    write_results(stem, result, lines)
    return result


if __name__ == "__main__":
    main()
