"""`experiments/sweep_success.py` wiring on CPU: which config every point evaluates, files and plots.

The evaluation itself (`eval_success.evaluate_tasks`, one compile per point for all tasks) is
covered by test_eval_success and the sharding tests; here a recording stand-in takes its place, so the module compiles nothing.
"""

import json

import pytest
from experiment_helpers import load_experiment

from depthcache_jax import DepthCacheConfig


@pytest.fixture(scope="module")
def sweep():
    return load_experiment("sweep_success")


def test_plan_lists_each_point_once_in_order(sweep):
    points = sweep.plan(
        ["curve", "r_max", "eta", "reinit"], [0.6, 0.3], [0.05, 0.9], [0.2], ["random"]
    )
    labels = [p.label for p in points]
    assert labels == [
        "identity",
        "depthcache",
        "random (retention=0.6)",
        "random (retention=0.3)",
        "depthcache (r_max=0.05, r_min=0.05)",  # r_min clipped to r_max
        f"depthcache (r_max=0.9, r_min={DepthCacheConfig().r_min})",  # the default r_min
        "depthcache (merge_window=5)",
        "depthcache (reinit_change=absolute)",
        "depthcache (reinit_change=increase)",
        "depthcache (reinit_change=unoccluded)",
    ]
    assert {p.sweep for p in points[4:6]} == {"r_max"}  # the curve's DepthCache points
    with pytest.raises(SystemExit, match="unknown sweep"):
        sweep.plan(["nope"], [], [], [], [])


def test_plan_aux_points_follow_the_r_max_points(sweep):
    """The wrist ratio points belong to the curve too (DepthCache's frontier), listed once."""
    points = sweep.plan(["curve", "aux"], [], [0.9], [], [], aux_ratios=[0.3, 0.9])
    assert [(p.sweep, p.label) for p in points[2:]] == [
        ("r_max", f"depthcache (r_max=0.9, r_min={DepthCacheConfig().r_min})"),
        ("aux", "depthcache (aux_merge_ratio=0.3)"),
        ("aux", "depthcache (aux_merge_ratio=0.9)"),
    ]


def test_plan_points_of_a_preset_start_from_its_config(sweep):
    """--depthcache depthcache_balanced: every DepthCache point is the preset with one field
    moved, and an r_max point clips the preset's own r_min (0.8), not the default's."""
    points = sweep.plan(
        ["curve", "aux"], [], [0.6, 0.9], [], [], aux_ratios=[0.2], depthcache="depthcache_balanced"
    )
    assert [p.label for p in points] == [
        "identity",
        "depthcache_balanced",
        "depthcache_balanced (r_max=0.6, r_min=0.6)",
        "depthcache_balanced (r_max=0.9, r_min=0.8)",
        "depthcache_balanced (aux_merge_ratio=0.2)",
    ]
    import types

    from depthcache_jax import models

    base, model = types.SimpleNamespace(task="pick_place"), models.get_config("policy_cpu")
    cfg = sweep.loop_config(base, model, points[-1], execute=5).compressor.config
    assert (cfg.r_min, cfg.r_max, cfg.aux_merge_ratio) == (0.8, 0.8, 0.2)
    alone = sweep.plan(["curve"], [0.5], [], [], ["random"], references=False)
    assert [p.label for p in alone] == ["random (retention=0.5)"]
    floors = sweep.plan(
        ["floor"], [], [], [], [], depthcache="depthcache_balanced", floors=[0.6], floor_cap=0.8
    )
    assert [p.label for p in floors] == ["depthcache_balanced (aux_merge_ratio=0.8, rho_floor=0.6)"]
    cfg = sweep.loop_config(base, model, floors[0], execute=5).compressor.config
    assert (cfg.r_min, cfg.aux_merge_ratio, cfg.rho_floor) == (0.8, 0.8, 0.6)


