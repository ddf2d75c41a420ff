"""The default mode: each compressor through the bucketed deployment loop (`depthcache_jax.deploy`)
with the policy of `depthcache_jax.cli.policy` (`run_closed_loop`)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from collections.abc import Sequence

import numpy as np

from depthcache_jax.cli.args import parse_latency
from depthcache_jax.cli.policy import resolve_loop
from depthcache_jax.cli.report import format_table
from depthcache_jax.overrides import parse_overrides


def fit_compressor(compressor, model, overrides: dict):
    """``(compressor fitted to the model, note or None)``: the compressor's defaults made to fit
    ``model``. FastV's default layer K = 2 does not exist in the 2-layer tiny model, so K is
    clipped to ``depth − 1`` (unless ``--set prune_layer=...`` asked for a layer) and the note says
    so."""
    from depthcache_jax import compressors
    from depthcache_jax.compressors.fastv import fit_prune_layer

    if compressor.kind != compressors.MODEL or "prune_layer" in overrides:
        return compressor, None
    config, note = fit_prune_layer(compressor.config, model.depth)
    if note is None:
        return compressor, None
    return compressor.replace(prune_layer=config.prune_layer), f"{compressor.name}: {note}"


def _seconds(value) -> str:
    """``"1.25"`` or ``"-"`` for a missing (None / NaN) number of seconds."""
    return "-" if value is None or not np.isfinite(value) else f"{float(value):.2f}"


def _primary_tokens(cfg, reduced) -> int:
    """Valid tokens of the compressor's primary (first) view in one `Reduced`."""
    count = cfg.compressor.views[0].num_patches
    return int(np.asarray(reduced.mask)[:count].sum())


