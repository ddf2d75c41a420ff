"""Named sim configs: keyword arguments for `depthcache_jax.sim.make` (big_vision style).

    from configs.sim import get_config
    task = depthcache_jax.sim.make("sort", **get_config("ci"))

* ``default`` — 224² images for both cameras (the pi0.5 / LIBERO resolution), clean depth.
* ``sensor`` — 224² with the RGB-D sensor model (holes beyond 3 m and at depth edges, 1 mm
  quantisation, 2 mm noise at 1 m growing with depth²).
* ``small`` — 64² images: closed-loop CPU runs.
* ``ci`` — 16² images: CPU tests.

Expert success (64–128 seeds per task, CPU, no rendering) and speeds are recorded by
``experiments/eval_experts.py`` and ``experiments/bench_sim.py`` under experiments/results/.
"""

from depthcache_jax.sim import SensorModel

_CONFIGS = {
    "default": {"resolution": 224},
    "sensor": {"resolution": 224, "sensor": SensorModel()},
    "small": {"resolution": 64},
    "ci": {"resolution": 16},
}


def get_config(arg: str = "default") -> dict:
    """``make`` keyword arguments of the named config (see the module docstring)."""
    if arg not in _CONFIGS:
        raise ValueError(f"configs.sim: unknown config {arg!r}; expected one of {sorted(_CONFIGS)}")
    return dict(_CONFIGS[arg])
