"""The main job: ``python -m depthcache_jax`` (or the ``depthcache-jax`` console script).

By default it runs the closed loop on CPU: a few episodes of the MJX tabletop task with the small
pi0.5-style policy, once per compressor (default: ``identity``, i.e. uncompressed, and
``depthcache``), through the bucketed deployment loop (`depthcache_jax.deploy`: the model really
runs on the compacted tokens). It shows a progress bar, prints a table (tokens per call, retention
ρ, latency per call, model and compressor time, success, compiles, padding waste) and writes under
``--out`` (default ``out/``) an animated GIF of the first DepthCache episode with the token map
overlaid, the token map of one frame (PNG), tokens over time (PNG) and ``summary.json``. With no
trained checkpoint (``checkpoints/policy_small_<task>``, see ``experiments/train_policy.py``) the
policy has random weights and the job says so: success is then meaningless (``--random-weights``
asks for them even where a checkpoint exists). A compressor whose
defaults do not fit the model is fitted and the job says so (FastV's layer 2 in the 2-layer tiny
model becomes layer 1); a compressor that fails is reported in the table with its error, the others
still run, every file is still written, and the exit code is 1.

``--synthetic`` runs the DepthCache compressor alone over the synthetic moving tabletop scene
(`depthcache_jax.synthetic`) on CPU: a progress bar, a per-step table (tokens, retention ρ,
compressor ms/step, phase, wrist mode, restores, re-initializations), a summary, and under
``--out`` (default ``out/``) the token map (PNG), tokens over time (PNG), an animated GIF of the
token map and ``summary.json``.

Example:
  python -m depthcache_jax                                   # closed loop, 2 episodes each
  python -m depthcache_jax --episodes 1 --compressors depthcache,tome_uniform
  python -m depthcache_jax --latency measured          # the world runs while the model thinks
  python -m depthcache_jax --latency 150 --latency-mode async --task perturb
  python -m depthcache_jax --synthetic --steps 60
  python -m depthcache_jax --synthetic --grid 4 --resolution 16 --token-dim 8 --steps 12 --out /tmp/o
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from collections.abc import Sequence

import numpy as np

from depthcache_jax import xla_flags
from depthcache_jax.overrides import parse_overrides


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows each flag's default, except where there is none to show (a switch off, or ``None``,
    whose help says what happens then)."""

    def _get_help_string(self, action):
        if action.default is None or action.default is False or action.default == []:
            return action.help
        return super()._get_help_string(action)


