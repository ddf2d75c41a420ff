"""experiments/paired_success.py on made-up eval_success files (no rollout runs here)."""

import itertools
import json

import pytest
from experiment_helpers import load_experiment

TASKS = ("pick_place", "stack", "sort", "perturb")


@pytest.fixture(scope="module")
def paired():
    return load_experiment("paired_success")


def enumerated_p(lost: int, won: int) -> float:
    """The reference: every one of the 2^k equally likely ways k discordant seeds can split, and
    the share at least as far from k/2 as the one observed."""
    k = lost + won
    far = abs(lost - k / 2)
    splits = list(itertools.product((0, 1), repeat=k))
    return sum(abs(sum(s) - k / 2) >= far for s in splits) / len(splits)


@pytest.mark.parametrize("lost,won", [(0, 0), (1, 0), (4, 1), (0, 5), (3, 3), (6, 1), (2, 7)])
def test_mcnemar_exact_is_the_share_of_splits_at_least_as_uneven(paired, lost, won):
    assert paired.mcnemar_exact(lost, won) == pytest.approx(enumerated_p(lost, won))


def test_paired_counts_the_seeds_that_differ_each_way(paired):
    reference = [True, True, True, False, False, True]
    other = [True, False, False, True, False, True]
    assert paired.paired(reference, other) == {
        "successes": 3,
        "lost": 2,
        "won": 1,
        "p": pytest.approx(1.0),
    }
    with pytest.raises(ValueError, match="6 reference seeds against 2"):
        paired.paired(reference, other[:2])


def write_run(directory, results, seed=0, seeds=4, tasks=TASKS):
    """One eval_success file per task; ``results``: name → per-seed successes (same every task)."""
    directory.mkdir(parents=True)
    for task in tasks:
        record = {
            "command": f"python experiments/eval_success.py --seeds {seeds} --seed {seed}",
            "git_commit": "abc",
            "device": "cpu",
            "results": {
                name: {
                    "seeds": seeds,
                    "successes": sum(wins),
                    "completion_s_all": [1.5 if w else None for w in wins],
                }
                for name, wins in results.items()
            },
        }
        (directory / f"eval_success_{task}_cpu.json").write_text(json.dumps(record))
    return str(directory)


def test_main_pairs_columns_of_two_runs_and_keeps_only_the_named_ones(paired, tmp_path):
    first = write_run(tmp_path / "a", {"identity": [1, 1, 1, 1], "depthcache": [0, 0, 0, 0]})
    second = write_run(tmp_path / "b", {"depthcache": [1, 0, 1, 1], "tome": [0, 1, 0, 1]})
    record = paired.main(
        [
            "--runs",
            f"{first}@identity,{second}",
            "--focus",
            "depthcache",
            "--out",
            str(tmp_path / "out"),
        ]
    )
    assert set(record["sources"]) == {"identity", "depthcache", "tome"}
    assert record["sources"]["depthcache"]["dir"] == second
    cell = record["comparisons"]["identity"]["depthcache"]["sort"]
    assert (cell["successes"], cell["lost"], cell["won"]) == (3, 1, 0)
    cell = record["comparisons"]["depthcache"]["tome"]["stack"]  # tome against depthcache
    assert (cell["lost"], cell["won"], cell["p"]) == (2, 1, pytest.approx(1.0))
    text = (tmp_path / "out" / "paired_success.md").read_text()
    assert "| tome | 2 (−2/+0, p 0.5) |" in text


def test_an_alias_pairs_two_runs_of_one_compressor(paired, tmp_path):
    first = write_run(tmp_path / "a", {"identity": [1, 1, 1, 1], "depthcache": [1, 1, 0, 0]})
    second = write_run(tmp_path / "b", {"depthcache": [1, 0, 1, 0]})
    record = paired.main(
        ["--runs", f"{first},{second}@depthcache=W05", "--reference", "depthcache"]
        + ["--out", str(tmp_path / "out")]
    )
    assert record["sources"]["W05"]["dir"] == second
    assert record["sources"]["depthcache"]["dir"] == first
    # seed 1: depthcache succeeds, W05 fails (lost); seed 2 the other way (won); every task alike
    cells = record["comparisons"]["depthcache"]["W05"]
    assert {(cells[t]["successes"], cells[t]["lost"], cells[t]["won"]) for t in TASKS} == {
        (2, 1, 1)
    }


