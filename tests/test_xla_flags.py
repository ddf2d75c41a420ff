"""xla_flags: the CPU flag is added only for jaxlib versions that still know it."""

import pytest

from depthcache_jax import xla_flags


@pytest.mark.parametrize(
    ("version", "supported"), [("0.10.2", True), ("0.11.2", False), ("0.12.0.1", False)]
)
def test_flag_only_for_old_jaxlib(monkeypatch, version, supported):
    monkeypatch.setattr(xla_flags.importlib.metadata, "version", lambda name: version)
    monkeypatch.setenv("XLA_FLAGS", "--xla_dump_to=/tmp/x")
    xla_flags.configure()
    flags = xla_flags.os.environ["XLA_FLAGS"]
    assert (xla_flags.FLAG in flags) == supported
    assert "--xla_dump_to=/tmp/x" in flags, "existing flags are kept"
