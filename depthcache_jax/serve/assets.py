"""What a served policy loads besides its weights: the tokenizer and the checkpoint's norm stats."""

from __future__ import annotations

import os
import pathlib

from depthcache_jax import models
from depthcache_jax.models.normalize import NormStats
from depthcache_jax.serve.specs import PolicySpec


def _openpi_cache() -> pathlib.Path:
    return pathlib.Path(os.environ.get("OPENPI_DATA_HOME", "~/.cache/openpi")).expanduser()


def make_tokenizer(spec: PolicySpec, path: str | os.PathLike | None = None):
    """The spec's tokenizer, padded to the model's ``max_token_len``."""
    max_len = spec.model.max_token_len
    if spec.tokenizer == "builtin":
        if path is not None:
            raise ValueError(f"config {spec.name!r} uses the built-in tokenizer; drop --tokenizer")
        return models.BuiltinTokenizer(max_len)
    path = pathlib.Path(path) if path else _openpi_cache() / "big_vision/paligemma_tokenizer.model"
    if not path.is_file():
        raise FileNotFoundError(
            f"--tokenizer: PaliGemma's SentencePiece model not found at {path} (openpi downloads "
            "gs://big_vision/paligemma_tokenizer.model there); pass its path"
        )
    return models.SentencePieceTokenizer(str(path), max_len)


def resolve_norm_stats(
    checkpoint: str | os.PathLike | None,
    asset_id: str | None = None,
    path: str | os.PathLike | None = None,
) -> dict[str, NormStats] | None:
    """The norm stats to serve with (see `ServedPolicy.from_checkpoint`); None for ``"none"`` or
    a random-weights policy without an explicit file."""
    if path is not None:
        if str(path).lower() == "none":
            return None
        return models.load_norm_stats(path)
    if checkpoint is None:
        return None
    assets = pathlib.Path(checkpoint).expanduser() / "assets"
    if asset_id is None:
        # Asset ids may hold a slash (openpi's pi05_libero: physical-intelligence/libero).
        found = sorted(p.parent for p in assets.rglob("norm_stats.json")) if assets.is_dir() else []
        if len(found) != 1:
            listed = [str(p.relative_to(assets)) for p in found]
            raise FileNotFoundError(
                f"{assets}: need exactly one assets/<asset_id>/norm_stats.json (found "
                f"{listed or 'none'}); pass --asset-id, --norm-stats PATH, or --norm-stats none "
                "for a policy trained on raw actions"
            )
        asset_id = str(found[0].relative_to(assets))
    file = assets / asset_id / "norm_stats.json"
    if not file.is_file():
        raise FileNotFoundError(f"{file}: no norm stats (pass --norm-stats PATH or none)")
    return models.load_norm_stats(file)
