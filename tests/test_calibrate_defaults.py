"""experiments/calibrate_defaults.py's choices, on made-up points (no rollout runs here)."""

import pytest
from experiment_helpers import load_experiment


@pytest.fixture(scope="module")
def calibrate():
    return load_experiment("calibrate_defaults")


def point(settings, rho, success):
    tasks = ("pick_place", "stack", "sort", "perturb")
    return {
        "settings": settings,
        "rho": dict.fromkeys(tasks, rho),
        "success": dict(zip(tasks, success)),
    }


def test_choose_wrist_takes_the_most_success_within_the_band_else_the_closest(calibrate):
    far = point({"a": 1}, 0.75, (1, 1, 1, 1))  # succeeds most, but 0.07 from 0.68
    low = point({"a": 2}, 0.69, (1, 0.5, 0.25, 1))
    high = point({"a": 3}, 0.67, (1, 0.75, 0.5, 1))
    assert calibrate.choose_wrist([far, low, high]) is high
    assert calibrate.choose_wrist([far, point({"a": 4}, 0.6, (1, 1, 1, 1))]) is far  # 0.07 < 0.08


def after_stage_two():
    """Stage 2 chose the paper's split (``paper``); ``result`` holds it, before stage 3."""
    paper = {"r_min": 0.25, "aux_merge_ratio": 0.6, "aux_protect": True}
    result = {
        "chosen": dict(paper),
        "stage2": [point(paper, 0.67, (1, 0.5, 0.25, 1))],
        "stage3": [],
    }
    return paper, result


def test_split_stage_measures_each_point_over_stage_twos_choice_and_may_keep_it(calibrate):
    paper, result = after_stage_two()
    measured = {  # (r_min, aux_merge_ratio) -> (mean rho, success)
        (0.5, 0.45): (0.69, (1, 0.75, 0.75, 1)),
        (0.7, 0.3): (0.72, (1, 1, 1, 1)),  # outside the band: never chosen over in-band points
    }
    seen = []

    def measure(stage, name, settings):
        seen.append((stage, name, settings))
        rho, success = measured[(settings["r_min"], settings["aux_merge_ratio"])]
        result[stage].append(point(settings, rho, success))

    calibrate.split_stage(result, "0.5:0.45,0.7:0.3", measure)
    assert [s for s, _, _ in seen] == ["stage3", "stage3"] and {n for _, n, _ in seen} == {
        "depthcache"
    }
    assert seen[0][2] == {"r_min": 0.5, "aux_merge_ratio": 0.45, "aux_protect": True}
    assert result["chosen_split"] == {"r_min": 0.5, "aux_merge_ratio": 0.45, "aux_protect": True}
    assert result["chosen"] == paper  # stage 3 never changes the defaults' choice
    measured[(0.5, 0.45)] = (0.69, (1, 0.25, 0.25, 1))  # worse than the paper's split
    result["stage3"] = []
    calibrate.split_stage(result, "0.5:0.45", measure)
    assert result["chosen_split"] == paper


def recording(result, seen):
    """A stand-in for `measure`: notes each point's settings and records it at ρ 0.68, all won."""

    def measure(stage, name, settings):
        seen.append(settings)
        result[stage].append(point(settings, 0.68, (1, 1, 1, 1)))

    return measure


def test_split_stage_moves_r_max_only_where_a_point_gives_it_and_rejects_other_shapes(calibrate):
    _, result = after_stage_two()
    seen = []
    measure = recording(result, seen)

    calibrate.split_stage(result, "0.7:0.45,0.9:0.3:0.9", measure)
    assert seen[0] == {"r_min": 0.7, "aux_merge_ratio": 0.45, "aux_protect": True}
    assert seen[1] == {"r_min": 0.9, "aux_merge_ratio": 0.3, "r_max": 0.9, "aux_protect": True}
    for bad in ("0.7", "0.7:0.45:0.9:0.68:1"):
        with pytest.raises(ValueError, match=f"{bad!r}.*r_min:aux_merge_ratio\\[:r_max"):
            calibrate.split_stage(result, bad, measure)


