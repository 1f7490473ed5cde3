"""Generation metrics (jaxschur.evaluate.metrics): FID, R-precision, matching, diversity, multimodality and
the repetition protocol, against their definitions written out naively; the results table."""

import json

import numpy as np
import pytest

from jaxschur.evaluate import metrics as M
from jaxschur.evaluate import report


def _naive_r_precision(text, motion, order, batch, top_k=3):
    """Guo et al.'s loop, one text at a time with Python sorting."""
    hits, match, used = np.zeros(top_k), 0.0, 0
    for start in range(0, len(order) - batch + 1, batch):
        idx = order[start : start + batch]
        for a, i in enumerate(idx):
            d = [float(np.sqrt(np.sum((text[i] - motion[j]) ** 2))) for j in idx]
            rank = sorted(range(batch), key=lambda b: (d[b], b)).index(a)
            hits += np.array([rank <= k for k in range(top_k)], float)
            match += d[a]
            used += 1
    return hits / used, match / used


def _naive_fid(a, b):
    mu1, mu2 = a.mean(0), b.mean(0)
    s1, s2 = np.cov(a, rowvar=False), np.cov(b, rowvar=False)
    tr_sqrt = np.sum(np.sqrt(np.linalg.eigvals(s1 @ s2).real.clip(min=0)))  # eigenvalues of S1 S2 are real, >= 0
    return float(np.sum((mu1 - mu2) ** 2) + np.trace(s1) + np.trace(s2) - 2 * tr_sqrt)


def test_fid_zero_on_itself_and_grows_with_mean_shift():
    x = np.random.default_rng(0).normal(size=(500, 8))
    assert M.fid(x, x) == pytest.approx(0.0, abs=1e-9)
    shifts = [0.1, 0.5, 1.0, 2.0]
    values = [M.fid(x, x + s) for s in shifts]
    assert all(a < b for a, b in zip(values, values[1:]))
    for s, v in zip(shifts, values):  # same covariance: FID = |shift|^2 = 8 s^2
        assert v == pytest.approx(8 * s * s, rel=1e-6)


def test_fid_matches_naive_and_scipy():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(300, 6)) @ rng.normal(size=(6, 6))
    b = 0.5 + rng.normal(size=(200, 6)) @ rng.normal(size=(6, 6))
    assert M.fid(a, b) == pytest.approx(_naive_fid(a, b), rel=1e-8)
    linalg = pytest.importorskip("scipy.linalg")
    s1, s2 = np.cov(a, rowvar=False), np.cov(b, rowvar=False)
    ref = np.sum((a.mean(0) - b.mean(0)) ** 2) + np.trace(s1 + s2 - 2 * linalg.sqrtm(s1 @ s2).real)
    assert M.fid(a, b) == pytest.approx(ref, rel=1e-7)


def test_r_precision_perfect_and_random():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(320, 16))
    topk, match = M.r_precision(x, x, order=rng.permutation(320))
    np.testing.assert_allclose(topk, 1.0)
    assert match == pytest.approx(0.0, abs=1e-6)
    t, m = rng.normal(size=(32 * 400, 16)), rng.normal(size=(32 * 400, 16))
    topk, _ = M.r_precision(t, m)
    np.testing.assert_allclose(topk, np.array([1, 2, 3]) / 32, atol=0.01)  # chance: k / 32


def test_r_precision_and_matching_match_naive():
    rng = np.random.default_rng(3)
    t = rng.normal(size=(100, 5))
    m = t + rng.normal(scale=1.0, size=(100, 5))  # correlated: hits between chance and 1
    order = rng.permutation(100)
    topk, match = M.r_precision(t, m, 32, order=order)
    ref_topk, ref_match = _naive_r_precision(t, m, order, 32)
    np.testing.assert_allclose(topk, ref_topk)
    assert match == pytest.approx(ref_match, rel=1e-10)
    assert 1 / 32 < topk[0] < topk[1] < topk[2] < 1
    np.testing.assert_allclose(M.distance_matrix(t[:3], m[:4]), np.linalg.norm(t[:3, None] - m[None, :4], axis=-1))


