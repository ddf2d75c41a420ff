"""The default mode: each compressor through the bucketed deployment loop (`depthcache_jax.deploy`)
with the policy of `depthcache_jax.cli.policy` (`run_closed_loop`).

The run in its steps: `_run_all` runs `_run_one` per compressor (a failure is kept, the others
still run); `_run_one` is `_configured_compressor`, `_deploy` and `_compressor_summary`;
`_save_figures` draws the plot and the token map of `pick_token_map_call`;
`depthcache_jax.cli.report` prints the table and writes ``summary.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from depthcache_jax.cli import report
from depthcache_jax.cli.args import parse_latency
from depthcache_jax.cli.policy import resolve_loop
from depthcache_jax.overrides import parse_overrides


def run_closed_loop(args: argparse.Namespace) -> dict:
    """The closed loop per compressor through the deployment loop; table, figures, summary.

    A compressor that fails is reported in the table (and ``summary.json``, under ``failed``) with
    its error; the others still run and every file is still written.
    """
    import jax

    from depthcache_jax import rollout

    model, params, note, names, base = resolve_loop(args)
    _print_setup(args, model, note, base)
    wait = parse_latency(args.latency)
    if wait is not None:
        _print_latency(args, wait, base)
    text = rollout.instruction_tokens(base)
    overrides = parse_overrides(args.set)
    if overrides:
        print(f"compressor overrides: {overrides}")
    runs = _run_all(names, args, model, params, text, base, overrides)
    report.print_loop_table(runs.rows, wait, perturb=bool(base.task.perturb))
    report.print_loop_notes(runs.results, runs.failed, base.num_tokens, note)
    os.makedirs(args.out, exist_ok=True)
    paths, token_map_call = _save_figures(args, runs.counts, base.num_tokens, runs.video)
    summary = {
        "mode": "closed_loop",
        "task": args.task,
        "policy": model.name,
        "weights": note,
        "device": jax.devices()[0].device_kind,
        "backend": jax.default_backend(),
        "num_tokens_total": base.num_tokens,
        "execute": args.execute,
        "latency": "off" if wait is None else wait,
        "latency_mode": "off" if wait is None else args.latency_mode,
        "seed": args.seed,
        "compressor_overrides": overrides,
        "compressors": runs.results,
        "failed": runs.failed,
        "token_map_call": token_map_call,
        "files": paths,
    }
    report.write_summary(args.out, summary)
    return summary


def _print_setup(args, model, note, base) -> None:
    """The run's first lines: task, policy and its layout, episodes, device; whose weights."""
    import jax

    total = base.num_tokens
    print(
        f"Closed loop: task {args.task!r} ({base.task.instruction!r}), policy {model.name} "
        f"({len(model.cameras)} cameras x {total // len(model.cameras)} tokens, width "
        f"{model.width}), {args.episodes} episode(s) of <= {base.calls_per_episode} calls x "
        f"{args.execute} actions per compressor, device {jax.devices()[0].device_kind}"
    )
    print(f"policy: {note}")


def _print_latency(args, wait, base) -> None:
    """What ``--latency`` / ``--latency-mode`` make the world do while the model thinks."""
    what = "each call's measured policy time" if wait == "measured" else f"{wait:g} ms a call"
    print(
        f"latency: the world keeps going for {what} ({args.latency_mode}: the robot "
        + {
            "sync": "holds still",
            "async": "executes the previous chunk",
            "rtc": "executes the previous chunk, and the new one is inpainted onto it",
        }[args.latency_mode]
        + f" meanwhile), at {1e3 * base.task.control_dt:g} ms a control step"
    )


class _Runs(NamedTuple):
    """Every compressor's run, in the order of ``--compressors``."""

    results: dict  # name -> its summary (the ones that ran)
    rows: list  # the table's rows, a failed compressor's included
    counts: dict  # name -> image tokens per call
    failed: dict  # name -> "ErrorType: message"
    video: tuple | None  # (name, LoopConfig, frames) of the first compressor that captured some


def _run_all(names, args, model, params, text, base, overrides) -> _Runs:
    """`_run_one` per compressor; one that raises is printed (with its traceback, on stderr),
    kept in ``failed`` and tabled as FAILED, and the next one runs."""
    import traceback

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
            rows.append(report.failed_row(name))
            continue
        video = video or captured
        counts_by_name[name] = counts
        results[name] = summary
        rows.append(report.loop_row(name, summary))
    return _Runs(results, rows, counts_by_name, failed, video)


