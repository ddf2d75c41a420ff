"""Test session setup: CPU, deterministic hypothesis, and the XLA:CPU flag MJX arms need."""

import os

# Before any JAX computation: CPU only, and the XLA:CPU flag MJX's hinge chains need where the
# installed jaxlib still has it (see depthcache_jax.xla_flags).
os.environ.setdefault("JAX_PLATFORMS", "cpu")

from depthcache_jax import xla_flags  # noqa: E402

xla_flags.configure()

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
