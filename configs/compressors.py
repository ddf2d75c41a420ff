"""Named compressor configs: DepthCache, its five ablations and the baselines (big_vision style).

Every entry is a registry name of `depthcache_jax.compressors`; ``get_config(arg)`` returns the
`Compressor` with its config bound, so an experiment driver selects one by name::

    python -c "from configs.compressors import get_config; print(get_config('fastv:retention=0.5'))"

``arg`` is ``NAME`` or ``NAME:key=value,key=value`` (values parsed as Python literals); the key
``small`` (``NAME:small=True``) swaps in a two-camera 4×4-patch, width-16 layout so the same name
runs on a CPU in seconds. Baselines compare with DepthCache at a matched retention ρ: pass the ρ
DepthCache reached (e.g. ``tome_uniform:retention=0.68``).

The entries (ρ = share of the N = 512 pi0.5 patch tokens kept; counts use ⌈ρ·N_v⌉ per view):

* ``depthcache`` — the full method (`DepthCacheConfig()` defaults; ρ emerges, paper 0.59–0.68).
* ``depthcache_no_partition`` — one uniform merge ratio (``uniform_ratio``) instead of eq. (1).
* ``depthcache_no_protection`` — no P_att ∪ P_edge: every patch may merge.
* ``depthcache_no_progressive`` — η = 1: the whole target is merged in the first frame.
* ``depthcache_no_reinit`` — eq. (4) never fires; the topology lives until a restore.
* ``depthcache_no_aux`` — the wrist view always passes at full resolution.
* ``identity`` — no compression (ρ = 1), the reference for speed-ups and success.
* ``tome_uniform`` — ToMe bipartite soft matching per frame over each whole view at ratio 1 − ρ;
  no depth, protection or memory (the paper's "transplanted token merging"). ρ = 0.6 default.
* ``random`` — a uniformly random ⌈ρ·N_v⌉ of each view each frame (seeded by ``seed``).
* ``pool2x2`` — 2×2 average pooling of the ⌊(N_v − ⌈ρ·N_v⌉)/3⌋ least-varying blocks per view
  (``block_order="spread"`` for a fixed pattern); ρ = 0.25 is full 2×2 pooling.
* ``fastv`` — FastV inside the LLM: all tokens pass here; the model keeps the top ⌈ρ·N⌉ image
  tokens by attention after layer K = ``prune_layer`` (``config.model_prune()``).

Not registered — VLA-Cache (reuse of static tokens' per-layer K/V from the previous step). Its
mechanism lives inside the language model across control steps: the K/V of the static, low-attention
image tokens at layers [2, 6, 9, 11] must be carried from the previous call's prefix pass into this
one. A pre-LLM compressor only chooses which tokens enter the model, so it cannot express it, and
``models.sample_actions`` rebuilds its prefix K/V cache every call by design (one call = one pure
function of the observation). An honest version needs a model entry point that takes and returns a
per-layer prefix cache plus a reuse mask; registering a token-dropping stand-in under its name would
misreport the method.

Results: none yet (the latency and success drivers will record theirs under experiments/results/).
"""

from __future__ import annotations

import ast

from depthcache_jax import compressors
from depthcache_jax.config import ViewSpec


def small_views() -> tuple[ViewSpec, ...]:
    """pi0.5's two-camera layout at CPU-test size: 4×4 patches of width 16, 16×16 depth each."""
    return (
        ViewSpec("base_0_rgb", "primary", (4, 4), 16, (16, 16)),
        ViewSpec("left_wrist_0_rgb", "auxiliary", (4, 4), 16, (16, 16)),
    )


def parse(arg: str) -> tuple[str, dict]:
    """``"NAME:key=value,..."`` → ``(NAME, {key: literal})``."""
    name, _, rest = arg.partition(":")
    overrides = {}
    for item in filter(None, (part.strip() for part in rest.split(","))):
        key, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"get_config({arg!r}): expected key=value, got {item!r}")
        try:
            overrides[key.strip()] = ast.literal_eval(value.strip())
        except (ValueError, SyntaxError):
            overrides[key.strip()] = value.strip()
    return name.strip(), overrides


def get_config(arg: str = "depthcache") -> compressors.Compressor:
    """The named compressor with ``arg``'s overrides (see the module docstring)."""
    name, overrides = parse(arg)
    if overrides.pop("small", False):
        overrides.setdefault("views", small_views())
    return compressors.get(name, **overrides)


NAMES: tuple[str, ...] = tuple(compressors.names())
