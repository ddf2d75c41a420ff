"""The main job's flags: `build_parser` (three groups: both modes, the closed loop, ``--synthetic``
only) and `parse_latency` (the ``--latency`` value)."""

from __future__ import annotations

import argparse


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
    _add_common_flags(parser.add_argument_group("both modes"))
    loop = parser.add_argument_group("closed loop (default mode)")
    _add_policy_flags(loop)
    _add_episode_flags(loop)
    _add_synthetic_flags(parser.add_argument_group("--synthetic mode only"))
    return parser


def _add_common_flags(common) -> None:
    """``--synthetic`` itself and the flags both modes read: seed, output directory, video, bar."""
    common.add_argument(
        "--synthetic",
        action="store_true",
        help="compressor alone over the synthetic moving tabletop scene (no model, no simulator)",
    )
    common.add_argument("--seed", type=int, default=0, help="seed of scenes and weights")
    common.add_argument("--out", default="out", help="output directory (created)")
    common.add_argument("--no-video", action="store_true", help="skip the animated GIF")
    common.add_argument("--no-progress", action="store_true", help="no progress bar")


def _add_policy_flags(loop) -> None:
    """What the closed loop runs: task, episodes, compressors (and ``--set`` overrides), policy
    config and its weights."""
    loop.add_argument("--task", default="pick_place", help="sim task (pick_place, stack, ...)")
    loop.add_argument("--episodes", type=int, default=2, help="episodes per compressor")
    loop.add_argument(
        "--compressors",
        default="identity,depthcache,tome_uniform",
        help="comma-separated registry names (compressors.names())",
    )
    loop.add_argument(
        "--model",
        default="policy_cpu",
        choices=("policy_cpu", "policy_small", "tiny"),
        help="policy config (default: the policy trained on this CPU, from its shipped checkpoint)",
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


def _add_episode_flags(loop) -> None:
    """How an episode runs: actions per call, steps, render size and the latency the world sees."""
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
        choices=("sync", "async", "rtc"),
        help="while waiting the robot holds still (sync, openpi's LIBERO runner), keeps "
        "executing the previous chunk (async, as deployed robots), or does so while the new "
        "chunk is inpainted onto it (rtc: Real-Time Chunking, docs/rtc.md)",
    )


def _add_synthetic_flags(synthetic) -> None:
    """The synthetic scene's episode and layout (``--synthetic`` only)."""
    synthetic.add_argument("--steps", type=int, default=60, help="steps per episode")
    synthetic.add_argument("--every", type=int, default=5, help="print every k-th step")
    synthetic.add_argument("--grid", type=int, default=16, help="patch grid per view (grid x grid)")
    synthetic.add_argument("--resolution", type=int, default=224, help="depth/image resolution")
    synthetic.add_argument("--token-dim", type=int, default=2048, help="token width D")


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
