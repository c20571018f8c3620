"""Word-level tokenizer for task instructions.

The vocabulary (runtime/vocab.txt, one word per line, line number = id; part of the policy I/O
contract, runtime/contract.py) starts with the two special tokens ``<pad>`` (id 0, fills the
fixed-length token row) and ``<unk>`` (id 1, any word not in the vocabulary). Text is normalised by lower-casing and splitting on every character that
is not a letter or digit, so "Put the red cube, then stop." -> ["put", "the", "red", "cube", "then", "stop"].

A policy trained on other instructions (Meta-World's MT10) has a vocabulary of its own: it travels
with the policy, in its checkpoint's config and, on export, in the ONNX model's metadata under
``VOCAB_METADATA_KEY`` (one word per line, as in vocab.txt), which the runtime reads back
(``from_metadata``). A model without that entry uses vocab.txt.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

PAD_ID = 0
UNK_ID = 1
SPECIAL_TOKENS = ("<pad>", "<unk>")
VOCAB_PATH = Path(__file__).with_name("vocab.txt")
VOCAB_METADATA_KEY = "qvla.vocab"  # ONNX model metadata_props key of a policy's own vocabulary

_WORD = re.compile(r"[a-z0-9]+")


def words(text: str) -> list[str]:
    """Normalised words of ``text`` (lower case, punctuation dropped)."""
    return _WORD.findall(text.lower())


class Tokenizer:
    """Maps instructions to fixed-length int64 rows of word ids, padded with ``PAD_ID``."""

    def __init__(self, vocab: list[str]):
        if list(vocab[: len(SPECIAL_TOKENS)]) != list(SPECIAL_TOKENS):
            raise ValueError(f"vocabulary must start with {SPECIAL_TOKENS}, got {vocab[:2]}")
        if len(set(vocab)) != len(vocab):
            raise ValueError("vocabulary has duplicate words")
        self.vocab = list(vocab)
        self.index = {w: i for i, w in enumerate(self.vocab)}

    @classmethod
    def load(cls, path: str | Path = VOCAB_PATH) -> "Tokenizer":
        lines = Path(path).read_text().splitlines()
        return cls([ln.strip() for ln in lines if ln.strip()])

    @classmethod
    def build(cls, texts: list[str]) -> "Tokenizer":
        """Vocabulary of every word in ``texts``, sorted, after the special tokens."""
        found = sorted({w for t in texts for w in words(t)})
        return cls(list(SPECIAL_TOKENS) + found)

    def save(self, path: str | Path = VOCAB_PATH) -> None:
        Path(path).write_text("\n".join(self.vocab) + "\n")

    def __len__(self) -> int:
        return len(self.vocab)

    def encode(self, text: str, length: int) -> np.ndarray:
        """int64 (length,) ids; longer instructions are truncated, shorter ones padded with 0."""
        ids = [self.index.get(w, UNK_ID) for w in words(text)][:length]
        out = np.full((length,), PAD_ID, dtype=np.int64)
        out[: len(ids)] = ids
        return out

    def decode(self, ids) -> str:
        """Words of the non-pad ids joined by spaces (unknown words come back as ``<unk>``)."""
        return " ".join(self.vocab[int(i)] for i in ids if int(i) != PAD_ID)


def knows_all_words(tokenizer: Tokenizer, texts) -> bool:
    """Whether every word of ``texts`` has its own id (none would become ``<unk>``)."""
    return all(w in tokenizer.index for t in texts for w in words(t))


def from_metadata(metadata: dict[str, str]) -> Tokenizer:
    """The tokenizer a model's metadata names (``VOCAB_METADATA_KEY``), else the shipped one."""
    text = metadata.get(VOCAB_METADATA_KEY)
    if text is None:
        return default_tokenizer()
    return Tokenizer([w for w in text.splitlines() if w])


_DEFAULT: Tokenizer | None = None


def default_tokenizer() -> Tokenizer:
    """The tokenizer over the shipped runtime/vocab.txt (loaded once)."""
    global _DEFAULT
    if _DEFAULT is None:
        _DEFAULT = Tokenizer.load()
    return _DEFAULT
