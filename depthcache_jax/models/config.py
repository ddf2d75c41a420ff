"""Static configuration of the pi0.5-style VLA (SigLIP encoder + two-expert Gemma + flow matching).

Every config is a frozen, hashable dataclass, so it is passed to `jax.jit` as a static argument.
`get_config("pi05")` is openpi's ``Pi0Config(pi05=True)`` (3.35B parameters, the tree of
``openpi-pi05-params.txt``); `get_config("tiny")` has the same structure and tree keys at toy widths
for CPU tests and for training small policies.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

PI05_CAMERAS = ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")


@dataclasses.dataclass(frozen=True)
class SiglipConfig:
    """SigLIP ViT encoder (openpi: So400m/14, width 1152, 27 layers, MLP 4304, 16 heads).

    Attributes:
      width: token width inside the ViT.
      depth: number of encoder blocks (the leading dim of the stacked ``encoderblock`` params).
      mlp_dim: hidden width of the block MLP.
      num_heads: attention heads (head dim = width / num_heads; 72 for So400m).
      patch_size: square patch side in pixels (conv kernel and stride).
      image_size: square model resolution in pixels; images are resized with padding to it.
      stem: channel widths of a convolutional stem before the patch embedding (Xiao et al. 2021,
        "Early Convolutions Help Transformers See Better"): one 3×3 stride-2 conv + GELU per
        entry (params ``stem_0``, ``stem_1``, ...), after which ``embedding`` is a
        ``patch_size / 2**len(stem)`` patchify conv over the stem's channels. The token grid is
        unchanged (``image_size / patch_size`` per side). ``()`` (openpi): ``embedding`` alone,
        a ``patch_size`` patchify over RGB.
    """

    width: int = 1152
    depth: int = 27
    mlp_dim: int = 4304
    num_heads: int = 16
    patch_size: int = 14
    image_size: int = 224
    stem: tuple[int, ...] = ()

    @property
    def embed_patch(self) -> int:
        """Kernel (= stride) of the ``embedding`` conv: the patch side left after the stem."""
        return self.patch_size // 2 ** len(self.stem)

    @property
    def grid(self) -> int:
        """Patches per image side (16 for 224/14)."""
        return self.image_size // self.patch_size

    @property
    def num_patches(self) -> int:
        """Tokens per image (256 for pi0.5)."""
        return self.grid * self.grid


@dataclasses.dataclass(frozen=True)
class GemmaConfig:
    """One Gemma expert (openpi ``gemma_2b`` or ``gemma_300m``).

    Both experts of a model must share ``depth``, ``num_heads``, ``num_kv_heads`` and ``head_dim``:
    their q/k/v are concatenated along the sequence into one attention.

    Attributes:
      width: residual width (2048 for gemma_2b, 1024 for gemma_300m).
      depth: number of layers (18).
      mlp_dim: GeGLU hidden width (16384 / 4096).
      num_heads: query heads (8).
      num_kv_heads: key/value heads (1, multi-query attention).
      head_dim: per-head width (256).
    """

    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    num_kv_heads: int
    head_dim: int


GEMMA_2B = GemmaConfig(
    width=2048, depth=18, mlp_dim=16384, num_heads=8, num_kv_heads=1, head_dim=256
)
GEMMA_300M = GemmaConfig(
    width=1024, depth=18, mlp_dim=4096, num_heads=8, num_kv_heads=1, head_dim=256
)


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """The whole pi0.5-style policy (static, hashable; pass as a static argument).

    Attributes:
      name: preset name (``"pi05"``, ``"tiny"``, ...), for logs and result files.
      vision: the SigLIP encoder; its ``head`` projects ``vision.width`` → ``prefix_expert.width``.
      prefix_expert: expert 0 (PaliGemma's Gemma-2B): image + text prefix.
      action_expert: expert 1 (Gemma-300M): the action tokens, with adaptive-RMSNorm time input.
      vocab_size: text vocabulary (257152 for PaliGemma's SentencePiece model).
      cameras: camera names in model order (openpi: base, left wrist, right wrist).
      action_dim: width of one action vector (openpi pads every robot to 32).
      action_horizon: actions per chunk (openpi default 50; pi05_libero 10).
      max_token_len: text slots of openpi's fixed layout (200 for pi0.5).
      num_steps: Euler denoising steps of `sample_actions` (openpi: 10, dt = -1/10).
      time_min_period / time_max_period: sincos time embedding periods (openpi 4e-3, 4.0).
      dtype: compute dtype (``"bfloat16"`` as openpi; ``"float32"`` makes CPU tests exact). Params
        are stored in ``param_dtype`` (float32, as openpi initialises them) and cast on use. SigLIP's
        patch conv and position embedding always run in float32, as in openpi.
      param_dtype: dtype `init_params` creates parameters in.
      rope_max_wavelength: RoPE base (10000).
      runtime: ``"fast"`` (default): `encode_images` / `sample_actions` run the unrolled, fused
        inference runtime of `models.fast` (same parameters, same outputs up to float rounding);
        ``"reference"``: the linen modules with openpi's scans and loops (tests, comparisons).
        Training (`compute_loss`) follows the same switch (`fast.velocity`: a prefix pass, then
        one suffix pass over its cache).
      attention_impl: prefix and SigLIP attention in the fast runtime: ``"auto"`` (cuDNN's fused
        flash attention on a CUDA GPU in bf16 where it compiles for the shapes, else the explicit
        softmax), ``"xla"`` (always the explicit softmax, as the reference computes it) or
        ``"cudnn"`` (always cuDNN; fails where unsupported).
      euler_loop: the fast runtime's Euler loop: ``"scan"`` (a ``lax.scan`` over the steps around
        the unrolled layers), ``"unrolled"`` (straight-line code, one flat graph; pi0.5 compiled
        12× longer on a CPU) or ``"auto"`` (the default: currently ``"scan"``).
      state_tokens: robot-state dims written into the prompt as discrete tokens (pi0.5's
        discrete state input, one 256-bin numeral per dim: `models.write_state`); 0: none
        (pi05_libero). The closed loop and the training collector write the sim's state
        (`sim.robot_state`); the server writes the client's (`serve.specs.PolicySpec`).
    """

    name: str = "pi05"
    vision: SiglipConfig = dataclasses.field(default_factory=SiglipConfig)
    prefix_expert: GemmaConfig = GEMMA_2B
    action_expert: GemmaConfig = GEMMA_300M
    vocab_size: int = 257152
    cameras: tuple[str, ...] = PI05_CAMERAS
    action_dim: int = 32
    action_horizon: int = 50
    max_token_len: int = 200
    num_steps: int = 10
    time_min_period: float = 4e-3
    time_max_period: float = 4.0
    dtype: Literal["bfloat16", "float32"] = "bfloat16"
    param_dtype: Literal["float32", "bfloat16"] = "float32"
    rope_max_wavelength: float = 10_000.0
    runtime: Literal["fast", "reference"] = "fast"
    attention_impl: Literal["auto", "xla", "cudnn"] = "auto"
    euler_loop: Literal["auto", "unrolled", "scan"] = "auto"
    state_tokens: int = 0

    def __post_init__(self):
        self._check_prompt()
        first, second = self.prefix_expert, self.action_expert
        for field in ("depth", "num_heads", "num_kv_heads", "head_dim"):
            if getattr(first, field) != getattr(second, field):
                raise ValueError(
                    f"ModelConfig {self.name!r}: experts must share {field}, got "
                    f"{getattr(first, field)} (prefix) vs {getattr(second, field)} (action)"
                )
        if first.num_heads % first.num_kv_heads:
            raise ValueError(
                f"ModelConfig {self.name!r}: num_heads {first.num_heads} is not a multiple of "
                f"num_kv_heads {first.num_kv_heads}"
            )
        if first.head_dim % 2:
            raise ValueError(f"ModelConfig {self.name!r}: RoPE needs an even head_dim")
        if self.vision.image_size % self.vision.patch_size:
            raise ValueError(
                f"ModelConfig {self.name!r}: image_size {self.vision.image_size} is not a multiple "
                f"of patch_size {self.vision.patch_size}"
            )
        if self.vision.patch_size % 2 ** len(self.vision.stem):
            raise ValueError(
                f"ModelConfig {self.name!r}: patch_size {self.vision.patch_size} is not a multiple "
                f"of 2**len(stem) = {2 ** len(self.vision.stem)} (each stem conv has stride 2)"
            )
        if self.vision.width % self.vision.num_heads:
            raise ValueError(
                f"ModelConfig {self.name!r}: vision width {self.vision.width} is not a multiple of "
                f"num_heads {self.vision.num_heads}"
            )
        if self.dtype not in ("bfloat16", "float32"):
            raise ValueError(f"ModelConfig {self.name!r}: dtype must be bfloat16 or float32")
        if self.num_steps < 1:
            raise ValueError(f"ModelConfig {self.name!r}: num_steps must be >= 1")
        if self.runtime not in ("fast", "reference"):
            raise ValueError(
                f"ModelConfig {self.name!r}: runtime must be 'fast' or 'reference', got "
                f"{self.runtime!r}"
            )
        if self.euler_loop not in ("auto", "unrolled", "scan"):
            raise ValueError(
                f"ModelConfig {self.name!r}: euler_loop must be 'auto', 'unrolled' or 'scan', got "
                f"{self.euler_loop!r}"
            )
        if self.attention_impl not in ("auto", "xla", "cudnn"):
            raise ValueError(
                f"ModelConfig {self.name!r}: attention_impl must be 'auto', 'xla' or 'cudnn', got "
                f"{self.attention_impl!r}"
            )

    def _check_prompt(self):
        if not 0 <= self.state_tokens < self.max_token_len:
            raise ValueError(
                f"ModelConfig {self.name!r}: state_tokens must be in [0, max_token_len "
                f"{self.max_token_len}), got {self.state_tokens}"
            )

    @property
    def depth(self) -> int:
        """Gemma layers (shared by both experts)."""
        return self.prefix_expert.depth

    @property
    def width(self) -> int:
        """Width of image and text tokens entering the LLM (the SigLIP head's output)."""
        return self.prefix_expert.width

    @property
    def tokens_per_camera(self) -> int:
        """Image tokens per camera (256 for pi0.5)."""
        return self.vision.num_patches

    @property
    def num_image_tokens(self) -> int:
        """Image tokens of openpi's fixed layout: every camera's patches (768 for pi0.5)."""
        return len(self.cameras) * self.tokens_per_camera

    def replace(self, **changes) -> ModelConfig:
        """A copy with ``changes`` applied (``dataclasses.replace``)."""
        return dataclasses.replace(self, **changes)


def pi05_config(action_horizon: int = 50, dtype: str = "bfloat16") -> ModelConfig:
    """openpi's ``Pi0Config(pi05=True)``: 3,353,433,872 parameters, 3 cameras at 224², 32-D actions.

    ``action_horizon=10`` is pi05_libero, 15 pi05_droid; the horizon does not change the tree.
    """
    return ModelConfig(name="pi05", action_horizon=action_horizon, dtype=dtype)


def tiny_config(dtype: str = "float32") -> ModelConfig:
    """pi0.5's structure at toy size: same tree keys, 2 layers each, 32² images with patch 8 (4×4).

    Widths: SigLIP 64 (4 heads of 16), prefix expert 64, action expert 32, 2 heads of 16 with one
    kv head; vocabulary 512 (covers the built-in tokenizer); 32-D actions, horizon 10, 48 text
    slots. Float32 compute by default so that CPU tests compare exactly.
    """
    return ModelConfig(
        name="tiny",
        vision=SiglipConfig(
            width=64, depth=2, mlp_dim=128, num_heads=4, patch_size=8, image_size=32
        ),
        prefix_expert=GemmaConfig(
            width=64, depth=2, mlp_dim=128, num_heads=2, num_kv_heads=1, head_dim=16
        ),
        action_expert=GemmaConfig(
            width=32, depth=2, mlp_dim=64, num_heads=2, num_kv_heads=1, head_dim=16
        ),
        vocab_size=512,
        action_dim=32,
        action_horizon=10,
        max_token_len=48,
        dtype=dtype,
    )


def policy_small_config(dtype: str = "float32") -> ModelConfig:
    """The small policy trained here by behaviour cloning (``experiments/train_policy.py``).

    pi0.5's structure with two cameras (openpi's lean layout) at 96² with patch 6 — pi0.5's own
    16×16 grid, 256 tokens per view. The grid matters more than the pixels: on an 8×8 grid every
    depth band boundary of the tabletop (wall, table, floor) protects two whole patch rows, and
    P_edge covered 62% of the view on MJX depth (35% at 16×16, as for pi0.5 at 224²). 4 layers per
    stack, SigLIP and the prefix expert 128 wide, the action expert 64; horizon 10 and no state in
    the prompt (pi05_libero), so the text is static per task. About 2.0M parameters.
    """
    return tiny_config(dtype).replace(
        name="policy_small",
        vision=SiglipConfig(
            width=128, depth=4, mlp_dim=256, num_heads=4, patch_size=6, image_size=96
        ),
        prefix_expert=GemmaConfig(
            width=128, depth=4, mlp_dim=512, num_heads=4, num_kv_heads=1, head_dim=32
        ),
        action_expert=GemmaConfig(
            width=64, depth=4, mlp_dim=256, num_heads=4, num_kv_heads=1, head_dim=32
        ),
        cameras=PI05_CAMERAS[:2],
        max_token_len=32,
    )


def policy_cpu_config(dtype: str = "float32") -> ModelConfig:
    """The policy trained on the 2-core CPU (``experiments/train_policy.py --model policy_cpu``).

    pi0.5's structure and two cameras (openpi's lean layout) with pi0.5's 16×16 token grid per
    view, sized so that an update and a closed-loop call fit this CPU (measured in
    ``experiments/results/bench_train_cpu.md``): 64² images through a two-layer convolutional
    stem (3×3 stride-2 convs to 16 and 32 channels, then a 1×1 ``embedding`` to the width: the
    stem learns to localise the cubes far faster from scratch than a linear patchify), one
    SigLIP block 64 wide, and two Gemma layers per expert (prefix 64 wide, action expert 64)
    with one head of 32 over one kv head. Horizon 10 (pi05_libero), float32 (XLA:CPU has no
    fast bf16 matmuls).
    """
    return tiny_config(dtype).replace(
        name="policy_cpu",
        vision=SiglipConfig(
            width=64, depth=1, mlp_dim=128, num_heads=2, patch_size=4, image_size=64, stem=(16, 32)
        ),
        prefix_expert=GemmaConfig(
            width=64, depth=2, mlp_dim=256, num_heads=1, num_kv_heads=1, head_dim=32
        ),
        action_expert=GemmaConfig(
            width=64, depth=2, mlp_dim=128, num_heads=1, num_kv_heads=1, head_dim=32
        ),
        cameras=PI05_CAMERAS[:2],
        max_token_len=32,
    )


_PRESETS = {
    "pi05": pi05_config,
    "pi05_libero": lambda: pi05_config(10),
    "tiny": tiny_config,
    "policy_small": policy_small_config,
    "policy_cpu": policy_cpu_config,
}


def get_config(name: str) -> ModelConfig:
    """The named preset: ``"pi05"`` (openpi's full model, horizon 50), ``"pi05_libero"``
    (horizon 10), ``"tiny"`` (CPU-sized, same tree keys), ``"policy_small"`` (the policy
    first trained here, on a GPU) or ``"policy_cpu"`` (the policy trained on the CPU).

    >>> get_config("tiny").depth
    2
    """
    if name not in _PRESETS:
        raise KeyError(f"unknown model config {name!r}; known: {sorted(_PRESETS)}")
    return _PRESETS[name]()