def build_parser() -> argparse.ArgumentParser:
    """The command-line flags of the main job, in three groups: both modes, the closed loop (the
    default mode) and ``--synthetic`` only; ``--help`` shows each default."""
    parser = argparse.ArgumentParser(
        prog="python -m depthcache_jax",
        description="DepthCache in JAX: run the compressor and write the token map, plot and video.",
        formatter_class=_HelpFormatter,
    )
    common = parser.add_argument_group("both modes")
    common.add_argument(
        "--synthetic",
        action="store_true",
        help="compressor alone over the synthetic moving tabletop scene (no model, no simulator)",
    )
    common.add_argument("--seed", type=int, default=0, help="seed of scenes and weights")
    common.add_argument("--out", default="out", help="output directory (created)")
    common.add_argument("--no-video", action="store_true", help="skip the animated GIF")
    common.add_argument("--no-progress", action="store_true", help="no progress bar")
    loop = parser.add_argument_group("closed loop (default mode)")
    loop.add_argument("--task", default="pick_place", help="sim task (pick_place, stack, ...)")
    loop.add_argument("--episodes", type=int, default=2, help="episodes per compressor")
    loop.add_argument(
        "--compressors",
        default="identity,depthcache,tome_uniform",
        help="comma-separated registry names (compressors.names())",
    )
    loop.add_argument(
        "--model",
        default="policy_small",
        choices=("policy_cpu", "policy_small", "tiny"),
        help="policy config",
    )
    loop.add_argument(
        "--checkpoint",
        default=None,
        help="params dir; by default checkpoints/<model>_<task> when it exists, else random weights",
    )
    loop.add_argument(
        "--random-weights",
        action="store_true",
        help="run the policy with random weights even where a trained checkpoint exists "
        "(success is then meaningless; the job says so)",
    )
    loop.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override a compressor config field (Python literal) wherever the field exists, "
        "e.g. --set edge_threshold=0.3 --set warmup_frames=3; repeatable",
    )
    loop.add_argument(
        "--execute",
        type=int,
        default=None,
        help="actions executed per model call; by default the checkpoint's policy.json, else 5",
    )
    loop.add_argument(
        "--max-steps",
        type=int,
        default=None,
        help="control steps per episode; by default the task's",
    )
    loop.add_argument(
        "--sim-resolution", type=int, default=None, help="render size; by default the model's"
    )
    loop.add_argument(
        "--latency",
        default="off",
        metavar="off|measured|MS",
        help="the world keeps going while the model thinks (docs/latency.md): 'measured' waits "
        "each call's own policy time on this device, a number waits that many ms a call; "
        "converted to control steps at the sim's rate",
    )
    loop.add_argument(
        "--latency-mode",
        default="sync",
        choices=("sync", "async"),
        help="while waiting the robot holds still (sync, openpi's LIBERO runner) or keeps "
        "executing the previous chunk (async, as deployed robots)",
    )
    synthetic = parser.add_argument_group("--synthetic mode only")
    synthetic.add_argument("--steps", type=int, default=60, help="steps per episode")
    synthetic.add_argument("--every", type=int, default=5, help="print every k-th step")
    synthetic.add_argument("--grid", type=int, default=16, help="patch grid per view (grid x grid)")
    synthetic.add_argument("--resolution", type=int, default=224, help="depth/image resolution")
    synthetic.add_argument("--token-dim", type=int, default=2048, help="token width D")
    return parser


def format_table(rows: Sequence[dict], columns: Sequence[tuple[str, str]]) -> str:
    """A fixed-width text table; ``columns`` are ``(key, header)`` pairs, values pre-formatted."""
    cells = [[str(row.get(key, "")) for key, _ in columns] for row in rows]
    widths = [
        max(len(header), *(len(c[i]) for c in cells)) if cells else len(header)
        for i, (_, header) in enumerate(columns)
    ]
    lines = ["  ".join(h.rjust(w) for (_, h), w in zip(columns, widths, strict=True))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(c.rjust(w) for c, w in zip(cell, widths, strict=True)) for cell in cells]
    return "\n".join(lines)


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


def parse_latency(value: str) -> float | str | None:
    """``--latency``: None (``off``), ``"measured"`` or milliseconds (a number >= 0).

    Raises:
      SystemExit: anything else, naming the flag.
    """
    value = str(value).strip().lower()
    if value in ("off", "measured"):
        return None if value == "off" else value
    try:
        ms = float(value)
    except ValueError:
        ms = -1.0
    if not 0 <= ms < float("inf"):
        raise SystemExit(f"--latency expects off, measured or a number of ms >= 0, got {value!r}")
    return ms


def resolve_loop(args):
    """What the main job and ``experiments/eval_success.py`` both start from.

    Returns:
      ``(model config, params, note, compressor names, identity LoopConfig)``; ``note`` says
      whether the params are a trained checkpoint or random weights.
    """
    from depthcache_jax import compressors, rollout

    model, params, note = _policy(args)
    args.execute = 5 if args.execute is None else args.execute
    names = [n.strip() for n in args.compressors.split(",") if n.strip()]
    unknown = sorted(set(names) - set(compressors.names()))
    if unknown:
        raise SystemExit(f"unknown compressor(s) {unknown}; known: {compressors.names()}")
    base = rollout.make_loop_config(
        args.task,
        model,
        "identity",
        resolution=args.sim_resolution,
        max_steps=args.max_steps,
        execute=args.execute,
    )
    return model, params, note, names, base


