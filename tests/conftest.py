"""Test session setup: CPU, hypothesis profiles (``HYPOTHESIS_PROFILE``: ``ci`` by default, fixed
examples; ``random`` for local search), the XLA:CPU flag MJX arms need, and XLA's optimisation
level.

Most of the suite's time is XLA compiling small programs, so tests compile with XLA:CPU's backend
optimisations off (`FAST_COMPILE`, about half the suite's time on 2 cores). Every comparison of two
of our paths compiles both alike, and every reference is NumPy or a formula with its tolerance, so a
test says the same at either level. A test whose claim holds only for the optimised program (bit
equality of two programs that XLA's optimiser makes equal) is marked ``full_optimisation``: it then
runs in a process of its own at the default level (tests/test_full_optimisation.py).
``DEPTHCACHE_TEST_XLA=full`` runs the whole suite at the default level."""

import os
import sys

# Before any JAX computation: CPU only, and the XLA:CPU flag MJX's hinge chains need where the
# installed jaxlib still has it (see depthcache_jax.xla_flags).
os.environ.setdefault("JAX_PLATFORMS", "cpu")
FAST_COMPILE = ("--xla_backend_optimization_level=0", "--xla_llvm_disable_expensive_passes=true")
FULL_OPTIMISATION = os.environ.get("DEPTHCACHE_TEST_XLA") == "full"
_flags = [flag for flag in os.environ.get("XLA_FLAGS", "").split() if flag not in FAST_COMPILE]
os.environ["XLA_FLAGS"] = " ".join(_flags + ([] if FULL_OPTIMISATION else list(FAST_COMPILE)))

from depthcache_jax import xla_flags  # noqa: E402

xla_flags.configure()

import pytest  # noqa: E402
from hypothesis import HealthCheck, settings  # noqa: E402

from depthcache_jax import mappings  # noqa: E402

_COMMON = dict(
    deadline=None,
    print_blob=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
# CI: the same 15 examples per property on every run, so a red CI is a change, never luck.
settings.register_profile("ci", derandomize=True, max_examples=15, **_COMMON)
# Local search (README, "Development"): fresh random examples each run, more of them; a failure is
# saved in .hypothesis/ and replayed first on the next run.
settings.register_profile("random", derandomize=False, max_examples=200, **_COMMON)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


@pytest.fixture(autouse=True, scope="module")
def _release_executables_near_the_mapping_limit():
    """A test worker compiles a few hundred programs, near the kernel's cap on mappings
    (`depthcache_jax.mappings`): past half of it, JAX's caches are cleared after the module. Not
    after each test: a module's tests may check that what its fixtures compiled is not compiled
    again (tests/test_serve_e2e.py)."""
    yield
    if mappings.release_if_near_limit(0.5):
        # A warmed policy cached across modules would now compile again on its first call.
        helpers = sys.modules.get("serve_helpers")
        if helpers is not None:
            helpers.tiny_policy.cache_clear()


def pytest_collection_modifyitems(config, items):
    """At `FAST_COMPILE`, a ``full_optimisation`` test is skipped here and run at the default level
    by tests/test_full_optimisation.py, in a process of its own."""
    if FULL_OPTIMISATION:
        return
    skip = pytest.mark.skip(reason="runs at full optimisation in tests/test_full_optimisation.py")
    for item in items:
        if item.get_closest_marker("full_optimisation"):
            item.add_marker(skip)
