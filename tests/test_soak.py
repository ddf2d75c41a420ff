"""experiments/soak.py, short: the deployment loop with every fault injected, no recompiles after
warmup, no non-finite action, every injected non-finite token reported, bounded memory."""

import pytest
from experiment_helpers import load_experiment

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def soak():
    return load_experiment("soak")


def test_short_soak_with_every_fault(soak):
    # Every fault at 15% per call (the full run: ~0.2 faults per call in all), after a warmup in
    # which each fault happens once.
    config = soak.SoakConfig(calls=40, rates=(0.15,) * len(soak.FAULTS))
    result = soak.run(config, progress=False)
    assert soak.passed(result), result
    assert result["recompiles_after_warmup"] == 0 and not result["retraces_after_warmup"]
    assert result["nonfinite_actions"] == 0 and result["compressor_state_finite"]
    assert result["nonfinite_tokens_reported"] == result["nonfinite_tokens_injected"] > 0
    assert sum(result["faults"].values()) >= 20
    assert result["calls"] == 40 and result["latency_ms_p99"] >= result["latency_ms_p50"] > 0
    assert abs(result["rss_growth_mb"]) < 100
