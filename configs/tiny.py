"""The ``tiny`` pi0.5: same tree keys as openpi's, toy widths, runs end to end on a CPU.

2 layers per stack, SigLIP width 64 on 32×32 images with patch 8 (3 cameras × 16 tokens), prefix
expert 64 wide, action expert 32, vocabulary 512 (the built-in tokenizer), 32-D actions, horizon 10.
Used by the CPU tests (``python -m pytest tests/test_models_*.py``), by ``python
experiments/bench_model.py --small``, and as the starting point for small policies trained here::

    from configs import tiny
    config = tiny.get_config()              # float32 compute; get_config("bf16") for bfloat16
"""

from depthcache_jax.models.config import ModelConfig, tiny_config


def get_config(arg: str = "") -> ModelConfig:
    """The tiny config; ``arg="bf16"`` computes in bfloat16 like the full model."""
    if arg not in ("", "bf16"):
        raise KeyError(f"configs.tiny: unknown variant {arg!r}; known: '', 'bf16'")
    return tiny_config(dtype="bfloat16" if arg == "bf16" else "float32")
