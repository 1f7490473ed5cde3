"""Comparison of a text encoder with a PyTorch `transformers.BertModel` fixture.

The fixture is written by `experiments/probes/record_text_reference.py` (see its docstring for the layout):
reference word-piece ids and the last hidden states at real tokens, plus mean-pooled sentence
embeddings. `compare_with_reference` tokenises and encodes the fixture's sentences with our code and
reports the largest absolute differences; tokenisation must match exactly.
"""

from __future__ import annotations

import dataclasses
import io
import json
from pathlib import Path

import numpy as np

from jaxschur.core.io import atomic_write_bytes

DEFAULT_FIXTURE = Path(__file__).resolve().parents[2] / "tests" / "fixtures" / "minilm_reference.npz"


@dataclasses.dataclass(frozen=True)
class Reference:
    sentences: tuple[str, ...]
    ids: list[list[int]]  # unpadded ids per sentence
    states: list[np.ndarray]  # (S_i, D) float32 per sentence
    sentence_embedding: np.ndarray  # (B, D)
    meta: dict


def write_reference(
    path: str | Path,
    sentences,
    input_ids: np.ndarray,
    attention_mask: np.ndarray,
    hidden: np.ndarray,
    sentence_embedding: np.ndarray,
    meta: dict,
) -> Path:
    """Write a fixture atomically. input_ids, attention_mask (B, S) right-padded; hidden (B, S, D); only
    the real tokens' states are kept (float32), row after row."""

    mask = np.asarray(attention_mask).astype(bool)
    lengths = mask.sum(1)
    assert all(mask[i, :n].all() for i, n in enumerate(lengths)), "padding must be on the right"
    buf = io.BytesIO()
    np.savez_compressed(
        buf,
        sentences=np.array(list(sentences)),
        input_ids=np.asarray(input_ids).astype(np.int32),
        attention_mask=mask.astype(np.int8),
        lengths=lengths.astype(np.int32),
        states=np.concatenate([np.asarray(hidden)[i, :n] for i, n in enumerate(lengths)]).astype(np.float32),
        sentence_embedding=np.asarray(sentence_embedding, np.float32),
        meta=np.array(json.dumps(meta)),
    )
    return atomic_write_bytes(path, buf.getvalue())


def load_reference(path: str | Path = DEFAULT_FIXTURE) -> Reference:
    with np.load(path, allow_pickle=False) as z:
        lengths = z["lengths"].astype(int)
        offsets = np.concatenate([[0], np.cumsum(lengths)])
        return Reference(
            sentences=tuple(str(s) for s in z["sentences"]),
            ids=[z["input_ids"][i, :n].tolist() for i, n in enumerate(lengths)],
            states=[z["states"][a:b] for a, b in zip(offsets[:-1], offsets[1:])],
            sentence_embedding=z["sentence_embedding"],
            meta=json.loads(str(z["meta"])),
        )


def compare_with_reference(encoder, ref: Reference) -> dict:
    """-> {"sentences", "ids_match", "ids_mismatched" (sentence indices), "max_abs_diff" (states at real
    tokens), "max_abs_diff_sentence_embedding"}. States are compared only where the ids match."""
    ours_ids = encoder.vocab.token_ids(ref.sentences)
    bad = [i for i, (a, b) in enumerate(zip(ours_ids, ref.ids)) if a != b]
    states, mask = encoder.encode(ref.sentences)  # (B, S, D), (B, S)
    sentence = encoder.embed(ref.sentences)  # (B, D)
    diffs = [float(np.abs(states[i][mask[i]] - ref.states[i]).max()) for i in range(len(ref.sentences)) if i not in bad]
    return {
        "sentences": len(ref.sentences),
        "ids_match": not bad,
        "ids_mismatched": bad,
        "max_abs_diff": max(diffs) if diffs else float("nan"),
        "max_abs_diff_sentence_embedding": float(np.abs(sentence - ref.sentence_embedding).max()),
    }
