"""DepthCache and its baselines behind one interface, selected by name.

    >>> from depthcache_jax import compressors
    >>> compressors.names()  # doctest: +ELLIPSIS
    ['depthcache', 'depthcache_no_aux', ..., 'tome_uniform']
    >>> compressor = compressors.get("pool2x2", retention=0.25)
    >>> state = compressor.init()
    >>> reduced, state = jax.jit(compressor.step)(state, frame)  # doctest: +SKIP

Every compressor takes the core's `Frame` and returns the core's `Reduced`; ``kind`` says which of
its invariants hold (``"merge"``, ``"drop"`` or ``"model"``, see `Compressor`).
"""

from depthcache_jax.compressors.common import DROP, DROPPED, KINDS, MERGE, MODEL, kept_count
from depthcache_jax.compressors.registry import Compressor, get, names, register

__all__ = [
    "DROP",
    "DROPPED",
    "KINDS",
    "MERGE",
    "MODEL",
    "Compressor",
    "get",
    "kept_count",
    "names",
    "register",
]
