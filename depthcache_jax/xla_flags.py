"""XLA:CPU flags the project needs, set only where the installed jaxlib understands them.

MJX's articulated arms are pathologically slow under XLA:CPU's fusion emitters (shared mjx notes:
288 ms → 0.96 ms per step for 8 envs), so CPU runs turn them off with
``--xla_cpu_use_fusion_emitters=false``. Newer XLA (jaxlib ≥ 0.11) removed the flag and aborts on
it as unknown — on every platform, GPU included — so it is added only for older jaxlib. The
environment is read when JAX creates its first backend: call `configure` before any computation.
"""

from __future__ import annotations

import importlib.metadata
import os

FLAG = "--xla_cpu_use_fusion_emitters=false"


def _jaxlib_version() -> tuple[int, ...]:
    try:
        text = importlib.metadata.version("jaxlib")
    except importlib.metadata.PackageNotFoundError:
        return ()
    return tuple(int(part) for part in text.split(".")[:2] if part.isdigit())


def flag_supported() -> bool:
    """Whether this jaxlib still knows ``--xla_cpu_use_fusion_emitters`` (it was dropped in 0.11)."""
    version = _jaxlib_version()
    return bool(version) and version < (0, 11)


def configure() -> None:
    """Adds `FLAG` to ``XLA_FLAGS`` when supported and not already set; a no-op otherwise."""
    flags = os.environ.get("XLA_FLAGS", "")
    if flag_supported() and "xla_cpu_use_fusion_emitters" not in flags:
        os.environ["XLA_FLAGS"] = (flags + " " + FLAG).strip()
