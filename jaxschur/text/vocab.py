"""WordPiece tokenisation of captions with the `tokenizers` package, read from the model's tokenizer.json.

The file is all-MiniLM-L6-v2's (BERT uncased: lowercase, accents kept, [CLS] ... [SEP]). It pads and
truncates every input to 128 on its own; here its padding is switched off and the batch is padded by
hand to a *bucket*: the batch's longest sequence rounded up to a multiple of `bucket` (16 by default)
and capped at `max_len`, so a jitted encoder compiles once per bucket, not once per length.
Truncation keeps the first `max_len - 2` word pieces and the closing [SEP], as Hugging Face's
`truncation=True, max_length=max_len` does. Departure: sentence-transformers truncates this model at
256 word pieces; captions are far shorter and 128 is the default here.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Sequence

import numpy as np
from tokenizers import Tokenizer

DEFAULT_MAX_LEN = 128
DEFAULT_BUCKET = 16


@dataclasses.dataclass(frozen=True)
class TokenBatch:
    """ids (B, S) int32 word-piece ids (pad id where masked), mask (B, S) bool (True = real token)."""

    ids: np.ndarray
    mask: np.ndarray

    @property
    def lengths(self) -> np.ndarray:
        """(B,) int32 number of real tokens per row, [CLS] and [SEP] included."""
        return self.mask.sum(axis=1).astype(np.int32)


def bucket_len(n: int, bucket: int, max_len: int) -> int:
    """n rounded up to a multiple of `bucket` (at least one bucket), capped at max_len."""
    return min(max(-(-n // bucket), 1) * bucket, max_len)


class Vocab:
    """A tokenizer.json read once; `tokenize(texts)` gives a padded TokenBatch."""

    def __init__(self, tokenizer: Tokenizer, max_len: int = DEFAULT_MAX_LEN, bucket: int = DEFAULT_BUCKET):
        if max_len < 2 or bucket < 1:
            raise ValueError(f"max_len must be >= 2 and bucket >= 1, got {max_len}, {bucket}")
        self._tok = tokenizer
        self.max_len, self.bucket = int(max_len), int(bucket)
        self.pad_id = tokenizer.token_to_id("[PAD]")
        if self.pad_id is None:
            raise ValueError("tokenizer.json has no [PAD] token")
        self._tok.no_padding()
        self._tok.enable_truncation(max_length=self.max_len)

    @classmethod
    def from_file(cls, path: str | Path, max_len: int = DEFAULT_MAX_LEN, bucket: int = DEFAULT_BUCKET) -> Vocab:
        return cls(Tokenizer.from_file(str(path)), max_len, bucket)

    @property
    def size(self) -> int:
        """V, the vocabulary size."""
        return self._tok.get_vocab_size()

    def token_ids(self, texts: Sequence[str]) -> list[list[int]]:
        """Unpadded ids of each text, [CLS] ... [SEP], truncated to max_len."""
        if isinstance(texts, str):
            raise TypeError("tokenize takes a list of strings, not one string")
        return [e.ids for e in self._tok.encode_batch(list(texts))]

    def tokenize(self, texts: Sequence[str], *, pad_to: int | None = None) -> TokenBatch:
        """Texts -> TokenBatch padded to `pad_to` (>= the longest row, <= max_len) or to the bucket."""
        rows = self.token_ids(texts)
        longest = max((len(r) for r in rows), default=1)
        s = bucket_len(longest, self.bucket, self.max_len) if pad_to is None else int(pad_to)
        if s < longest or s > self.max_len:
            raise ValueError(f"pad_to={s} must lie in [{longest}, {self.max_len}]")
        ids = np.full((len(rows), s), self.pad_id, np.int32)  # (B, S)
        mask = np.zeros((len(rows), s), bool)  # (B, S)
        for i, r in enumerate(rows):
            ids[i, : len(r)] = r
            mask[i, : len(r)] = True
        return TokenBatch(ids, mask)
