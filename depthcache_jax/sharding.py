"""Data parallelism over devices with JAX's own sharding: one mesh axis, the batch of envs/robots.

Everything that scales out here is independent per environment (a closed-loop episode) or per
robot (a served connection), so one 1-D `jax.sharding.Mesh` over the devices with the batch split
along its ``"batch"`` axis is all it takes: no collectives, no scheduler.

* `make_mesh` builds the mesh over the first ``N`` devices (default all of them); ``N`` larger than
  what JAX sees is an error naming the flag that asked for it.
* `pad_batch` pads the batch to a whole number of chunks per device by repeating row 0 (a real
  env, so the padding runs valid inputs); the caller keeps the first ``size`` rows (`unpad`).
  Padding, never a "batch must divide" error, so any seed count runs on any device count.
* `data_parallel` is ``jit(shard_map(lax.map(vmap(fn))))``: each device runs its own rows as
  ``vmap(fn)`` over chunks of ``chunk`` rows, one chunk after another, with the replicated
  arguments (params, prompt) as a local copy. `shard_map` rather than leaving the partitioning to
  the compiler (``jit`` + `NamedSharding` inputs alone): through the closed loop's scatters, MJX's
  solver loops and ``lax.cond`` the SPMD partitioner inserted all-gathers and all-reduces (3 + 2 in
  the compiled rollout on 4 CPU devices) where none are needed; the per-device program of
  `shard_map` has none.
* `gather` brings a batch-sharded result to the host, across processes too.

Same seeds, same results on any number of devices, bit for bit: a row's result does not depend on
the other rows, but XLA compiles one program per *shape* and rounds differently for different
batch sizes (XLA:CPU, MJX physics of one action chunk: 2e-8 apart between a vmap of 2 and of 4
envs; over an episode such differences can grow). So the batch size of one ``vmap`` is fixed
(``chunk``, `default_chunk`: what each device gets when *all* devices share the batch) and does
not change with the number of devices: one device runs ``N`` times as many chunks. Then 1, 2, 4
or 8 devices run the same per-device program and the scaling measured is the devices' alone.

Multi-host: after ``jax.distributed.initialize()`` ``jax.devices()`` lists every process's devices,
so the same code builds one mesh over all hosts; each process passes the same (host) inputs,
`jax.device_put` keeps its own shards, and `gather` all-gathers the results to every process.

Example:
  >>> mesh = make_mesh(4)                                                     # doctest: +SKIP
  >>> chunk = default_chunk(6)                           # doctest: +SKIP (2 on 4 devices)
  >>> run = data_parallel(functools.partial(rollout.rollout, cfg), mesh,      # doctest: +SKIP
  ...                     in_axes=(None, None, 0), chunk=chunk)
  >>> keys, size = pad_batch(jax.random.split(key, 6), mesh, chunk)  # doctest: +SKIP (8 rows)
  >>> out = run(*replicate((params, text), mesh), shard_batch(keys, mesh))    # doctest: +SKIP
  >>> records = unpad(gather(out[1]), size)                                   # doctest: +SKIP
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

#: The one mesh axis: environments (evaluation) or robots (serving).
BATCH = "batch"


def make_mesh(num_devices: int | None = None, *, flag: str = "--devices") -> Mesh:
    """A 1-D mesh over the first ``num_devices`` of ``jax.devices()`` (default: all of them).

    Args:
      num_devices: how many devices; None for all that JAX sees (all local devices in one
        process; every host's after ``jax.distributed.initialize``).
      flag: the option that asked, named in the error.

    Raises:
      ValueError: ``num_devices`` < 1 or more than JAX sees (the message names ``flag`` and how to
        get more CPU devices), or a subset of the devices in a multi-process run.
    """
    devices = jax.devices()
    count = len(devices) if num_devices is None else int(num_devices)
    if not 1 <= count <= len(devices):
        platform = devices[0].platform
        hint = (
            " (on a CPU, XLA_FLAGS=--xla_force_host_platform_device_count=N before JAX starts "
            "gives N devices)"
            if platform == "cpu"
            else ""
        )
        raise ValueError(
            f"{flag} {count}: need 1 <= {flag} <= {len(devices)}, the {platform} devices JAX "
            f"sees{hint}"
        )
    if jax.process_count() > 1 and count != len(devices):
        raise ValueError(
            f"{flag} {count}: a multi-process run uses all {len(devices)} devices of its "
            f"{jax.process_count()} processes; leave {flag} out"
        )
    return Mesh(np.asarray(devices[:count]), (BATCH,))


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading axis split over the mesh (rows ``[d·b, (d+1)·b)`` on device ``d``)."""
    return NamedSharding(mesh, PartitionSpec(BATCH))


def replicated(mesh: Mesh) -> NamedSharding:
    """A full copy on every device of the mesh."""
    return NamedSharding(mesh, PartitionSpec())


def default_chunk(size: int) -> int:
    """Rows per ``vmap`` for a batch of ``size``: ``⌈size / jax.device_count()⌉``, what one device
    gets when every device shares the batch; the same whatever mesh it then runs on."""
    if size < 1:
        raise ValueError(f"default_chunk: need a batch of at least 1, got {size}")
    return -(-size // jax.device_count())


def padded_size(size: int, mesh: Mesh, chunk: int | None = None) -> int:
    """Rows after `pad_batch`: the next multiple of ``mesh.size · chunk`` (of ``mesh.size`` for
    ``chunk=None``)."""
    if size < 1:
        raise ValueError(f"padded_size: need a batch of at least 1, got {size}")
    step = mesh.size * (1 if chunk is None else chunk)
    return -(-size // step) * step


def pad_batch(tree: Any, mesh: Mesh, chunk: int | None = None) -> tuple[Any, int]:
    """Pads every leaf's leading axis to `padded_size` by repeating row 0.

    Returns:
      ``(padded tree, size)``: rows ``>= size`` are padding (masked: drop them with `unpad`).
      Repeating a real row keeps the padding's inputs valid (a fresh scene, a real key), so it
      cannot raise or produce NaNs that a caller might trip over.
    """
    sizes = {leaf.shape[0] for leaf in jax.tree.leaves(tree)}
    if len(sizes) != 1:
        raise ValueError(f"pad_batch: leaves disagree on the batch size: {sorted(sizes)}")
    (size,) = sizes
    total = padded_size(size, mesh, chunk)

    def pad(leaf):
        if total == size:
            return leaf
        fill = jnp.repeat(leaf[:1], total - size, axis=0)
        return jnp.concatenate([jnp.asarray(leaf), fill], axis=0)

    return jax.tree.map(pad, tree), size


def unpad(tree: Any, size: int) -> Any:
    """The first ``size`` rows of every leaf (drops `pad_batch`'s padding)."""
    return jax.tree.map(lambda leaf: leaf[:size], tree)


def shard_batch(tree: Any, mesh: Mesh) -> Any:
    """`jax.device_put` with the leading axis split over ``mesh`` (its length must divide)."""
    for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
        if leaf.shape[0] % mesh.size:
            raise ValueError(
                f"shard_batch: {jax.tree_util.keystr(path)} has {leaf.shape[0]} rows, not a "
                f"multiple of the {mesh.size} devices (pad_batch first)"
            )
    return jax.device_put(tree, batch_sharding(mesh))


def replicate(tree: Any, mesh: Mesh) -> Any:
    """`jax.device_put` of a full copy onto every device of ``mesh`` (params, prompts)."""
    return jax.device_put(tree, replicated(mesh))


def data_parallel(
    fn: Callable, mesh: Mesh, in_axes: Sequence[int | None], chunk: int | None = None
) -> Callable:
    """``jit(shard_map(lax.map(vmap(fn, in_axes))))``: ``fn`` over rows, rows split over ``mesh``.

    Args:
      fn: a pure function of one row (static arguments bound, e.g. with `functools.partial`).
      mesh: a `make_mesh` mesh.
      in_axes: per positional argument, 0 (batched along the leading axis, split over the mesh)
        or None (the same for every row, replicated).
      chunk: rows per ``vmap``: each device runs its rows as ``lax.map`` over chunks of
        ``vmap(fn)``, one chunk after another. None: one ``vmap`` over all of a device's rows.
        A fixed ``chunk`` makes the per-device program the same whatever the number of devices
        (see the module docstring), and bounds the memory of one device.

    Returns:
      The jitted function. Pass its batched arguments placed with `shard_batch` (or as host
      arrays), with a leading axis that ``mesh.size · chunk`` divides (`pad_batch`), and the
      others with `replicate`; outputs have the same leading axis, batch-sharded. It compiles once
      per input shape; ``.lower(...).compile()`` works as for any ``jax.jit``.
    """
    in_axes = tuple(in_axes)
    if any(axis not in (0, None) for axis in in_axes):
        raise ValueError(f"data_parallel: in_axes must be 0 or None, got {in_axes}")
    if chunk is not None and chunk < 1:
        raise ValueError(f"data_parallel: chunk must be >= 1, got {chunk}")
    specs = tuple(PartitionSpec(BATCH) if axis == 0 else PartitionSpec() for axis in in_axes)
    vmapped = jax.vmap(fn, in_axes=in_axes)

    def per_device(*args):
        if chunk is None:
            return vmapped(*args)
        rows = {
            a.shape[0] for x, axis in zip(args, in_axes) if axis == 0 for a in jax.tree.leaves(x)
        }
        (size,) = rows
        if size % chunk:
            raise ValueError(
                f"data_parallel: {size} rows per device, not a multiple of chunk {chunk}"
            )
        split = lambda a: a.reshape(size // chunk, chunk, *a.shape[1:])
        batched = [jax.tree.map(split, x) if axis == 0 else None for x, axis in zip(args, in_axes)]

        def one(chunk_args):
            full = [c if axis == 0 else x for c, x, axis in zip(chunk_args, args, in_axes)]
            return vmapped(*full)

        # Always a loop, also for one chunk: the same program for 1 device as for N.
        out = jax.lax.map(one, batched)
        return jax.tree.map(lambda a: a.reshape(size, *a.shape[2:]), out)

    mapped = jax.shard_map(
        per_device,
        mesh=mesh,
        in_specs=specs,
        out_specs=PartitionSpec(BATCH),
        # Rows are independent, so nothing crosses devices and there is nothing for the varying-
        # axis check to protect; and MJX's solver has ``lax.cond``s whose branches differ only in
        # that annotation (one returns a per-row flag, the other a constant), which it rejects.
        check_vma=False,
    )
    shardings = tuple(NamedSharding(mesh, spec) for spec in specs)
    return jax.jit(mapped, in_shardings=shardings, out_shardings=batch_sharding(mesh))


def gather(tree: Any) -> Any:
    """A (batch-sharded) result as host NumPy arrays, the whole batch on every process.

    Typed PRNG keys come back as their ``key_data``.
    """

    def one(leaf):
        if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            leaf = jax.random.key_data(leaf)
        if isinstance(leaf, jax.Array) and not leaf.is_fully_addressable:
            from jax.experimental import multihost_utils

            return np.asarray(multihost_utils.process_allgather(leaf, tiled=True))
        return np.asarray(jax.device_get(leaf))

    return jax.tree.map(one, tree)
