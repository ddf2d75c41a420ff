"""`experiments/eval_success.py`'s statistics: Wilson intervals and the chunk-to-chunk change."""

import numpy as np
import pytest
from experiment_helpers import load_experiment


@pytest.fixture(scope="module")
def ev():
    return load_experiment("eval_success")


def test_wilson_interval_values(ev):
    low, high = ev.wilson(9, 10)
    assert (round(low, 3), round(high, 3)) == (0.596, 0.982)  # the textbook 95 % values
    assert ev.wilson(0, 128)[0] == 0.0 and 0.02 < ev.wilson(0, 128)[1] < 0.03
    assert ev.wilson(128, 128)[1] == pytest.approx(1.0) and ev.wilson(128, 128)[0] > 0.97
    assert ev.wilson(0, 0) == (0.0, 1.0)


def test_chunk_change_compares_the_overlap_of_consecutive_calls(ev):
    seeds, calls, horizon, execute = 2, 4, 6, 2
    actions = np.zeros((seeds, calls, horizon, 7), np.float32)
    # Seed 0 re-plans exactly what it planned (a chunk that slides): change 0 on its overlap...
    for t in range(calls):
        actions[0, t] = (np.arange(horizon) + t * execute)[:, None]
    # ...seed 1 plans +1 everywhere on its second call: the 1→2 and 2→3 pairs differ by 1... but
    # the pair (2, 3) crosses into episode 1 and does not count.
    actions[1, 1] = 1.0
    first = np.array([[True] * 4, [True, True, True, False]])
    change = ev.chunk_change(actions, first, execute)
    # Pairs: seed 0: 3 pairs of 0; seed 1: (0,1) = 1, (1,2) = 1 → mean 2/5.
    assert abs(change - 2 / 5) < 1e-6
    assert np.isnan(ev.chunk_change(actions, first, horizon))  # nothing left unexecuted


def test_summary_table_means_and_deltas_against_identity(ev):
    r = lambda s, rho: {"success_rate": s, "retention_rho": rho}  # noqa: E731
    results = {
        "pick_place": {"identity": r(1.0, 1.0), "depthcache": r(0.9, 0.6), "random": r(0.2, 0.6)},
        "perturb": {"identity": r(0.8, 1.0), "depthcache": r(0.8, 0.7)},  # random cut short
    }
    table = ev.summary_table(results, seeds=128)
    rows = table["rows"]
    assert table["tasks"] == ["pick_place", "perturb"] and list(rows) == list(results["pick_place"])
    assert rows["identity"]["delta_pp"] == 0.0
    assert rows["depthcache"]["mean_success"] == pytest.approx(0.85)
    assert rows["depthcache"]["delta_pp"] == pytest.approx(-5.0)
    assert rows["depthcache"]["mean_rho"] == pytest.approx(0.65)
    assert rows["random"]["mean_success"] is None and rows["random"]["delta_pp"] is None
    page = "\n".join(ev.render_summary(table))
    assert "| depthcache | 0.900 (0.60) | 0.800 (0.70) | 0.850 | -5.0 | 0.650 |" in page
    assert "| random | 0.200 (0.60) | – | – | – | – |" in page


def test_rows_under_latency_compare_with_identity_at_the_same_latency(ev):
    r = lambda s: {"success_rate": s, "retention_rho": 1.0}  # noqa: E731
    results = {"sort": {
        "identity@cpu (5.4 ms)": r(0.9), "identity@h100 (20.6 ms)": r(0.5),
        "random@cpu (4.9 ms)": r(0.6), "random@h100 (18.4 ms)": r(0.4),
        "identity@50 ms": r(0.8), "random@50 ms": r(0.2), "random@100 ms": r(0.1),
    }}  # fmt: skip
    rows = ev.summary_table(results, seeds=64)["rows"]
    assert rows["random@cpu (4.9 ms)"]["delta_pp"] == pytest.approx(100 * (0.6 - 0.9))
    assert rows["random@h100 (18.4 ms)"]["delta_pp"] == pytest.approx(100 * (0.4 - 0.5))
    assert rows["random@50 ms"]["delta_pp"] == pytest.approx(100 * (0.2 - 0.8))
    assert rows["random@100 ms"]["delta_pp"] is None  # no identity at 100 ms
    assert rows["identity@h100 (20.6 ms)"]["delta_pp"] == 0.0


#: Summary keys that describe the call rather than the episodes.
REPORTS = {  # two bench_latency reports, as `latency.bench_latency_ms` reads them
    "cpu": {"rows": [{"row": "lean", "policy_ms": 8.0}, {"row": "depthcache", "policy_ms": 5.7}]},
    "h100": {
        "rows": [{"row": "lean", "policy_ms": 20.6}, {"row": "depthcache", "policy_ms": 60.0}]
    },
}


