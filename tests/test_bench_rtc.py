"""`experiments/bench_rtc.py` on the tiny config: the guided call it times really is RTC (its
frozen actions follow the previous chunk; the plain call's do not), and a run writes its record
(no timing is asserted)."""

import json

import jax
import numpy as np
from experiment_helpers import load_experiment

from depthcache_jax import models
from depthcache_jax.models.config import tiny_config


def test_the_guided_call_inpaints_and_the_plain_one_does_not():
    bench = load_experiment("bench_rtc")
    config = tiny_config().replace(cameras=("base_0_rgb", "left_wrist_0_rgb"))
    params = models.init_params(config, jax.random.key(0))
    plain, guided, prev = bench.make_calls(config, params, delay=4, execute=5)
    prev = np.asarray(prev)[0]
    key = jax.random.key(3)
    gap = lambda actions: np.abs(np.asarray(actions)[0, :4] - prev[:4]).mean()  # noqa: E731
    assert gap(guided(key)) < 0.5 * gap(plain(key))


def test_a_run_writes_its_record(tmp_path):
    bench = load_experiment("bench_rtc")
    argv = ["--model", "tiny", "--dtype", "float32", "--iters", "2", "--out", str(tmp_path)]
    result = bench.main(argv)
    assert len(result["samples"]["plain"]) == len(result["samples"]["rtc"]) == 2
    saved = json.loads(next(tmp_path.glob("bench_rtc_tiny_*.json")).read_text())
    for field in ("command", "commit", "device", "date", "plain", "rtc", "overhead"):
        assert field in saved, field
    assert saved["overhead"] == result["rtc"] / result["plain"] - 1.0