def pick_token_map_call(cfg, frames: Sequence[dict]) -> tuple[int, bool]:
    """``(index, merged)``: the call drawn in ``token_map.png``. The middle one of the calls whose
    primary view is merged (fewer tokens than patches), so the map shows merged groups; with no
    such call (``merged = False``), the middle one past warmup, so the depth regions and protected
    patches still show, else the middle call."""
    full = cfg.compressor.views[0].num_patches
    merged = [i for i, f in enumerate(frames) if _primary_tokens(cfg, f["reduced"]) < full]
    if merged:
        return merged[len(merged) // 2], True
    phase = lambda f: int(np.asarray(getattr(f.get("compressor_state"), "phase", 0)))
    past_warmup = [i for i, f in enumerate(frames) if phase(f) != 0]
    candidates = past_warmup or list(range(len(frames)))
    return candidates[len(candidates) // 2], False


def _run_one(name, args, model, params, text, base, overrides, capture_video):
    """One compressor through the deployment loop: ``(summary, counts, video frames or None)``."""
    import jax
    from tqdm.auto import tqdm

    from depthcache_jax import compressors, deploy, latency, rollout

    compressor = compressors.get(name)
    fields = {f.name for f in dataclasses.fields(compressor.config)}
    applied = {k: v for k, v in overrides.items() if k in fields}
    compressor, note = fit_compressor(compressor.replace(**applied), model, applied)
    if note:
        print(note)
    wait = parse_latency(getattr(args, "latency", "off"))
    cfg = rollout.make_loop_config(
        base.task,
        model,
        compressor,
        execute=args.execute,
        num_calls=base.calls_per_episode,
        latency_mode="off" if wait is None else args.latency_mode,
    )
    frames = []
    capture = capture_video and cfg.compressor.kind != compressors.MODEL and name != "identity"
    calls = args.episodes * cfg.calls_per_episode
    bar = tqdm(total=calls, desc=name, disable=args.no_progress, file=sys.stderr)

    def on_call(index, record, extras):
        bar.update(1)
        bar.set_postfix(tokens=int(record.num_tokens), episode=int(record.episode))
        if capture and int(record.episode) == 0:
            frames.append(jax.device_get(extras) | {"tokens": int(record.num_tokens)})

    try:
        records, stats = deploy.run_deployment(
            cfg,
            params,
            text,
            jax.random.key(args.seed),
            num_calls=calls,
            on_call=on_call,
            until_episodes=args.episodes,
            lat=latency.fixed_ms(wait) if isinstance(wait, float) else None,
            measured_latency=wait == "measured",
        )
    finally:
        bar.close()
    summary = stats.summary()
    summary["sim"] = _sim_summary(records, cfg, wait)
    success = [bool(r.success) for r in records if bool(r.done)]
    counts = [int(r.num_tokens) for r in records]
    summary.update(
        compressor=name,
        episodes=len(success),
        successes=int(sum(success)),
        success_rate=float(sum(success) / max(len(success), 1)),
        tokens_model_mean=float(np.mean(counts)),
        retention_rho=float(np.mean(counts) / base.num_tokens),
        tokens_per_call=counts,
    )
    if note:
        summary["note"] = note
    return summary, counts, ((name, cfg, frames) if capture and frames else None)


def _sim_summary(records, cfg, wait) -> dict:
    """The episodes in simulated time (`rollout.episode_stats`): the latency waited per call, the
    seconds to success and, on ``perturb``, from the push to the grasp (NaN → None)."""
    from depthcache_jax import rollout

    fields = rollout.StepRecord.__dataclass_fields__
    stacked = rollout.StepRecord(**{k: np.stack([getattr(r, k) for r in records]) for k in fields})
    stats = rollout.episode_stats(stacked, cfg.task.control_dt)
    done = stats["done"]
    clean = lambda values: [None if np.isnan(v) else round(float(v), 3) for v in values[done]]
    finite = lambda values: values[done][np.isfinite(values[done])]
    completion, recovery = finite(stats["completion_s"]), finite(stats["recovery_s"])
    return {
        "latency": "off" if wait is None else wait,
        "latency_mode": cfg.latency_mode,
        "control_ms": 1e3 * cfg.task.control_dt,
        "wait_steps_mean": float(np.mean([int(r.delay) for r in records])),
        "calls_per_episode": float(np.mean(stats["calls"][done])) if done.any() else None,
        "episode_s": clean(stats["sim_s"]),
        "completion_s": clean(stats["completion_s"]),
        "recovery_s": clean(stats["recovery_s"]),
        "completion_s_median": float(np.median(completion)) if completion.size else None,
        "recovery_s_median": float(np.median(recovery)) if recovery.size else None,
    }


def run_closed_loop(args: argparse.Namespace) -> dict:
    """The closed loop per compressor through the deployment loop; table, figures, summary.

    A compressor that fails is reported in the table (and ``summary.json``, under ``failed``) with
    its error; the others still run and every file is still written.
    """
    import traceback

    import jax

    from depthcache_jax import rollout, viz

    model, params, note, names, base = resolve_loop(args)
    total = base.num_tokens
    print(
        f"Closed loop: task {args.task!r} ({base.task.instruction!r}), policy {model.name} "
        f"({len(model.cameras)} cameras x {total // len(model.cameras)} tokens, width "
        f"{model.width}), {args.episodes} episode(s) of <= {base.calls_per_episode} calls x "
        f"{args.execute} actions per compressor, device {jax.devices()[0].device_kind}"
    )
    print(f"policy: {note}")
    wait = parse_latency(args.latency)
    if wait is not None:
        what = "each call's measured policy time" if wait == "measured" else f"{wait:g} ms a call"
        print(
            f"latency: the world keeps going for {what} ({args.latency_mode}: the robot "
            + ("holds still" if args.latency_mode == "sync" else "executes the previous chunk")
            + f" meanwhile), at {1e3 * base.task.control_dt:g} ms a control step"
        )
    text = rollout.instruction_tokens(base)
    overrides = parse_overrides(args.set)
    if overrides:
        print(f"compressor overrides: {overrides}")
    results, rows, counts_by_name, failed = {}, [], {}, {}
    video = None
    for name in names:
        try:
            summary, counts, captured = _run_one(
                name, args, model, params, text, base, overrides, video is None
            )
        except Exception as error:  # one compressor's failure must not lose the others' results
            failed[name] = f"{type(error).__name__}: {error}"
            print(f"{name} FAILED: {failed[name]}", file=sys.stderr)
            traceback.print_exc(file=sys.stderr)
            rows.append({"name": name, "tokens": "FAILED", "rho": "-", "success": "-"})
            continue
        video = video or captured
        counts_by_name[name] = counts
        results[name] = summary
        rows.append(
            {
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
                "wait": f"{summary['sim']['wait_steps_mean']:.1f}",
                "calls": f"{summary['sim']['calls_per_episode'] or float('nan'):.1f}",
                "episode_s": _seconds(np.mean(summary["sim"]["episode_s"] or [np.nan])),
                "recovery": _seconds(summary["sim"]["recovery_s_median"]),
            }
        )
    latency_columns = []
    if wait is not None:
        latency_columns = [("wait", "wait steps/call"), ("calls", "calls/episode")]
        latency_columns += [("episode_s", "sim s/episode")]
        latency_columns += [("recovery", "recovery s")] if base.task.perturb else []
    print(
        format_table(
            rows,
            [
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
                *latency_columns,
            ],
        )
    )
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

    os.makedirs(args.out, exist_ok=True)
    paths = {
        "tokens_over_time": viz.save_tokens_over_time(
            os.path.join(args.out, "tokens_over_time.png"),
            counts_by_name,
            total=total,
            title="Image tokens per model call (episodes back to back)",
            xlabel="model call",
        )
    }
    token_map_call = None
    if video is not None:
        name, cfg, frames = video
        views = cfg.compressor.config
        state_of = lambda f: (
            f["compressor_state"] if hasattr(f["compressor_state"], "region") else None
        )
        token_map_call, merged = pick_token_map_call(cfg, frames)
        shown = frames[token_map_call]
        primary = cfg.compressor.views[0]
        paths["token_map"] = viz.save_token_map(
            os.path.join(args.out, "token_map.png"),
            views,
            shown["rgb"],
            shown["reduced"],
            state_of(shown),
            title=f"{name}, episode 0, call {token_map_call}: {shown['tokens']}/{total} tokens"
            + ("" if merged else f" ({primary.name} never merged in this episode)"),
        )
        if not args.no_video:
            paths["video"] = viz.save_token_map_animation(
                os.path.join(args.out, "episode.gif"),
                views,
                [f["rgb"] for f in frames],
                [f["reduced"] for f in frames],
                [state_of(f) for f in frames],
                titles=[
                    f"{name} call {i}: {f['tokens']}/{total} tokens" for i, f in enumerate(frames)
                ],
            )
    summary = {
        "mode": "closed_loop",
        "task": args.task,
        "policy": model.name,
        "weights": note,
        "device": jax.devices()[0].device_kind,
        "backend": jax.default_backend(),
        "num_tokens_total": total,
        "execute": args.execute,
        "latency": "off" if wait is None else wait,
        "latency_mode": "off" if wait is None else args.latency_mode,
        "seed": args.seed,
        "compressor_overrides": overrides,
        "compressors": results,
        "failed": failed,
        "token_map_call": token_map_call,
        "files": paths,
    }
    with open(os.path.join(args.out, "summary.json"), "w") as handle:
        json.dump(summary, handle, indent=2)
    print("wrote " + ", ".join(paths.values()) + f", {os.path.join(args.out, 'summary.json')}")
    return summary
