"""Text states of a whole dataset, encoded once per dataset version and encoder, kept in one file.

The frozen encoder's output depends only on the caption, so training never needs to run it: every
distinct caption of the store is encoded once and its real tokens' states are kept. File layout
(safetensors, readable with numpy alone, in the spirit of the store's shards):
  states   (N_tokens, D) float16 (default; float32 on request): the real tokens of every distinct
           caption, row after row ([CLS] ... [SEP], no padding). float16 keeps ~3 significant
           digits; the states lie within a few units, far from its 65504 range.
  offsets  (N + 1,) int64: caption r is states[offsets[r]:offsets[r+1]]
  metadata: format, dataset_key, encoder (its fingerprint), encoder_name, dim, dtype,
            texts (JSON list, row order), clips (JSON {clip id: [row of each caption]})
The *dataset key* is sha256 over the sorted (clip id, captions) pairs: the store's manifest has no
version number, and these pairs are all the cache depends on (adding clips or `update_clip` of
captions changes it; new streams or curation do not). `build_text_cache` reuses a file whose
dataset key, encoder fingerprint and dtype match, and rebuilds it otherwise. The write is atomic
(core.io). Reading memory-maps `states`, so a large cache costs no RAM until rows are gathered.
"""

from __future__ import annotations

import hashlib
import json
import struct
from pathlib import Path
from typing import Sequence

import numpy as np
from safetensors.numpy import save_file

from jaxschur.core.io import atomic_write
from jaxschur.text.vocab import DEFAULT_BUCKET, bucket_len

FORMAT = "jaxschur-text-cache-1"
CACHE_DIR = "text_cache"  # default folder inside the store
_CHUNK = 256  # captions per encode call while building (bounds the padded float32 batch)
_ST_DTYPES = {"F16": np.float16, "F32": np.float32, "I64": np.int64}


def dataset_text_key(store) -> str:
    """sha256 of the sorted (clip id, captions) pairs of a DatasetStore (the cache's dataset version)."""
    pairs = sorted((r.id, list(r.captions)) for r in store.clips())
    return hashlib.sha256(json.dumps(pairs, ensure_ascii=False, separators=(",", ":")).encode("utf-8")).hexdigest()


def default_cache_path(store, encoder) -> Path:
    """<store>/text_cache/<encoder name>-<max_len>.safetensors."""
    return Path(store.root) / CACHE_DIR / f"{encoder.name}-{encoder.max_len}.safetensors"


