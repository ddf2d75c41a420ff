"""openpi-layout checkpoints: save → load round trip, value-key stripping, mismatch errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from models_reference import random_params

from depthcache_jax import models

CONFIG = models.get_config("tiny")


@pytest.fixture(scope="module")
def params():
    return random_params(CONFIG, seed=3)


def _actions(params):
    image_tokens = jnp.asarray(np.random.default_rng(0).normal(size=(1, 32, CONFIG.width)))
    noise = jnp.asarray(np.random.default_rng(1).normal(size=(1, 10, 32)), jnp.float32)
    return models.sample_actions(
        CONFIG, params, image_tokens.astype(jnp.float32), jnp.ones((1, 32), bool), None,
        jnp.arange(1, 9)[None], jnp.ones((1, 8), bool), jax.random.key(0), noise=noise,
    )[0]  # fmt: skip


def test_save_load_round_trip_gives_identical_actions(params, tmp_path):
    models.save_params(tmp_path, params)
    assert (tmp_path / "params").is_dir()
    loaded = models.load_openpi_params(tmp_path, CONFIG)  # tiny: float32 as computed
    assert jax.tree.structure(loaded) == jax.tree.structure(params)
    for a, b in zip(jax.tree.leaves(loaded), jax.tree.leaves(params)):
        assert a.dtype == jnp.float32
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(_actions(loaded), _actions(params))
    bf16 = models.load_openpi_params(tmp_path / "params", CONFIG, dtype=jnp.bfloat16)
    assert all(leaf.dtype == jnp.bfloat16 for leaf in jax.tree.leaves(bf16))
    with pytest.raises(models.CheckpointError, match="already exists"):
        models.save_params(tmp_path, params)


def test_nnx_value_keys_are_stripped(params, tmp_path):
    models.save_params(tmp_path, jax.tree.map(lambda x: {"value": x}, params))
    loaded = models.load_openpi_params(tmp_path, CONFIG)
    assert jax.tree.structure(loaded) == jax.tree.structure(params)


def test_wrong_shape_names_the_key_path(params, tmp_path):
    bad = jax.tree.map(lambda x: x, params)
    q = bad["PaliGemma"]["llm"]["layers"]["attn"]["q_einsum"]
    q["w"] = q["w"][:, :, :, :8]
    models.save_params(tmp_path, bad)
    with pytest.raises(models.CheckpointError) as error:
        models.load_openpi_params(tmp_path, CONFIG)
    message = str(error.value)
    assert "PaliGemma/llm/layers/attn/q_einsum/w" in message
    assert "(2, 2, 64, 16)" in message and "(2, 2, 64, 8)" in message


def test_missing_and_unexpected_keys_are_named(params, tmp_path):
    missing = jax.tree.map(lambda x: x, params)
    del missing["action_out_proj"]["bias"]
    models.save_params(tmp_path / "missing", missing)
    with pytest.raises(models.CheckpointError, match="action_out_proj/bias missing"):
        models.load_openpi_params(tmp_path / "missing", CONFIG)
    extra = jax.tree.map(lambda x: x, params)
    extra["state_proj"] = {"bias": jnp.zeros(4)}
    with pytest.raises(models.CheckpointError, match="unexpected key path state_proj/bias"):
        models.check_params(CONFIG, extra)


def test_unreadable_checkpoint_names_the_directory(tmp_path):
    (tmp_path / "params").mkdir()
    (tmp_path / "params" / "_METADATA").write_text("not json")
    with pytest.raises(models.CheckpointError, match="params"):
        models.load_openpi_params(tmp_path, CONFIG)


def test_missing_path_and_empty_folder_say_so(tmp_path):
    missing = tmp_path / "nowhere"
    with pytest.raises(
        models.CheckpointError, match=r"nowhere: the checkpoint path does not exist"
    ):
        models.load_openpi_params(missing, CONFIG)
    (tmp_path / "empty").mkdir()
    with pytest.raises(
        models.CheckpointError, match=r"empty: the folder is empty, it holds no orbax"
    ):
        models.load_openpi_params(tmp_path / "empty", CONFIG)
    (tmp_path / "other" / "params").mkdir(parents=True)
    (tmp_path / "other" / "params" / "notes.txt").write_text("hello")
    with pytest.raises(models.CheckpointError, match=r"holds no orbax checkpoint .*notes\.txt"):
        models.load_openpi_params(tmp_path / "other", CONFIG)
    (tmp_path / "file").write_text("x")
    with pytest.raises(models.CheckpointError, match="not a directory"):
        models.load_openpi_params(tmp_path / "file", CONFIG)


def test_init_params_matches_the_abstract_tree(tmp_path):
    # rbg keys: the threefry init compiles slowly on the CPU runners
    params = models.init_params(CONFIG, jax.random.key(0, impl="rbg"))
    models.check_params(CONFIG, params)
    assert models.count_params(params) == sum(np.size(x) for x in jax.tree.leaves(params))
    norm = params["PaliGemma"]["llm"]["layers"]["pre_attention_norm_1"]["Dense_0"]["kernel"]
    np.testing.assert_array_equal(norm, 0.0)  # openpi's zero-initialised adaptive norm


def test_shipped_checkpoint_needs_params_and_its_run_record(tmp_path):
    from depthcache_jax.models.checkpoint import SHIPPED_DIR, shipped_checkpoint

    assert SHIPPED_DIR.name == "checkpoints" and SHIPPED_DIR.parent.name == "depthcache_jax"
    folder = tmp_path / "policy_cpu"
    assert shipped_checkpoint("policy_cpu", root=tmp_path) is None
    (folder / "params").mkdir(parents=True)
    assert shipped_checkpoint("policy_cpu", root=tmp_path) is None  # no policy.json: not a run
    (folder / "policy.json").write_text('{"tasks": ["pick_place", "sort"]}')
    assert shipped_checkpoint("policy_cpu", root=tmp_path) == folder
    assert shipped_checkpoint("policy_cpu", "sort", root=tmp_path) == folder
    assert shipped_checkpoint("policy_cpu", "stack", root=tmp_path) is None
    assert shipped_checkpoint("policy_small", root=tmp_path) is None


def test_the_shipped_cpu_policy_loads_for_every_task_without_a_flag():
    """The committed `policy_cpu` checkpoint: found for every task, restored against its config's
    tree (every key and shape checked), and what the main job runs with no --model or
    --checkpoint."""
    import json

    from depthcache_jax import sim
    from depthcache_jax.cli import _policy, build_parser
    from depthcache_jax.models.checkpoint import SHIPPED_DIR, shipped_checkpoint

    folder = shipped_checkpoint("policy_cpu")
    assert folder == SHIPPED_DIR / "policy_cpu"
    info = json.loads((folder / "policy.json").read_text())
    assert info["config"] == "policy_cpu" and set(info["tasks"]) == set(sim.TASK_NAMES)
    config = models.get_config("policy_cpu")
    params = models.load_openpi_params(folder, config)
    assert models.count_params(params) == 349_568
    for task in sim.TASK_NAMES:
        args = build_parser().parse_args(["--task", task])  # the main job's defaults
        assert args.model == "policy_cpu" and args.checkpoint is None and args.execute is None
        model, loaded, note = _policy(args)
        assert model == config and note == f"trained checkpoint {folder}"
        assert args.execute == info["execute"]  # the receding horizon it was trained with
        np.testing.assert_array_equal(
            loaded["action_out_proj"]["kernel"], params["action_out_proj"]["kernel"]
        )
