"""The small pi0.5-style policy trained here (behaviour cloning on the scripted experts).

Same structure and tree keys as openpi's pi0.5, at a size that trains in minutes on one GPU and
runs closed loop on a CPU: two cameras (third-person + wrist, openpi's lean layout without the
masked right wrist) at 96² with patch 6, i.e. pi0.5's 16×16 grid = 256 tokens per view (on an 8×8
grid the tabletop's depth band boundaries alone protected 62% of the patches). 4 layers per stack; SigLIP and the prefix expert 128 wide, the
action expert 64; horizon 10 (pi05_libero); no state in the prompt (pi05_libero), so the text is
static per task and the whole closed loop stays inside ``jit``/``scan``. The preset itself lives in
the package (`depthcache_jax.models.get_config("policy_small")`) so an installed package has it.

Produced by (GPU machine; experiments/results/train_policy.md holds the numbers it gave)::

    python experiments/train_policy.py --task pick_place --episodes 192 --steps 3000

Used by::

    from configs import policy_small
    config = policy_small.get_config()
"""

from depthcache_jax.models.config import ModelConfig, policy_small_config


def get_config(arg: str = "") -> ModelConfig:
    """The small policy's `ModelConfig`; ``arg="bf16"`` computes in bfloat16."""
    if arg not in ("", "bf16"):
        raise KeyError(f"configs.policy_small: unknown variant {arg!r}; known: '', 'bf16'")
    return policy_small_config("bfloat16" if arg == "bf16" else "float32")
