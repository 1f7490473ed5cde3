"""Generation metrics of Guo et al. 2022 (HumanML3D, "Generating Diverse and Natural 3D Human Motions
from Text"), in float64 numpy, and the evaluation protocol around them.

Definitions (as in their `utils/metrics.py` and `motion_loaders` evaluation loop):
  * R-precision: the data is shuffled and cut into batches of 32 (the remainder dropped); in each
    batch the Euclidean distance matrix text x motion is ranked per text, and top-k counts a hit
    when the text's own motion is among its k nearest (k = 1, 2, 3, cumulative).
  * matching score: the mean distance between each text and its own motion, over the same batches.
  * FID: Frechet distance between Gaussians fit to generated and real motion embeddings,
    |mu1 - mu2|^2 + tr(S1 + S2 - 2 (S1 S2)^(1/2)), covariances with np.cov (ddof 1).
  * diversity: mean distance over 300 random pairs (two index draws without replacement).
  * multimodality: per text, mean distance over 10 random pairs of its samples (Guo et al. generate
    30 samples for each of 100 texts), averaged over texts.
  * 20 repetitions; each metric reports the mean and 1.96 * std / sqrt(20) (np.std, ddof 0).
The trace of the matrix square root avoids scipy: tr (S1 S2)^(1/2) = tr (A S2 A)^(1/2) with
A = S1^(1/2), the eigenvalues of S1 S2 being those of the symmetric PSD A S2 A (both via eigh).

Departures, because generated motion comes in as a fixed set here: Guo et al. regenerate every
repetition, so their FID varies between repetitions; with one given set, the repetitions vary the
R-precision batches, the caption drawn for motions with several, and the random pairs, and FID's
interval is 0 (pass several generated sets as repetitions through `evaluate_embeddings` to get
one). Smaller sets than the protocol needs are scored with what there is: R-precision batches of
min(32, N) (reported as "r_batch"; chance top-k is k / r_batch), min(300, N) diversity pairs.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

R_BATCH = 32
TOP_K = 3
DIVERSITY_PAIRS = 300
MM_TIMES = 10
REPEATS = 20
KEYS = ("r1", "r2", "r3", "fid", "matching", "diversity", "multimodality")


# ----------------------------------------------------------------------------------- primitives


def distance_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distances (N, D) x (M, D) -> (N, M) float64."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    d2 = np.sum(a * a, 1)[:, None] - 2.0 * a @ b.T + np.sum(b * b, 1)[None, :]
    return np.sqrt(np.maximum(d2, 0.0))


def top_k_hits(dist: np.ndarray, top_k: int = TOP_K) -> np.ndarray:
    """Square distance matrix (B, B), row i's positive at column i -> (B, top_k) bool, cumulative:
    [i, k] is True when motion i ranks within the k + 1 nearest of text i (ties broken by index)."""
    order = np.argsort(dist, axis=1, kind="stable")  # (B, B)
    hit = order[:, :top_k] == np.arange(dist.shape[0])[:, None]  # (B, min(top_k, B))
    if hit.shape[1] < top_k:  # fewer candidates than k: the positive is always within the k nearest
        hit = np.concatenate([hit, np.zeros((hit.shape[0], top_k - hit.shape[1]), bool)], axis=1)
    return np.cumsum(hit, axis=1) > 0


def r_precision(
    text: np.ndarray, motion: np.ndarray, batch: int = R_BATCH, top_k: int = TOP_K, order: np.ndarray | None = None
) -> tuple[np.ndarray, float]:
    """(top-k fractions (top_k,), matching score) over consecutive batches of `order` (default the
    given order; pass a permutation to shuffle). Rows i of text and motion are a pair."""
    n = text.shape[0]
    assert motion.shape[0] == n and batch >= 1, (text.shape, motion.shape, batch)
    order = np.arange(n) if order is None else np.asarray(order)
    used = (n // batch) * batch
    if used == 0:
        raise ValueError(f"R-precision needs at least {batch} pairs, got {n}")
    hits, match = np.zeros(top_k), 0.0
    for i in range(0, used, batch):
        idx = order[i : i + batch]
        dist = distance_matrix(text[idx], motion[idx])  # (batch, batch)
        hits += top_k_hits(dist, top_k).sum(axis=0)
        match += float(np.trace(dist))
    return hits / used, match / used


def _sqrtm_psd(s: np.ndarray) -> np.ndarray:
    w, v = np.linalg.eigh((s + s.T) / 2.0)
    return (v * np.sqrt(np.maximum(w, 0.0))[None, :]) @ v.T


def frechet_distance(mu1, sigma1, mu2, sigma2) -> float:
    """|mu1 - mu2|^2 + tr(S1) + tr(S2) - 2 tr (S1 S2)^(1/2), for PSD covariances, in float64."""
    mu1, mu2 = np.asarray(mu1, np.float64), np.asarray(mu2, np.float64)
    s1, s2 = np.asarray(sigma1, np.float64), np.asarray(sigma2, np.float64)
    a = _sqrtm_psd(s1)
    m = a @ s2 @ a
    w = np.linalg.eigvalsh((m + m.T) / 2.0)
    tr_sqrt = float(np.sum(np.sqrt(np.maximum(w, 0.0))))
    diff = mu1 - mu2
    return max(0.0, float(diff @ diff + np.trace(s1) + np.trace(s2) - 2.0 * tr_sqrt))  # >= 0 but for rounding


def gaussian_stats(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, D) -> mean (D,), covariance (D, D) (np.cov, ddof 1), float64."""
    x = np.asarray(x, np.float64)
    return x.mean(axis=0), np.cov(x, rowvar=False)


