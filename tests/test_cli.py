"""The main job's CLI on a tiny layout: table printed, files written."""

import json
import os

import pytest

from depthcache_jax.cli import format_table, main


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
    assert summary["steps"] == 8 and len(summary["tokens_per_step"]) == 8
    assert 0 < summary["retention_rho"] <= 1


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
    assert summary["compressors"]["identity"]["retention_rho"] == 1.0
    assert summary["compressors"]["depthcache"]["episodes"] == 1
