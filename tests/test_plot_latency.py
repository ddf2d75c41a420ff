"""`experiments/plot_latency.py`: which numbers each plot draws, from hand-built results."""

import json

import numpy as np
import pytest
from experiment_helpers import load_experiment


@pytest.fixture(scope="module")
def plots():
    return load_experiment("plot_latency")


def row(ms, mode, success, completion, recovery=None, median=None):
    return {
        "latency_ms": ms, "latency_mode": mode, "success_rate": success,
        "completion_s_all": completion, "recovery_s_all": recovery or [None] * len(completion),
        "completion_s_median": median,
    }  # fmt: skip


def test_times_take_recovery_on_perturb_and_completion_elsewhere(plots):
    perturb = {
        "task": "perturb",
        "results": {"identity@50 ms": row(50, "sync", 0.5, [4.0, None], [1.5, None])},
    }
    sort = {"task": "sort", "results": {"identity@50 ms": row(50, "sync", 0.5, [20.0, None, float("nan")])}}  # fmt: skip
    assert plots.row_times(perturb)["identity@50 ms"].tolist() == [1.5]
    assert plots.row_times(sort)["identity@50 ms"].tolist() == [20.0]


def test_sweep_points_are_per_compressor_and_mode_sorted_by_latency(plots):
    results = [
        {"task": "perturb", "results": {
            "identity@100 ms": row(100.0, "sync", 0.5, [], median=6.0),
            "identity@0 ms": row(0.0, "sync", 1.0, [], median=4.0),
            "depthcache@0 ms": row(0.0, "sync", 0.75, [], median=None),
            "identity": {"success_rate": 1.0},  # a row of the waiting loop: not on the curve
        }},
        {"task": "perturb", "results": {"identity@0 ms": row(0.0, "async", 1.0, [], median=4.0)}},
        {"task": "perturb", "results": {"depthcache@0 ms": dict(
            row(0.0, "sync", 1.0, [], median=3.0), overrides={"aux_merge_ratio": 0.25})}},
    ]  # fmt: skip
    points = plots.sweep_points(results)
    assert points[("identity", "sync")] == [(0.0, 1.0, 4.0), (100.0, 0.5, 6.0)]
    assert points[("identity", "async")] == [(0.0, 1.0, 4.0)]
    ((ms, success, median),) = points[("depthcache", "sync")]
    assert (ms, success) == (0.0, 0.75) and np.isnan(median)
    assert points[("depthcache (aux_merge_ratio=0.25)", "sync")] == [(0.0, 1.0, 3.0)]
    assert len(points) == 4  # identity sync and async, depthcache with and without the override


def test_rtc_lines_are_told_apart_by_their_guidance_cap(plots):
    """β from the row, or from an older file's ``--rtc-beta`` (5, the default, when absent)."""
    results = [
        {"task": "sort", "results": {"identity@0 ms": dict(
            row(0.0, "rtc", 1.0, [], median=4.0), rtc_max_guidance_weight=0.0)}},
        {"task": "sort", "command": "python eval_success.py --latency-mode rtc --rtc-beta 0.25",
         "results": {"identity@0 ms": row(0.0, "rtc", 0.5, [], median=5.0)}},
        {"task": "sort", "command": "python eval_success.py --latency-mode rtc",
         "results": {"identity@0 ms": row(0.0, "rtc", 0.25, [], median=6.0)}},
    ]  # fmt: skip
    points = plots.sweep_points(results)
    assert points[("identity", "rtc β=0")] == [(0.0, 1.0, 4.0)]
    assert points[("identity", "rtc β=0.25")] == [(0.0, 0.5, 5.0)]
    assert points[("identity", "rtc β=5")] == [(0.0, 0.25, 6.0)]


def test_main_writes_one_png_per_task_or_sweep(plots, tmp_path):
    result = {"task": "sort", "results": {
        "identity@50 ms": row(50.0, "sync", 1.0, [20.0, 22.0, 25.0], median=22.0),
        "depthcache@50 ms": row(50.0, "sync", 0.5, [18.0, None, None], median=18.0),
    }}  # fmt: skip
    path = tmp_path / "sort.json"
    path.write_text(json.dumps(result))
    (times,) = plots.main(["times", str(path), "--out", str(tmp_path)])
    (sweep,) = plots.main(["sweep", str(path), "--out", str(tmp_path)])
    assert times.name == "latency_times_sort.png" and times.stat().st_size > 10_000
    assert sweep.name == "latency_sweep_sort.png" and sweep.stat().st_size > 10_000
