"""Times DepthCache's `step` alone under jit, per kind of frame, this step against the one before.

Issue 36 splits frames in two kinds. A *steady* frame (warmup pass-through, or merging with nothing
scheduled) carries the topology as it is; a *topology* frame (initialization, merges added, an
eq. (3) restore, an eq. (4) re-initialization) does the heavy work. This driver times both kinds
on each layout (``--layouts``, default the CPU policy's ``preset``, 2 x 256 patches x 64 with depth
64², and ``pi05``, 2 x 256 x 2048 with depth 224²), in one run and interleaved:

* **batch 1**: a 60-step synthetic episode (warmup, the eq. (2) ramp, steady frames with the wrist
  in Full-View and in Merge, a restore, re-initializations). At every step each step function
  (``new``: `depthcache_jax.step`; ``old``: the step before issue 36, the frozen copy in
  ``tests/frozen_step``) runs ``--reps`` times on the same state and frame, the two taken in turn
  (the order alternates), ``block_until_ready`` after each call, compilation excluded; a frame's
  time is the median of its reps. Each frame is classified by what it did (`profile_step.classify`)
  and the two steps' outputs are checked to be bit-identical as they go.
* **vmap**: ``--batches`` (default 64) robots, either all at the same kind of frame (one frame of
  each kind stacked; under ``vmap`` both sides of every `branch.cond` run, so the kinds cost about
  the same) or at staggered phases (robot b at step ``(t + 7 b) mod T``), old and new in turn.

The host is a 2-core CPU shared with other jobs: the numbers are relative (old vs new, taken in
turn, see the load average in the file), not absolute.

Writes ``experiments/results/bench_step_<device>.{json,md}`` with the command, git commit, device,
date and jax version. Targets (issue 36, reported, not tested): on the CPU, the preset's steady
frame ≤ 0.15 ms and topology frame ≤ 0.5 ms, pi0.5's steady frame ≤ 1 ms; issue 11's GPU targets
(≤ 0.2 ms at batch 1, ≤ 20 µs per robot at vmap 64) where it runs on a GPU.

Usage:
  python experiments/bench_step.py                      # both layouts, old vs new
  python experiments/bench_step.py --layouts preset --no-old
  python experiments/bench_step.py --layouts preset --batches "" --variant aux_protect=False
  python experiments/bench_step.py --layouts small --batches 4 --steps 20   # smoke, seconds
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import re
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from common import ROOT, run_record
from profile_step import LAYOUTS, classify, frame_kinds, layout_config

from depthcache_jax import compressors, init, step
from depthcache_jax.overrides import parse_overrides
from depthcache_jax.synthetic import make_episode

#: Issue 36's CPU targets and issue 11's GPU targets (ms per frame at batch 1; µs per robot).
TARGETS = {
    "cpu_steady_ms_preset": 0.15,
    "cpu_topology_ms_preset": 0.5,
    "cpu_steady_ms_pi05": 1.0,
    "gpu_ms_batch1": 0.2,
    "gpu_us_per_robot_batch64": 20.0,
}
#: The kinds of frame that only carry the topology (the issue's "steady" frames).
STEADY = ("warmup, wrist Full-View", "steady, wrist Full-View")
#: Steady on the primary, with the wrist in Merge: its view is matched afresh every frame.
WRIST_MERGE = ("warmup, wrist Merge", "steady, wrist Merge")


def step_functions(old: bool, variants: tuple[str, ...] = ()) -> dict:
    """``{"new": step, "old": the frozen step before issue 36}`` (``old`` when asked and found),
    and one column per variant, ``"FIELD=VALUE[,FIELD=VALUE]"``: the step at that config change
    (batch 1 only; the change rides on the function as ``changes``). ``--reuse K`` is the variant
    ``aux_reuse=K``, named ``reuse<K>``."""
    steps = {"new": step}
    for spec in variants:
        variant = functools.partial(step)
        variant.changes = parse_overrides(spec.split(","))
        reuse = variant.changes.get("aux_reuse") if len(variant.changes) == 1 else None
        steps[f"reuse{reuse}" if reuse else spec] = variant
    if old:
        sys.path.insert(0, str(ROOT / "tests"))
        try:
            from frozen_step import cache as frozen

            old_step = functools.partial(frozen.step)
            old_step.adapt = _to_frozen
            steps["old"] = old_step
        except ImportError:
            print("tests/frozen_step not found: timing the new step only", flush=True)
    return steps


def _to_frozen(state):
    """A live state as the frozen step carries it: without the wrist topology, its age and the
    token credit (state the frozen step predates; empty leaves, batched or not)."""
    empty = lambda x: jnp.zeros(x.shape[:-1] + (0,) if x.ndim else (0,), x.dtype)  # noqa: E731
    return state.replace(
        aux_assignment=empty(state.aux_assignment),
        aux_age=empty(state.aux_age),
        token_credit=empty(state.token_credit),
    )


def _adapt(fn):
    return getattr(fn, "adapt", lambda state: state)


def _bits(tree):
    return [np.asarray(x).tobytes() for x in jax.tree.leaves(tree)]


def _timed(fn, *args):
    start = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return (time.perf_counter() - start) * 1e3, out


def bench_episode(cfg, frames, steps: dict, reps: int) -> list[dict]:
    """Batch 1 over the episode, the step functions in turn; one row per frame. Each rep also
    times the identity compressor's step on the same frame (``identity_ms``): what any step that
    takes this `Frame` and returns a `Reduced` of every token costs, the floor of a steady frame."""
    first = jax.tree.map(lambda leaf: leaf[0], frames)
    configs = {name: cfg.replace(**getattr(fn, "changes", {})) for name, fn in steps.items()}
    compiled = {
        name: jax.jit(lambda s, f, fn=fn, c=configs[name]: fn(c, s, f))
        .lower(_adapt(fn)(init(configs[name])), first)
        .compile()
        for name, fn in steps.items()
    }
    identity = compressors.get("identity", views=cfg.views)
    floor_state = identity.init()
    floor = jax.jit(identity.step).lower(floor_state, first).compile()
    states = {name: _adapt(fn)(init(configs[name])) for name, fn in steps.items()}
    rows = []
    for t in range(jax.tree.leaves(frames)[0].shape[0]):
        frame = jax.block_until_ready(jax.tree.map(lambda leaf, t=t: leaf[t], frames))
        millis = {name: [] for name in [*steps, "identity"]}
        outs = {}
        for rep in range(reps):
            order = list(steps) if (t + rep) % 2 == 0 else list(steps)[::-1]
            for name in order:
                ms, outs[name] = _timed(compiled[name], states[name], frame)
                millis[name].append(ms)
            millis["identity"].append(_timed(floor, floor_state, frame)[0])
        row = {"t": t, "kind": classify(states["new"], outs["new"][1])}
        row.update({f"{name}_ms": float(np.median(v)) for name, v in millis.items()})
        if "old" in outs:
            row["identical"] = _bits(outs["old"]) == _bits(outs["new"])
        rows.append(row)
        states = {name: out[1] for name, out in outs.items()}
    return rows


def bench_vmap(cfg, frames, steps: dict, batch: int, reps: int, staggered_steps: int) -> dict:
    """``vmap`` over ``batch`` robots: each kind of frame stacked, and staggered phases."""
    kinds = frame_kinds(cfg, frames)
    stack = lambda tree: jax.tree.map(lambda x: jnp.stack([x] * batch), tree)
    fns = {name: jax.jit(jax.vmap(lambda s, f, fn=fn: fn(cfg, s, f))) for name, fn in steps.items()}
    state0, frame0, _ = next(iter(kinds.values()))
    compiled = {
        n: fn.lower(stack(_adapt(steps[n])(state0)), stack(frame0)).compile()
        for n, fn in fns.items()
    }
    result = {"batch": batch, "kinds": {}, "staggered": {}}
    for kind, (state, frame, _) in kinds.items():
        args = {n: (stack(_adapt(fn)(state)), stack(frame)) for n, fn in steps.items()}
        millis = {name: [] for name in steps}
        for rep in range(reps + 1):  # the first round warms up
            order = list(steps) if rep % 2 == 0 else list(steps)[::-1]
            for name in order:
                ms, _ = _timed(compiled[name], *args[name])
                if rep:
                    millis[name].append(ms)
        result["kinds"][kind] = {f"{n}_ms": float(np.median(v)) for n, v in millis.items()}
    length = jax.tree.leaves(frames)[0].shape[0]
    offsets = 7 * np.arange(batch)
    gather = jax.jit(lambda idx: jax.tree.map(lambda leaf: leaf[idx], frames))
    states = {
        name: _adapt(fn)(jax.vmap(lambda _: init(cfg))(jnp.arange(batch)))
        for name, fn in steps.items()
    }
    millis = {name: [] for name in steps}
    for t in range(staggered_steps):
        frame = jax.block_until_ready(gather(jnp.asarray((t + offsets) % length)))
        for name in list(steps) if t % 2 == 0 else list(steps)[::-1]:
            ms, (_, states[name]) = _timed(compiled[name], states[name], frame)
            millis[name].append(ms)
    result["staggered"] = {f"{n}_ms": float(np.median(v[1:] or v)) for n, v in millis.items()}
    return result


def summarize(rows: list[dict], names) -> dict:
    """Per kind and per group (steady, wrist Merge, topology): frames and median ms per step."""
    groups = {
        "steady": [r for r in rows if r["kind"] in STEADY],
        "steady, wrist Merge": [r for r in rows if r["kind"] in WRIST_MERGE],
        "topology": [r for r in rows if r["kind"].startswith("topology")],
        "episode": rows,
    }
    for kind in sorted({r["kind"] for r in rows}):
        groups[kind] = [r for r in rows if r["kind"] == kind]
    out = {}
    for group, members in groups.items():
        entry = {"frames": len(members)}
        for name in names:
            values = [r[f"{name}_ms"] for r in members]
            entry[f"{name}_ms"] = float(np.median(values)) if values else None
        out[group] = entry
    return out


def run_layout(name: str, steps: dict, args) -> dict:
    cfg = layout_config(name)
    frames = jax.block_until_ready(make_episode(cfg, jax.random.key(args.seed), args.steps))
    start = time.perf_counter()
    rows = bench_episode(cfg, frames, steps, args.reps)
    summary = summarize(rows, [*steps, "identity"])
    print(f"[{name}] batch 1 ({time.perf_counter() - start:.0f} s):", flush=True)
    for group, entry in summary.items():
        cells = ", ".join(f"{n} {_fmt(entry[f'{n}_ms'])} ms" for n in steps)
        print(f"  {group:32s} {entry['frames']:3d} frames: {cells}", flush=True)
    vmap = []
    exact = {name: fn for name, fn in steps.items() if not hasattr(fn, "changes")}
    for batch in [int(b) for b in args.batches.split(",") if b]:
        start = time.perf_counter()
        vmap.append(bench_vmap(cfg, frames, exact, batch, args.vmap_reps, args.staggered_steps))
        print(
            f"[{name}] vmap {batch} ({time.perf_counter() - start:.0f} s): {vmap[-1]}", flush=True
        )
    views = [
        f"{v.role} {v.grid[0]}x{v.grid[1]}x{v.token_dim} depth {v.depth_shape}" for v in cfg.views
    ]
    identical = [r["identical"] for r in rows if "identical" in r]
    fields = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg) if f.name != "views"}
    return {
        "layout": name,
        "views": views,
        "config": {
            k: v if isinstance(v, int | float | str | bool) else repr(v) for k, v in fields.items()
        },
        "batch1": {"summary": summary, "frames": rows},
        "old_new_bit_identical": all(identical) if identical else None,
        "vmap": vmap,
    }


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--layouts", default="preset,pi05", help=f"comma-separated of {LAYOUTS}")
    parser.add_argument("--steps", type=int, default=60, help="episode length at batch 1")
    parser.add_argument("--reps", type=int, default=5, help="calls per frame and step function")
    parser.add_argument("--batches", default="64", help="comma-separated vmap batch sizes")
    parser.add_argument("--vmap-reps", type=int, default=3, help="calls per kind under vmap")
    parser.add_argument("--staggered-steps", type=int, default=10, help="staggered vmap steps")
    parser.add_argument("--no-old", action="store_true", help="time the current step only")
    parser.add_argument(
        "--reuse", type=int, default=0, help="also time the step at aux_reuse=K (batch 1)"
    )
    parser.add_argument(
        "--variant",
        action="append",
        default=[],
        metavar="FIELD=VALUE[,FIELD=VALUE]",
        help="also time the step at this config change, in turn with the others (batch 1)",
    )
    parser.add_argument("--note", action="append", default=[], help="a line for the result file")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    args = parser.parse_args(argv)

    device = jax.devices()[0]
    tag = re.sub(r"[^a-z0-9]+", "_", device.device_kind.lower()).strip("_")
    print(f"device: {device.device_kind} ({device.platform}), jax {jax.__version__}", flush=True)
    variants = ([f"aux_reuse={args.reuse}"] if args.reuse else []) + args.variant
    steps = step_functions(not args.no_old, tuple(variants))
    load_start = list(os.getloadavg())
    layouts = [run_layout(name, steps, args) for name in args.layouts.split(",") if name]
    result = {
        **run_record("bench_step", __file__, argv, ("depthcache_jax", "experiments/bench_step.py")),
        # Other jobs share small CPU machines; the load says how much the numbers can be trusted.
        "load_average_1_5_15_start": load_start,
        "load_average_1_5_15_end": list(os.getloadavg()),
        "cpu_count": os.cpu_count(),
        "notes": args.note,
        "steps": list(steps),
        "layouts": layouts,
        "targets": TARGETS,
    }
    os.makedirs(args.out, exist_ok=True)
    stem = os.path.join(args.out, f"bench_step_{tag}")
    with open(stem + ".json", "w") as handle:
        json.dump(result, handle, indent=2)
    with open(stem + ".md", "w") as handle:
        handle.write(_markdown(result))
    print(f"wrote {stem}.json and {stem}.md")
    return result


def _verdict(value, target) -> str:
    if value is None:
        return "-"
    return f"≤ {target} ms: {'met' if value <= target else 'NOT met'}"


def _layout_markdown(layout: dict, names, platform: str) -> list[str]:
    summary = layout["batch1"]["summary"]
    floor = "identity_ms" in summary["episode"]  # the identity step, timed beside (older files)
    ones = [*names, "identity"] if floor else list(names)
    head1 = " | ".join(f"{n} ms" for n in ones)
    head = " | ".join(f"{n} ms" for n in names)
    ratio = "old / new |" if "old" in names else ""
    lines = [
        f"## `{layout['layout']}`: " + "; ".join(layout["views"]),
        "",
        "Config: every field at the working tree's default; the ones that set the merge counts: "
        + ", ".join(
            f"{k}={layout['config'][k]}"
            for k in ("r_min", "r_max", "merge_window", "aux_merge_ratio", "warmup_frames")
            if k in layout.get("config", {})
        )
        + ".",
        "",
        "Batch 1, median ms per frame (each frame: the median of its reps), "
        f"old and new bit-identical on every frame: {layout['old_new_bit_identical']}."
        + (
            " identity ms: the identity compressor's step on the same frames, timed in the same "
            "reps (the cost of taking the Frame and returning every token: a steady frame's floor)."
            if floor
            else ""
        ),
        "",
        f"| frames | count | {head1} | {ratio} target |",
        "|---|---|" + "---|" * len(ones) + ("---|" if ratio else "") + "---|",
    ]
    targets = {
        ("preset", "steady"): TARGETS["cpu_steady_ms_preset"],
        ("preset", "topology"): TARGETS["cpu_topology_ms_preset"],
        ("pi05", "steady"): TARGETS["cpu_steady_ms_pi05"],
    }
    for group, entry in summary.items():
        cells = [_fmt(entry[f"{n}_ms"]) for n in ones]
        if ratio:
            old, new = entry.get("old_ms"), entry.get("new_ms")
            cells.append(f"{old / new:.2f}×" if old and new else "-")
        target = targets.get((layout["layout"], group)) if platform == "cpu" else None
        verdict = _verdict(entry["new_ms"], target) if target else ""
        label = f"**{group}**" if group in ("steady", "topology", "episode") else group
        lines.append(f"| {label} | {entry['frames']} | " + " | ".join(cells) + f" | {verdict} |")
    names = [n for n in names if n in ("new", "old")]  # the variants run at batch 1 only
    head = " | ".join(f"{n} ms" for n in names)
    for vmap in layout["vmap"]:
        batch = vmap["batch"]
        lines += [
            "",
            f"vmap {batch}, ms per batched step (µs per robot in brackets):",
            "",
            f"| robots at | {head} | {ratio}",
            "|---|" + "---|" * len(names) + ("---|" if ratio else ""),
        ]
        entries = {**{f"all: {k}": v for k, v in vmap["kinds"].items()}}
        entries["staggered phases"] = vmap["staggered"]
        for label, entry in entries.items():
            cells = [
                f"{entry[f'{n}_ms']:.2f} ({1e3 * entry[f'{n}_ms'] / batch:.0f})" for n in names
            ]
            if ratio:
                cells.append(f"{entry['old_ms'] / entry['new_ms']:.2f}×")
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines + [""]


def _markdown(result: dict) -> str:
    names = result["steps"]
    lines = [
        f"# bench_step on {result['device']}: steady and topology frames, old vs new",
        "",
        f"- command: `{result['command']}`",
        f"- git commit: `{result['git_commit']}`",
        f"- device: {result['device']} ({result['platform']}), jax {result['jax_version']}",
        f"- date: {result['date']}",
        f"- host load average (1/5/15 min): {result['load_average_1_5_15_start']} at the start, "
        f"{result['load_average_1_5_15_end']} at the end, {result['cpu_count']} CPUs",
        *[f"- note: {note}" for note in result["notes"]],
        "- new: `depthcache_jax.step`; old: the step before issue 36 (tests/frozen_step, the "
        "package's step path at f281ae6); taken in turn, frame by frame",
        "- **steady** = warmup pass-through and merging frames with nothing scheduled, the wrist "
        "in Full-View; **topology** = initialization, merges added, restore, re-initialization; "
        "**steady, wrist Merge** = the same primary frames with the wrist in Merge, its view "
        "matched afresh (the exact default: its tokens change every frame)",
        "",
    ]
    for layout in result["layouts"]:
        lines += _layout_markdown(layout, names, result["platform"])
    return "\n".join(lines)


def _fmt(value) -> str:
    return "-" if value is None else f"{value:.3f}"


if __name__ == "__main__":
    main()
