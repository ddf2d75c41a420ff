"""`experiments/bench_train.py` on the tiny model: both runtimes timed on the same updates."""

import json

from experiment_helpers import load_experiment


def test_small_run_times_both_runtimes_on_the_same_updates(tmp_path):
    bench_train = load_experiment("bench_train")
    result = bench_train.main(["--small", "--results", str(tmp_path)])
    rows = {row["runtime"]: row for row in result["rows"]}
    assert sorted(rows) == ["fast", "reference"]
    for row in rows.values():
        assert len(row["losses"]) == 3 and row["ms_per_step_median"] > 0
    # float32: the two runtimes take the same updates, so their losses agree to rounding
    assert rows["reference"]["loss_max_abs_diff_vs_first"] < 1e-4
    assert rows["fast"]["losses"][0] != rows["fast"]["losses"][-1]  # the params did change
    saved = json.loads((tmp_path / "bench_train_cpu_small.json").read_text())
    assert saved["git_commit"] and saved["batch"] == 4
    table = (tmp_path / "bench_train_cpu_small.md").read_text()
    assert "| fast |" in table and "| reference |" in table
