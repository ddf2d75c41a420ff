"""openpi's pi0.5 (``Pi0Config(pi05=True)``): SigLIP So400m/14 + Gemma-2B + Gemma-300M, 3.35B params.

Used to load real openpi checkpoints and for GPU latency runs; on CPU build it only abstractly::

    from configs import pi05
    config = pi05.get_config()                 # horizon 50; get_config("libero") → horizon 10
    params = depthcache_jax.models.load_openpi_params("<openpi ckpt>/pi05_base", config)

    # abstract (tests): jax.eval_shape(functools.partial(init_params, config), key)

GPU latency: ``python experiments/bench_model.py`` (results in experiments/results/).
"""

from depthcache_jax.models.config import ModelConfig, pi05_config

_HORIZONS = {"": 50, "base": 50, "libero": 10, "droid": 15}


def get_config(arg: str = "") -> ModelConfig:
    """The pi0.5 model config; ``arg`` picks the action horizon: "" / "base" 50, "libero" 10,
    "droid" 15 (openpi's pi05_base / pi05_libero / pi05_droid)."""
    if arg not in _HORIZONS:
        raise KeyError(f"configs.pi05: unknown variant {arg!r}; known: {sorted(_HORIZONS)}")
    return pi05_config(action_horizon=_HORIZONS[arg])
