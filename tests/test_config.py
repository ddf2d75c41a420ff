"""config.py: defaults, hashability, derived sizes, validation errors that name the field."""

import jax
import pytest

import depthcache_jax as dc
from depthcache_jax.config import ABLATIONS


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
    assert dc.DepthCacheConfig().aux_rounds == 2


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
