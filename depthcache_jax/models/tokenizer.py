"""Prompt tokenizers: openpi's pi0.5 prompt format over SentencePiece or a small built-in vocabulary.

Prompt format (openpi's ``PaligemmaTokenizer``): the task text is stripped, ``_`` and newlines
become spaces; then

- with a state (pi0.5 with discrete state input): ``"Task: {text}, State: {bins};\\nAction: "``,
  where the quantile-normalised state in [−1, 1] is bucketed into 256 bins and written as integers
  separated by spaces; encoded with BOS;
- without a state (pi05_libero): BOS + ``text`` + ``"\\n"``.

Tokens are padded with id 0 (mask False) to ``max_len`` or truncated to it.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import Protocol

import jax.numpy as jnp
import numpy as np

STATE_BINS = 256


def format_prompt(text: str, state: np.ndarray | None = None) -> tuple[str, bool]:
    """The prompt string and whether a trailing ``"\\n"`` is encoded separately (no state)."""
    cleaned = text.strip().replace("_", " ").replace("\n", " ")
    if state is None:
        return cleaned, True
    bins = np.digitize(np.asarray(state), bins=np.linspace(-1, 1, STATE_BINS + 1)[:-1]) - 1
    state_text = " ".join(str(int(b)) for b in bins)
    return f"Task: {cleaned}, State: {state_text};\nAction: ", False


def pad_tokens(tokens: Sequence[int], max_len: int | None) -> tuple[np.ndarray, np.ndarray]:
    """``(tokens [L] int32, mask [L] bool)``: pad with 0 / truncate to ``max_len`` (None: as is)."""
    tokens = list(tokens)
    length = len(tokens) if max_len is None else max_len
    tokens = tokens[:length]
    mask = [True] * len(tokens) + [False] * (length - len(tokens))
    tokens = tokens + [0] * (length - len(tokens))
    return np.asarray(tokens, np.int32), np.asarray(mask, bool)


class Tokenizer(Protocol):
    """What the policy needs from a tokenizer."""

    max_len: int
    vocab_size: int

    def encode(
        self, text: str, state: np.ndarray | None = None, max_len: int | None = -1
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(text_tokens [L] int32, text_mask [L] bool)`` for one prompt.

        ``max_len=-1`` pads to ``self.max_len``; None returns the valid tokens only (lean layout).
        """
        ...


class SentencePieceTokenizer:
    """PaliGemma's SentencePiece tokenizer (vocabulary 257152) for real openpi checkpoints.

    Needs the optional ``sentencepiece`` package (``pip install depthcache_jax[tokenizer]``); it is
    imported when the tokenizer is built.

    Args:
      path: the ``.model`` file (openpi downloads ``paligemma_tokenizer.model``).
      max_len: padded length (pi0.5: 200).
    """

    def __init__(self, path: str, max_len: int = 200):
        try:
            import sentencepiece
        except ImportError as error:
            raise ImportError(
                "SentencePieceTokenizer needs `sentencepiece`: pip install 'depthcache_jax[tokenizer]'"
            ) from error
        self._model = sentencepiece.SentencePieceProcessor(model_file=str(path))
        self.max_len = max_len
        self.vocab_size = self._model.get_piece_size()

    def encode(self, text, state=None, max_len=-1):
        """See `Tokenizer.encode` (BOS + SentencePiece ids of the pi0.5 prompt)."""
        prompt, newline = format_prompt(text, state)
        tokens = [self._model.bos_id(), *self._model.encode(prompt)]
        if newline:
            tokens += self._model.encode("\n")
        return pad_tokens(tokens, self.max_len if max_len == -1 else max_len)


# Words of our task instructions (sim tasks: pick/place, stacking, sorting, drawers) and of the
# pi0.5 prompt frame. Ids: 0 pad, 1 bos, 2 eos, 3 unk, then punctuation, the 256 state bins'
# numerals and these words.
_WORDS = """
task state action
pick up place put it in into on onto the a an and one by of to from at then
stack unstack push pull open close slide move lift drop grasp release turn
red green blue yellow
cube cubes block blocks bin bowl plate tray box
drawer drawers handle top middle bottom left right front back inside
""".split()
_PUNCTUATION = [",", ";", ":", ".", "\n"]
_SPECIALS = ["<pad>", "<bos>", "<eos>", "<unk>"]
_PATTERN = re.compile(r"\n|\d+|[a-z]+|[^\sa-z\d]")
#: `BuiltinTokenizer`'s id of the numeral ``"0"``: bin ``b`` is written as id ``NUMERAL_BASE + b``.
NUMERAL_BASE = len(_SPECIALS) + len(_PUNCTUATION)
#: Pieces after the state's numerals in the pi0.5 prompt (``; \n action :``).
_STATE_SUFFIX = 4