def test_every_point_evaluates_its_own_config(sweep, tmp_path):
    seen = []

    def fake_evaluate(cfg, params, tasks, seeds, seed, chunk=None):
        seen.append(cfg.compressor)
        assert chunk == 3
        assert [t.name for t in tasks] == ["pick_place", "perturb"]
        assert {t.max_steps for t in tasks} == {10}
        rho = getattr(cfg.compressor.config, "retention", 0.6)
        return {
            t.name: {
                "seeds": seeds, "successes": 1, "success_rate": 0.5, "success_ci95": (0.1, 0.9),
                "tokens_per_call_mean": 32 * rho, "retention_rho": rho, "chunk_change": 0.1,
                "reinits_per_episode": 0.0, "compile_s": 0.0,
            }
            for t in tasks
        }  # fmt: skip

    argv = [
        "--model", "tiny", "--tasks", "pick_place,perturb", "--seeds", "2", "--max-steps", "10",
        "--sweeps", "curve,eta,reinit", "--rhos", "0.5", "--r-max", "0.9", "--etas", "1.0",
        "--aux-ratios", "0.45", "--curve-compressors", "tome_uniform", "--chunk", "3", "--out", str(tmp_path),
    ]  # fmt: skip
    result = sweep.main(argv, evaluate_tasks=fake_evaluate)
    names = [c.name for c in seen]
    assert (
        names
        == ["identity", "depthcache", "tome_uniform", "depthcache", "depthcache", "depthcache"]
        + ["depthcache"] * 3
    )
    assert seen[2].config.retention == 0.5
    assert (seen[3].config.r_max, seen[3].config.r_min) == (0.9, DepthCacheConfig().r_min)
    assert seen[4].config.aux_merge_ratio == 0.45
    assert seen[5].config.merge_window == 1
    assert [c.config.reinit_change for c in seen[6:]] == ["absolute", "increase", "unoccluded"]
    saved = json.loads((tmp_path / "sweep_success_cpu.json").read_text())
    assert len(saved["tasks"]["pick_place"]) == 9 and saved == json.loads(json.dumps(result))
    assert len(saved["tasks"]["perturb"]) == 9  # one call per point served both tasks
    page = (tmp_path / "sweep_success_cpu.md").read_text()
    assert "| eta | depthcache | merge_window=1 |" in page and "git commit" in page
    for task in ("pick_place", "perturb"):
        assert (tmp_path / f"sweep_success_{task}_cpu.png").stat().st_size > 10_000


def test_budget_stops_new_points_and_says_so(sweep, tmp_path):
    calls = []
    result = sweep.main(
        ["--model", "tiny", "--tasks", "pick_place", "--max-steps", "10", "--sweeps", "reinit",
         "--budget-s", "0", "--out", str(tmp_path)],
        evaluate_tasks=lambda *a, **k: calls.append(a),
    )  # fmt: skip
    assert not calls and len(result["not_run"]) == 3
    assert "Not run" in (tmp_path / "sweep_success_cpu.md").read_text()


def test_fastv_points_fit_a_two_layer_model(sweep):
    """FastV's default layer K = 2 does not exist in a 2-layer policy (``policy_cpu``): the point is
    clipped to K = depth − 1 as the main job does, and a point that sets K keeps it (and a K the
    model lacks is refused by `LoopConfig`, naming the field)."""
    import types

    from depthcache_jax import models

    model = models.get_config("policy_cpu")
    assert model.depth == 2
    base = types.SimpleNamespace(task="pick_place")
    curve = sweep.Point("curve", "fastv", (("retention", 0.5),))
    cfg = sweep.loop_config(base, model, curve, execute=5)
    assert (cfg.compressor.config.prune_layer, cfg.compressor.config.retention) == (1, 0.5)
    asked = sweep.Point("curve", "fastv", (("prune_layer", 1), ("retention", 0.4)))
    assert sweep.loop_config(base, model, asked, execute=5).compressor.config.prune_layer == 1
    wrong = sweep.Point("curve", "fastv", (("prune_layer", 2),))
    with pytest.raises(ValueError, match="prune_layer"):
        sweep.loop_config(base, model, wrong, execute=5)


def test_merge_keeps_every_run_and_refuses_unlike_runs(sweep, tmp_path):
    def run(name, seeds, compressor):
        row = {"sweep": "curve", "compressor": compressor, "settings": {}, "result": {
            "seeds": seeds, "successes": 1, "success_rate": 0.5, "success_ci95": [0.1, 0.9],
            "tokens_per_call_mean": 10.0, "retention_rho": 0.5, "chunk_change": 0.1,
            "reinits_per_episode": 0.0, "compile_s": 0.0}}  # fmt: skip
        record = {
            "command": f"python sweep {name}", "git_commit": name, "date": "d", "device": "cpu",
            "seeds": seeds, "seed": 0, "policy": "tiny", "weights": "w", "execute": 5,
            "tasks": {"perturb": [row]}, "not_run": [f"{name} point"],
        }  # fmt: skip
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps(record))
        return str(path)

    a, b = run("a", 2, "identity"), run("b", 2, "random")
    merged = sweep.main(["--merge", f"{a},{b}", "--out", str(tmp_path / "m")])
    rows = merged["tasks"]["perturb"]
    assert [(r["compressor"], r["run"]) for r in rows] == [("identity", 0), ("random", 1)]
    assert [m["git_commit"] for m in merged["merged_from"]] == ["a", "b"]
    assert merged["not_run"] == ["a point", "b point"]
    page = (tmp_path / "m" / "sweep_success_merged.md").read_text()
    assert "merged run 1: `python sweep b` at `b`" in page
    assert (tmp_path / "m" / "sweep_success_perturb_merged.png").stat().st_size > 10_000
    with pytest.raises(SystemExit, match="differ in \\['seeds'\\]"):
        sweep.merge([a, run("c", 4, "random")])