def test_latency_plan_gives_each_compressor_its_own_measured_time(ev):
    plan = ev.latency_plan(["identity", "depthcache"], [0.0], REPORTS)
    assert plan["identity"] == [("identity@cpu (8.0 ms)", 8.0), ("identity@h100 (20.6 ms)", 20.6)]
    assert plan["depthcache"] == [
        ("depthcache@cpu (5.7 ms)", 5.7),
        ("depthcache@h100 (60.0 ms)", 60.0),
    ]
    assert ev.latency_plan(["random"], [0.0, 50.0], {}) == {
        "random": [("random@0 ms", 0.0), ("random@50 ms", 50.0)]
    }
    with pytest.raises(ValueError, match=r"--latency-from \['cpu', 'h100'\]: no 'fastv' row"):
        ev.latency_plan(["fastv"], [0.0], REPORTS)


def test_latencies_with_the_same_wait_share_one_rollout(ev):
    # 50 ms control steps: ⌈5.7/50⌉ = ⌈20.6/50⌉ = 1, ⌈60/50⌉ = ⌈100/50⌉ = 2, 0 ms waits none.
    same = ev.distinct_delays([5.7, 20.6, 60.0, 0.0, 100.0], 0.05)
    assert same == {5.7: 5.7, 20.6: 5.7, 60.0: 60.0, 0.0: 0.0, 100.0: 60.0}


def test_latency_from_runs_each_distinct_wait_once_and_names_its_rows(ev, tmp_path, monkeypatch):
    import json

    runs = []

    def fake_latencies(cfg, params, text, seeds, seed, latency_ms, mesh, chunk):
        runs.append((cfg.compressor.name, list(latency_ms)))
        row = {
            "seeds": seeds, "successes": 1, "success_rate": 1 / seeds, "success_ci95": [0.0, 1.0],
            "tokens_per_call_mean": 10.0, "retention_rho": 0.5, "reinits_per_episode": 0.0,
            "chunk_change": 0.0, "completion_s_median": 1.0, "completion_s_p90": 2.0,
            "recovery_s_median": None, "compile_s": 0.0, "run_s": 1.0, "episodes_per_s": 1.0,
            "ms_per_call_per_env": 1.0, "per_device_batch": seeds, "chunk": seeds,
            "padding_envs": 0,
        }  # fmt: skip
        return {ms: dict(row, latency_ms=ms) for ms in latency_ms}

    monkeypatch.setattr(ev, "evaluate_latencies", fake_latencies)
    paths = []
    for tag, report in REPORTS.items():
        paths.append(f"{tag}={tmp_path / f'{tag}.json'}")
        (tmp_path / f"{tag}.json").write_text(json.dumps(report))
    argv = [
        "--model", "tiny", "--task", "pick_place", "--compressors", "identity,depthcache",
        "--seeds", "2", "--max-steps", "10", "--latency-mode", "sync",
        "--latency-from", ",".join(paths), "--out", str(tmp_path),
    ]  # fmt: skip
    result = ev.main(argv)
    assert runs == [("identity", [8.0]), ("depthcache", [5.7, 60.0])]  # 20.6 waits as 8.0 does
    rows = result["results"]
    assert rows["identity@h100 (20.6 ms)"]["latency_ms"] == 20.6
    assert rows["identity@h100 (20.6 ms)"]["same_delay_as_ms"] == 8.0
    assert "same_delay_as_ms" not in rows["depthcache@h100 (60.0 ms)"]
    with pytest.raises(SystemExit):  # a latency source needs a loop that waits
        ev.main(["--model", "tiny", "--latency-from", paths[0], "--out", str(tmp_path)])


def test_rtc_beta_and_schedule_reach_the_loop_config(ev, tmp_path, monkeypatch):
    seen = []

    def fake_latencies(cfg, params, text, seeds, seed, latency_ms, mesh, chunk):
        seen.append((cfg.latency_mode, cfg.rtc_max_guidance_weight, cfg.rtc_schedule))
        raise SystemExit(0)  # the config is all this test reads

    monkeypatch.setattr(ev, "evaluate_latencies", fake_latencies)
    base = ["--model", "tiny", "--task", "pick_place", "--compressors", "identity", "--seeds",
            "2", "--max-steps", "10", "--out", str(tmp_path), "--latency-ms", "100"]  # fmt: skip
    for extra in (
        ["--latency-mode", "rtc", "--rtc-beta", "1.5", "--rtc-schedule", "zeros"],
        ["--latency-mode", "rtc"],
        ["--latency-mode", "sync", "--rtc-beta", "1.5"],  # ignored outside rtc
    ):
        with pytest.raises(SystemExit):
            ev.main(base + extra)
    assert seen == [("rtc", 1.5, "zeros"), ("rtc", 5.0, "exp"), ("sync", 5.0, "exp")]


