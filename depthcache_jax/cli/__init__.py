"""The main job: ``python -m depthcache_jax`` (or the ``depthcache-jax`` console script).

By default it runs the closed loop on CPU: a few episodes of the MJX tabletop task with the
pi0.5-style policy trained on this CPU (``policy_cpu``, from its shipped checkpoint), once per
compressor (default: ``identity``, i.e. uncompressed,
``depthcache`` and ``tome_uniform``), through the bucketed deployment loop (`depthcache_jax.deploy`: the model really
runs on the compacted tokens). It shows a progress bar, prints a table (tokens per call, retention
ρ, latency per call, model and compressor time, success, compiles, padding waste) and writes under
``--out`` (default ``out/``) an animated GIF of the first DepthCache episode with the token map
overlaid, the token map of one frame (PNG), tokens over time (PNG) and ``summary.json``. With no
trained checkpoint (the shipped multi-task ``checkpoints/<model>``, else
``checkpoints/<model>_<task>``; see ``experiments/train_policy.py`` and `cli.policy`) the policy
has random weights and the job says so: success is then meaningless (``--random-weights``
asks for them even where a checkpoint exists). A compressor whose
defaults do not fit the model is fitted and the job says so (FastV's layer 2 in the 2-layer tiny
model becomes layer 1); a compressor that fails is reported in the table with its error, the others
still run, every file is still written, and the exit code is 1.

``--synthetic`` runs the DepthCache compressor alone over the synthetic moving tabletop scene
(`depthcache_jax.synthetic`) on CPU: a progress bar, a per-step table (tokens, retention ρ,
compressor ms/step, phase, wrist mode, restores, re-initializations), a summary, and under
``--out`` (default ``out/``) the token map (PNG), tokens over time (PNG), an animated GIF of the
token map and ``summary.json``.

The package, bottom up: `cli.args` (the flags: `build_parser`, `parse_latency`) and `cli.report`
(the tables and ``summary.json``); `cli.policy` (the policy's weights and `resolve_loop`, which
``experiments/`` share); the two runs, `cli.closed_loop` (`run_closed_loop`) and `cli.synthetic`
(`run_synthetic`); and `main` here, which picks one.

Example:
  python -m depthcache_jax                                   # closed loop, 2 episodes each
  python -m depthcache_jax --episodes 1 --compressors depthcache,tome_uniform
  python -m depthcache_jax --latency measured          # the world runs while the model thinks
  python -m depthcache_jax --latency 150 --latency-mode async --task perturb
  python -m depthcache_jax --synthetic --steps 60
  python -m depthcache_jax --synthetic --grid 4 --resolution 16 --token-dim 8 --steps 12 --out /tmp/o
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from depthcache_jax import xla_flags
from depthcache_jax.cli.args import build_parser, parse_latency
from depthcache_jax.cli.closed_loop import fit_compressor, pick_token_map_call, run_closed_loop
from depthcache_jax.cli.policy import _policy as _policy  # private, but tests read cli._policy
from depthcache_jax.cli.policy import default_checkpoint, resolve_loop, shared_checkpoint
from depthcache_jax.cli.report import format_table
from depthcache_jax.cli.synthetic import run_synthetic
from depthcache_jax.overrides import parse_overrides

__all__ = [
    "build_parser",
    "default_checkpoint",
    "fit_compressor",
    "format_table",
    "main",
    "parse_latency",
    "parse_overrides",
    "pick_token_map_call",
    "resolve_loop",
    "run_closed_loop",
    "run_synthetic",
    "shared_checkpoint",
]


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