class BuiltinTokenizer:
    """A word-level tokenizer covering our task instructions, for small policies trained here.

    Lower-cases, splits into words, numerals and punctuation; unknown words map to ``<unk>`` (3).
    Uses the same pi0.5 prompt format as `SentencePieceTokenizer` (ids differ, so it is only
    meaningful for models trained with it, e.g. the ``tiny`` config, vocabulary 512).

    Args:
      max_len: padded length.
    """

    def __init__(self, max_len: int = 48):
        numerals = [str(i) for i in range(STATE_BINS)]
        self.vocab = [*_SPECIALS, *_PUNCTUATION, *numerals, *_WORDS]
        self.ids = {word: index for index, word in enumerate(self.vocab)}
        self.max_len = max_len
        self.vocab_size = len(self.vocab)
        self.bos_id, self.unk_id = self.ids["<bos>"], self.ids["<unk>"]

    def words(self, text: str) -> list[int]:
        """Ids of ``text``'s pieces (no BOS)."""
        return [self.ids.get(piece, self.unk_id) for piece in _PATTERN.findall(text.lower())]

    def encode(self, text, state=None, max_len=-1):
        """See `Tokenizer.encode` (BOS + word ids of the pi0.5 prompt). A state is clipped to
        [−1, 1] first, so every dim is one numeral (bins 0..255), as `write_state` writes it."""
        state = None if state is None else np.clip(np.asarray(state, np.float32), -1.0, 1.0)
        prompt, newline = format_prompt(text, state)
        tokens = [self.bos_id, *self.words(prompt)] + (self.words("\n") if newline else [])
        return pad_tokens(tokens, self.max_len if max_len == -1 else max_len)

    def decode(self, tokens: Sequence[int]) -> str:
        """Space-joined pieces of the non-pad ids (for debugging)."""
        return " ".join(self.vocab[int(t)] for t in tokens if int(t) != 0)


def encode_batch(
    tokenizer: Tokenizer,
    texts: Sequence[str],
    states: Sequence[np.ndarray] | None = None,
    max_len: int | None = -1,
) -> tuple[np.ndarray, np.ndarray]:
    """``(text_tokens [B, L], text_mask [B, L])``; with ``max_len=None`` L is the longest prompt."""
    states = [None] * len(texts) if states is None else list(states)
    encoded = [tokenizer.encode(t, s, max_len=None) for t, s in zip(texts, states)]
    if max_len is None:
        length = max(len(tokens) for tokens, _ in encoded)
    else:
        length = tokenizer.max_len if max_len == -1 else max_len
    padded = [pad_tokens(tokens, length) for tokens, _ in encoded]
    return np.stack([t for t, _ in padded]), np.stack([m for _, m in padded])


def prompt_template(
    tokenizer: Tokenizer, text: str, state_dims: int, max_len: int
) -> tuple[np.ndarray, np.ndarray]:
    """``(tokens [max_len], mask)`` of ``text``'s prompt, with a placeholder state of
    ``state_dims`` zeros for `write_state` to overwrite (0: no state, pi05_libero's prompt).

    Raises if the prompt does not fit ``max_len``: truncation would cut the state off silently.
    """
    state = np.zeros(state_dims, np.float32) if state_dims else None
    tokens, _ = tokenizer.encode(text, state=state, max_len=None)
    if state_dims and len(tokens) > max_len:
        raise ValueError(
            f"prompt {text!r} with {state_dims} state dims: {len(tokens)} tokens, the model "
            f"has max_token_len {max_len}"
        )
    return tokenizer.encode(text, state=state, max_len=max_len)


def state_bins(state):
    """``[..., D]`` int32: pi0.5's bins of a normalised state, in JAX (`format_prompt`'s rule).

    ``state`` is clipped to [−1, 1]; the bin is the number of the edges
    ``linspace(−1, 1, 257)[:−1]`` at or below it, minus one (``np.digitize`` − 1).
    """
    edges = jnp.linspace(-1.0, 1.0, STATE_BINS + 1)[:-1]
    x = jnp.clip(jnp.asarray(state, jnp.float32), -1.0, 1.0)
    return (jnp.searchsorted(edges, x, side="right") - 1).astype(jnp.int32)


def write_state(text_tokens, text_mask, state):
    """pi0.5's discrete state input written into a `BuiltinTokenizer` prompt, in JAX.

    ``(text_tokens [L], text_mask [L])`` must be ``BuiltinTokenizer.encode(text, state=s)`` of any
    placeholder ``s`` of ``D`` dims (`make_task_bank` and `rollout.instruction_tokens` encode with
    zeros): the D numerals before the prompt's last four pieces (``; \n action :``) are replaced
    by those of ``state`` ``[D]`` (normalised). The result equals encoding with ``state`` itself,
    so a closed loop or a training batch re-writes the state of every call without the host.
    Pure and fixed-shape (``vmap`` it over a batch).
    """
    dims = jnp.shape(state)[-1]
    start = jnp.sum(text_mask.astype(jnp.int32)) - _STATE_SUFFIX - dims
    slots = start + jnp.arange(dims)
    tokens = text_tokens.at[slots].set(NUMERAL_BASE + state_bins(state))
    return tokens.astype(text_tokens.dtype), text_mask
