"""``--set FIELD=VALUE`` parsing (both CLIs)."""

import pytest

from depthcache_jax.overrides import parse_overrides


def test_values_are_python_literals_else_strings():
    parsed = parse_overrides(["edge_threshold=0.3", " warmup = 5", "mode=fast", "views=(1, 2)"])
    assert parsed == {"edge_threshold": 0.3, "warmup": 5, "mode": "fast", "views": (1, 2)}


@pytest.mark.parametrize("item", ["edge_threshold", "=0.3"])
def test_a_missing_field_or_sign_names_the_item(item):
    with pytest.raises(SystemExit, match=repr(item)):
        parse_overrides([item])
