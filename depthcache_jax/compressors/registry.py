"""One interface for every compressor, and a registry of named configs the drivers select by name.

A `Compressor` binds a static config to a module's pure pair ``init(config) -> state`` and
``step(config, state, frame) -> (Reduced, state)``. It is a frozen, hashable dataclass, so both
``jax.jit(compressor.step)`` and ``jax.jit(step_fn, static_argnums=0)(config, ...)`` work and cache.

    >>> from depthcache_jax import compressors
    >>> compressor = compressors.get("tome_uniform", retention=0.5)
    >>> state = compressor.init()
    >>> reduced, state = jax.jit(compressor.step)(state, frame)  # doctest: +SKIP
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax

from depthcache_jax import cache
from depthcache_jax.compressors import fastv, identity, pool, random_drop, tome_uniform
from depthcache_jax.compressors.common import DROP, KINDS, MERGE, MODEL
from depthcache_jax.config import ABLATIONS, PRESETS, DepthCacheConfig, ablation, preset
from depthcache_jax.types import Frame, Reduced


@dataclasses.dataclass(frozen=True)
class Compressor:
    """A compressor with its config bound.

    Attributes:
      name: the registry name (``"depthcache"``, ``"fastv"``, ...).
      config: the static, hashable config (a frozen dataclass with at least ``views``).
      kind: which `Reduced` invariants hold: ``"merge"`` (every patch is represented; valid sizes
        of a view sum to its patch count), ``"drop"`` (dropped patches have assignment -1 and no
        token), ``"model"`` (the identity here; the model reduces inside the LLM, e.g. FastV).
      init_fn: the module's ``init(config) -> state``.
      step_fn: the module's ``step(config, state, frame) -> (Reduced, state)``.
      randomized: whether ``init_fn`` takes a ``key`` (random drop); see `init`.
    """

    name: str
    config: Any
    kind: str
    init_fn: Callable[[Any], Any]
    step_fn: Callable[[Any, Any, Frame], tuple[Reduced, Any]]
    randomized: bool = False

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(
                f"Compressor {self.name!r}: kind must be one of {KINDS}, got {self.kind!r}"
            )

    def init(self, key: jax.Array | None = None) -> Any:
        """The state before the first frame.

        Args:
          key: optional PRNG key (raw ``uint32[2]`` or typed) for a randomized compressor; a rollout
            that resets per episode or ``vmap``s over robots should pass its per-episode key, or
            every episode and robot replays the same random draws (the config's seed). Deterministic
            compressors ignore it.
        """
        if key is not None and self.randomized:
            return self.init_fn(self.config, key=key)
        return self.init_fn(self.config)

    def step(self, state: Any, frame: Frame) -> tuple[Reduced, Any]:
        """One frame: ``(Reduced, next state)``. Pure; jit it as ``jax.jit(compressor.step)``."""
        return self.step_fn(self.config, state, frame)

    @property
    def views(self):
        """The camera layout the compressor expects (``config.views``)."""
        return self.config.views

    def model_prune(self, num_image_tokens: int | None = None):
        """The model's static prune hook for a ``"model"``-kind compressor (FastV), else None.

        Lets a rollout treat every compressor alike::

            actions, attention, *_ = sample_actions(..., prune=compressor.model_prune(t_img))
        """
        if self.kind != MODEL:
            return None
        return self.config.model_prune(num_image_tokens)

    def replace(self, **overrides) -> Compressor:
        """The same compressor with config fields changed (``dataclasses.replace`` on the config)."""
        if not overrides:
            return self
        known = {f.name for f in dataclasses.fields(self.config)}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise TypeError(
                f"compressor {self.name!r}: unknown config field(s) {unknown}; "
                f"{type(self.config).__name__} has {sorted(known)}"
            )
        return dataclasses.replace(self, config=dataclasses.replace(self.config, **overrides))


_REGISTRY: dict[str, Callable[[], Compressor]] = {}


def register(name: str, factory: Callable[[], Compressor], *, overwrite: bool = False) -> None:
    """Registers ``factory`` (no arguments → a `Compressor` with its default config) as ``name``."""
    if not overwrite and name in _REGISTRY:
        raise KeyError(f"compressor {name!r} is already registered (pass overwrite=True)")
    _REGISTRY[name] = factory


def names() -> list[str]:
    """The registered compressor names, sorted."""
    return sorted(_REGISTRY)


def get(name: str, **overrides) -> Compressor:
    """The compressor ``name`` with ``overrides`` applied to its default config.

    >>> get("random", retention=0.5, seed=3).config.seed
    3
    """
    if name not in _REGISTRY:
        raise KeyError(f"unknown compressor {name!r}; registered: {names()}")
    compressor = _REGISTRY[name]()
    if compressor.name != name:
        compressor = dataclasses.replace(compressor, name=name)
    return compressor.replace(**overrides)


# ---- built-ins --------------------------------------------------------------------------------------


def _depthcache(config: DepthCacheConfig, name: str) -> Callable[[], Compressor]:
    return lambda: Compressor(name, config, MERGE, cache.init, cache.step)


register("depthcache", _depthcache(DepthCacheConfig(), "depthcache"))
for _ablation in ABLATIONS:
    register(
        f"depthcache_{_ablation}",
        _depthcache(ablation(_ablation), f"depthcache_{_ablation}"),
    )
for _preset in PRESETS:
    register(f"depthcache_{_preset}", _depthcache(preset(_preset), f"depthcache_{_preset}"))

register(
    "identity",
    lambda: Compressor("identity", identity.IdentityConfig(), MERGE, identity.init, identity.step),
)
register(
    "tome_uniform",
    lambda: Compressor(
        "tome_uniform",
        tome_uniform.ToMeUniformConfig(),
        MERGE,
        tome_uniform.init,
        tome_uniform.step,
    ),
)
register(
    "random",
    lambda: Compressor(
        "random",
        random_drop.RandomDropConfig(),
        DROP,
        random_drop.init,
        random_drop.step,
        randomized=True,
    ),
)
register(
    "pool2x2",
    lambda: Compressor("pool2x2", pool.PoolConfig(), MERGE, pool.init, pool.step),
)
register(
    "fastv",
    lambda: Compressor("fastv", fastv.FastVConfig(), MODEL, fastv.init, fastv.step),
)
