"""How long a model call takes, as data: the latency model of the closed loop (issue 28).

The simulated world does not wait for the model. A model call that takes ``t`` ms costs
``d = ⌈t / control_ms⌉`` control steps of simulated time (the first control tick at or after the
chunk arrives), during which the world keeps going (`depthcache_jax.rollout`, ``latency_mode``).
The call's time is linear in the image tokens the language model sees::

    t = ms + ms_per_token · tokens,        d = steps + ⌈t / control_ms⌉   (clipped to [0, MAX_DELAY])

so one `Latency` covers the three sources the loop takes ``d`` from:

* a fixed number of control steps: `fixed_steps` (``ms = ms_per_token = 0``);
* a per-compressor latency in ms, e.g. measured by ``experiments/bench_latency.py`` on the device
  in use (`bench_latency_ms` reads its report): `fixed_ms`;
* a tokens → ms model fitted to a ``experiments/bench_model.py`` sweep (`fit_tokens_ms`):
  `linear`, so a compressor that keeps fewer tokens waits fewer steps, call by call.

A `Latency` is a pytree of traced scalars: ``vmap`` or ``scan`` over it, and one compile of the
loop serves every latency. The sim's control rate is `sim.Task.control_dt` (20 Hz by default:
50 ms per control step).

Example:
  >>> lat = fixed_ms(120.0)                                    # doctest: +SKIP
  >>> int(delay_steps(lat, tokens=32, control_dt=0.05))        # ⌈120 / 50⌉          # doctest: +SKIP
  3
  >>> a, b = fit_tokens_ms(json.load(open("bench_model_cpu.json")))                 # doctest: +SKIP
  >>> lat = linear(a + b * text_tokens, b)                    # per image token       # doctest: +SKIP
"""

from __future__ import annotations

import json
import pathlib
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

#: Largest delay in control steps (50 s at 20 Hz): the counter saturates there.
MAX_DELAY = 1000
#: A call time within this fraction of a control step above a multiple of it does not cost one
#: more step (float rounding of ms / control_ms must not turn 100 ms at 50 ms a step into 3).
_TOLERANCE = 1e-4
#: ``bench_latency`` row names that are not compressor registry names.
BENCH_ROW_COMPRESSOR = {"lean": "identity"}


@struct.dataclass
class Latency:
    """One environment's model-call latency (traced scalars; ``vmap`` adds a batch axis).

    Attributes:
      steps: int32, control steps added to every call.
      ms: float32, milliseconds per call.
      ms_per_token: float32, milliseconds per image token the language model sees.
    """

    steps: jax.Array
    ms: jax.Array
    ms_per_token: jax.Array


def _make(steps=0, ms=0.0, ms_per_token=0.0) -> Latency:
    return Latency(
        steps=jnp.asarray(steps, jnp.int32),
        ms=jnp.asarray(ms, jnp.float32),
        ms_per_token=jnp.asarray(ms_per_token, jnp.float32),
    )


def zero() -> Latency:
    """No latency: ``d = 0`` (the frozen-world loop, step for step)."""
    return _make()


def fixed_steps(steps) -> Latency:
    """Every call costs ``steps`` control steps (exact: no ms conversion)."""
    return _make(steps=steps)


def fixed_ms(ms) -> Latency:
    """Every call takes ``ms`` milliseconds (e.g. a compressor's measured policy time)."""
    return _make(ms=ms)


def linear(ms, ms_per_token) -> Latency:
    """A call takes ``ms + ms_per_token · tokens`` milliseconds (`fit_tokens_ms`)."""
    return _make(ms=ms, ms_per_token=ms_per_token)


def call_ms(latency: Latency, tokens) -> jax.Array:
    """float32 milliseconds of a call on ``tokens`` image tokens (the ``steps`` term excluded)."""
    return latency.ms + latency.ms_per_token * jnp.asarray(tokens, jnp.float32)


def delay_steps(latency: Latency, tokens, control_dt: float) -> jax.Array:
    """int32 control steps ``d`` a call on ``tokens`` image tokens costs (module docstring).

    Args:
      latency: the `Latency` (traced).
      tokens: int32 image tokens the language model saw in this call (traced).
      control_dt: seconds per control step (static, `sim.Task.control_dt`).
    """
    control_ms = 1e3 * float(control_dt)
    steps = jnp.ceil(call_ms(latency, tokens) / control_ms - _TOLERANCE).astype(jnp.int32)
    return jnp.clip(latency.steps + jnp.maximum(steps, 0), 0, MAX_DELAY)


def steps_for_ms(ms: float, control_dt: float) -> int:
    """Host-side `delay_steps` of a fixed ``ms``: ``⌈ms / control_ms⌉`` control steps."""
    steps = int(np.ceil(float(ms) / (1e3 * float(control_dt)) - _TOLERANCE))
    return min(max(steps, 0), MAX_DELAY)


def _load(report) -> dict:
    if isinstance(report, Mapping):
        return dict(report)
    return json.loads(pathlib.Path(report).read_text())


def fit_tokens_ms(
    sweep,
    *,
    part: str = "e2e",
    runtime: str = "fast",
    horizon: int = 10,
    value: str = "latency_ms",
    tokens: str = "length",
) -> tuple[float, float]:
    """``(a ms, b ms per token)``: the least-squares line ``ms = a + b · tokens`` through a sweep.

    Args:
      sweep: a ``bench_model`` report (its dict, or the path of its JSON): ``{"rows": [...]}``,
        each row with ``part``, ``runtime``, ``horizon``, ``value`` and ``tokens``.
      part, runtime, horizon: which rows to fit (default: the fast end-to-end call at H = 10).
      value: the row's time to fit (``latency_ms``: what a caller waits; ``device_ms``).
      tokens: the row's token count (``length``: the prefix length L, image plus text tokens).

    Returns:
      ``(a, b)`` in ms and ms per token. A loop whose text prefix has ``text`` tokens waits
      ``linear(a + b · text, b)`` per call on its image tokens.

    Raises:
      ValueError: fewer than two distinct token counts among the matching rows (no line), naming
        the filter.
    """
    rows = [
        row
        for row in _load(sweep).get("rows", [])
        if row.get("part") == part
        and row.get("runtime") == runtime
        and row.get("horizon") == horizon
        and row.get(value) is not None
        and row.get(tokens) is not None
    ]
    counts = np.array([float(row[tokens]) for row in rows])
    times = np.array([float(row[value]) for row in rows])
    if np.unique(counts).size < 2:
        raise ValueError(
            f"fit_tokens_ms: need rows at >= 2 distinct {tokens!r} with part={part!r}, "
            f"runtime={runtime!r}, horizon={horizon}, {value!r}; found {sorted(set(counts))}"
        )
    slope, intercept = np.polyfit(counts, times, 1)
    return float(intercept), float(slope)


def bench_latency_ms(report, value: str = "policy_ms") -> dict[str, float]:
    """Per compressor (registry name), the milliseconds of a call from a ``bench_latency`` report.

    Args:
      report: the report's dict or the path of its JSON (``{"rows": [{"row": name, ...}]}``).
      value: the row's time: ``policy_ms`` (compressor + host read + model: what the robot waits
        for, rendering and physics excluded) or ``model_ms``.

    Returns:
      ``{compressor: ms}``; the ``lean`` row is the ``identity`` compressor, the ``openpi`` row
      (the reference runtime) is kept under its own name.
    """
    out = {}
    for row in _load(report).get("rows", []):
        if row.get(value) is None:
            continue
        out[BENCH_ROW_COMPRESSOR.get(row["row"], row["row"])] = float(row[value])
    return out
