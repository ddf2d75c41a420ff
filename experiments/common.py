"""What every experiment driver records next to its numbers: command, commit, device, date."""

from __future__ import annotations

import datetime
import json
import os
import pathlib
import re
import shlex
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


def eval_success_records(directory: pathlib.Path, tasks, option: str) -> dict:
    """{task: its JSON record} of one `eval_success --out` folder, which must hold exactly one
    ``eval_success_<task>_*.json`` per task (``option`` names the flag that gave the folder)."""
    records = {}
    for task in tasks:
        files = sorted(pathlib.Path(directory).glob(f"eval_success_{task}_*.json"))
        if len(files) != 1:
            raise SystemExit(
                f"{option} {directory}: expected one eval_success_{task}_*.json, found {len(files)}"
            )
        records[task] = json.loads(files[0].read_text())
    return records


def command_seed(command: str) -> int:
    """The ``--seed`` a driver's recorded command ran with (``--seed N`` or ``--seed=N``; 0, the
    drivers' default, when absent).

    >>> command_seed("python experiments/eval_success.py --seeds 32 --seed 7")
    7
    """
    words = shlex.split(command)
    for i, word in enumerate(words):
        if word == "--seed" and i + 1 < len(words):
            return int(words[i + 1])
        if word.startswith("--seed="):
            return int(word.split("=", 1)[1])
    return 0
