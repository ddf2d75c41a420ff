"""The main job's CLI on a tiny layout: table printed, files written."""

import json
import os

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
