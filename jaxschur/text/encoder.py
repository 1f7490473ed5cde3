"""The frozen text encoder behind one small interface, chosen by name in a config.

`load_text_encoder(TextEncoderConfig(name="minilm"))` returns an object with `.dim`, `.max_len`,
`.name`, `.fingerprint` (changes when the weights, tokenizer or max_len change; the text cache keys on
it), `.encode(texts) -> (states (B, S, D) float32, mask (B, S) bool)` (word-level last hidden states,
0 at padding, S = the batch's longest text rounded up to the bucket) and `.embed(texts) -> (B, D)`
(L2-normalised sentence embedding). Another encoder plugs in through `register_text_encoder`.

The paper's encoder is T5-XL, which cannot be had offline; DESIGN.md's substitute is
all-MiniLM-L6-v2 (6-layer BERT, 384 wide), a real pretrained word-level prefix. The forward is jitted
once per (batch bucket, length bucket): batches are cut into chunks of `batch_size` texts, each chunk
padded to a power-of-two row count and a multiple-of-`bucket` length.
"""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path
from typing import Callable, Protocol, Sequence

import jax
import numpy as np

from jaxschur.core.compile_cache import rows_bucket
from jaxschur.text import assets, minilm
from jaxschur.text.vocab import DEFAULT_BUCKET, DEFAULT_MAX_LEN, Vocab, bucket_len


@dataclasses.dataclass(frozen=True)
class TextEncoderConfig:
    """name: a key of ENCODERS. max_len: truncation in tokens ([CLS] and [SEP] included). bucket: lengths
    are padded to a multiple of it. batch_size: texts per forward call. model_dir: override the files'
    folder (default: $JAXSCHUR_MINILM_DIR, else the installed package)."""

    name: str = "minilm"
    max_len: int = DEFAULT_MAX_LEN
    bucket: int = DEFAULT_BUCKET
    batch_size: int = 64
    model_dir: str | None = None


class TextEncoder(Protocol):
    name: str
    dim: int
    max_len: int

    @property
    def fingerprint(self) -> str: ...

    def encode(self, texts: Sequence[str]) -> tuple[np.ndarray, np.ndarray]: ...

    def embed(self, texts: Sequence[str]) -> np.ndarray: ...


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()


class MiniLMEncoder:
    """all-MiniLM-L6-v2 in pure JAX (jaxschur.text.minilm) with its WordPiece vocabulary."""

    def __init__(
        self, cfg: TextEncoderConfig, files: Path, params: minilm.Params, bert_cfg: minilm.BertConfig, vocab: Vocab
    ):
        if cfg.max_len > bert_cfg.max_positions:
            raise ValueError(f"max_len {cfg.max_len} exceeds the model's {bert_cfg.max_positions} positions")
        self.cfg, self.files, self.bert_cfg, self.vocab = cfg, files, bert_cfg, vocab
        self.name, self.dim, self.max_len = cfg.name, bert_cfg.width, cfg.max_len
        self.params = jax.device_put(params)
        self._forward = minilm.make_forward(bert_cfg)
        self._fingerprint: str | None = None

    @classmethod
    def load(cls, cfg: TextEncoderConfig) -> MiniLMEncoder:
        files = assets.minilm_dir(cfg.model_dir)
        params, bert_cfg = minilm.load_bert_params(files)
        return cls(cfg, files, params, bert_cfg, Vocab.from_file(files / "tokenizer.json", cfg.max_len, cfg.bucket))

    @property
    def fingerprint(self) -> str:
        """sha256 over the encoder's name, max_len and the bytes of its three files."""
        if self._fingerprint is None:
            h = hashlib.sha256(f"{self.name}:{self.max_len}".encode())
            for f in assets.REQUIRED:
                h.update(_file_sha256(self.files / f).encode())
            self._fingerprint = h.hexdigest()
        return self._fingerprint

    def forward(self, ids: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Token ids (B, S) int32 and mask (B, S) bool -> (states (B, S, D), sentence (B, D)) float32.
        No bucketing here: each new (B, S) compiles once."""
        st, se = self._forward(self.params, np.asarray(ids, np.int32), np.asarray(mask, bool))
        return np.asarray(st), np.asarray(se)

    def _run(self, texts: Sequence[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """-> states (B, S, D) float32, mask (B, S) bool, sentence (B, D) float32."""
        texts = list(texts)
        if not texts:
            return np.zeros((0, 1, self.dim), np.float32), np.zeros((0, 1), bool), np.zeros((0, self.dim), np.float32)
        lens = [len(r) for r in self.vocab.token_ids(texts)]
        s_all = bucket_len(max(lens), self.cfg.bucket, self.max_len)
        states = np.zeros((len(texts), s_all, self.dim), np.float32)  # (B, S, D)
        mask = np.zeros((len(texts), s_all), bool)  # (B, S)
        sentence = np.zeros((len(texts), self.dim), np.float32)  # (B, D)
        bs = self.cfg.batch_size
        for start in range(0, len(texts), bs):
            chunk = texts[start : start + bs]
            tok = self.vocab.tokenize(chunk)  # (n, S_chunk), S_chunk <= s_all
            n, s = tok.ids.shape
            rows = rows_bucket(n, bs)
            ids = np.full((rows, s), self.vocab.pad_id, np.int32)  # (rows, S)
            m = np.zeros((rows, s), bool)
            ids[:n], m[:n] = tok.ids, tok.mask
            st, se = self.forward(ids, m)
            states[start : start + n, :s] = st[:n]
            mask[start : start + n, :s] = tok.mask
            sentence[start : start + n] = se[:n]
        return states, mask, sentence

    def encode(self, texts: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """Texts -> (states (B, S, D) float32, 0 at padding; mask (B, S) bool)."""
        states, mask, _ = self._run(texts)
        return states, mask

    def embed(self, texts: Sequence[str]) -> np.ndarray:
        """Texts -> (B, D) float32 unit-norm sentence embeddings (mean pooling, as sentence-transformers)."""
        return self._run(texts)[2]


ENCODERS: dict[str, Callable[[TextEncoderConfig], TextEncoder]] = {"minilm": MiniLMEncoder.load}


def register_text_encoder(name: str, loader: Callable[[TextEncoderConfig], TextEncoder]) -> None:
    """Make `TextEncoderConfig(name=name)` load through `loader(cfg)`."""
    ENCODERS[name] = loader


def load_text_encoder(cfg: TextEncoderConfig | None = None) -> TextEncoder:
    """The encoder named by cfg.name (default: all-MiniLM-L6-v2, max_len 128)."""
    cfg = TextEncoderConfig() if cfg is None else cfg
    try:
        loader = ENCODERS[cfg.name]
    except KeyError:
        raise ValueError(f"unknown text encoder {cfg.name!r}; choose from {sorted(ENCODERS)}") from None
    return loader(cfg)
