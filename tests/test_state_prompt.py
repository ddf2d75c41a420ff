"""pi0.5's discrete state input for the policies trained here: the robot's state in the prompt.

The in-JAX writer (`models.write_state`, `state_bins`) is checked against the host tokenizer's
string path (`BuiltinTokenizer.encode(text, state)`, which formats the bins with ``np.digitize``);
the sim's state (`sim.robot_state`) against LIBERO's layout written out; the loop's and the
deployment loop's prompts against the host tokenizer fed the state read from the episode on the
host, normalised by openpi's formula written out in NumPy.
"""

from depthcache_jax import xla_flags  # noqa: E402

xla_flags.configure()  # before any JAX computation

import json  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from depthcache_jax import compressors, deploy, make_buckets, models, rollout, sim, training  # noqa: E402
from depthcache_jax.models.checkpoint import CheckpointError, check_prompt_state  # noqa: E402
from depthcache_jax.models.config import tiny_config  # noqa: E402
from depthcache_jax.models.tokenizer import NUMERAL_BASE  # noqa: E402
from depthcache_jax.serve.specs import LIBERO, PolicySpec  # noqa: E402

PROMPTS = ("put the red cube in the bin", "put the red, green and blue cubes in the bin one by one")
RESOLUTION = 32


def _host_bins(state):
    """openpi's rule written out: 256 bins over [-1, 1], clipped to the first and last."""
    edges = np.linspace(-1, 1, 257)[:-1]
    return np.clip(np.digitize(np.clip(state, -1, 1), edges) - 1, 0, 255)


def test_state_bins_match_digitize_at_the_edges_and_beyond():
    edges = np.linspace(-1, 1, 257)[:-1].astype(np.float32)
    values = np.concatenate([edges, edges + 1e-4, edges - 1e-4, [1.0, -1.0, 1.5, -7.0, 0.999]])
    got = np.asarray(models.state_bins(jnp.asarray(values, jnp.float32)))
    np.testing.assert_array_equal(got, _host_bins(values.astype(np.float32)))
    assert got.min() == 0 and got.max() == 255


@pytest.mark.parametrize("prompt", PROMPTS)
def test_write_state_equals_encoding_with_the_state(prompt):
    tokenizer = models.BuiltinTokenizer(40)
    template = tokenizer.encode(prompt, state=np.zeros(8))
    write = jax.jit(models.write_state)
    rng = np.random.default_rng(0)
    for _ in range(50):
        state = rng.uniform(-1.3, 1.3, 8).astype(np.float32)
        tokens, mask = write(jnp.asarray(template[0]), jnp.asarray(template[1]), state)
        want_tokens, want_mask = tokenizer.encode(prompt, state=state)
        np.testing.assert_array_equal(np.asarray(tokens), want_tokens)
        np.testing.assert_array_equal(np.asarray(mask), want_mask)
        # The numerals are the bins, at ids NUMERAL_BASE + bin (the vocabulary's layout).
        words = tokenizer.decode(want_tokens).split()
        numerals = [int(w) for w in words[words.index("state") + 2 :][:8]]
        np.testing.assert_array_equal(numerals, _host_bins(state))


def test_write_state_vmaps_over_a_batch():
    tokenizer = models.BuiltinTokenizer(40)
    tokens, masks = zip(*(tokenizer.encode(p, state=np.zeros(5)) for p in PROMPTS), strict=True)
    states = np.random.default_rng(1).uniform(-1, 1, (2, 5)).astype(np.float32)
    batched, _ = jax.vmap(models.write_state)(jnp.asarray(tokens), jnp.asarray(masks), states)
    for row, (prompt, state) in enumerate(zip(PROMPTS, states, strict=True)):
        np.testing.assert_array_equal(batched[row], tokenizer.encode(prompt, state=state)[0])


def test_prompt_template_refuses_a_prompt_that_would_cut_the_state():
    tokenizer = models.BuiltinTokenizer()
    with pytest.raises(
        ValueError, match=r"8 state dims: 32 tokens, the model has max_token_len 31"
    ):
        models.prompt_template(tokenizer, PROMPTS[1], 8, 31)
    tokens, mask = models.prompt_template(tokenizer, PROMPTS[1], 8, 32)
    assert mask.all() and tokens[-1] == tokenizer.ids[":"]
    plain = models.prompt_template(tokenizer, PROMPTS[0], 0, 20)  # no state: pi05_libero's prompt
    np.testing.assert_array_equal(plain[0], tokenizer.encode(PROMPTS[0], max_len=20)[0])


