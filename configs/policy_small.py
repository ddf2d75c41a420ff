"""The small pi0.5-style policy trained here (behaviour cloning on the scripted experts).

Same structure and tree keys as openpi's pi0.5, at a size that trains in minutes on one GPU and
runs closed loop on a CPU: two cameras (third-person + wrist, openpi's lean layout without the
masked right wrist) at 96² with patch 12, i.e. an 8×8 grid = 64 tokens per view, so DepthCache has
a real patch grid to partition. 4 layers per stack; SigLIP and the prefix expert 128 wide, the
action expert 64; horizon 10 (pi05_libero); no state in the prompt (pi05_libero), so the text is
static per task and the whole closed loop stays inside ``jit``/``scan``.

Produced by (GPU machine, see experiments/results/train_policy.md for the numbers it gave)::

    python experiments/train_policy.py --task pick_place --episodes 256 --steps 4000

Used by::

    from configs import policy_small
    config = policy_small.get_config()
"""

from depthcache_jax.models.config import GemmaConfig, SiglipConfig, tiny_config

RESOLUTION = 96
PATCH = 12


def get_config(arg: str = ""):
    """The small policy's `ModelConfig`; ``arg="bf16"`` computes in bfloat16."""
    if arg not in ("", "bf16"):
        raise KeyError(f"configs.policy_small: unknown variant {arg!r}; known: '', 'bf16'")
    return tiny_config().replace(
        name="policy_small",
        vision=SiglipConfig(
            width=128, depth=4, mlp_dim=256, num_heads=4, patch_size=PATCH, image_size=RESOLUTION
        ),
        prefix_expert=GemmaConfig(
            width=128, depth=4, mlp_dim=512, num_heads=4, num_kv_heads=1, head_dim=32
        ),
        action_expert=GemmaConfig(
            width=64, depth=4, mlp_dim=256, num_heads=4, num_kv_heads=1, head_dim=32
        ),
        cameras=("base_0_rgb", "left_wrist_0_rgb"),
        action_horizon=10,
        max_token_len=32,
        dtype="bfloat16" if arg == "bf16" else "float32",
    )
