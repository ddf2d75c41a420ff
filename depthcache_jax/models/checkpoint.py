"""openpi-compatible parameter checkpoints (orbax), with a tree check that names the bad key.

Layout, as openpi's ``restore_params`` expects: ``<dir>/params`` is an orbax PyTree checkpoint of
the item ``{"params": <nested dict>}``. A tree saved from an ``nnx.State`` has a trailing ``value``
key on every leaf; it is stripped on load.
"""

from __future__ import annotations

import functools
import math
import pathlib
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from depthcache_jax.models.config import ModelConfig
from depthcache_jax.models.pi05 import init_params


class CheckpointError(ValueError):
    """A checkpoint could not be read, or its tree does not match the model's."""


def flatten_params(params: Mapping) -> dict[str, object]:
    """Nested dict → ``{"PaliGemma/llm/layers/attn/q_einsum/w": leaf, ...}`` in key order."""
    flat = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        flat["/".join(str(getattr(k, "key", getattr(k, "name", k))) for k in path)] = leaf
    return flat


def expected_shapes(config: ModelConfig) -> dict[str, tuple[int, ...]]:
    """``{key path: shape}`` of `init_params` for ``config`` (abstract; nothing is allocated)."""
    abstract = jax.eval_shape(functools.partial(init_params, config), jax.random.key(0))
    return {path: tuple(leaf.shape) for path, leaf in flatten_params(abstract).items()}


def check_params(config: ModelConfig, params: Mapping, name: str = "params") -> None:
    """Raises `CheckpointError` at the first key path (in the model's key order) that is missing,
    has another shape, or is unexpected; the message names the path and both shapes."""
    expected = expected_shapes(config)
    actual = {path: tuple(np.shape(leaf)) for path, leaf in flatten_params(params).items()}
    for path, shape in expected.items():
        if path not in actual:
            raise CheckpointError(
                f"{name}: key path {path} missing (expected shape {shape}) for config "
                f"{config.name!r}"
            )
        if actual[path] != shape:
            raise CheckpointError(
                f"{name}: key path {path}: expected shape {shape}, got {actual[path]} "
                f"(config {config.name!r})"
            )
    extra = [path for path in actual if path not in expected]
    if extra:
        raise CheckpointError(
            f"{name}: unexpected key path {extra[0]} with shape {actual[extra[0]]} "
            f"({len(extra)} unexpected in all) for config {config.name!r}"
        )


def _strip_value(tree: Mapping) -> Mapping:
    """Drops a trailing ``value`` key when every leaf path ends in it (an ``nnx.State`` dump)."""
    flat = flatten_params(tree)
    if not flat or not all(path.split("/")[-1] == "value" for path in flat):
        return tree

    def strip(node):
        if isinstance(node, Mapping):
            if set(node) == {"value"} and not isinstance(node["value"], Mapping):
                return node["value"]
            return {key: strip(child) for key, child in node.items()}
        return node

    return strip(tree)


def _params_dir(path: str | pathlib.Path) -> pathlib.Path:
    path = pathlib.Path(path).expanduser().resolve()
    return path / "params" if (path / "params").is_dir() else path


def check_prompt_state(path: str | pathlib.Path, config: ModelConfig) -> None:
    """Raises `CheckpointError` when the checkpoint's ``policy.json`` (a run of ours; openpi's
    checkpoints have none) records a different ``state_tokens`` (0 when absent) than ``config``:
    the policy would read a prompt it was not trained on."""
    import json

    folder = pathlib.Path(path).expanduser().resolve()
    folder = folder.parent if folder.name == "params" else folder
    info = folder / "policy.json"
    if not info.is_file():
        return
    trained = int(json.loads(info.read_text()).get("state_tokens", 0))
    if trained != config.state_tokens:
        raise CheckpointError(
            f"{folder}: trained with {trained} state tokens in its prompt (policy.json), config "
            f"{config.name!r} has state_tokens={config.state_tokens}"
        )