TIMING_KEYS = ("compile_s", "run_s", "episodes_per_s", "ms_per_call_per_env", "padding_envs")
TIMING_KEYS += ("tasks_in_compile", "per_device_batch", "chunk")


@pytest.mark.slow
def test_tasks_in_one_compile_keep_their_own_rows(ev):
    """`evaluate_tasks`: each task's rows get its own plan, episode length and the seeds `evaluate`
    would give it; listing the tasks the other way round (the same compiled program) gives every
    task the same summary, so no task reads another's rows."""
    from models_reference import random_params

    from depthcache_jax import rollout, sim
    from depthcache_jax.models.config import tiny_config

    model = tiny_config().replace(cameras=("base_0_rgb", "left_wrist_0_rgb"))
    place = sim.make("pick_place", resolution=16, max_steps=10)  # 2 calls of 5 actions
    stack = sim.make("stack", resolution=16, max_steps=15)  # 3 calls
    cfg = rollout.make_loop_config(place, model, "identity")
    params = random_params(model, seed=2)  # nothing zero: the actions follow the prompt
    together = ev.evaluate_tasks(cfg, params, [place, stack], 2, 7)
    swapped = ev.evaluate_tasks(cfg, params, [stack, place], 2, 7)
    assert list(together) == ["pick_place", "stack"] and list(swapped) == ["stack", "pick_place"]
    assert [r["calls_per_episode"] for r in together.values()] == [2, 3]
    assert {r["tasks_in_compile"] for r in together.values()} == {2}
    assert swapped["stack"]["compile_s"] < 0.5 * together["stack"]["compile_s"]  # no recompile
    drop = lambda r: {k: v for k, v in r.items() if k not in TIMING_KEYS}  # noqa: E731
    for task in ("pick_place", "stack"):
        assert drop(together[task]) == drop(swapped[task]), task
    a, b = together["pick_place"]["chunk_change"], together["stack"]["chunk_change"]
    assert abs(a - b) > 1e-4, "the tasks' rows must differ, else the swap proves nothing"


@pytest.mark.slow
def test_latencies_run_in_one_compile_and_each_waits_its_own(ev):
    """`evaluate_latencies`: every latency's seeds in one compiled call, each waiting
    ⌈ms / control_ms⌉ control steps per model call; 0 ms reproduces the loop that waits (off)."""
    from models_reference import random_params

    from depthcache_jax import rollout, sim
    from depthcache_jax.models.config import tiny_config

    model = tiny_config().replace(cameras=("base_0_rgb", "left_wrist_0_rgb"))
    place = sim.make("pick_place", resolution=16, max_steps=10)  # 2 calls of 5 actions
    params = random_params(model, seed=2)
    off = rollout.make_loop_config(place, model, "identity")
    cfg = rollout.make_loop_config(place, model, "identity", latency_mode="sync")
    text = rollout.instruction_tokens(cfg)
    control_ms = 1e3 * place.control_dt
    slow = 2.5 * control_ms  # 3 control steps per call
    per_ms = ev.evaluate_latencies(cfg, params, text, 2, 7, [0.0, slow])
    assert list(per_ms) == [0.0, slow]
    assert per_ms[0.0]["delay_steps_mean"] == 0.0
    assert per_ms[slow]["delay_steps_mean"] == float(np.ceil(slow / control_ms)) == 3.0
    assert {r["latency_mode"] for r in per_ms.values()} == {"sync"}
    again = ev.evaluate_latencies(cfg, params, text, 2, 7, [slow, 0.0])
    assert again[0.0]["compile_s"] < 0.5 * per_ms[0.0]["compile_s"]  # no recompile
    drop = lambda r: {k: v for k, v in r.items() if k not in TIMING_KEYS}  # noqa: E731
    assert drop(again[slow]) == drop(per_ms[slow])
    waited = ev.evaluate(off, params, rollout.instruction_tokens(off), 2, 7)
    for key in ("successes", "tokens_per_call_mean", "chunk_change", "completion_s_all"):
        assert per_ms[0.0][key] == waited[key], key
    with pytest.raises(ValueError, match="latency_mode"):
        ev.evaluate_latencies(off, params, text, 2, 7, [0.0])