def test_earlier_points_reads_files_written_before_stage_three(calibrate, tmp_path):
    import json
    import types

    old = {"seed": 7, "seeds_per_task": 16, "command": "earlier", "stage0": [], "stage1": []}
    old["stage2"] = [{"compressor": "depthcache", "settings": {"r_min": 0.25}}]
    path = tmp_path / "old.json"
    path.write_text(json.dumps(old))
    args = types.SimpleNamespace(resume=[str(path)], seed=7, seeds=16)
    done = calibrate.earlier_points(args)
    assert list(done.values()) == [old["stage2"][0] | {"measured_by": "earlier"}]
    with pytest.raises(SystemExit, match="other seeds"):
        calibrate.earlier_points(types.SimpleNamespace(resume=[str(path)], seed=7, seeds=32))


def test_split_stage_takes_a_rho_floor_as_the_fourth_value(calibrate):
    _, result = after_stage_two()
    seen = []
    measure = recording(result, seen)

    calibrate.split_stage(result, "0.8:0.45:0.8:0.68", measure)
    assert seen == [
        {
            "r_min": 0.8,
            "aux_merge_ratio": 0.45,
            "r_max": 0.8,
            "rho_floor": 0.68,
            "aux_protect": True,
        }
    ]


def _eval_run(directory, seed_flag, rhos, rates, settings):
    """eval_success's per-task files of one compressor (only the fields `eval_point` reads)."""
    import json

    directory.mkdir()
    for task, rho, rate in zip(("pick_place", "stack", "sort", "perturb"), rhos, rates):
        row = {"retention_rho": rho, "success_rate": rate, "overrides": settings}
        run = {"command": f"python eval_success.py {seed_flag} --seeds 32", "results": {"dc": row}}
        (directory / f"eval_success_{task}_cpu.json").write_text(json.dumps(run))


def test_choose_reads_eval_runs_and_applies_the_rule_but_refuses_evaluation_seeds(
    calibrate, tmp_path
):
    """Three made-up probes: ``far`` succeeds most but sits 0.05 from 0.68; ``near`` and ``tie``
    tie on success within the band, and ``near`` is the closer to 0.68."""
    _eval_run(tmp_path / "far", "--seed 7", [0.73] * 4, [1, 1, 1, 1], {"a": 1})
    _eval_run(tmp_path / "tie", "--seed 7", [0.69] * 4, [1, 0.75, 1, 1], {"a": 2})
    _eval_run(tmp_path / "near", "--seed 7", [0.68, 0.69, 0.68, 0.67], [1, 1, 0.75, 1], {"a": 3})
    dirs = ",".join(str(tmp_path / d) for d in ("far", "tie", "near"))
    chosen = calibrate.main(["--choose", dirs])
    assert chosen["directory"] == str(tmp_path / "near") and chosen["settings"] == {"a": 3}
    assert chosen["rho"]["pick_place"] == 0.68 and chosen["success"]["sort"] == 0.75
    # at an operating point of 0.73 only ``far`` is within 0.02: it is chosen
    chosen = calibrate.main(["--choose", dirs, "--target-rho", "0.73"])
    assert chosen["directory"] == str(tmp_path / "far")
    with pytest.raises(SystemExit):
        calibrate.main(["--choose", dirs, "--target-rho", "1.5"])
    _eval_run(tmp_path / "held_out", "--seed 0", [0.68] * 4, [1] * 4, {})
    _eval_run(tmp_path / "default_seed", "", [0.68] * 4, [1] * 4, {})
    for name in ("held_out", "default_seed"):
        with pytest.raises(SystemExit, match="evaluation seeds"):
            calibrate.main(["--choose", str(tmp_path / name)])
