"""The Python blocks of the README and of docs/*.md run, so the documented examples cannot drift.

Every ```python block of README.md and of each page under docs/ is executed in a fresh namespace
with the page's own text; a block in a new section (or a new page) runs as written too. A block is
found by its section heading (``## ...``) wherever it lives, so a section can move between the
README and docs/ without touching this file. One substitution, so CI stays fast on a 2-core CPU, is
documented here:

* "The closed loop as a function" compiles and runs the whole closed loop (render → encode →
  compress → act → MJX under ``lax.scan``), which takes minutes with ``policy_small``; the test runs
  it with the ``tiny`` policy (two cameras, 32² images, 2 model layers) in place of
  ``policy_small`` and 10-step episodes, i.e. ``models.get_config`` and
  ``rollout.make_loop_config`` are patched, not the README's text. `tests/test_rollout.py` checks
  the same functions' results.

* "Serve an openpi checkpoint with DepthCache" is the robot's side: it runs in the environment of
  the published openpi-client (``.venv-client``, numpy < 2; ``.ci/run`` creates it) against the
  served tiny policy of `tests/serve_helpers.py` on a free port (``port=8000`` → that port), after
  a prelude that defines the robot's inputs (``img``, ``wrist``, ``eef_pos``, ..., ``depth``).
  Without that environment it skips locally and fails in CI, as `tests/test_serve_e2e.py` does.

The Quickstart runs as written (pi0.5's layout, 512 tokens of 2048) and the model block runs on the
``tiny`` config, as it says.
"""

from __future__ import annotations

import functools
import json
import pathlib
import re

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = sorted((ROOT / "docs").glob("*.md"))
#: The README stays one screen's depth: what it is, the commands, the quickstart, the main job,
#: serving in one block, one results table, the layout; the rest is in docs/ (issue 27).
README_MAX_LINES = 200


def python_blocks(path: pathlib.Path) -> list[tuple[str, int, str, str]]:
    """``(section heading, line number, code, file)`` of every ```python block, in page order."""
    text = path.read_text()
    blocks, section = [], ""
    for match in re.finditer(r"^## ([^\n]+)$|^```python\n(.*?)^```", text, re.M | re.S):
        if match.group(1) is not None:
            section = match.group(1).strip()
        else:
            line = text[: match.start()].count("\n") + 2
            blocks.append((section, line, match.group(2), str(path.relative_to(ROOT))))
    return blocks


BLOCKS = [block for path in (README, *DOCS) for block in python_blocks(path)]
SECTIONS = sorted({section for section, *_ in BLOCKS})


def find_block(prefix: str) -> tuple[str, int, str, str]:
    """The one block whose section heading starts with ``prefix``, in the README or docs/."""
    (block,) = [b for b in BLOCKS if b[0].startswith(prefix)]
    return block


def run_block(section: str, line: int, code: str, file: str = "README.md") -> dict:
    namespace: dict = {"__name__": f"readme_{line}"}
    exec(compile(code, f"{ROOT / file}:{line}", "exec"), namespace)
    return namespace


def test_readme_has_the_documented_blocks():
    assert {"Quickstart", "The closed loop as a function"} <= set(SECTIONS), SECTIONS
    assert any(section.startswith("The model: pi0.5") for section in SECTIONS), SECTIONS


def test_readme_stays_short_and_keeps_ci_s_commands():
    lines = README.read_text().splitlines()
    assert len(lines) <= README_MAX_LINES, f"README.md: {len(lines)} lines; move detail to docs/"
    # .ci/run runs the README's test command: the two must stay identical
    ci_command = pathlib.Path(ROOT / ".ci" / "run").read_text().strip().splitlines()[-1]
    assert ci_command == ".venv/bin/python -m pytest"
    assert any(line.endswith("&& " + ci_command) for line in lines[:10]), lines[:10]


def test_every_docs_page_opens_with_what_it_is_for():
    for page in DOCS:
        lines = page.read_text().splitlines()
        assert lines[0].startswith("# "), f"{page.name}: starts with a '# Title' line"
        opening = lines[2] if len(lines) > 2 and lines[1] == "" else ""
        assert opening.strip() and not opening.startswith("#"), (
            f"{page.name}: the title, a blank line, then one line saying what the page is for"
        )


def test_relative_links_resolve():
    for page in (README, *DOCS, ROOT / "experiments" / "results" / "README.md"):
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", page.read_text()):
            if "://" in target or target.startswith("mailto:"):
                continue
            assert (page.parent / target).exists(), f"{page.relative_to(ROOT)}: {target} missing"