def default_checkpoint(model_name: str, task: str, package_dir=None):
    """Where the main job looks for trained weights when ``--checkpoint`` is not given.

    First the package's multi-task checkpoint ``depthcache_jax/checkpoints/<model>`` (what
    ``experiments/train_policy.py`` writes) when its ``policy.json`` lists ``task``; then the
    single-task ``checkpoints/<model>_<task>`` of the working directory or of the repository. The
    returned path may not exist (then the job runs random weights and says so).
    """
    import pathlib

    from depthcache_jax.models.checkpoint import shipped_checkpoint

    package_dir = pathlib.Path(package_dir or pathlib.Path(__file__).resolve().parents[1])
    shipped = shipped_checkpoint(model_name, task, package_dir / "checkpoints")
    if shipped is not None:
        return shipped
    legacy = pathlib.Path(f"checkpoints/{model_name}_{task}")
    in_repo = package_dir.parent / legacy
    return legacy if legacy.is_dir() or not in_repo.is_dir() else in_repo


def shared_checkpoint(model_name: str, tasks, package_dir=None) -> None:
    """Checks that `default_checkpoint` gives one checkpoint for all of ``tasks`` (one multi-task
    policy, or none at all), as a run of several tasks in one compile needs.

    Raises:
      SystemExit: the tasks would load different (existing) checkpoints.
    """
    import pathlib

    found = {str(default_checkpoint(model_name, t, package_dir)) for t in tasks}
    if len(found) > 1 and any(pathlib.Path(f).is_dir() for f in found):
        raise SystemExit(
            f"--tasks: the default checkpoints differ per task ({sorted(found)}); give one "
            "multi-task --checkpoint or run the tasks one by one"
        )


def _policy(args):
    """``(model config, params, note)``: the trained checkpoint when there is one, else random."""
    import pathlib

    import jax

    from depthcache_jax import models

    if args.model in ("policy_cpu", "policy_small"):
        model = models.get_config(args.model)
    else:
        from depthcache_jax.models.config import tiny_config

        model = tiny_config().replace(cameras=("base_0_rgb", "left_wrist_0_rgb"))
    asked_random = getattr(args, "random_weights", False)
    if asked_random and args.checkpoint is not None:
        raise SystemExit("--random-weights and --checkpoint: give one of them")
    if args.checkpoint is not None:
        path = pathlib.Path(args.checkpoint)
    else:
        path = default_checkpoint(model.name, args.task)
    if not asked_random and ((path / "params").is_dir() or (args.checkpoint and path.is_dir())):
        params = models.load_openpi_params(path, model)
        info = path / "policy.json"
        if getattr(args, "execute", None) is None and info.is_file():
            # Run the policy with the receding horizon it was trained for.
            args.execute = int(json.loads(info.read_text()).get("execute", 5))
        return model, params, f"trained checkpoint {path}"
    params = models.init_params(model, jax.random.key(args.seed))
    if asked_random:
        return model, params, "RANDOM WEIGHTS (--random-weights): success rates are meaningless"
    note = (
        f"RANDOM WEIGHTS: no trained checkpoint at {path} (train one with "
        "experiments/train_policy.py); success rates below are meaningless"
    )
    return model, params, note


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


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m depthcache_jax``; returns the process exit code."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["serve"]:  # `depthcache-jax serve ...`: the openpi policy server
        from depthcache_jax.serve.cli import main as serve_main

        return serve_main(argv[1:])
    args = build_parser().parse_args(argv)
    # MJX arms on XLA:CPU (see `xla_flags`); XLA reads the flags at the first computation.
    xla_flags.configure()
    if args.steps < 1 or args.episodes < 1:
        raise SystemExit("--steps and --episodes must be >= 1")
    if args.synthetic:
        run_synthetic(args)
        return 0
    summary = run_closed_loop(args)
    return 1 if summary["failed"] else 0


if __name__ == "__main__":
    sys.exit(main())
