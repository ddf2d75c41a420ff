"""Test session setup: CPU, deterministic hypothesis, and the XLA:CPU flag MJX arms need."""

import os

# Must be set before jax is imported anywhere. Deep hinge chains are pathologically slow with the
# XLA:CPU fusion emitters (see shared mjx-notes); the flag costs rendering ~10%.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
_flags = os.environ.get("XLA_FLAGS", "")
if "xla_cpu_use_fusion_emitters" not in _flags:
    os.environ["XLA_FLAGS"] = (_flags + " --xla_cpu_use_fusion_emitters=false").strip()

from hypothesis import HealthCheck, settings  # noqa: E402

settings.register_profile(
    "ci",
    derandomize=True,
    deadline=None,
    max_examples=15,
    print_blob=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
settings.load_profile("ci")
