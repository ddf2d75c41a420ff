"""`experiments/bench_loop_step.py`'s summary against medians written out (no timing)."""

import pytest
from experiment_helpers import load_experiment


@pytest.fixture(scope="module")
def bench():
    return load_experiment("bench_loop_step")


def test_summary_is_the_median_per_wrist_mode(bench):
    rows = [
        {"wrist": "merge", "warm_ms": 0.4, "cold_ms": 0.5},
        {"wrist": "merge", "warm_ms": 0.2, "cold_ms": 0.1},
        {"wrist": "merge", "warm_ms": 0.3, "cold_ms": 0.9},
        {"wrist": "full", "warm_ms": 0.1, "cold_ms": 0.2},
    ]
    summary = bench.summarize(rows)
    assert summary["merge"] == {"calls": 3, "warm_ms": 0.3, "cold_ms": 0.5}
    assert summary["full"] == {"calls": 1, "warm_ms": 0.1, "cold_ms": 0.2}
    assert summary["all"]["calls"] == 4
    assert summary["all"]["warm_ms"] == pytest.approx(0.25)  # median of 0.1, 0.2, 0.3, 0.4
    assert "merge" not in bench.summarize(rows[3:])  # an empty group is left out
