"""The main job's CLI on a tiny layout: table printed, files written."""

import json
import os

import numpy as np
import pytest

from depthcache_jax.cli import format_table, main
from depthcache_jax.compact import make_buckets, select_bucket


def test_format_table_aligns_columns():
    text = format_table([{"a": "1", "b": "long"}], [("a", "alpha"), ("b", "b")])
    header, rule, row = text.splitlines()
    assert header.split() == ["alpha", "b"] and len(header) == len(rule) == len(row)


def test_synthetic_job_writes_table_and_files(tmp_path, capsys):
    out = tmp_path / "out"
    code = main(
        [
            "--synthetic",
            "--grid",
            "4",
            "--resolution",
            "16",
            "--token-dim",
            "8",
            "--steps",
            "8",
            "--out",
            str(out),
            "--no-progress",
        ]
    )
    assert code == 0
    printed = capsys.readouterr().out
    assert "tokens" in printed and "rho" in printed and "ms/step" in printed
    for name in ("token_map.png", "tokens_over_time.png", "token_map.gif", "summary.json"):
        assert os.path.getsize(out / name) > 0, name
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == 8 and summary["num_tokens_total"] == 32  # two 4x4 views
    counts = np.asarray(summary["tokens_per_step"])
    assert counts[0] == 32 and counts.min() < 32, "the first step passes every token"
    assert summary["tokens_min"] == counts.min()
    assert summary["tokens_mean"] == pytest.approx(counts.mean())
    assert summary["retention_rho"] == pytest.approx(counts.mean() / 32)
    assert summary["retention_rho_after_warmup"] == pytest.approx(counts[5:].mean() / 32)


@pytest.mark.slow
def test_closed_loop_job_writes_table_video_and_plot(tmp_path, capsys):
    out = tmp_path / "loop"
    args = ["--model", "tiny", "--sim-resolution", "32", "--episodes", "1", "--max-steps", "10"]
    args += ["--compressors", "identity,depthcache"]
    code = main([*args, "--out", str(out), "--no-progress"])
    assert code == 0
    printed = capsys.readouterr().out
    assert "RANDOM WEIGHTS" in printed  # no checkpoint for the tiny model: said plainly
    for column in ("tokens/call", "rho", "ms/call", "compressor ms", "success", "padding waste"):
        assert column in printed, column
    for name in ("episode.gif", "token_map.png", "tokens_over_time.png", "summary.json"):
        assert os.path.getsize(out / name) > 0, name
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["compressors"]) == {"identity", "depthcache"}
    total = 2 * 16  # two cameras of 4x4 tokens
    for name, result in summary["compressors"].items():
        counts = np.asarray(result["tokens_per_call"])
        buckets = [select_bucket(int(c), make_buckets(total)) for c in counts]
        assert result["episodes"] == 1, name
        assert result["retention_rho"] == pytest.approx(counts.mean() / total), name
        waste = sum(b - c for b, c in zip(buckets, counts)) / sum(buckets)
        assert result["padding_waste"] == pytest.approx(waste), name
        assert result["buckets_used"] == sorted(set(buckets)), name
    identity = summary["compressors"]["identity"]
    assert identity["tokens_per_call"] == [total] * len(identity["tokens_per_call"])
    assert identity["padding_waste"] == 0.0
