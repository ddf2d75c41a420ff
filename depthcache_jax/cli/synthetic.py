"""``--synthetic``: the DepthCache compressor alone over the synthetic moving tabletop scene
(`depthcache_jax.synthetic`), no model and no simulator (`run_synthetic`)."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

from depthcache_jax.cli.report import format_table


def _layout(args):
    from depthcache_jax.config import DepthCacheConfig, pi05_views

    return DepthCacheConfig(views=pi05_views(args.resolution, args.grid, args.token_dim))


def run_synthetic(args: argparse.Namespace) -> dict:
    """Runs the compressor over one synthetic episode; prints the table; writes the figures.

    Returns:
      the summary dict that is also written to ``<out>/summary.json``.
    """
    import jax
    from tqdm.auto import tqdm

    from depthcache_jax import init, step, viz
    from depthcache_jax.synthetic import SceneConfig, synthetic_frame, synthetic_images
    from depthcache_jax.types import AUX_MERGE, WARMUP

    cfg = _layout(args)
    scene = SceneConfig()
    key = jax.random.key(args.seed)
    total = cfg.num_tokens
    make_frame = jax.jit(synthetic_frame, static_argnums=(0, 3))
    compress = jax.jit(step, static_argnums=0)
    state = init(cfg)

    print(
        f"DepthCache over the synthetic tabletop scene: {len(cfg.views)} views x "
        f"{cfg.views[0].num_patches} patches x {cfg.views[0].token_dim} = {total} tokens, "
        f"{args.steps} steps, device {jax.devices()[0].device_kind} ({jax.default_backend()})"
    )
    rows, records, millis = [], [], []
    compile_start = time.perf_counter()
    frame = make_frame(cfg, key, 0, scene)
    compress.lower(cfg, state, frame).compile()
    compile_s = time.perf_counter() - compile_start
    keep_for_video = not args.no_video
    restores_before, reinits_before = 0, 0
    for t in tqdm(range(args.steps), desc="compressor", disable=args.no_progress, file=sys.stderr):
        frame = make_frame(cfg, key, t, scene)
        jax.block_until_ready(frame)
        start = time.perf_counter()
        reduced, state = compress(cfg, state, frame)
        jax.block_until_ready((reduced, state))
        millis.append((time.perf_counter() - start) * 1e3)
        count = int(reduced.num_tokens)
        restores, reinits = int(state.restore_count), int(state.reinit_count)
        record = {
            "step": t,
            "tokens": count,
            "rho": count / total,
            "ms": millis[-1],
            "phase": "warmup" if int(state.phase) == WARMUP else "merging",
            "wrist": "merge" if int(state.aux_mode) == AUX_MERGE else "full",
            "restore": restores > restores_before,
            "reinit": reinits > reinits_before,
            "protected": int(state.protected.sum()),
            "carrying": bool(frame.carrying),
        }
        restores_before, reinits_before = restores, reinits
        records.append(record)
        if keep_for_video or t == args.steps - 1:
            record["_reduced"] = jax.device_get(reduced)
            record["_state"] = jax.device_get(state)
        if (
            t % max(args.every, 1) == 0
            or t == args.steps - 1
            or record["restore"]
            or record["reinit"]
        ):
            rows.append(
                {
                    **record,
                    "rho": f"{record['rho']:.3f}",
                    "ms": f"{record['ms']:.2f}",
                    "restore": "yes" if record["restore"] else "",
                    "reinit": "yes" if record["reinit"] else "",
                    "carrying": "yes" if record["carrying"] else "",
                }
            )
    columns = [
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
    print(format_table(rows, columns))

    counts = np.array([r["tokens"] for r in records])
    steady = counts[cfg.warmup_frames :] if len(counts) > cfg.warmup_frames else counts
    summary = {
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
    print(
        format_table(
            [
                {
                    "tokens": f"{summary['tokens_mean']:.1f}",
                    "rho": f"{summary['retention_rho']:.3f}",
                    "rho_w": f"{summary['retention_rho_after_warmup']:.3f}",
                    "ms": f"{summary['compressor_ms_median']:.2f}",
                    "compile": f"{compile_s:.1f}",
                    "restores": summary["restores"],
                    "reinits": summary["reinits"],
                }
            ],
            [
                ("tokens", "mean tokens"),
                ("rho", "rho"),
                ("rho_w", "rho after warmup"),
                ("ms", "compressor ms/step (median)"),
                ("compile", "compile s"),
                ("restores", "restores"),
                ("reinits", "re-inits"),
            ],
        )
    )

    os.makedirs(args.out, exist_ok=True)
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
    if keep_for_video:
        paths["video"] = viz.save_token_map_animation(
            os.path.join(args.out, "token_map.gif"),
            cfg,
            [synthetic_images(cfg, r["step"], scene) for r in records],
            [r["_reduced"] for r in records],
            [r["_state"] for r in records],
            titles=[f"step {r['step']}: {r['tokens']}/{total} tokens" for r in records],
        )
    summary["files"] = paths
    with open(os.path.join(args.out, "summary.json"), "w") as handle:
        json.dump(summary, handle, indent=2)
    print("wrote " + ", ".join(paths.values()) + f", {os.path.join(args.out, 'summary.json')}")
    return summary
