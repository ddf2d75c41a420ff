"""Quantile normalisation of state and actions, as openpi's pi0.5 (``use_quantile_norm``).

``normalize``: ``(x − q01) / (q99 − q01 + 1e−6) · 2 − 1`` maps the 1st..99th percentile to [−1, 1];
``unnormalize`` is its inverse. Both act on the first ``len(q01)`` dims and pass the rest through
(actions are padded to 32 dims; statistics cover the robot's own dims).
"""

from __future__ import annotations

import dataclasses
import json
import pathlib

import jax.numpy as jnp
import numpy as np
from flax import struct


@struct.dataclass
class NormStats:
    """Per-dimension statistics of one quantity (openpi's ``NormStats``).

    Attributes:
      mean: ``[D]``; std: ``[D]``; q01: ``[D]`` 1st percentile; q99: ``[D]`` 99th percentile.
    """

    mean: np.ndarray
    std: np.ndarray
    q01: np.ndarray
    q99: np.ndarray


def _split(x, stats: NormStats):
    dims = min(x.shape[-1], np.shape(stats.q01)[-1])
    return x[..., :dims], x[..., dims:], stats.q01[..., :dims], stats.q99[..., :dims]


def _concat(head, tail):
    xp = np if isinstance(head, np.ndarray) else jnp
    return xp.concatenate([head, tail], axis=-1) if tail.shape[-1] else head


def normalize(x, stats: NormStats):
    """``[..., D']`` → quantile-normalised (first ``len(q01)`` dims; numpy or jax arrays)."""
    head, tail, q01, q99 = _split(x, stats)
    return _concat((head - q01) / (q99 - q01 + 1e-6) * 2.0 - 1.0, tail)


def unnormalize(x, stats: NormStats):
    """Inverse of `normalize`: ``(x + 1) / 2 · (q99 − q01 + 1e−6) + q01`` on the first dims."""
    head, tail, q01, q99 = _split(x, stats)
    return _concat((head + 1.0) / 2.0 * (q99 - q01 + 1e-6) + q01, tail)


def load_norm_stats(path: str | pathlib.Path) -> dict[str, NormStats]:
    """Reads openpi's ``norm_stats.json`` (``{"norm_stats": {"state": {...}, "actions": {...}}}``).

    ``path`` is the file or its directory (``<ckpt>/assets/<asset_id>``). Missing ``mean``/``std``
    default to zeros/ones; quantiles are required.
    """
    path = pathlib.Path(path)
    if path.is_dir():
        path = path / "norm_stats.json"
    data = json.loads(path.read_text())
    data = data.get("norm_stats", data)
    stats = {}
    for name, entry in data.items():
        missing = [key for key in ("q01", "q99") if entry.get(key) is None]
        if missing:
            raise ValueError(
                f"{path}: norm_stats[{name!r}] lacks {missing} (quantile norm needs them)"
            )
        q01 = np.asarray(entry["q01"], np.float32)
        stats[name] = NormStats(
            mean=np.asarray(entry.get("mean", np.zeros_like(q01)), np.float32),
            std=np.asarray(entry.get("std", np.ones_like(q01)), np.float32),
            q01=q01,
            q99=np.asarray(entry["q99"], np.float32),
        )
    return stats


def save_norm_stats(path: str | pathlib.Path, stats: dict[str, NormStats]) -> None:
    """Writes ``stats`` in openpi's ``norm_stats.json`` format (``path`` is the file)."""
    payload = {
        "norm_stats": {
            name: {f.name: np.asarray(getattr(s, f.name)).tolist() for f in dataclasses.fields(s)}
            for name, s in stats.items()
        }
    }
    pathlib.Path(path).write_text(json.dumps(payload, indent=2))


def pad_to_dim(x, dim: int):
    """Zero-pads the last axis to ``dim`` (openpi pads state and actions to the model's 32)."""
    if x.shape[-1] > dim:
        raise ValueError(f"pad_to_dim: last axis {x.shape[-1]} exceeds {dim}")
    xp = np if isinstance(x, np.ndarray) else jnp
    pad = [(0, 0)] * (x.ndim - 1) + [(0, dim - x.shape[-1])]
    return xp.pad(x, pad)
