"""`experiments/bench_train.py` on the tiny model (the driver's plumbing; that both runtimes take
the same updates is `test_models_fast.test_training_loss_and_gradients_match_the_joint_pass`)."""

import json

from experiment_helpers import load_experiment


def test_small_run_times_each_runtime_and_writes_its_table(tmp_path):
    bench_train = load_experiment("bench_train")
    result = bench_train.main(["--small", "--runtimes", "fast", "--results", str(tmp_path)])
    (row,) = result["rows"]
    assert row["runtime"] == "fast" and row["loss_max_abs_diff_vs_first"] == 0.0
    assert len(row["losses"]) == 3 and row["ms_per_step_median"] > 0
    assert row["losses"][0] != row["losses"][-1]  # the updates changed the params
    saved = json.loads((tmp_path / "bench_train_cpu_small.json").read_text())
    assert saved["git_commit"] and saved["batch"] == 4 and saved["rows"] == result["rows"]
    table = (tmp_path / "bench_train_cpu_small.md").read_text()
    assert "| fast |" in table and "1.00×" in table
