"""experiments/bench_step.py on CPU: its columns and a smoke run (no timing asserted)."""

import json

import pytest
from experiment_helpers import load_experiment


@pytest.fixture(scope="module")
def bench_step():
    return load_experiment("bench_step")


def test_variants_name_their_columns_and_carry_their_config_change(bench_step):
    steps = bench_step.step_functions(False, ("aux_reuse=4", "aux_protect=False,r_max=0.9"))
    assert list(steps) == ["new", "reuse4", "aux_protect=False,r_max=0.9"]
    assert steps["reuse4"].changes == {"aux_reuse": 4}
    assert steps["aux_protect=False,r_max=0.9"].changes == {"aux_protect": False, "r_max": 0.9}
    assert not hasattr(steps["new"], "changes")


def test_a_variant_is_timed_beside_the_step_on_the_small_layout(bench_step, tmp_path):
    argv = ["--layouts", "small", "--steps", "8", "--reps", "1", "--batches", "", "--no-old"]
    bench_step.main([*argv, "--variant", "aux_protect=False", "--out", str(tmp_path)])
    result = json.loads((tmp_path / "bench_step_cpu.json").read_text())
    assert result["steps"] == ["new", "aux_protect=False"]
    episode = result["layouts"][0]["batch1"]["summary"]["episode"]
    assert episode["frames"] == 8 and episode["aux_protect=False_ms"] > 0
    assert "aux_protect=False ms" in (tmp_path / "bench_step_cpu.md").read_text()
