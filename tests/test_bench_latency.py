"""`experiments/bench_latency.py` on CPU without timing anything: the speedups and Amdahl bounds
against the formulas written out, the table's columns, and ``--model policy_cpu``'s setup (the
shipped trained weights in fp32 at 64², its own actions, no openpi row) with a zero budget, so
no row compiles."""

import json

import numpy as np
import pytest
from experiment_helpers import load_experiment


@pytest.fixture(scope="module")
def bench():
    return load_experiment("bench_latency")


def fake_row(name, tokens, model_ms, call_ms, compress_ms=1.0, buckets=(512,)):
    """A `run_row` result whose every call ran in one of ``buckets`` at ``model_ms`` per bucket."""
    per_bucket = [b for b in buckets for _ in range(3)]
    return {
        "row": name, "runtime": "fast", "tokens_mean": tokens, "slots_mean": max(buckets),
        "retention": tokens / 512, "buckets": list(buckets), "observe_ms": 9.0,
        "compress_ms": compress_ms, "read_ms": 0.5, "model_ms": model_ms,
        "policy_ms": compress_ms + 0.5 + model_ms, "call_ms": call_ms,
        "per_call_buckets": per_bucket,
        "per_call_model_ms": [2.0 + 0.01 * b for b in per_bucket],  # a = 2 ms, b = 10 µs/token
        "per_call_compiled": [0] * len(per_bucket),
        "row_s": 1.0, "compile_s": 0.5,
    }  # fmt: skip


def test_speedups_and_bounds_follow_their_formulas(bench):
    rows = [
        fake_row("lean", 512, model_ms=7.12, call_ms=40.0),
        fake_row("tome_uniform", 320, model_ms=5.2, call_ms=37.0, buckets=(320,)),
    ]
    fit = bench.summarize(rows, num_tokens=512)
    assert fit["fit_intercept_ms"] == pytest.approx(2.0)
    assert fit["fit_ms_per_token"] == pytest.approx(0.01)
    lean, tome = rows
    # Written out: policy = 1 + 0.5 + model; the bound's model is a + b·ρN = 2 + 0.01·320 = 5.2.
    assert tome["speedup_vs_lean"] == pytest.approx(8.62 / 6.7)
    assert tome["amdahl_vs_lean"] == pytest.approx(8.62 / 5.2)
    assert tome["achieved_vs_lean"] == pytest.approx((8.62 / 6.7) / (8.62 / 5.2))
    assert tome["call_speedup_vs_lean"] == pytest.approx(40.0 / 37.0)
    # The whole call if only the model shrank: 40 − 7.12 of render, encoder and MJX stay.
    assert tome["call_amdahl_vs_lean"] == pytest.approx(40.0 / (40.0 - 7.12 + 5.2))
    assert lean["call_amdahl_vs_lean"] == pytest.approx(40.0 / (40.0 - 7.12 + 7.12))
    assert np.isnan(tome["speedup_vs_openpi"])  # no openpi row


def test_the_table_has_openpi_columns_only_with_its_row(bench):
    rows = [fake_row("lean", 512, 7.12, 40.0), fake_row("random", 320, 5.2, 37.0, buckets=(320,))]
    info = {
        "model": "policy_cpu", "task": "pick_place", "driver": "model", "calls": 3,
        "provenance": {"device": "cpu:cpu"}, "rows": rows, "fit": bench.summarize(rows, 512),
        "not_run": [], "resolution": [64, 64],
    }  # fmt: skip
    page = bench.markdown(info)
    table = [line for line in page.splitlines() if line.startswith("|")]
    assert len(table) == 4 and len({line.count("|") for line in table}) == 1
    assert "vs openpi" not in table[0] and "call bound" in table[0] and "64×64" in page
    assert len(bench.table_columns(True)) == len(bench.table_columns(False)) + 3


def test_policy_cpu_loads_the_trained_checkpoint_and_drives_itself(bench, tmp_path):
    info = bench.main(["--model", "policy_cpu", "--budget-s", "0", "--out", str(tmp_path)])
    assert info["weights"].startswith("trained checkpoint") and info["dtype"] == "float32"
    assert tuple(info["resolution"]) == (64, 64) and info["driver"] == "model"
    assert info["not_run"] == ["lean", *bench.COMPRESSORS]  # no openpi row: two cameras
    saved = json.loads((tmp_path / "bench_latency_cpu_policy_cpu.json").read_text())
    assert saved["weights"] == info["weights"] and saved["rows"] == []
    assert "Not run: lean" in (tmp_path / "bench_latency_cpu_policy_cpu.md").read_text()


def test_a_row_name_can_carry_config_changes(bench):
    assert bench.parse_row("depthcache") == ("depthcache", {})
    assert bench.parse_row("depthcache[aux_reuse=4]") == ("depthcache", {"aux_reuse": 4})
    assert bench.parse_row("depthcache[aux_reuse=2+aux_protect=True]") == (
        "depthcache",
        {"aux_reuse": 2, "aux_protect": True},
    )
    with pytest.raises(SystemExit, match="NAME"):
        bench.parse_row("depthcache[aux_reuse=4")