def fid(a: np.ndarray, b: np.ndarray) -> float:
    """FID between two embedding sets (N, D) and (M, D)."""
    return frechet_distance(*gaussian_stats(a), *gaussian_stats(b))


def diversity(x: np.ndarray, pairs: int = DIVERSITY_PAIRS, rng=None) -> float:
    """Mean distance between min(pairs, N) random pairs of rows of x (N, D)."""
    rng = np.random.default_rng(rng)
    x = np.asarray(x, np.float64)
    k = min(pairs, x.shape[0])
    first, second = rng.choice(x.shape[0], k, replace=False), rng.choice(x.shape[0], k, replace=False)
    return float(np.linalg.norm(x[first] - x[second], axis=1).mean())


def multimodality(x: np.ndarray, times: int = MM_TIMES, rng=None) -> float:
    """x (N_texts, N_samples, D): mean over texts of the mean distance of min(times, N_samples) random
    pairs of that text's samples (Guo et al. draw the pair indices once for all texts)."""
    rng = np.random.default_rng(rng)
    x = np.asarray(x, np.float64)
    assert x.ndim == 3 and x.shape[1] >= 2, x.shape
    k = min(times, x.shape[1])
    first, second = rng.choice(x.shape[1], k, replace=False), rng.choice(x.shape[1], k, replace=False)
    return float(np.linalg.norm(x[:, first] - x[:, second], axis=-1).mean())


def mean_ci95(values: Sequence[float]) -> tuple[float, float]:
    """(mean, 1.96 * std / sqrt(n)) with np.std (ddof 0), as Guo et al.'s `get_metric_statistics`."""
    v = np.asarray(values, np.float64)
    return float(v.mean()), float(1.96 * v.std() / np.sqrt(v.size))


# ------------------------------------------------------------------------------------- protocol


def evaluate_embeddings(
    text_sets: Sequence[np.ndarray],
    motion: np.ndarray | Sequence[np.ndarray],
    real: np.ndarray | None = None,
    mm: np.ndarray | None = None,
    *,
    repeats: int = REPEATS,
    seed: int = 0,
    r_batch: int = R_BATCH,
    diversity_pairs: int = DIVERSITY_PAIRS,
    mm_times: int = MM_TIMES,
) -> dict:
    """The protocol on embeddings.

    text_sets: per motion i, the embeddings (K_i, D) of its captions; each repetition draws one.
    motion: (N, D) generated (or real) motion embeddings, or a list of `repeats` such arrays (one
    generated set per repetition, as Guo et al.). real: (M, D) real test-motion embeddings for FID
    (None: no FID). mm: (N_texts, N_samples, D) for multimodality (None: not reported).
    Returns {key: mean, ..., "ci95": {key: half-width}, "n", "repeats", "r_batch"}; keys missing
    their inputs are None.
    """
    sets = [np.asarray(motion)] * repeats if isinstance(motion, np.ndarray) else [np.asarray(m) for m in motion]
    if len(sets) != repeats:
        raise ValueError(f"{len(sets)} generated sets for {repeats} repetitions")
    n = sets[0].shape[0]
    if len(text_sets) != n or any(m.shape[0] != n for m in sets):
        raise ValueError(f"{len(text_sets)} texts for {[m.shape[0] for m in sets]} motions")
    text_sets = [np.asarray(t, np.float64).reshape(-1, sets[0].shape[1]) for t in text_sets]
    if any(t.shape[0] == 0 for t in text_sets):
        raise ValueError("a motion has no caption")
    b = min(r_batch, n)
    real_stats = gaussian_stats(real) if real is not None else None
    per = {k: [] for k in KEYS}
    for rep in range(repeats):
        # one stream per purpose, so rows of the same size share batches and pairs whatever their captions
        rng_text, rng_order, rng_div, rng_mm = (np.random.default_rng([seed, rep, k]) for k in range(4))
        emb = sets[rep]
        text = np.stack([t[rng_text.integers(t.shape[0])] for t in text_sets])  # (N, D)
        topk, match = r_precision(text, emb, b, TOP_K, order=rng_order.permutation(n))
        per["r1"].append(topk[0]), per["r2"].append(topk[1]), per["r3"].append(topk[2])
        per["matching"].append(match)
        per["diversity"].append(diversity(emb, diversity_pairs, rng_div))
        if real_stats is not None:
            per["fid"].append(frechet_distance(*gaussian_stats(emb), *real_stats))
        if mm is not None:
            per["multimodality"].append(multimodality(mm, mm_times, rng_mm))
    out: dict = {"ci95": {}}
    for k in KEYS:
        if per[k]:
            out[k], out["ci95"][k] = mean_ci95(per[k])
        else:
            out[k], out["ci95"][k] = None, None
    out.update(n=int(n), repeats=int(repeats), r_batch=int(b))
    return out


