"""config.py: defaults, hashability, derived sizes, validation errors that name the field."""

import dataclasses

import jax
import numpy as np
import pytest

import depthcache_jax as dc
from depthcache_jax.config import ABLATIONS, pi05_views


def test_default_is_pi05_two_camera_layout():
    cfg = dc.DepthCacheConfig()
    assert [v.role for v in cfg.views] == ["primary", "auxiliary"]
    assert all(v.grid == (16, 16) and v.token_dim == 2048 for v in cfg.views)
    assert cfg.primary.depth_shape == (224, 224) and cfg.num_tokens == 512
    assert (cfg.warmup_frames, cfg.num_regions, cfg.merge_window, cfg.r_max) == (5, 3, 5, 0.7)
    assert cfg.actions.translation == (0, 1, 2) and cfg.actions.gripper == 6
    assert hash(cfg) == hash(dc.DepthCacheConfig()) and cfg == dc.DepthCacheConfig()


def test_config_is_a_static_jit_argument():
    calls = []

    def f(cfg, x):
        calls.append(1)
        return x * cfg.num_tokens

    g = jax.jit(f, static_argnums=0)
    g(dc.DepthCacheConfig(), 1.0)
    g(dc.DepthCacheConfig(), 2.0)
    assert len(calls) == 1


def test_rounds_cover_the_scheduled_share():
    assert dc.DepthCacheConfig().rounds == 1
    assert dc.ablation("no_progressive").rounds == 2
    assert dc.DepthCacheConfig(aux_protect=False).aux_rounds == 2  # 0.6 of the view: 2 rounds
    assert dc.DepthCacheConfig().aux_rounds == 3  # protected patches leave a larger share


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"r_max": 1.5}, "r_max"),
        ({"r_min": 0.8, "r_max": 0.7}, "r_min"),
        ({"warmup_frames": 0}, "warmup_frames"),
        ({"depth_reduce": "max"}, "depth_reduce"),
        ({"history_len": 1}, "history_len"),
    ],
)
def test_invalid_values_name_the_field(changes, field):
    with pytest.raises(ValueError, match=field):
        dc.DepthCacheConfig(**changes)


def test_view_validation():
    with pytest.raises(ValueError, match="multiple"):
        dc.ViewSpec("cam", "primary", (16, 16), 8, (100, 100))
    with pytest.raises(ValueError, match="primary view needs a depth_shape"):
        dc.ViewSpec("cam", "primary", (4, 4), 8, None)
    aux = dc.ViewSpec("wrist", "auxiliary", (4, 4), 8, None)
    with pytest.raises(ValueError, match="exactly one primary"):
        dc.DepthCacheConfig(views=(aux,))


def test_ablations_flip_exactly_one_switch():
    base = dc.DepthCacheConfig()
    for name in ABLATIONS:
        changed = dc.ablation(name)
        diff = [f for f in base.__dataclass_fields__ if getattr(base, f) != getattr(changed, f)]
        assert len(diff) == 1 and diff[0].startswith("use_"), (name, diff)


def test_balanced_preset_takes_one_ratio_at_every_depth_and_a_lighter_wrist():
    base, balanced = dc.DepthCacheConfig(), dc.preset("balanced")
    diff = {f for f in base.__dataclass_fields__ if getattr(base, f) != getattr(balanced, f)}
    assert diff == {"r_min", "r_max", "aux_merge_ratio", "rho_floor"}
    assert balanced.r_min == balanced.r_max == 0.8 > base.r_max  # one ratio: eq. (1) is flat
    assert balanced.aux_merge_ratio == 0.45 < base.aux_merge_ratio
    assert balanced.rho_floor == 0.68 and base.rho_floor is None
    # Applied over its base: the fields it does not name keep the base's values.
    assert dc.preset("balanced", base.replace(edge_threshold=0.5)).edge_threshold == 0.5
    with pytest.raises(KeyError, match="unknown preset 'fast'; known: \\['balanced'\\]"):
        dc.preset("fast")


