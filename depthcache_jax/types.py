"""The compressor's data: its per-step input `Frame`, its output `Reduced` and its carried `CacheState`.

All three are registered pytree dataclasses (``flax.struct``): every field is a traced array leaf, so
they pass through ``jit``, ``vmap`` and ``lax.scan`` unchanged. Per convention, none of them
validates in ``__init__`` (``vmap``/``eval_shape`` build them with placeholder leaves); shapes are
checked at trace time by `check_frame` / `check_state`.

Shapes below use: V views, N_v patches of view v, N = N_total = Σ N_v, D token width, P patches of
the primary view, S = K + 1 region slots, L depth-history length, H_a action horizon, A action dim.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from depthcache_jax.config import DepthCacheConfig

# Phases of the primary view's cycle.
WARMUP = 0
MERGING = 1

# Modes of the auxiliary two-state machine (Sec. III-C).
AUX_FULL = 0
AUX_MERGE = 1

# Region label of protected patches (never merged).
PROTECTED = -1


@struct.dataclass
class Frame:
    """One control step's input to a compressor.

    Attributes:
      tokens: tuple, one ``[N_v, D]`` float array per view in camera order. A token with a NaN or
        inf entry is allowed: every compressor replaces it, never merges it and counts it
        (`Reduced.num_nonfinite`; see `depthcache_jax.sanitize`).
      depth: tuple, one ``[H, W]`` metric depth map per view (metres, z-depth) at pixel resolution, or
        ``None`` for an auxiliary view without depth. Invalid pixels (0, negative, NaN, inf) are
        allowed and treated as holes.
      attention: ``[N]`` the previous model call's text→image attention per image token (valid text
        queries, head-averaged); zeros when there is none (first frame).
      actions: ``[H_a, A]`` the previous model call's predicted action chunk; zeros at the start.
      carrying: bool scalar, whether the gripper holds an object (gates re-initialization).
      robot: optional robot self-filter mask of the primary view: ``[H, W]`` bool per depth pixel
        or ``[P]`` bool per patch, True where the camera sees the robot's own body (a simulator's
        geom ids; on a real robot its model projected at the measured joints, as MoveIt's mesh
        filter and ROS's ``robot_self_filter`` do). ``None`` (the default) is the paper's literal
        behaviour: every depth change is a change of the scene. DepthCache's use of it is
        ``DepthCacheConfig.robot_filter`` / ``robot_split`` (docs/paper-gaps.md); the baselines
        ignore it.
    """

    tokens: tuple[jax.Array, ...]
    depth: tuple[jax.Array | None, ...]
    attention: jax.Array
    actions: jax.Array
    carrying: jax.Array
    robot: jax.Array | None = None


@struct.dataclass
class Reduced:
    """A compressor's fixed-capacity output over all views, in camera order.

    Slot ``i`` belongs to patch ``i`` of the concatenated views: it is valid when patch ``i`` is the
    representative of an output token, and then holds the size-weighted mean of the current frame's
    patch tokens that token stands for.

    Attributes:
      tokens: ``[N, D]`` output tokens (zeros in invalid slots); dtype of the input tokens.
      mask: ``[N]`` bool, valid output tokens.
      positions: ``[N]`` int32, original raster index (within the concatenated views) of each token's
        representative patch (for slot-indexed outputs simply ``arange(N)``).
      sizes: ``[N]`` int32, how many patches each valid token stands for (0 in invalid slots). For
        merging compressors (DepthCache, ToMe, pooling) the valid sizes of a view sum to its patch
        count; a dropping compressor (random drop) leaves dropped patches unrepresented.
      num_tokens: int32 scalar, ``mask.sum()``.
      assignment: ``[N]`` int32, for each input patch the slot of the output token it belongs to
        (the merge topology, for visualisation and checks); -1 for a patch a dropping compressor
        removed.
      num_nonfinite: int32 scalar, input tokens of this frame with a NaN or inf entry. Each was
        replaced by the mean of its view's finite tokens and is its own output token (never merged;
        see `depthcache_jax.sanitize`).
    """

    tokens: jax.Array
    mask: jax.Array
    positions: jax.Array
    sizes: jax.Array
    num_tokens: jax.Array
    assignment: jax.Array
    num_nonfinite: jax.Array


@struct.dataclass
class CacheState:
    """DepthCache's carried state (one robot; ``vmap`` adds a leading batch axis to every leaf).

    Primary view (P patches, S = K + 1 region slots; slot K holds patches of unknown depth):

    Attributes:
      phase: int32 scalar, ``WARMUP`` (0) or ``MERGING`` (1).
      frame: int32 scalar, frames seen since `init` (saturating).
      warmup_count: int32 scalar, warmup frames accumulated so far in the current cycle.
      attention_sum: ``[P]`` float32, text→image attention summed over the warmup frames.
      protected: ``[P]`` bool, P = P_att ∪ P_edge, fixed until the next re-initialization.
      attention_protected: ``[P]`` bool, P_att alone (eq. (4) averages over it).
      region: ``[P]`` int32, region slot of each patch in ``[0, K]``; ``PROTECTED`` (-1) if protected.
      region_depth: ``[S]`` float32, mean depth of each region (K-Means centroid; 0 for slot K).
      region_ratio: ``[S]`` float32, merge ratio r_k, eq. (1).
      region_target: ``[S]`` int32, m_k = ⌊r_k·|R_k|⌋ merges at convergence.
      region_progress: ``[S]`` int32, frames since the region's t0 (saturates at W); eq. (2).
      region_merged: ``[S]`` int32, merges applied so far in the current topology.
      restored: ``[S]`` bool, region held at full resolution by eq. (3) until it is static again.
      assignment: ``[P]`` int32, the merge topology: for each patch the (view-local) index of its
        output token's representative patch; ``arange(P)`` is the identity.
      depth_history: ``[L, P]`` float32 ring buffer of patch depths (0 where unknown).
      history_valid: ``[L, P]`` bool, which history entries hold a known depth.
      history_head: int32 scalar, next ring-buffer row to write.
      init_depth: ``[P]`` float32, patch depth at t_init (eq. (4) reference).
      init_valid: ``[P]`` bool, where ``init_depth`` is known.
      aux_mode: int32 scalar, ``AUX_FULL`` (0) or ``AUX_MERGE`` (1), shared by all auxiliary views
        (they are driven by the same action chunk).
      aux_gripper: float32 scalar, the gripper command in force (the first command of the last
        chunk seen); 0 (neutral, what an all-zero start-of-episode chunk carries) before any.
      aux_assignment: ``[N_aux]`` int32, the auxiliary views' topology on the last frame, view by
        view (view-local representatives; the identity in Full-View). The next frame's attention
        arrives in its slots; ``aux_protect`` spreads it back over the patches. Empty (``[0]``)
        unless ``aux_protect`` is on.
      aux_age: int32 scalar, how many Merge frames in a row have reused the carried wrist topology
        (`aux_reuse`; empty (``[0]``) when it is off).
      token_credit: float32 scalar, Σ (kept − ``rho_floor`` · N) over the calls since `init`: how
        far the episode's kept tokens run above the floor (`auxiliary.aux_allowance`). Empty
        (``[0]``) unless ``rho_floor`` is set.
      reinit_count: int32 scalar, re-initializations so far (saturating; diagnostics).
      reinit_score: float32 scalar, eq. (4)'s left side on the last merging frame (0 in warmup and
        with ``use_reinit`` off; diagnostics, `depthcache_jax.diagnostics`).
      restore_count: int32 scalar, region restores so far (saturating; diagnostics).
      nonfinite_count: int32 scalar, non-finite input tokens seen so far, all views (saturating;
        diagnostics; see `depthcache_jax.sanitize`).
    """

    phase: jax.Array
    frame: jax.Array
    warmup_count: jax.Array
    attention_sum: jax.Array
    protected: jax.Array
    attention_protected: jax.Array
    region: jax.Array
    region_depth: jax.Array
    region_ratio: jax.Array
    region_target: jax.Array
    region_progress: jax.Array
    region_merged: jax.Array
    restored: jax.Array
    assignment: jax.Array
    depth_history: jax.Array
    history_valid: jax.Array
    history_head: jax.Array
    init_depth: jax.Array
    init_valid: jax.Array
    aux_mode: jax.Array
    aux_gripper: jax.Array
    aux_assignment: jax.Array
    aux_age: jax.Array
    token_credit: jax.Array
    reinit_count: jax.Array
    reinit_score: jax.Array
    restore_count: jax.Array
    nonfinite_count: jax.Array


# ---- trace-time validation -------------------------------------------------------------------------


def _shape_error(field: str, expected: Any, actual: Any, what: str = "shape") -> ValueError:
    return ValueError(f"{field}: expected {what} {expected}, got {actual}")


def check_array(field: str, value: Any, shape: tuple[int, ...] | None, kind: str) -> None:
    """Raises a ValueError naming ``field`` if ``value``'s shape or dtype kind is wrong.

    ``kind`` is ``"float"``, ``"int"``, ``"bool"`` or ``"number"`` (float or int).
    """
    if not hasattr(value, "shape") or not hasattr(value, "dtype"):
        raise ValueError(f"{field}: expected an array, got {type(value).__name__}")
    if shape is not None and tuple(value.shape) != tuple(shape):
        raise _shape_error(field, tuple(shape), tuple(value.shape))
    dtype = np.dtype(value.dtype)
    ok = {
        "float": jnp.issubdtype(dtype, jnp.floating),
        "int": jnp.issubdtype(dtype, jnp.integer),
        "bool": dtype == np.bool_,
        "number": jnp.issubdtype(dtype, jnp.floating) or jnp.issubdtype(dtype, jnp.integer),
    }[kind]
    if not ok:
        raise _shape_error(field, f"a {kind} dtype", dtype, what="dtype")


def check_frame(cfg: DepthCacheConfig, frame: Frame, action_dim: int | None = None) -> None:
    """Checks a `Frame` against ``cfg`` at trace time; errors name the field and both shapes.

    Reads only ``cfg.views``, ``cfg.num_tokens`` and (when ``action_dim`` is None)
    ``cfg.actions.action_dim``, so any compressor config with those fields can use it.
    """
    if not isinstance(frame, Frame):
        raise TypeError(f"frame: expected a depthcache_jax.Frame, got {type(frame).__name__}")
    views = cfg.views
    if not isinstance(frame.tokens, tuple | list) or len(frame.tokens) != len(views):
        got = (
            len(frame.tokens)
            if isinstance(frame.tokens, tuple | list)
            else type(frame.tokens).__name__
        )
        raise ValueError(f"frame.tokens: expected a tuple of {len(views)} views, got {got}")
    if not isinstance(frame.depth, tuple | list) or len(frame.depth) != len(views):
        got = (
            len(frame.depth)
            if isinstance(frame.depth, tuple | list)
            else type(frame.depth).__name__
        )
        raise ValueError(f"frame.depth: expected a tuple of {len(views)} views, got {got}")
    for index, view in enumerate(views):
        check_array(
            f"frame.tokens[{index}] ({view.name})",
            frame.tokens[index],
            (view.num_patches, view.token_dim),
            "float",
        )
        depth = frame.depth[index]
        if depth is None:
            if view.role == "primary":
                raise ValueError(
                    f"frame.depth[{index}] ({view.name}): the primary view needs depth"
                )
            continue
        if view.depth_shape is None:
            raise ValueError(
                f"frame.depth[{index}] ({view.name}): the view is configured without depth "
                f"(depth_shape=None), got an array of shape {tuple(depth.shape)}"
            )
        check_array(f"frame.depth[{index}] ({view.name})", depth, view.depth_shape, "number")
    check_array("frame.attention", frame.attention, (cfg.num_tokens,), "number")
    check_array("frame.actions", frame.actions, None, "number")
    dim = cfg.actions.action_dim if action_dim is None else action_dim
    if frame.actions.ndim != 2 or frame.actions.shape[1] < dim:
        raise _shape_error("frame.actions", f"(H_a, >={dim})", tuple(frame.actions.shape))
    check_array("frame.carrying", frame.carrying, (), "bool")
    if frame.robot is not None:
        primary = views[next(i for i, v in enumerate(views) if v.role == "primary")]
        shapes = ((primary.num_patches,), primary.depth_shape)
        if tuple(frame.robot.shape) not in shapes:
            raise _shape_error(
                "frame.robot", f"{shapes[0]} (patches) or {shapes[1]} (pixels)", frame.robot.shape
            )
        check_array("frame.robot", frame.robot, None, "bool")


def check_state(expected: Any, state: Any, name: str = "state") -> None:
    """Checks that ``state`` has the tree structure, shapes and dtypes of ``expected``.

    ``expected`` is typically ``jax.eval_shape(functools.partial(init, cfg))``. Errors name the key
    path, the expected and the actual shape or dtype. Every compressor's ``step`` calls this at
    trace time (free at run time), so a state from another config (grid, ``num_regions``, history
    length), a leaf of another dtype, or a batched state given to an unbatched step fail here
    instead of deep inside ``lax.cond``.
    """
    hint = "; build the state with init() of the same config (a batched state needs jax.vmap)"
    expected_leaves, expected_tree = jax.tree_util.tree_flatten_with_path(expected)
    leaves, tree = jax.tree_util.tree_flatten_with_path(state)
    if expected_tree != tree:
        raise ValueError(
            f"{name}: expected the tree of init's {type(expected).__name__}, got a "
            f"{type(state).__name__} with another structure: {tree} vs {expected_tree}{hint}"
        )
    for (path, want), (_, got) in zip(expected_leaves, leaves, strict=True):
        key = name + jax.tree_util.keystr(path)
        if tuple(want.shape) != tuple(np.shape(got)):
            raise ValueError(
                f"{key}: expected shape {tuple(want.shape)}, got {tuple(np.shape(got))}{hint}"
            )
        got_dtype = np.dtype(getattr(got, "dtype", None) or np.asarray(got).dtype)
        if np.dtype(want.dtype) != got_dtype:
            raise ValueError(f"{key}: expected dtype {np.dtype(want.dtype)}, got {got_dtype}{hint}")
