"""``--synthetic``: the DepthCache compressor alone over the synthetic moving tabletop scene
(`depthcache_jax.synthetic`), no model and no simulator (`run_synthetic`).

The run in its steps: `_run_episode` (compile, then one compressor step per frame, timed),
`_summary` (what ``summary.json`` holds) and `_save_figures`; `depthcache_jax.cli.report` prints.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

from depthcache_jax.cli import report


def _layout(args):
    from depthcache_jax.config import DepthCacheConfig, pi05_views

    return DepthCacheConfig(views=pi05_views(args.resolution, args.grid, args.token_dim))


def run_synthetic(args: argparse.Namespace) -> dict:
    """Runs the compressor over one synthetic episode; prints the table; writes the figures.

    Returns:
      the summary dict that is also written to ``<out>/summary.json``.
    """
    import jax

    from depthcache_jax.synthetic import SceneConfig

    cfg, scene = _layout(args), SceneConfig()
    print(
        f"DepthCache over the synthetic tabletop scene: {len(cfg.views)} views x "
        f"{cfg.views[0].num_patches} patches x {cfg.views[0].token_dim} = {cfg.num_tokens} tokens, "
        f"{args.steps} steps, device {jax.devices()[0].device_kind} ({jax.default_backend()})"
    )
    records, state, compile_s = _run_episode(args, cfg, scene)
    report.print_synthetic_steps(records, args.every)
    summary = _summary(args, cfg, records, state, compile_s)
    report.print_synthetic_summary(summary)
    os.makedirs(args.out, exist_ok=True)
    summary["files"] = _save_figures(args, cfg, scene, records)
    report.write_summary(args.out, summary)
    return summary


def _run_episode(args, cfg, scene):
    """Compiles the compressor step, then runs it over ``args.steps`` frames.

    Returns:
      ``(records, final state, compile seconds)``: one `_record` per step; the steps drawn later
      (every step for the GIF, else the last) also keep their ``_reduced`` and ``_state``.
    """
    import jax
    from tqdm.auto import tqdm

    from depthcache_jax import init, step
    from depthcache_jax.synthetic import synthetic_frame

    key = jax.random.key(args.seed)
    make_frame = jax.jit(synthetic_frame, static_argnums=(0, 3))
    compress = jax.jit(step, static_argnums=0)
    state = init(cfg)
    compile_start = time.perf_counter()
    frame = make_frame(cfg, key, 0, scene)
    compress.lower(cfg, state, frame).compile()
    compile_s = time.perf_counter() - compile_start
    keep_for_video = not args.no_video
    records, counts_before = [], (0, 0)
    for t in tqdm(range(args.steps), desc="compressor", disable=args.no_progress, file=sys.stderr):
        frame = make_frame(cfg, key, t, scene)
        jax.block_until_ready(frame)
        start = time.perf_counter()
        reduced, state = compress(cfg, state, frame)
        jax.block_until_ready((reduced, state))
        millis = (time.perf_counter() - start) * 1e3
        records.append(_record(cfg, t, millis, frame, reduced, state, counts_before))
        counts_before = (int(state.restore_count), int(state.reinit_count))
        if keep_for_video or t == args.steps - 1:
            records[-1]["_reduced"] = jax.device_get(reduced)
            records[-1]["_state"] = jax.device_get(state)
    return records, state, compile_s


def _record(cfg, t, millis, frame, reduced, state, counts_before) -> dict:
    """One step's row: tokens, ρ, time, phase, wrist mode, and whether a restore or a
    re-initialization happened in it (``counts_before``: the two counters before the step)."""
    from depthcache_jax.types import AUX_MERGE, WARMUP

    count = int(reduced.num_tokens)
    restores, reinits = int(state.restore_count), int(state.reinit_count)
    return {
        "step": t,
        "tokens": count,
        "rho": count / cfg.num_tokens,
        "ms": millis,
        "phase": "warmup" if int(state.phase) == WARMUP else "merging",
        "wrist": "merge" if int(state.aux_mode) == AUX_MERGE else "full",
        "restore": restores > counts_before[0],
        "reinit": reinits > counts_before[1],
        "protected": int(state.protected.sum()),
        "carrying": bool(frame.carrying),
    }


def _summary(args, cfg, records, state, compile_s) -> dict:
    """What ``summary.json`` holds (its ``files`` added later): tokens, ρ (also past warmup),
    compressor time, compile time and the state's counters."""
    import jax

    total = cfg.num_tokens
    counts = np.array([r["tokens"] for r in records])
    millis = [r["ms"] for r in records]
    steady = counts[cfg.warmup_frames :] if len(counts) > cfg.warmup_frames else counts
    return {
        "mode": "synthetic",
        "device": jax.devices()[0].device_kind,
        "backend": jax.default_backend(),
        "views": [v.name for v in cfg.views],
        "num_tokens_total": total,
        "steps": args.steps,
        "seed": args.seed,
        "tokens_mean": float(counts.mean()),
        "tokens_min": int(counts.min()),
        "retention_rho": float(counts.mean() / total),
        "retention_rho_after_warmup": float(steady.mean() / total),
        "compressor_ms_median": float(np.median(millis)),
        "compressor_ms_p90": float(np.percentile(millis, 90)),
        "compile_s": compile_s,
        "restores": int(state.restore_count),
        "reinits": int(state.reinit_count),
        "nonfinite_tokens": int(state.nonfinite_count),
        "tokens_per_step": counts.tolist(),
    }


def _save_figures(args, cfg, scene, records) -> dict:
    """Writes the token map of the last step, tokens over time (restores and re-initializations
    marked) and, unless ``--no-video``, the animated token map; returns ``{kind: path}``."""
    from depthcache_jax import viz
    from depthcache_jax.synthetic import synthetic_images

    total = cfg.num_tokens
    counts = np.array([r["tokens"] for r in records])
    events = {
        "restore": [r["step"] for r in records if r["restore"]],
        "re-init": [r["step"] for r in records if r["reinit"]],
    }
    paths = {
        "token_map": viz.save_token_map(
            os.path.join(args.out, "token_map.png"),
            cfg,
            synthetic_images(cfg, args.steps - 1, scene),
            records[-1]["_reduced"],
            records[-1]["_state"],
            title=f"step {args.steps - 1}: {counts[-1]}/{total} tokens",
        ),
        "tokens_over_time": viz.save_tokens_over_time(
            os.path.join(args.out, "tokens_over_time.png"),
            {"DepthCache": counts},
            total=total,
            events=events,
        ),
    }
    if not args.no_video:
        paths["video"] = viz.save_token_map_animation(
            os.path.join(args.out, "token_map.gif"),
            cfg,
            [synthetic_images(cfg, r["step"], scene) for r in records],
            [r["_reduced"] for r in records],
            [r["_state"] for r in records],
            titles=[f"step {r['step']}: {r['tokens']}/{total} tokens" for r in records],
        )
    return paths
