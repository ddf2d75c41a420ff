"""`depthcache_jax.mappings`: the mapping count against /proc read another way, and the release."""

import jax
import jax.numpy as jnp
import pytest

from depthcache_jax import mappings


def _proc_lines() -> int:
    with open("/proc/self/maps", "rb") as maps:
        return len(maps.readlines())


@pytest.mark.skipif(mappings.count() is None, reason="no /proc (not Linux)")
def test_count_is_the_lines_of_proc_maps_and_the_kernel_cap():
    seen, cap = mappings.count()
    with open("/proc/sys/vm/max_map_count") as limit:
        assert cap == int(limit.read())
    assert abs(seen - _proc_lines()) <= 8  # reading maps may itself map a page or two


def test_release_clears_jits_only_past_the_share(monkeypatch):
    f = jax.jit(lambda x: x + 1)
    f(jnp.ones(3))
    assert f._cache_size() == 1
    monkeypatch.setattr(mappings, "count", lambda: (100, 1000))
    assert not mappings.release_if_near_limit(0.5)  # 100 of 1000: under half, nothing cleared
    assert f._cache_size() == 1
    assert mappings.release_if_near_limit(0.05)  # past 5 %: cleared
    assert f._cache_size() == 0
    assert float(f(jnp.ones(3))[0]) == 2.0  # and it still works, compiling again


def test_release_without_proc_does_nothing(monkeypatch):
    monkeypatch.setattr(mappings, "LIMIT", "/nonexistent/max_map_count")
    assert mappings.count() is None
    assert not mappings.release_if_near_limit(0.0)