def test_quickstart_runs_as_written():
    namespace = run_block(*find_block("Quickstart"))
    reduced, capacity = namespace["reduced"], namespace["capacity"]
    # The bucket holds every valid token: nothing was folded into the last slot.
    count = int(reduced.num_tokens)
    assert capacity in namespace["buckets"] and capacity >= count
    assert int(np.asarray(namespace["mask"]).sum()) == count
    np.testing.assert_array_equal(
        np.asarray(namespace["positions"])[:count], np.flatnonzero(np.asarray(reduced.mask))
    )
    counts = np.asarray(namespace["counts"])
    assert counts.shape == (60,) and counts.min() < 512  # the episode compresses


def test_model_block_runs_on_the_tiny_config():
    namespace = run_block(*find_block("The model: pi0.5"))
    config = namespace["config"]
    assert config.name == "tiny"
    tokens_per_camera = config.tokens_per_camera
    assert namespace["image_tokens"].shape == (1, 2 * tokens_per_camera, config.width)
    actions = np.asarray(namespace["actions"])
    assert actions.shape == (1, config.action_horizon, config.action_dim)
    assert np.isfinite(actions).all()
    assert namespace["attention"].shape == (1, 2 * tokens_per_camera)


@pytest.mark.slow
def test_closed_loop_block_runs_with_the_tiny_policy(monkeypatch):
    """The substitution of the module docstring: tiny policy, 10-step episodes."""
    from depthcache_jax import models, rollout
    from depthcache_jax.models.config import tiny_config

    tiny = tiny_config().replace(cameras=("base_0_rgb", "left_wrist_0_rgb"))
    get_config = models.get_config
    monkeypatch.setattr(
        models, "get_config", lambda name: tiny if name == "policy_small" else get_config(name)
    )
    monkeypatch.setattr(
        rollout,
        "make_loop_config",
        functools.partial(rollout.make_loop_config, max_steps=10),
    )
    namespace = run_block(*find_block("The closed loop as a function"))
    records = namespace["records"]
    calls = namespace["cfg"].num_calls
    assert namespace["cfg"].model is tiny and calls == 2  # 10 steps, 5 actions per call
    assert np.asarray(records.num_tokens).shape == (calls,)
    assert np.isfinite(np.asarray(records.actions)).all()


#: The robot's inputs the serve block reads (LIBERO: 224² images, 8-D state; depth at 112²).
SERVE_PRELUDE = """
import json
import numpy as np
rng = np.random.default_rng(0)
img = rng.integers(0, 256, (256, 256, 3)).astype(np.uint8)
wrist = rng.integers(0, 256, (256, 256, 3)).astype(np.uint8)
eef_pos, axis_angle, gripper_qpos = np.zeros(3), np.zeros(3), np.zeros(2)
task_description = "put the red cube in the bin"
depth = np.full((112, 112), 1.2, np.float32)
"""


def test_serve_client_block_runs_against_the_served_tiny_policy():
    import subprocess

    from serve_helpers import client_python, in_ci, tiny_policy

    from depthcache_jax import serve

    client = client_python()
    if client is None:
        reason = "no openpi-client environment (.venv-client): see tests/test_serve_e2e.py"
        if in_ci():
            raise RuntimeError(f"CI=true but {reason}")
        pytest.skip(reason)
    _, _, code, _ = find_block("Serve an openpi checkpoint")
    assert "port=8000" in code
    server = serve.PolicyServer(tiny_policy(), "127.0.0.1", 0).start()
    try:
        script = SERVE_PRELUDE + code.replace("port=8000", f"port={server.port}")
        script += "\nprint(json.dumps([list(np.shape(action_chunk)), bool(np.isfinite(action_chunk).all())]))\n"
        done = subprocess.run(
            [client, "-c", script], capture_output=True, text=True, timeout=240, check=False
        )
    finally:
        server.stop()
    assert done.returncode == 0, done.stderr[-3000:]
    shape, finite = json.loads(done.stdout.strip().splitlines()[-1])
    assert shape == [10, 7] and finite


COVERED = ("Quickstart", "The model: pi0.5", "The closed loop as a function", "Serve an openpi")
OTHERS = [block for block in BLOCKS if not block[0].startswith(COVERED)]


@pytest.mark.parametrize("block", OTHERS, ids=[f"{file}:{line}" for _, line, _, file in OTHERS])
def test_every_other_block_runs_as_written(block):
    """A new README or docs/ block runs as written too; one that cannot run in CI needs a
    documented substitution above."""
    run_block(*block)