def _run_one(name, args, model, params, text, base, overrides, capture_video):
    """One compressor through the deployment loop: ``(summary, counts, video frames or None)``."""
    from depthcache_jax import compressors, rollout

    compressor, note = _configured_compressor(name, model, overrides)
    wait = parse_latency(getattr(args, "latency", "off"))
    cfg = rollout.make_loop_config(
        base.task,
        model,
        compressor,
        execute=args.execute,
        num_calls=base.calls_per_episode,
        latency_mode="off" if wait is None else args.latency_mode,
    )
    capture = capture_video and cfg.compressor.kind != compressors.MODEL and name != "identity"
    records, stats, frames = _deploy(name, args, cfg, params, text, wait, capture)
    summary = _compressor_summary(name, records, stats, cfg, base, wait, note)
    return (
        summary,
        summary["tokens_per_call"],
        ((name, cfg, frames) if capture and frames else None),
    )


def _configured_compressor(name, model, overrides):
    """``(compressor, note or None)``: the registry's ``name`` with the ``--set`` overrides that
    are fields of its config, fitted to the model (`fit_compressor`; its note is printed)."""
    from depthcache_jax import compressors

    compressor = compressors.get(name)
    fields = {f.name for f in dataclasses.fields(compressor.config)}
    applied = {k: v for k, v in overrides.items() if k in fields}
    compressor, note = fit_compressor(compressor.replace(**applied), model, applied)
    if note:
        print(note)
    return compressor, note


def _deploy(name, args, cfg, params, text, wait, capture):
    """``args.episodes`` episodes of ``cfg`` through `deploy.run_deployment`, with a progress bar
    (`depthcache_jax.progress`: heartbeat lines and a watchdog off a terminal).

    Returns:
      ``(records, stats, frames)``: ``frames`` holds each call of episode 0 (its extras and token
      count) when ``capture``, else it is empty.
    """
    import jax

    from depthcache_jax import deploy, latency, progress

    frames = []
    calls = args.episodes * cfg.calls_per_episode
    # A call that compiles a new bucket takes seconds: the watchdog waits a minute at least.
    bar = progress.Progress(
        name, calls, unit="call", line_s=10.0, watchdog_min_s=60.0, disable=args.no_progress
    )

    def on_call(index, record, extras):
        bar.advance()
        bar.status(f"tokens {int(record.num_tokens)}, episode {int(record.episode)}")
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
    return records, stats, frames


def _compressor_summary(name, records, stats, cfg, base, wait, note) -> dict:
    """One compressor's entry of ``summary.json``: the deployment's timings and compiles
    (``stats.summary()``), simulated time (`_sim_summary`), success and tokens per call."""
    summary = stats.summary()
    summary["sim"] = _sim_summary(records, cfg, wait)
    success = [bool(r.success) for r in records if bool(r.done)]
    summary["stages"] = _stage_summary(records, cfg, max(len(success), 1))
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
    return summary


def _stage_summary(records, cfg, episodes: int) -> dict:
    """`diagnostics.summarize` over every call (docs/diagnostics.md): which stage of DepthCache's
    cycle held the token count."""
    import jax

    from depthcache_jax import diagnostics

    stacked = jax.tree.map(lambda *leaves: np.stack(leaves), *(r.diagnostics for r in records))
    primary = next(v for v in cfg.compressor.views if v.role == "primary").num_patches
    counted = np.ones(len(records), bool)
    return diagnostics.summarize(stacked, counted, episodes, primary)


def _sim_summary(records, cfg, wait) -> dict:
    """The episodes in simulated time (`rollout.episode_stats`): the latency waited per call, the
    seconds to success, on ``perturb`` from the push to the grasp, and the jerk of the executed
    commands at the chunk boundaries (m/s³, `depthcache_jax.smoothness`) (NaN → None)."""
    import jax

    from depthcache_jax import rollout

    stacked = jax.tree.map(lambda *leaves: np.stack(leaves), *records)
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
        "boundary_jerk": clean(stats["boundary_jerk"]),
    }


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


def _save_figures(args, counts_by_name, total, video):
    """Writes tokens over time of every compressor and, for the captured one, `_save_token_map`'s
    figures.

    Returns:
      ``({kind: path}, the call drawn in token_map.png or None)``.
    """
    from depthcache_jax import viz

    paths = {
        "tokens_over_time": viz.save_tokens_over_time(
            os.path.join(args.out, "tokens_over_time.png"),
            counts_by_name,
            total=total,
            title="Image tokens per model call (episodes back to back)",
            xlabel="model call",
        )
    }
    if video is None:
        return paths, None
    drawn, token_map_call = _save_token_map(args, video, total)
    return paths | drawn, token_map_call


def _save_token_map(args, video, total):
    """The token map of one call of the captured episode (`pick_token_map_call`) and, unless
    ``--no-video``, the episode as an animated token map: ``({kind: path}, that call)``."""
    from depthcache_jax import viz

    paths = {}
    name, cfg, frames = video
    views = cfg.compressor.config
    state_of = lambda f: f["compressor_state"] if hasattr(f["compressor_state"], "region") else None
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
            titles=[f"{name} call {i}: {f['tokens']}/{total} tokens" for i, f in enumerate(frames)],
        )
    return paths, token_map_call