def test_robot_state_is_libero_layout_and_its_bounds_normalise_to_the_unit_box():
    proprio = jnp.asarray([0.1, -0.2, 0.3, 0.7, 0.06], jnp.float32)
    np.testing.assert_allclose(
        sim.robot_state(proprio), [0.1, -0.2, 0.3, 0.0, 0.0, 0.7, 0.03, -0.03], rtol=1e-6
    )
    stats = rollout.SIM_STATE_STATS
    low = sim.robot_state(jnp.asarray([*sim.tasks.EE_LOW, -np.pi, 0.0]))
    high = sim.robot_state(jnp.asarray([*sim.tasks.EE_HIGH, np.pi, 0.08]))
    low, high = (np.asarray(models.normalize(x, stats)) for x in (low, high))
    np.testing.assert_allclose(low[[0, 1, 2, 5, 6]], -1.0, atol=1e-4)
    np.testing.assert_allclose(high[[0, 1, 2, 5, 6]], 1.0, atol=1e-4)
    # The second finger's joint runs the other way: open (0.08) is its q01.
    np.testing.assert_allclose(high[7], -1.0, atol=1e-4)


def test_model_config_and_policy_spec_check_the_state_tokens():
    with pytest.raises(
        ValueError, match=r"state_tokens must be in \[0, max_token_len 48\), got 48"
    ):
        tiny_config().replace(state_tokens=48)
    with pytest.raises(ValueError, match="state_tokens must be in"):
        tiny_config().replace(state_tokens=-1)
    model = tiny_config().replace(cameras=("base_0_rgb", "left_wrist_0_rgb"))
    with pytest.raises(ValueError, match="state_in_prompt True but the model was trained with 0"):
        PolicySpec("x", model, LIBERO, 7, True, "builtin")
    PolicySpec("x", model.replace(state_tokens=8), LIBERO, 7, True, "builtin")


def test_a_checkpoint_trained_with_other_state_tokens_is_refused(tmp_path):
    model = tiny_config()
    check_prompt_state(tmp_path, model)  # no policy.json (openpi's checkpoints): nothing to check
    (tmp_path / "policy.json").write_text(json.dumps({"config": "tiny"}))
    check_prompt_state(tmp_path / "params", model)  # absent: trained without a state
    (tmp_path / "policy.json").write_text(json.dumps({"state_tokens": 8}))
    with pytest.raises(CheckpointError, match="trained with 8 state tokens .* state_tokens=0"):
        check_prompt_state(tmp_path, model)
    check_prompt_state(tmp_path, model.replace(state_tokens=8))


def test_numeral_rows_start_smooth_and_nothing_else_changes():
    table = training.numeral_table(8)
    omega = np.geomspace(1.0, 1.0 / 256, 4)
    np.testing.assert_allclose(table[37, 1], np.sqrt(2) * np.sin(37 * omega[1]), rtol=1e-5)
    np.testing.assert_allclose(table[200, 6], np.sqrt(2) * np.cos(200 * omega[2]), rtol=1e-5)
    wide = training.numeral_table(64)
    near = np.linalg.norm(wide[100] - wide[101])
    assert near < np.linalg.norm(wide[100] - wide[160])
    params = models.init_params(tiny_config(), jax.random.key(0))
    started = training.init_state_numerals(params)
    before = np.asarray(params["PaliGemma"]["llm"]["embedder"]["input_embedding"])
    after = np.asarray(started["PaliGemma"]["llm"]["embedder"]["input_embedding"])
    rows = slice(NUMERAL_BASE, NUMERAL_BASE + 256)
    np.testing.assert_array_equal(after[rows], training.numeral_table(before.shape[1]))
    untouched = np.ones(len(before), bool)
    untouched[rows] = False
    np.testing.assert_array_equal(after[untouched], before[untouched])


# ---- the loops write the state of the episode they run -------------------------------------------


