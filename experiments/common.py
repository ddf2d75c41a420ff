"""What every experiment driver records next to its numbers: command, commit, device, date."""

from __future__ import annotations

import datetime
import os
import pathlib
import subprocess
import sys

import jax

ROOT = pathlib.Path(__file__).resolve().parents[1]


def git_commit(*paths: str) -> str:
    """``HEAD``'s hash, with ``+dirty`` if ``paths`` (default: the whole tree) have changes.

    ``$DEPTHCACHE_COMMIT`` overrides it: the GPU machine receives a copy of the tree without
    ``.git``, so its runs are told the commit they were sent from (``<hash>+wt``).
    """
    if os.environ.get("DEPTHCACHE_COMMIT"):
        return os.environ["DEPTHCACHE_COMMIT"]
    try:
        run = lambda *args: subprocess.run(
            ["git", *args], cwd=ROOT, capture_output=True, text=True, check=True
        ).stdout.strip()
        commit = run("rev-parse", "HEAD")
        dirty = run("status", "--porcelain", "--", *paths)
        return (commit + ("+dirty" if dirty else "")) or "unknown"
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def provenance() -> dict:
    """Command, commit, device (platform:kind), UTC date and jax version of this run."""
    device = jax.devices()[0]
    return {
        "command": " ".join(["python", *sys.argv]),
        "commit": git_commit(),
        "device": f"{device.platform}:{device.device_kind}",
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "jax": jax.__version__,
    }