def load_openpi_params(
    path: str | pathlib.Path,
    config: ModelConfig,
    dtype: jnp.dtype | str | None = None,
    *,
    check_state: bool = True,
) -> dict:
    """Restores an openpi (or `save_params`) checkpoint and checks it against ``config``'s tree.

    Args:
      path: the checkpoint directory holding ``params/`` (e.g. openpi's ``pi05_base``), or the
        ``params`` directory itself.
      config: the model config whose `init_params` tree the checkpoint must match.
      dtype: dtype of every restored leaf. None means the config's compute dtype: bfloat16 for
        pi05 (openpi restores bf16 at inference) and float32 for tiny. Pass ``jnp.float32`` to
        resume training of a full-size model.
      check_state: `check_prompt_state` first (False: a training run that changes the prompt).

    Returns:
      the nested params dict, on the default device.

    Raises:
      CheckpointError: the directory is not a readable orbax checkpoint (names the directory), or
        the tree differs from the model's (names the first differing key path and both shapes),
        or its ``policy.json`` records other state tokens (`check_prompt_state`).
    """
    given = pathlib.Path(path).expanduser()
    if not given.exists():
        raise CheckpointError(f"{given}: the checkpoint path does not exist")
    if check_state:
        check_prompt_state(given, config)
    directory = _params_dir(path)
    if not directory.is_dir():
        raise CheckpointError(f"{directory}: not a directory (expected a checkpoint folder)")
    layout = "expected <dir>/params as written by openpi or save_params"
    if not any(directory.iterdir()):
        raise CheckpointError(
            f"{directory}: the folder is empty, it holds no orbax checkpoint ({layout})"
        )
    dtype = jnp.dtype(config.dtype if dtype is None else dtype)
    checkpointer = ocp.PyTreeCheckpointer()
    try:
        metadata = checkpointer.metadata(directory)
        tree = getattr(metadata, "item_metadata", metadata)
        tree = getattr(tree, "tree", tree)
    except Exception as error:  # orbax raises many types; name the directory
        raise CheckpointError(
            f"{directory}: not a readable orbax checkpoint with a 'params' item ({error})"
        ) from error
    if not isinstance(tree, Mapping) or "params" not in tree:
        found = sorted(child.name for child in directory.iterdir())[:5]
        what = (
            "holds no orbax checkpoint" if not isinstance(tree, Mapping) else "has no 'params' item"
        )
        raise CheckpointError(f"{directory}: {what} ({layout}; found {found})")
    item = {"params": tree["params"]}
    # Check shapes from the metadata first: a mismatch is reported before reading any array.
    check_params(config, _strip_value(item["params"]), name=str(directory))
    sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    restore_args = jax.tree.map(
        lambda _: ocp.ArrayRestoreArgs(sharding=sharding, restore_type=jax.Array, dtype=dtype),
        item,
    )
    try:
        restored = checkpointer.restore(
            directory, args=ocp.args.PyTreeRestore(item=item, restore_args=restore_args)
        )
    except Exception as error:
        raise CheckpointError(f"{directory}: restoring the arrays failed ({error})") from error
    params = _strip_value(restored["params"])
    check_params(config, params, name=str(directory))
    return params


def save_params(path: str | pathlib.Path, params: Mapping, *, overwrite: bool = False) -> None:
    """Writes ``params`` as ``<path>/params`` = orbax ``{"params": params}`` (openpi's layout).

    Leaves keep their dtype. ``overwrite`` replaces an existing ``<path>/params``.
    """
    directory = pathlib.Path(path).expanduser().resolve() / "params"
    if directory.exists() and not overwrite:
        raise CheckpointError(f"{directory}: already exists (pass overwrite=True to replace it)")
    item = {"params": jax.tree.map(jnp.asarray, dict(params))}
    ocp.PyTreeCheckpointer().save(directory, item, force=overwrite)


def count_params(params: Mapping) -> int:
    """Total number of parameters (3,353,433,872 for pi05)."""
    return sum(math.prod(np.shape(leaf)) for leaf in jax.tree.leaves(params))


#: Where the package ships trained policies: ``depthcache_jax/checkpoints/<config name>``.
SHIPPED_DIR = pathlib.Path(__file__).resolve().parents[1] / "checkpoints"


def shipped_checkpoint(
    model_name: str, task: str | None = None, root: str | pathlib.Path | None = None
) -> pathlib.Path | None:
    """The trained checkpoint the package ships for config ``model_name``, or None.

    A shipped checkpoint is ``<root>/<model_name>`` (default `SHIPPED_DIR`) holding openpi's
    ``params/`` and the training run's ``policy.json``; with ``task``, it must also list that
    task among the ones it was trained on. The main job and the server both default to it.
    """
    import json

    folder = pathlib.Path(root or SHIPPED_DIR) / model_name
    info = folder / "policy.json"
    if not ((folder / "params").is_dir() and info.is_file()):
        return None
    if task is not None and task not in json.loads(info.read_text()).get("tasks", []):
        return None
    return folder
