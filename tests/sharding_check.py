"""Multi-device checks, run by ``tests/test_sharding.py`` in a subprocess with 4 CPU devices.

XLA reads ``--xla_force_host_platform_device_count`` once, when JAX creates its CPU backend, so
these checks cannot run in the pytest process (one device by then). Each check prints one line
``ok <name> <seconds>``; any failure raises (non-zero exit, traceback on stderr).

Usage: ``python tests/sharding_check.py [eval] [serve]`` (default both).
"""

from __future__ import annotations

import os
import sys

DEVICES = 4
CHUNK = 2
os.environ["XLA_FLAGS"] = (
    os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={DEVICES}"
).strip()
os.environ["JAX_PLATFORMS"] = "cpu"

import pathlib  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "experiments"), str(ROOT / "tests")]

from depthcache_jax import xla_flags  # noqa: E402

xla_flags.configure()

import concurrent.futures  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402

from depthcache_jax import compressors, models, rollout, sharding  # noqa: E402
from depthcache_jax.models.config import tiny_config  # noqa: E402


def _equal(a, b, what: str) -> None:
    """Every leaf bit-identical (NaNs included), else an error naming the first differing leaf."""
    for (path, x), y in zip(
        jax.tree_util.tree_leaves_with_path(a), jax.tree.leaves(b), strict=True
    ):
        if not np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True):
            raise AssertionError(f"{what}: {jax.tree_util.keystr(path)} differs")


def _ok(name: str, start: float) -> None:
    print(f"ok {name} {time.perf_counter() - start:.1f}", flush=True)


def check_placement() -> None:
    """Rows land on the devices in order; a batch the mesh does not divide is refused."""
    start = time.perf_counter()
    mesh = sharding.make_mesh(DEVICES)
    rows, size = sharding.pad_batch(np.arange(6, dtype=np.float32), mesh, 1)
    assert size == 6 and rows.shape == (8,), rows.shape
    out = sharding.data_parallel(lambda x: 2 * x, mesh, (0,), chunk=1)(
        sharding.shard_batch(rows, mesh)
    )
    placed = {shard.device.id: shard.data.tolist() for shard in out.addressable_shards}
    want = [[0.0, 2.0], [4.0, 6.0], [8.0, 10.0], [0.0, 0.0]]  # 2·row; rows 6, 7 repeat row 0
    assert placed == {d.id: w for d, w in zip(jax.devices(), want, strict=True)}, placed
    try:
        sharding.shard_batch(np.zeros(6), mesh)
    except ValueError as error:
        assert "pad_batch first" in str(error), error
    else:
        raise AssertionError("6 rows on 4 devices were accepted")
    _ok("placement", start)


def check_eval() -> None:
    """`eval_success --devices 4` equals `--devices 1` bit for bit, padding included."""
    import eval_success

    start = time.perf_counter()
    model = tiny_config().replace(cameras=("base_0_rgb", "left_wrist_0_rgb"))
    views = rollout.loop_views(model, 16)
    # One-frame warmup and one-shot merging, so the 2-call episodes already compress.
    compressor = compressors.get(
        "depthcache", views=views, warmup_frames=1, merge_window=1, use_protection=False, r_min=0.5
    )
    cfg = rollout.make_loop_config(
        "pick_place", model, compressor, resolution=16, max_steps=10, num_calls=3, episode_calls=2
    )
    params = models.init_params(cfg.model, jax.random.key(0))
    text = rollout.instruction_tokens(cfg)
    keys = jax.random.split(jax.random.key(7), 4)
    one, four = sharding.make_mesh(1), sharding.make_mesh(DEVICES)

    # Vmaps of 2: one device runs 2 chunks one after another, each of 4 devices one (4 rows of
    # padding). The two programs compile concurrently: XLA compiles a module on one core.
    run = lambda mesh, keys=keys: eval_success.rollout_seeds(cfg, params, text, keys, mesh, CHUNK)
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        (single, single_timing), (split, split_timing) = pool.map(run, (one, four))
    assert (single_timing["rows"], single_timing["per_device"]) == (4, 4), single_timing
    assert (split_timing["rows"], split_timing["per_device"]) == (8, 2), split_timing
    assert single.num_tokens.shape == (4, 3), single.num_tokens.shape
    _equal(single, split, "4 seeds on 4 devices vs 1 device")
    assert (single.num_tokens < cfg.num_tokens).any(), "nothing compressed: a weak check"
    assert not np.array_equal(single.actions[0], single.actions[1]), "seeds gave equal episodes"
    _ok("eval_devices_equal", start)

    # 3 seeds: 5 padding rows on 4 devices, the same compiled shape (no new compile).
    start = time.perf_counter()
    padded, timing = run(four, keys[:3])
    assert timing["compile_s"] < 0.5 * split_timing["compile_s"], (timing, split_timing)
    _equal(sharding.unpad(single, 3), padded, "3 seeds padded to 8 rows vs 1 device")
    _ok("eval_padding", start)

    start = time.perf_counter()
    summaries = [
        eval_success.evaluate(cfg, params, text, 4, 7, mesh, CHUNK) for mesh in (one, four)
    ]
    drop = ("devices", "per_device_batch", "padding_envs", "compile_s", "run_s")
    drop += ("episodes_per_s", "ms_per_call_per_env")
    same = [{k: v for k, v in s.items() if k not in drop} for s in summaries]
    assert same[0] == same[1], summaries
    assert summaries[1]["devices"] == DEVICES and summaries[1]["padding_envs"] == 4, summaries
    _ok("eval_summary_equal", start)


CHECKS = {"placement": check_placement, "eval": check_eval}

if __name__ == "__main__":
    assert jax.device_count() == DEVICES, jax.devices()
    for name in sys.argv[1:] or list(CHECKS):
        CHECKS[name]()
