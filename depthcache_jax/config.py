"""Static configuration of the DepthCache compressor.

Everything here is a frozen, hashable dataclass so that it can be passed to `jax.jit` as a static
argument: changing a field recompiles, carrying the same config never does. Defaults are the paper's
(Sec. III, IV-A) where it gives one; where it is silent the default is ours and the field's comment
says "[gap]" (see `shared/reference/method.md`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import numpy as np

PRIMARY: Literal["primary"] = "primary"
AUXILIARY: Literal["auxiliary"] = "auxiliary"

# ---- static field validation (shared by every compressor config) --------------------------------
#
# Configs are static jit arguments, so a bad value must fail when the config is built, with a message
# that names the field; a silently accepted one (``warmup_frames=2.5`` acting as 3, a negative
# threshold turning compression off) is worse than an error. The helpers return the value in a
# canonical Python type (numpy scalars → int/float, lists → tuples) so equal configs hash alike.


def _describe(value) -> str:
    return f"{value!r} ({type(value).__name__})"


def _is_int(value) -> bool:
    return isinstance(value, int | np.integer) and not isinstance(value, bool | np.bool_)


def check_int(owner: str, name: str, value, minimum: int | None = None, *, optional: bool = False):
    """``value`` as an int ``>= minimum`` (``None`` passes when ``optional``); else a ValueError
    naming ``owner.name``, the expected type and range and the value given."""
    if value is None and optional:
        return None
    wanted = "an int" + (f" >= {minimum}" if minimum is not None else "")
    wanted += " or None" if optional else ""
    if not _is_int(value):
        raise ValueError(f"{owner}.{name}: expected {wanted}, got {_describe(value)}")
    if minimum is not None and value < minimum:
        raise ValueError(f"{owner}.{name}: expected {wanted}, got {value}")
    return int(value)


def check_float(
    owner: str,
    name: str,
    value,
    low: float = -math.inf,
    high: float = math.inf,
    *,
    low_open: bool = False,
    high_open: bool = False,
):
    """``value`` as a float in the interval ``[low, high]`` (``(`` / ``)`` where open); NaN never
    passes, ±inf only where the interval reaches it. Else a ValueError naming ``owner.name``."""
    interval = f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
    wanted = f"a number in {interval}"
    if not (_is_int(value) or isinstance(value, float | np.floating)):
        raise ValueError(f"{owner}.{name}: expected {wanted}, got {_describe(value)}")
    value = float(value)
    below = value <= low if low_open else value < low
    above = value >= high if high_open else value > high
    if math.isnan(value) or below or above:
        raise ValueError(f"{owner}.{name}: expected {wanted}, got {value}")
    return value


def check_bool(owner: str, name: str, value) -> bool:
    """``value`` as a bool (Python or numpy bool only; ``0``/``1`` are not accepted)."""
    if not isinstance(value, bool | np.bool_):
        raise ValueError(f"{owner}.{name}: expected a bool, got {_describe(value)}")
    return bool(value)


def check_choice(owner: str, name: str, value, choices: tuple):
    """``value`` if it is one of ``choices``; else a ValueError listing them."""
    if not isinstance(value, str | int) or value not in choices:
        raise ValueError(f"{owner}.{name}: expected one of {choices}, got {_describe(value)}")
    return value


def check_int_tuple(owner: str, name: str, value, length: int | None, minimum: int | None):
    """``value`` (a tuple or list of ints ``>= minimum``, of ``length`` if given) as a tuple."""
    wanted = f"a tuple of {length if length is not None else ''} ints".replace("  ", " ")
    wanted += f" >= {minimum}" if minimum is not None else ""
    if not isinstance(value, tuple | list) or (length is not None and len(value) != length):
        raise ValueError(f"{owner}.{name}: expected {wanted}, got {_describe(value)}")
    if not all(_is_int(v) and (minimum is None or v >= minimum) for v in value):
        raise ValueError(f"{owner}.{name}: expected {wanted}, got {value!r}")
    return tuple(int(v) for v in value)


def set_fields(instance, **values) -> None:
    """Writes canonical values into a frozen dataclass from its ``__post_init__``."""
    for name, value in values.items():
        object.__setattr__(instance, name, value)


@dataclasses.dataclass(frozen=True)
class ViewSpec:
    """One camera view as the compressor sees it.

    Attributes:
      name: camera name (openpi's ``base_0_rgb``, ``left_wrist_0_rgb``, ...).
      role: ``"primary"`` (the third-person view: full DepthCache cycle) or ``"auxiliary"`` (a wrist
        view: the two-state machine of Sec. III-C).
      grid: patch grid ``(rows, cols)``; the view has ``rows * cols`` tokens in raster order.
      token_dim: width of each token (2048 for pi0.5 after the SigLIP head).
      depth_shape: pixel resolution ``(H, W)`` of the view's depth map, or ``None`` when the view has
        no depth (allowed for auxiliary views only). ``H`` and ``W`` must be multiples of ``grid``.
    """

    name: str
    role: Literal["primary", "auxiliary"] = PRIMARY
    grid: tuple[int, int] = (16, 16)
    token_dim: int = 2048
    depth_shape: tuple[int, int] | None = (224, 224)

    def __post_init__(self):
        owner = f"ViewSpec({self.name!r})"
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"ViewSpec.name: expected a non-empty str, got {_describe(self.name)}")
        check_choice(owner, "role", self.role, (PRIMARY, AUXILIARY))
        set_fields(
            self,
            grid=check_int_tuple(owner, "grid", self.grid, 2, 1),
            token_dim=check_int(owner, "token_dim", self.token_dim, 1),
        )
        if self.depth_shape is None:
            if self.role == PRIMARY:
                raise ValueError(f"{owner}.depth_shape: the primary view needs a depth_shape")
        else:
            set_fields(
                self, depth_shape=check_int_tuple(owner, "depth_shape", self.depth_shape, 2, 1)
            )
            rows, cols = self.grid
            height, width = self.depth_shape
            if height % rows or width % cols:
                raise ValueError(
                    f"{owner}.depth_shape: {self.depth_shape} is not a multiple of grid {self.grid}"
                )

    @property
    def num_patches(self) -> int:
        return self.grid[0] * self.grid[1]

    @property
    def patch_pixels(self) -> tuple[int, int]:
        """Pixels per patch ``(ph, pw)`` of the depth map."""
        assert self.depth_shape is not None
        return self.depth_shape[0] // self.grid[0], self.depth_shape[1] // self.grid[1]


def pi05_views(
    resolution: int = 224, grid: int = 16, token_dim: int = 2048
) -> tuple[ViewSpec, ...]:
    """pi0.5's two-camera layout: the third-person view and the (left) wrist view."""
    return (
        ViewSpec("base_0_rgb", PRIMARY, (grid, grid), token_dim, (resolution, resolution)),
        ViewSpec("left_wrist_0_rgb", AUXILIARY, (grid, grid), token_dim, (resolution, resolution)),
    )


@dataclasses.dataclass(frozen=True)
class ActionLayout:
    """Which dimensions of an action vector mean what (default: LIBERO's 7-D end-effector delta).

    Attributes:
      action_dim: length of one action vector.
      translation: indices of the end-effector translation deltas (x, y, z).
      gripper: index of the gripper command (LIBERO: -1 open, +1 closed).
    """

    action_dim: int = 7
    translation: tuple[int, ...] = (0, 1, 2)
    gripper: int = 6

    def __post_init__(self):
        owner = "ActionLayout"
        action_dim = check_int(owner, "action_dim", self.action_dim, 1)
        translation = check_int_tuple(owner, "translation", self.translation, None, 0)
        gripper = check_int(owner, "gripper", self.gripper, 0)
        set_fields(self, action_dim=action_dim, translation=translation, gripper=gripper)
        dims = (*translation, gripper)
        if not translation or any(not 0 <= d < action_dim for d in dims):
            raise ValueError(
                f"ActionLayout: translation {translation} and gripper {gripper} must be indices "
                f"in [0, action_dim={action_dim}) and translation non-empty"
            )
        if len(set(dims)) != len(dims):
            raise ValueError(
                f"ActionLayout: translation {translation} and gripper {gripper} must be distinct"
            )


def _check_views(owner: str, views) -> tuple[ViewSpec, ...]:
    """``views`` as a tuple of `ViewSpec`: one primary, one token width, unique names."""
    if isinstance(views, list):
        views = tuple(views)
    if not isinstance(views, tuple) or not views or not all(isinstance(v, ViewSpec) for v in views):
        raise ValueError(f"{owner}.views: expected a tuple of ViewSpec, got {_describe(views)}")
    roles = [v.role for v in views]
    if roles.count(PRIMARY) != 1:
        raise ValueError(f"{owner}.views: exactly one primary view needed, got roles {roles}")
    if len({v.token_dim for v in views}) != 1:
        dims = [v.token_dim for v in views]
        raise ValueError(f"{owner}.views: all views need one token_dim, got {dims}")
    if len({v.name for v in views}) != len(views):
        raise ValueError(f"{owner}.views: view names must be unique")
    return views


@dataclasses.dataclass(frozen=True)
class DepthCacheConfig:
    """Static configuration of DepthCache (hashable; pass as a static argument).

    ``DepthCacheConfig()`` is pi0.5's two-camera layout: a primary third-person view and one wrist
    view, each 16x16 patches of width 2048 from 224² images, with depth at 224².

    Attributes (paper symbol in brackets):
      views: the camera views in model order; exactly one is primary.
      warmup_frames [N]: frames of uncompressed pass-through that accumulate attention.
      num_regions [K]: K-Means clusters over the depth of unprotected patches.
      merge_window [W]: frames over which merging is spread, eq. (2) (η = 1/W).
      r_min: merge ratio of the nearest region, eq. (1). [gap] The paper does not give it: 0.25,
        calibrated so that the primary view's steady state without the wrist pipeline meets
        Table III's total ρ of 0.88 (0.882 on the calibration seeds; docs/paper-gaps.md).
      r_max: merge ratio of the farthest region, eq. (1).
      attention_std: P_att threshold is μ + attention_std·σ of the accumulated attention (paper: 1).
      edge_threshold [τ_edge]: a patch is a depth edge if the largest depth jump between adjacent
        valid pixels inside it exceeds this. [gap] 0.05, i.e. a 5% relative jump when
        ``edge_relative`` (|Δd|/d), metres otherwise. On the MJX tabletop at 224² the jumps are
        bimodal (70% of patches < 0.09, object and table borders > 1), so the value matters little
        on clean depth; 0.05 stays above 1–2% sensor noise.
      edge_relative: use the relative jump |Δd|/min(d) so one τ_edge works near and far. [gap]
      depth_reduce: pixel → patch depth, ``"median"`` or ``"mean"`` of the valid pixels. [gap]
      min_valid_fraction: a patch whose valid-pixel fraction is below this has unknown depth and
        goes to its own region at r_min, is never an edge, counts as static and is ignored by
        re-initialization. [gap] 0.25.
      change_valid_fraction: share of valid pixels a patch needs for *change detection* (the depth
        history, eq. (3), and the re-initialization reference, eq. (4)). [gap] 1.0: a hole that
        comes and goes shifts the median of a sloped patch by itself, so only hole-free patches
        may signal motion; a patch with holes counts as static and is ignored by eq. (4).
      kmeans_iters: Lloyd iterations of the deterministic 1-D K-Means (quantile init). [gap] 10.
      static_eps [ε]: a patch is static if its depth range over the history is below this (metres).
        [gap] 0.01.
      history_len: depth-history ring buffer length (frames). [gap] None → W.
      restore_fraction [γ]: restore a region when its non-static fraction exceeds this, eq. (3).
        [gap] 0.3.
      restore_scope: what eq. (3) restores: ``"region"`` (the paper: a region whose non-static
        fraction exceeds γ goes back to full resolution) or ``"moving"`` (only the moving patches
        leave their groups, frame by frame, and the rest of the region stays merged). [ours]
        ``"region"``.
      reinit_threshold [δ_reinit]: re-initialize when the mean |d(t) − d(t_init)| over P_att exceeds
        this (metres), eq. (4). [gap] 0.02.
      reinit_change: what eq. (4) counts as a patch's change (`schedule.reinit_score`):
        ``"absolute"`` (the paper's |Δd|), ``"increase"`` (only depth that grew: the target left;
        the arm passing in front counts 0) or ``"unoccluded"`` (|Δd| over the attended patches
        that did not come closer by more than ``static_eps``). [ours] ``"absolute"``.
      uniform_ratio: the single merge ratio used when ``use_depth_partition`` is off. [gap] 0.4, the
        midpoint of [r_min, r_max], so the ablation removes a similar share of tokens.
      merge_rounds: bipartite rounds per frame. [gap] None → the fewest rounds that can reach the
        frame's largest scheduled share (1 with progressive merging, 2 in one-shot mode).
      aux_motion_high: mean end-effector translation per action step above which the chunk is
        "in transit" (→ Merge when the gripper is stable). [gap] 0.3 (LIBERO actions are scaled to
        [-1, 1]).
      aux_motion_low: mean translation below which the chunk is "small motion" (→ Full-View when
        the gripper changes). [gap] 0.15.
      aux_gripper_change: the gripper "changes" within the chunk when the range of its commands,
        together with the command in force (the previous chunk's first one), exceeds this. [gap]
        0.5. Including the command in force matters: chunked policies (and our experts) switch the
        gripper *between* chunks, so a chunk alone is often constant.
      aux_merge_ratio: share of wrist tokens removed in the Merge state. [gap] 0.6, calibrated
        so that the episode-mean ρ with the wrist pipeline meets Table I's 0.68 (0.662 on the
        calibration seeds; docs/paper-gaps.md).
      aux_full_when_slow: also enter Full-View when the chunk's motion is below
        ``aux_motion_low`` with the gripper stable (the slow final approach to a grasp or a
        placement is not transit). [ours] False: the paper's machine, Full-View only on a gripper
        change (docs/paper-gaps.md).
      aux_protect: in Merge, keep the wrist patches the model attends to out of the matching: the
        previous call's attention, spread evenly over the patches of each token it reached, above
        μ + ``attention_std``·σ of the view (P_att's rule, per frame). The merge count stays
        ⌊``aux_merge_ratio``·N⌋, taken from the other patches, so ρ is unchanged. [gap] True: the
        paper does not give the wrist reduction; chosen by the calibration's stage-2 rule on the
        calibration seeds (docs/paper-gaps.md). False is the uniform merge over the whole view.
      rho_floor: the least episode-mean ρ (kept share of all views' tokens over the calls since
        `init`) that the wrist's Merge state may take the episode to. A Merge frame then removes
        ⌊``aux_merge_ratio``·N⌋ wrist tokens at most, and fewer where more would leave the running
        mean below the floor (`auxiliary.aux_allowance`; the running surplus is
        `CacheState.token_credit`). [ours] None: the paper's fixed Merge ratio. A long episode's
        primary view spends more of its calls merged, so at a fixed ratio it runs at a lower ρ than
        a short one; the floor holds each episode near one ρ instead (docs/paper-gaps.md).
      aux_reuse: in Merge, reuse the wrist topology matched on an earlier Merge frame for up to
        this many following Merge frames before matching afresh (issue 36: a Merge frame then
        costs a gather, not a bipartite matching). The reused groups average this frame's tokens
        under the earlier pairing, so this is an approximation (docs/paper-gaps.md has its measured
        effect). A non-finite token leaves its reused group. [ours] 0: match every frame, exact.
      robot_filter: robot self-filtering (`Frame.robot`; ignored when a frame carries no mask):
        patches under the robot's own body are neither moving (eq. (3)) nor changed (eq. (4)),
        never enter the depth history, the re-initialization reference, K-Means or P_edge.
        [ours] True; see docs/paper-gaps.md.
      robot_split: with ``robot_filter``, a patch under the robot also leaves its merged group
        while the robot covers it (its own token this frame, out of this frame's matching), so the
        arm is never averaged into the background. [ours] see docs/paper-gaps.md.
      robot_patch_fraction: a patch is "under the robot" when the share of its pixels that show
        the robot exceeds this (a per-pixel `Frame.robot`). [ours] 0: any robot pixel.
      actions: layout of the action vector.
      use_depth_partition / use_protection / use_progressive / use_restore / use_reinit /
      use_auxiliary: one switch per component; turning one off is exactly the paper's ablation.
    """

    views: tuple[ViewSpec, ...] = dataclasses.field(default_factory=pi05_views)
    warmup_frames: int = 5
    num_regions: int = 3
    merge_window: int = 5
    r_min: float = 0.25
    r_max: float = 0.7
    attention_std: float = 1.0
    edge_threshold: float = 0.05
    edge_relative: bool = True
    depth_reduce: Literal["median", "mean"] = "median"
    min_valid_fraction: float = 0.25
    change_valid_fraction: float = 1.0
    kmeans_iters: int = 10
    static_eps: float = 0.01
    history_len: int | None = None
    restore_fraction: float = 0.3
    restore_scope: Literal["region", "moving"] = "region"
    reinit_threshold: float = 0.02
    reinit_change: Literal["absolute", "increase", "unoccluded"] = "absolute"
    uniform_ratio: float = 0.4
    merge_rounds: int | None = None
    aux_motion_high: float = 0.3
    aux_motion_low: float = 0.15
    aux_gripper_change: float = 0.5
    aux_merge_ratio: float = 0.6
    aux_full_when_slow: bool = False
    aux_protect: bool = True
    rho_floor: float | None = None
    aux_reuse: int = 0
    robot_filter: bool = True
    robot_split: bool = True
    robot_patch_fraction: float = 0.0
    actions: ActionLayout = dataclasses.field(default_factory=ActionLayout)
    use_depth_partition: bool = True
    use_protection: bool = True
    use_progressive: bool = True
    use_restore: bool = True
    use_reinit: bool = True
    use_auxiliary: bool = True

    def __post_init__(self):
        owner = "DepthCacheConfig"
        set_fields(self, views=_check_views(owner, self.views))
        ints = {
            name: check_int(owner, name, getattr(self, name), 1)
            for name in ("warmup_frames", "num_regions", "merge_window", "kmeans_iters")
        }
        ints["history_len"] = check_int(owner, "history_len", self.history_len, 2, optional=True)
        ints["merge_rounds"] = check_int(owner, "merge_rounds", self.merge_rounds, 1, optional=True)
        ints["aux_reuse"] = check_int(owner, "aux_reuse", self.aux_reuse, 0)
        unit = ("r_min", "r_max", "uniform_ratio", "aux_merge_ratio", "restore_fraction")
        unit += ("robot_patch_fraction",)
        floats = {name: check_float(owner, name, getattr(self, name), 0.0, 1.0) for name in unit}
        if self.rho_floor is not None:
            floats["rho_floor"] = check_float(owner, "rho_floor", self.rho_floor, 0.0, 1.0)
        for name in ("min_valid_fraction", "change_valid_fraction"):
            floats[name] = check_float(owner, name, getattr(self, name), 0.0, 1.0, low_open=True)
        # Thresholds in metres (or a relative jump): > 0; inf means "never". A component is
        # switched off with its use_* flag, not with a threshold that makes it fire everywhere.
        for name in ("edge_threshold", "static_eps", "reinit_threshold"):
            floats[name] = check_float(owner, name, getattr(self, name), 0.0, low_open=True)
        for name in ("attention_std", "aux_motion_high", "aux_motion_low", "aux_gripper_change"):
            floats[name] = check_float(owner, name, getattr(self, name), 0.0)
        flags = (
            "edge_relative",
            "use_depth_partition",
            "use_protection",
            "use_progressive",
            "use_restore",
            "use_reinit",
            "use_auxiliary",
            "robot_filter",
            "robot_split",
            "aux_full_when_slow",
            "aux_protect",
        )
        bools = {name: check_bool(owner, name, getattr(self, name)) for name in flags}
        check_choice(owner, "depth_reduce", self.depth_reduce, ("median", "mean"))
        check_choice(owner, "restore_scope", self.restore_scope, ("region", "moving"))
        check_choice(
            owner, "reinit_change", self.reinit_change, ("absolute", "increase", "unoccluded")
        )
        if not isinstance(self.actions, ActionLayout):
            raise ValueError(
                f"{owner}.actions: expected an ActionLayout, got {_describe(self.actions)}"
            )
        set_fields(self, **ints, **floats, **bools)
        if self.r_min > self.r_max:
            raise ValueError(f"{owner}.r_min: r_min={self.r_min} > r_max={self.r_max}")
        if self.aux_motion_low > self.aux_motion_high:
            raise ValueError(
                f"{owner}.aux_motion_low: aux_motion_low={self.aux_motion_low} > "
                f"aux_motion_high={self.aux_motion_high} (the hysteresis band is empty)"
            )

    # ---- derived static quantities -------------------------------------------------------------
    @property
    def primary_index(self) -> int:
        return next(i for i, v in enumerate(self.views) if v.role == PRIMARY)

    @property
    def primary(self) -> ViewSpec:
        return self.views[self.primary_index]

    @property
    def auxiliary_indices(self) -> tuple[int, ...]:
        return tuple(i for i, v in enumerate(self.views) if v.role == AUXILIARY)

    @property
    def view_offsets(self) -> tuple[int, ...]:
        """Start of each view's tokens in the concatenated sequence."""
        offsets, total = [], 0
        for view in self.views:
            offsets.append(total)
            total += view.num_patches
        return tuple(offsets)

    @property
    def num_tokens(self) -> int:
        """N_total: all views' patches together (the output capacity)."""
        return sum(v.num_patches for v in self.views)

    @property
    def num_slots(self) -> int:
        """Region slots in the state: K depth clusters plus one for patches of unknown depth."""
        return self.num_regions + 1

    @property
    def history(self) -> int:
        return self.history_len if self.history_len is not None else max(self.merge_window, 2)

    @property
    def rounds(self) -> int:
        """Bipartite rounds per frame: one round removes at most half of a region's tokens."""
        if self.merge_rounds is not None:
            return self.merge_rounds
        ratio = max(self.r_max, self.uniform_ratio)
        # Progressive: the largest per-frame share of the *current* tokens is reached in the last
        # frame of the window, (r/W) / (1 - r (W-1)/W); one-shot needs the whole ratio at once.
        if self.use_progressive and self.merge_window > 1:
            window = self.merge_window
            share = (ratio / window) / max(1.0 - ratio * (window - 1) / window, 1e-6)
        else:
            share = ratio
        share = min(share, 0.999)
        return max(1, math.ceil(-math.log2(1.0 - share)))

    @property
    def aux_rounds(self) -> int:
        """Bipartite rounds needed for the wrist view's Merge ratio in one frame."""
        share = min(self.aux_merge_ratio, 0.999)
        rounds = max(1, math.ceil(-math.log2(1.0 - share))) if share > 0 else 1
        # Protected patches leave the others a larger share to lose: one round more.
        return rounds + int(self.aux_protect)

    @property
    def holds_rho_floor(self) -> bool:
        """Whether the wrist's Merge count follows `rho_floor` (the state then carries the credit)."""
        return self.rho_floor is not None and self.use_auxiliary and bool(self.auxiliary_indices)

    @property
    def carries_aux_topology(self) -> bool:
        """Whether the state carries the wrist topology (`aux_protect` or `aux_reuse` reads it)."""
        return (
            self.use_auxiliary
            and bool(self.auxiliary_indices)
            and (self.aux_protect or self.aux_reuse > 0)
        )

    def replace(self, **changes) -> DepthCacheConfig:
        """A copy with some fields changed (``dataclasses.replace``)."""
        return dataclasses.replace(self, **changes)


# ---- the paper's ablations (Table IV), each one switch ------------------------------------------
ABLATIONS: dict[str, dict] = {
    "no_partition": {"use_depth_partition": False},
    "no_protection": {"use_protection": False},
    "no_progressive": {"use_progressive": False},
    "no_reinit": {"use_reinit": False},
    "no_aux": {"use_auxiliary": False},
}


# ---- operating points the paper does not give, each chosen on calibration seeds ---------------------
#: ``balanced``: the split of calibration stage 3 (docs/paper-gaps.md). The defaults follow the
#: paper's split, the primary view to Table III's 0.88 and the wrist the rest of the way to 0.68;
#: this one takes more from the primary view (every region at one ratio, 0.8, past the paper's
#: r_max of 0.7) and less from the wrist (at most 0.45 in Merge, and only as much as keeps the
#: episode's running ρ at 0.68, `rho_floor`), at about the same total ρ on every task.
PRESETS: dict[str, dict] = {
    "balanced": {"r_min": 0.8, "r_max": 0.8, "aux_merge_ratio": 0.45, "rho_floor": 0.68},
}


def preset(name: str, base: DepthCacheConfig | None = None) -> DepthCacheConfig:
    """The named operating point of ``base`` (default config): ``balanced``.

    >>> preset("balanced").aux_merge_ratio
    0.45
    """
    if name not in PRESETS:
        raise KeyError(f"unknown preset {name!r}; known: {sorted(PRESETS)}")
    return (base or DepthCacheConfig()).replace(**PRESETS[name])


def ablation(name: str, base: DepthCacheConfig | None = None) -> DepthCacheConfig:
    """The named ablation of ``base`` (default config): ``no_partition``, ``no_protection``, ...

    >>> ablation("no_progressive").use_progressive
    False
    """
    if name not in ABLATIONS:
        raise KeyError(f"unknown ablation {name!r}; known: {sorted(ABLATIONS)}")
    return (base or DepthCacheConfig()).replace(**ABLATIONS[name])