def _host_prompt(instruction, env, dims):
    """The host's prompt for ``env``: proprio read on the host, openpi's normalisation in NumPy."""
    data = jax.device_get(env.data)
    proprio = np.concatenate([data.qpos[0:4], [np.asarray(sim.tasks.aperture(env.data))]])
    state = np.asarray(sim.robot_state(proprio))
    q01, q99 = sim.STATE_Q01, sim.STATE_Q99
    normalised = (state - q01) / (q99 - q01 + 1e-6) * 2.0 - 1.0
    return models.BuiltinTokenizer().encode(
        instruction, state=normalised[:dims], max_len=tiny_config().max_token_len
    )[0]


@pytest.fixture(scope="module")
def state_loop():
    model = tiny_config("float32").replace(
        cameras=("base_0_rgb", "left_wrist_0_rgb"), state_tokens=8
    )
    compressor = compressors.get("identity", views=rollout.loop_views(model, RESOLUTION))
    cfg = rollout.make_loop_config(
        "pick_place", model, compressor, num_calls=3, resolution=RESOLUTION, episode_calls=3
    )
    params = models.init_params(model, jax.random.key(0))
    return cfg, params, rollout.instruction_tokens(cfg)


def test_the_closed_loop_prompt_is_the_episodes_state(state_loop):
    cfg, _, text = state_loop
    loop = rollout.init_loop(cfg, jax.random.key(3))
    env = loop.env.replace(data=loop.env.data.replace(qpos=loop.env.data.qpos.at[0].add(0.05)))
    tokens, _ = jax.jit(rollout.prompt_text, static_argnums=0)(cfg.model, text, env)
    np.testing.assert_array_equal(tokens, _host_prompt(cfg.task.instruction, env, 8))
    assert rollout.prompt_text(cfg.model.replace(state_tokens=0), text, env) is text


def test_the_deployment_loop_calls_the_model_with_each_calls_state(state_loop, monkeypatch):
    cfg, params, text = state_loop
    seen = []
    act_compact = deploy.act_compact

    def recording(cfg_, params_, prompt, reduced, capacity, key, guidance=None):
        seen.append(np.asarray(prompt[0]))
        return act_compact(cfg_, params_, prompt, reduced, capacity, key, guidance)

    monkeypatch.setattr(deploy, "act_compact", recording)
    loop = deploy._init_loop(cfg, jax.random.key(4))
    buckets = make_buckets(cfg.num_tokens)
    for _ in range(3):
        want = _host_prompt(cfg.task.instruction, loop.env, 8)
        loop, _, _ = deploy.deploy_step(cfg, params, text, loop, buckets)
        np.testing.assert_array_equal(seen[-1], want)
    assert len({tuple(s) for s in seen}) > 1  # the hand moved, and the prompt followed it


def test_the_server_writes_the_state_the_loop_would(state_loop):
    """A LIBERO client sending `sim.robot_state` gets the prompt the closed loop trained on: the
    server normalises with the checkpoint's norm stats (`rollout.SIM_STATE_STATS` as
    ``train_policy`` writes them) and the host tokenizer writes the bins."""
    from depthcache_jax.serve import policy as served

    cfg, params, text = state_loop
    spec = PolicySpec("tiny_state", cfg.model, LIBERO, 7, True, "builtin")
    identity = models.NormStats(*(np.full(7, v, np.float32) for v in (0, 1, -1, 1)))
    policy = served.ServedPolicy(
        spec,
        params,
        served.make_compressor(spec, "identity"),
        models.BuiltinTokenizer(cfg.model.max_token_len),
        {"state": rollout.SIM_STATE_STATS, "actions": identity},
    )
    loop = rollout.init_loop(cfg, jax.random.key(5))
    image = np.zeros((RESOLUTION, RESOLUTION, 3), np.uint8)
    obs = {
        "observation/image": image,
        "observation/wrist_image": image,
        "observation/state": np.asarray(sim.robot_state(sim.tasks.proprio(loop.env.data))),
        "prompt": cfg.task.instruction,
    }
    _, (tokens, mask) = policy._prepare(obs)
    want_tokens, want_mask = rollout.prompt_text(cfg.model, text, loop.env)
    np.testing.assert_array_equal(tokens, want_tokens)
    np.testing.assert_array_equal(mask, want_mask)