def test_tasks_pairs_runs_of_one_task(paired, tmp_path):
    full = write_run(tmp_path / "a", {"identity": [1, 1, 1, 1]})
    # a run of stack alone: `eval_success --tasks stack`
    stack = write_run(tmp_path / "b", {"depthcache": [1, 0, 0, 1]}, tasks=("stack",))
    out = ["--out", str(tmp_path / "out")]
    record = paired.main(["--runs", f"{full},{stack}", "--tasks", "stack", *out])
    assert record["tasks"] == ["stack"]
    cell = record["comparisons"]["identity"]["depthcache"]
    assert list(cell) == ["stack"] and (cell["stack"]["lost"], cell["stack"]["won"]) == (2, 0)
    assert "| column | stack |" in (tmp_path / "out" / "paired_success.md").read_text()
    with pytest.raises(SystemExit, match="expected one eval_success_pick_place"):
        paired.main(["--runs", f"{full},{stack}", *out])


def test_main_refuses_runs_that_cannot_pair(paired, tmp_path):
    first = write_run(tmp_path / "a", {"identity": [1, 1, 1, 1], "depthcache": [0, 0, 0, 0]})
    other_seeds = write_run(tmp_path / "b", {"tome": [1, 1, 1, 1]}, seed=7)
    same_name = write_run(tmp_path / "c", {"depthcache": [1, 1, 1, 1]})
    out = ["--out", str(tmp_path / "out")]
    with pytest.raises(SystemExit, match="different \\(seeds, seed\\)"):
        paired.main(["--runs", f"{first},{other_seeds}", *out])
    with pytest.raises(SystemExit, match="'depthcache' is in"):
        paired.main(["--runs", f"{first},{same_name}", *out])
    with pytest.raises(SystemExit, match="has no \\['random'\\]"):
        paired.main(["--runs", f"{first}@random", *out])
    with pytest.raises(SystemExit, match="no column 'tome'"):
        paired.main(["--runs", first, "--reference", "tome", *out])


def test_outcomes_refuses_a_file_whose_counts_disagree(paired):
    result = {"successes": 3, "completion_s_all": [1.0, None, 2.0]}
    with pytest.raises(SystemExit, match="has 2 successes, successes says 3"):
        paired.outcomes(result, "x")


def test_a_sweep_file_gives_one_column_per_point_with_the_run_that_made_it(paired, tmp_path):
    runs = [
        {
            "command": f"python experiments/sweep_success.py --seed 0 #{i}",
            "git_commit": f"c{i}",
            "device": "NVIDIA H200",
        }
        for i in range(2)
    ]

    def point(run, retention, wins):
        result = {
            "seeds": 4,
            "successes": sum(wins),
            "completion_s_all": [2.0 if w else None for w in wins],
        }
        return {
            "sweep": "curve",
            "compressor": "tome_uniform",
            "run": run,
            "settings": {"retention": retention},
            "result": result,
        }

    sweep = {
        "command": "python experiments/sweep_success.py --merge a,b",
        "seeds": 4,
        "seed": 0,
        "merged_from": runs,
        "tasks": {t: [point(0, 0.6, [1, 0, 0, 1]), point(1, 0.5, [0, 0, 0, 1])] for t in TASKS},
    }
    (tmp_path / "sweep.json").write_text(json.dumps(sweep))
    run = write_run(tmp_path / "a", {"depthcache": [1, 1, 1, 1]})
    record = paired.main(
        [
            "--runs",
            f"{run},{tmp_path / 'sweep.json'}",
            "--reference",
            "depthcache",
            "--out",
            str(tmp_path / "out"),
        ]
    )
    rows = record["comparisons"]["depthcache"]
    assert rows["tome_uniform:retention=0.6"]["stack"]["lost"] == 2
    assert rows["tome_uniform:retention=0.5"]["perturb"]["lost"] == 3
    assert record["sources"]["tome_uniform:retention=0.5"]["git_commit"] == "c1"
    assert record["sources"]["tome_uniform:retention=0.6"]["git_commit"] == "c0"
