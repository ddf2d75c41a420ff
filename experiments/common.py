"""What every experiment driver records next to its numbers: command, commit, device, date."""

from __future__ import annotations

import datetime
import json
import os
import pathlib
import re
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


def device_tag(device=None) -> str:
    """The device as a file-name slug (``cpu``, ``nvidia_h100_80gb_hbm3``) for result files."""
    device = jax.devices()[0] if device is None else device
    if device.platform == "cpu":
        return "cpu"
    return re.sub(r"[^a-z0-9]+", "_", device.device_kind.lower()).strip("_")


def write_results(stem: str, result: dict, lines: list[str]) -> None:
    """``<stem>.json`` (``result``) and ``<stem>.md`` (``lines``), on process 0 only: with several
    hosts every process holds the same results."""
    if jax.process_index() != 0:
        return
    os.makedirs(os.path.dirname(stem) or ".", exist_ok=True)
    with open(stem + ".json", "w") as handle:
        json.dump(result, handle, indent=2)
    with open(stem + ".md", "w") as handle:
        handle.write("\n".join(lines) + "\n")
    print(f"wrote {stem}.json and {stem}.md")


def run_record(benchmark: str, script: str, argv=None, commit_paths: tuple[str, ...] = ()) -> dict:
    """The provenance fields a driver's result JSON starts with: ``benchmark``, ``command`` (as
    run, relative to the working directory), ``git_commit`` (of ``commit_paths``, default the whole
    tree), ``device`` (its kind), ``platform``, UTC ``date`` and ``jax_version``."""
    device = jax.devices()[0]
    return {
        "benchmark": benchmark,
        "command": "python " + " ".join([os.path.relpath(script), *(argv or sys.argv[1:])]),
        "git_commit": git_commit(*commit_paths),
        "device": device.device_kind,
        "platform": device.platform,
        "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "jax_version": jax.__version__,
    }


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