def test_diversity_multimodality_ci_match_naive():
    rng = np.random.default_rng(4)
    x = rng.normal(size=(400, 7))
    got = M.diversity(x, 300, np.random.default_rng(9))
    r = np.random.default_rng(9)
    i, j = r.choice(400, 300, replace=False), r.choice(400, 300, replace=False)
    assert got == pytest.approx(np.mean([np.linalg.norm(x[a] - x[b]) for a, b in zip(i, j)]), rel=1e-12)

    mm = rng.normal(size=(20, 30, 7))
    got = M.multimodality(mm, 10, np.random.default_rng(5))
    r = np.random.default_rng(5)
    i, j = r.choice(30, 10, replace=False), r.choice(30, 10, replace=False)
    ref = np.mean([np.mean([np.linalg.norm(mm[t, a] - mm[t, b]) for a, b in zip(i, j)]) for t in range(20)])
    assert got == pytest.approx(ref, rel=1e-12)

    v = rng.normal(size=20)
    mean, ci = M.mean_ci95(v)
    assert mean == pytest.approx(v.mean()) and ci == pytest.approx(1.96 * np.sqrt(np.mean((v - v.mean()) ** 2) / 20))


def test_evaluate_embeddings_protocol():
    rng = np.random.default_rng(6)
    motion = rng.normal(size=(70, 8))
    # each motion has two captions: its own embedding and a slightly moved copy
    texts = [np.stack([m, m + 1e-3]) for m in motion]
    out = M.evaluate_embeddings(texts, motion, motion, rng.normal(size=(5, 4, 8)), repeats=20)
    assert out["r1"] == 1.0 and out["ci95"]["r1"] == 0.0 and out["r_batch"] == 32 and out["n"] == 70
    assert out["fid"] == pytest.approx(0.0, abs=1e-9) and out["matching"] < 1e-2
    assert out["diversity"] > 0 and out["ci95"]["diversity"] > 0 and out["multimodality"] > 0
    # no real set, no mm samples: those metrics are absent, not made up
    noisy = motion + rng.normal(size=motion.shape)
    out = M.evaluate_embeddings(texts, noisy, repeats=5)
    assert out["fid"] is None and out["multimodality"] is None and 1 / 32 < out["r1"] < 1
    # several generated sets (one per repetition) give FID an interval
    sets = [motion + rng.normal(scale=0.3, size=motion.shape) for _ in range(4)]
    out = M.evaluate_embeddings(texts, sets, motion, repeats=4)
    assert out["fid"] > 0 and out["ci95"]["fid"] > 0
    small = M.evaluate_embeddings(texts[:10], motion[:10], repeats=2)  # fewer than 32: one batch of all
    assert small["r_batch"] == 10 and small["r1"] == 1.0
    with pytest.raises(ValueError, match="texts for"):
        M.evaluate_embeddings(texts[:5], motion, repeats=1)


def test_report_merges_rows_and_writes_markdown(tmp_path):
    row = lambda s, v: report.make_row(
        s, {**{k: v for k in M.KEYS}, "ci95": {k: 0.01 for k in M.KEYS}, "n": 3, "repeats": 20}
    )  # noqa: E731
    report.record([row("real", 0.5)], preset="p", results_dir=tmp_path, command="test")
    path, md, rows = report.record(
        [row("ours", 0.4), row("real", 0.6)], preset="p", results_dir=tmp_path, command="test"
    )
    doc = json.loads(path.read_text())
    assert len(doc["runs"]) == 1 and [r["setting"] for r in doc["runs"][0]["rows"]] == ["real", "ours"]
    assert doc["runs"][0]["rows"][0]["r1"] == 0.6  # replaced, not duplicated
    assert set(doc["runs"][0]["rows"][0]) >= {
        "setting",
        "fid",
        "r1",
        "r2",
        "r3",
        "matching",
        "diversity",
        "multimodality",
        "ci95",
    }
    text = md.read_text()
    assert "| real | 0.600 ± 0.010" in text and "| ours |" in text and "R@1" in text