# Per field, values that must be rejected with a message naming the field: wrong types (a string,
# a float for an int, an int for a bool) and out-of-range values (negative thresholds, zero sizes).
BAD_VALUES = {
    "views": [(), [1], "base"],
    "warmup_frames": ["5", 2.5, 0, True, None],
    "num_regions": [0, 1.0],
    "merge_window": [0, "5"],
    "r_min": [-0.1, "0.1", float("nan")],
    "r_max": [1.5, None],
    "attention_std": [-1.0, float("nan"), "1"],
    "edge_threshold": [-0.05, 0.0, "0.05"],
    "edge_relative": [1, "yes"],
    "depth_reduce": ["max", 3],
    "reinit_change": ["relative", 1],
    "min_valid_fraction": [0.0, 1.5],
    "change_valid_fraction": [0.0, -1.0],
    "kmeans_iters": [0, 2.5],
    "static_eps": [-0.01, 0.0],
    "history_len": [1, 2.5],
    "restore_fraction": [-0.1, 1.1],
    "reinit_threshold": [-0.02, 0.0, float("nan")],
    "uniform_ratio": [1.2, "0.4"],
    "merge_rounds": [0, 1.5],
    "aux_motion_high": [-0.3, float("nan")],
    "aux_motion_low": [-0.15, 0.5],  # 0.5 > aux_motion_high = 0.3
    "aux_gripper_change": [-0.5, "0.5"],
    "aux_merge_ratio": [1.5, -0.1],
    "actions": [None, (0, 1, 2)],
    "use_depth_partition": [0, None],
    "use_protection": [1],
    "use_progressive": ["False"],
    "use_restore": [0.0],
    "use_reinit": [1],
    "use_auxiliary": [None],
    "restore_scope": ["regions", 0],
    "robot_filter": [1, "True"],
    "robot_split": [None],
    "robot_patch_fraction": [-0.1, 1.5, "0"],
    "aux_full_when_slow": [0],
    "aux_protect": [1, "False"],
    "aux_reuse": [-1, 1.5, None],
    "rho_floor": [-0.1, 1.5, "0.7", float("nan")],
}


def test_every_field_has_rejected_values():
    assert set(BAD_VALUES) == {f.name for f in dataclasses.fields(dc.DepthCacheConfig)}


@pytest.mark.parametrize(
    ("field", "value"), [(field, value) for field, values in BAD_VALUES.items() for value in values]
)
def test_bad_field_values_raise_naming_the_field(field, value):
    with pytest.raises(ValueError, match=rf"DepthCacheConfig\.{field}: ") as error:
        dc.DepthCacheConfig(**{field: value})
    if field not in ("views", "actions", "aux_motion_low", "depth_reduce", "reinit_change"):
        assert "expected" in str(error.value) and repr(value)[:3] in str(error.value)


def test_canonical_values_keep_configs_equal_and_hashable():
    odd = dc.DepthCacheConfig(warmup_frames=np.int64(3), r_min=0, views=list(pi05_views()))
    plain = dc.DepthCacheConfig(warmup_frames=3, r_min=0.0)
    assert odd == plain and hash(odd) == hash(plain)
    assert type(odd.warmup_frames) is int and type(odd.r_min) is float
    assert odd.replace(warmup_frames=4).warmup_frames == 4
    with pytest.raises(ValueError, match="warmup_frames"):
        plain.replace(warmup_frames=2.5)
    # inf is a valid threshold ("never"): no depth edges, nothing ever re-initializes.
    assert dc.DepthCacheConfig(edge_threshold=float("inf"), reinit_threshold=float("inf"))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"grid": (0, 4)}, r"ViewSpec\('cam'\)\.grid"),
        ({"grid": (4, 4.0)}, r"\.grid"),
        ({"token_dim": 0}, r"\.token_dim"),
        ({"token_dim": "8"}, r"\.token_dim"),
        ({"depth_shape": (16,)}, r"\.depth_shape"),
        ({"role": "wrist"}, r"\.role"),
    ],
)
def test_view_fields_are_checked(kwargs, message):
    base = {
        "name": "cam",
        "role": "primary",
        "grid": (4, 4),
        "token_dim": 8,
        "depth_shape": (16, 16),
    }
    with pytest.raises(ValueError, match=message):
        dc.ViewSpec(**{**base, **kwargs})
    assert dc.ViewSpec("cam", grid=[4, 4], depth_shape=[16, 16]).grid == (4, 4)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"action_dim": 0}, r"action_dim"),
        ({"translation": (0, 1, 9)}, r"translation"),
        ({"translation": ()}, r"translation"),
        ({"gripper": 1}, r"distinct"),
        ({"gripper": 6.0}, r"ActionLayout\.gripper"),
    ],
)
def test_action_layout_fields_are_checked(kwargs, message):
    with pytest.raises(ValueError, match=message):
        dc.ActionLayout(**kwargs)
