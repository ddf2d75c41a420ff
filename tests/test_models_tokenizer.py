"""Tokenizers: pi0.5 prompt format, padding, coverage of our task instructions."""

import numpy as np
import pytest

from depthcache_jax import models
from depthcache_jax.models.tokenizer import format_prompt

TASKS = [
    "pick up the red cube and place it in the bin",
    "stack the red cube on the blue cube",
    "put the red, green and blue cubes in the bin one by one",
    "stack the yellow cube on the green cube",
    "open the top drawer",
    "close the bottom drawer",
    "put the blue cube in the middle drawer and close it",
]


def test_builtin_covers_task_instructions():
    tokenizer = models.BuiltinTokenizer()
    for task in TASKS:
        tokens, mask = tokenizer.encode(task, state=np.linspace(-1, 1, 8))
        assert tokens.shape == mask.shape == (tokenizer.max_len,)
        assert tokenizer.unk_id not in tokens[mask], tokenizer.decode(tokens)
        assert tokens[0] == tokenizer.bos_id and (tokens[~mask] == 0).all()
        assert mask[: mask.sum()].all()  # valid tokens first
    assert tokenizer.vocab_size <= models.get_config("tiny").vocab_size


def test_prompt_format_follows_openpi():
    prompt, newline = format_prompt(" pick_up the cube\n", np.array([-1.0, 0.0, 0.999]))
    assert prompt == "Task: pick up the cube, State: 0 128 255;\nAction: " and not newline
    assert format_prompt("open the drawer") == ("open the drawer", True)
    tokenizer = models.BuiltinTokenizer()
    tokens, mask = tokenizer.encode("open the drawer", max_len=None)
    assert tokenizer.decode(tokens) == "<bos> open the drawer \n" and mask.all()


def test_padding_truncation_and_batches():
    tokenizer = models.BuiltinTokenizer(max_len=6)
    tokens, mask = tokenizer.encode(TASKS[0])
    assert tokens.shape == (6,) and mask.all()
    batch_tokens, batch_mask = models.encode_batch(tokenizer, TASKS[:2], max_len=None)
    lengths = [len(tokenizer.encode(t, max_len=None)[0]) for t in TASKS[:2]]
    assert batch_tokens.shape == (2, max(lengths))
    np.testing.assert_array_equal(batch_mask.sum(axis=1), lengths)


def test_sentencepiece_is_optional():
    try:
        import sentencepiece  # noqa: F401
    except ImportError:
        with pytest.raises(ImportError, match="sentencepiece"):
            models.SentencePieceTokenizer("/nonexistent.model")
    else:
        with pytest.raises(OSError):
            models.SentencePieceTokenizer("/nonexistent.model")