def _read_header(path: Path) -> tuple[dict, dict, int]:
    """safetensors header -> (tensor entries, metadata, byte offset of the data section)."""
    with open(path, "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        header = json.loads(f.read(n))
    return {k: v for k, v in header.items() if k != "__metadata__"}, header.get("__metadata__", {}), 8 + n


class TextCache:
    """A cache file opened for reading; `batch(rows)` gathers padded states for training."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        entries, meta, data_start = _read_header(self.path)
        if meta.get("format") != FORMAT:
            raise ValueError(f"{self.path}: not a text cache (format {meta.get('format')!r}, expected {FORMAT!r})")
        self.meta = meta
        self.dataset_key, self.encoder, self.encoder_name = meta["dataset_key"], meta["encoder"], meta["encoder_name"]
        self.dim, self.dtype = int(meta["dim"]), meta["dtype"]
        self.texts: tuple[str, ...] = tuple(json.loads(meta["texts"]))
        self.clip_rows: dict[str, list[int]] = json.loads(meta["clips"])
        self._row = {t: i for i, t in enumerate(self.texts)}

        def tensor(name):
            e = entries[name]
            dtype, shape, (a, b) = np.dtype(_ST_DTYPES[e["dtype"]]), tuple(e["shape"]), e["data_offsets"]
            if b == a:
                return np.zeros(shape, dtype)
            return np.memmap(self.path, dtype=dtype, mode="r", offset=data_start + a, shape=shape)

        self.states = tensor("states")  # (N_tokens, D), memory-mapped
        self.offsets = np.asarray(tensor("offsets"), np.int64)  # (N + 1,)
        assert self.states.shape[1:] == (self.dim,) and self.offsets.shape == (len(self.texts) + 1,), (
            self.states.shape,
            self.offsets.shape,
        )

    def __len__(self) -> int:
        return len(self.texts)

    @property
    def lengths(self) -> np.ndarray:
        """(N,) int64 token count of each row."""
        return np.diff(self.offsets)

    def row(self, text: str) -> int:
        try:
            return self._row[text]
        except KeyError:
            raise KeyError(f"caption {text!r} is not in {self.path}") from None

    def rows(self, clip_id: str) -> list[int]:
        """Rows of the clip's captions, in the clip's caption order."""
        try:
            return self.clip_rows[clip_id]
        except KeyError:
            raise KeyError(f"clip {clip_id!r} is not in {self.path}") from None

    def tokens(self, row: int) -> np.ndarray:
        """(S_row, D) float32 states of one row."""
        return np.asarray(self.states[self.offsets[row] : self.offsets[row + 1]], np.float32)

    def batch(
        self, rows: Sequence[int], *, pad_to: int | None = None, bucket: int = DEFAULT_BUCKET
    ) -> tuple[np.ndarray, np.ndarray]:
        """Rows -> (states (B, S, D) float32, 0 at padding; mask (B, S) bool), S = `pad_to` or the
        longest row rounded up to a multiple of `bucket`."""
        lens = self.lengths[np.asarray(rows, np.int64)] if len(rows) else np.zeros(0, np.int64)
        longest = int(lens.max(initial=1))
        s = bucket_len(longest, bucket, 1 << 30) if pad_to is None else int(pad_to)
        if s < longest:
            raise ValueError(f"pad_to={s} is shorter than the longest row ({longest} tokens)")
        states = np.zeros((len(rows), s, self.dim), np.float32)  # (B, S, D)
        mask = np.zeros((len(rows), s), bool)  # (B, S)
        for i, (r, n) in enumerate(zip(rows, lens)):
            states[i, :n] = self.states[self.offsets[r] : self.offsets[r + 1]]
            mask[i, :n] = True
        return states, mask


def load_text_cache(path: str | Path) -> TextCache:
    return TextCache(path)


def _matches(path: Path, dataset_key: str, encoder, dtype: str) -> bool:
    try:
        _, meta, _ = _read_header(path)
    except (OSError, ValueError, struct.error):
        return False
    return (meta.get("format"), meta.get("dataset_key"), meta.get("encoder"), meta.get("dtype")) == (
        FORMAT,
        dataset_key,
        encoder.fingerprint,
        dtype,
    )


def build_text_cache(
    store, encoder, out_path: str | Path | None = None, *, dtype: str = "float16", force: bool = False
) -> TextCache:
    """Encode every distinct caption of `store` (a DatasetStore) with `encoder` and write the cache
    atomically to `out_path` (default `default_cache_path`). A file already there with the same
    dataset key, encoder fingerprint and dtype is reused unless `force`."""
    if dtype not in ("float16", "float32"):
        raise ValueError(f"dtype must be 'float16' or 'float32', got {dtype!r}")
    path = Path(out_path) if out_path is not None else default_cache_path(store, encoder)
    key = dataset_text_key(store)
    if not force and path.is_file() and _matches(path, key, encoder, dtype):
        return TextCache(path)

    recs = store.clips()
    # Row order: by length then text (deterministic; similar lengths share a chunk, so little padding).
    texts = sorted({c for r in recs for c in r.captions}, key=lambda t: (len(t), t))
    row = {t: i for i, t in enumerate(texts)}
    parts, lengths = [], []
    for start in range(0, len(texts), _CHUNK):
        states, mask = encoder.encode(texts[start : start + _CHUNK])  # (n, S, D), (n, S)
        for st, m in zip(states, mask):
            parts.append(st[m].astype(dtype))  # (S_row, D): real tokens are a prefix
            lengths.append(int(m.sum()))
    flat = np.concatenate(parts, axis=0) if parts else np.zeros((0, encoder.dim), dtype)  # (N_tokens, D)
    offsets = np.concatenate([[0], np.cumsum(lengths, dtype=np.int64)]).astype(np.int64)  # (N + 1,)
    meta = {
        "format": FORMAT,
        "dataset_key": key,
        "encoder": encoder.fingerprint,
        "encoder_name": encoder.name,
        "dim": str(encoder.dim),
        "dtype": dtype,
        "max_len": str(encoder.max_len),
        "texts": json.dumps(texts, ensure_ascii=False),
        "clips": json.dumps({r.id: [row[c] for c in r.captions] for r in recs}, ensure_ascii=False),
    }
    atomic_write(
        path, lambda tmp: save_file({"states": np.ascontiguousarray(flat), "offsets": offsets}, tmp, metadata=meta)
    )
    return TextCache(path)