def _text_sets(evaluator, texts) -> list[np.ndarray]:
    """texts: per motion a caption or a sequence of captions -> per motion (K_i, latent), unique captions embedded once."""
    groups = [[t] if isinstance(t, str) else list(t) for t in texts]
    unique = sorted({c for g in groups for c in g})
    emb = evaluator.embed_texts(unique) if unique else np.zeros((0, evaluator.cfg.latent), np.float32)
    where = {c: i for i, c in enumerate(unique)}
    return [emb[[where[c] for c in g]] for g in groups]


def evaluate_motions(evaluator, texts, motions, real=None, mm_motions: dict | None = None, **kw) -> dict:
    """Score generated motions with a trained `Evaluator`.

    texts: per motion its caption (str), or its captions (a random one per repetition).
    motions: robot `Motion`s or un-normalised canonical frames (T_i, E), one per text; or a list of
    `repeats` such lists (a fresh generated set for each repetition). real: the same for ground
    truth test motion (for FID). mm_motions: {caption: [samples]}, every caption with the same
    number of samples (extra samples are dropped). kw: `evaluate_embeddings` options.
    """
    sets = [list(m) for m in motions] if motions and isinstance(motions[0], (list, tuple)) else [list(motions)]
    if any(len(texts) != len(m) for m in sets):
        raise ValueError(f"{len(texts)} texts for {[len(m) for m in sets]} motions")
    real_emb = evaluator.embed_motions(list(real)) if real is not None else None
    mm = None
    if mm_motions:
        k = min(len(v) for v in mm_motions.values())
        if k < 2:
            raise ValueError("multimodality needs at least 2 samples per caption")
        flat = [m for v in mm_motions.values() for m in list(v)[:k]]
        mm = evaluator.embed_motions(flat).reshape(len(mm_motions), k, -1)  # (N_texts, N_samples, latent)
    emb = [evaluator.embed_motions(m) for m in sets]
    return evaluate_embeddings(_text_sets(evaluator, texts), emb[0] if len(emb) == 1 else emb, real_emb, mm, **kw)


def real_set(store, split: str, layout, max_len: int) -> tuple[list[tuple[str, ...]], list[np.ndarray], list[str]]:
    """Ground truth of a split: (captions per clip, first max_len canonical frames per clip, clip ids),
    for the robot clips with at least one caption."""
    from jaxschur.evaluate.data import as_frames

    texts, frames, ids = [], [], []
    for r in store.clips(split=split, stream="robot"):
        if not r.captions:
            continue
        texts.append(tuple(r.captions))
        frames.append(as_frames(store.load_robot(r.id), layout, max_len))
        ids.append(r.id)
    if not ids:
        raise ValueError(f"{store.root}: no captioned robot clips in split {split!r}")
    return texts, frames, ids


def score_real(evaluator, store, split: str = "test", max_clips: int | None = None, **kw) -> dict:
    """The reference row: ground-truth motion of `split` (its first `max_clips` clips, the captions a
    generated row with `max_captions` draws for) scored like generated motion (FID against itself)."""
    texts, frames, _ = real_set(store, split, evaluator.layout, evaluator.cfg.max_len)
    texts, frames = texts[:max_clips], frames[:max_clips]
    emb = evaluator.embed_frames(frames)
    return evaluate_embeddings(_text_sets(evaluator, texts), emb, emb, None, **kw)
