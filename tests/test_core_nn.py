"""Tests for jaxschur.core.nn: numpy references, causality, masking, RoPE invariants, jit agreement."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxschur.core import nn

_attention = jax.jit(nn.attention)  # eager dispatch of every small op is slow on CPU; eager vs jit is tested below


def _rand(seed, *shape):
    return np.random.default_rng(seed).standard_normal(shape).astype(np.float32)


def test_dense_and_count_params():
    p = nn.init_dense(jax.random.key(0), 4, 3)
    x = _rand(1, 2, 5, 4)
    np.testing.assert_allclose(
        nn.dense(p, jnp.asarray(x)), x @ np.asarray(p["w"]) + np.asarray(p["b"]), rtol=1e-5, atol=1e-5
    )
    assert "b" not in nn.init_dense(jax.random.key(0), 4, 3, bias=False)
    assert nn.count_params(p) == 4 * 3 + 3
    assert nn.count_params({"a": p, "b": [jnp.zeros((2, 2))]}) == 19


def _np_conv1d(x, w, b, stride, dilation, padding):
    b_, t, _ = x.shape
    k = w.shape[0]
    span = dilation * (k - 1) + 1
    if padding == "same":
        out = -(-t // stride)
        total = max((out - 1) * stride + span - t, 0)
        lo, hi = total // 2, total - total // 2
    elif padding == "causal":
        lo, hi = dilation * (k - 1), 0
    else:
        lo = hi = 0
    xp = np.pad(x, ((0, 0), (lo, hi), (0, 0)))
    t_out = (xp.shape[1] - span) // stride + 1
    y = np.zeros((b_, t_out, w.shape[2]), np.float64)
    for i in range(t_out):
        for j in range(k):
            y[:, i] += xp[:, i * stride + j * dilation] @ w[j]
    return y + b


@pytest.mark.parametrize("padding", ["same", "causal", "valid"])
@pytest.mark.parametrize("stride,dilation,kernel", [(1, 1, 3), (2, 1, 4), (1, 2, 3), (2, 3, 3), (3, 1, 1)])
def test_conv1d_matches_numpy(padding, stride, dilation, kernel):
    t = 11
    p = nn.init_conv1d(jax.random.key(0), 3, 5, kernel)
    p["b"] = jnp.asarray(_rand(2, 5))
    x = _rand(1, 2, t, 3)
    y = nn.conv1d(p, jnp.asarray(x), stride=stride, dilation=dilation, padding=padding)
    assert y.shape == (2, nn.conv1d_out_len(t, kernel, stride=stride, dilation=dilation, padding=padding), 5)
    if padding != "valid":
        assert y.shape[1] == math.ceil(t / stride)
    ref = _np_conv1d(x, np.asarray(p["w"]), np.asarray(p["b"]), stride, dilation, padding)
    np.testing.assert_allclose(y, ref, rtol=1e-4, atol=1e-4)


def test_causal_conv_does_not_see_future():
    p = nn.init_conv1d(jax.random.key(0), 2, 4, 3)
    x = jnp.asarray(_rand(1, 1, 16, 2))
    t0 = 9
    x2 = x.at[:, t0].add(5.0)
    y, y2 = (nn.conv1d(p, v, dilation=2, padding="causal") for v in (x, x2))
    np.testing.assert_array_equal(y[:, :t0], y2[:, :t0])
    assert not np.allclose(y[:, t0], y2[:, t0])
    # 'same' padding does look ahead, so this test would catch a wrong padding choice
    ys, ys2 = (nn.conv1d(p, v, dilation=2, padding="same") for v in (x, x2))
    assert not np.allclose(ys[:, :t0], ys2[:, :t0])


def test_conv1d_bad_padding():
    p = nn.init_conv1d(jax.random.key(0), 2, 4, 3)
    with pytest.raises(ValueError, match="padding"):
        nn.conv1d(p, jnp.zeros((1, 5, 2)), padding="full")


def test_upsample_nearest():
    x = jnp.arange(6.0).reshape(1, 3, 2)
    y = nn.upsample_nearest(x, 2)
    assert y.shape == (1, 6, 2)
    np.testing.assert_array_equal(y[0, ::2], x[0])
    np.testing.assert_array_equal(y[0, 1::2], x[0])


def test_embedding_and_tied_logits():
    p = nn.init_embedding(jax.random.key(0), 7, 4)
    ids = jnp.asarray([[0, 6, 3]])
    e = nn.embedding(p, ids)
    assert e.shape == (1, 3, 4)
    np.testing.assert_array_equal(e[0, 1], p["table"][6])
    logits = nn.tied_logits(p, e)
    assert logits.shape == (1, 3, 7)
    np.testing.assert_allclose(logits, np.asarray(e) @ np.asarray(p["table"]).T, rtol=1e-5, atol=1e-6)


def test_norms_match_numpy_and_run_in_float32():
    x = _rand(0, 2, 3, 8) * 3 + 1
    scale, bias = _rand(1, 8), _rand(2, 8)
    rms = nn.rmsnorm({"scale": jnp.asarray(scale)}, jnp.asarray(x), eps=1e-5)
    np.testing.assert_allclose(rms, x / np.sqrt((x**2).mean(-1, keepdims=True) + 1e-5) * scale, rtol=1e-5, atol=1e-5)
    ln = nn.layernorm({"scale": jnp.asarray(scale), "bias": jnp.asarray(bias)}, jnp.asarray(x), eps=1e-3)
    ref = (x - x.mean(-1, keepdims=True)) / np.sqrt(x.var(-1, keepdims=True) + 1e-3) * scale + bias
    np.testing.assert_allclose(ln, ref, rtol=1e-5, atol=1e-5)
    # eps actually matters for a near-zero input
    small = jnp.full((1, 4), 3e-2)
    assert float(nn.rmsnorm(nn.init_rmsnorm(None, 4), small, eps=1.0)[0, 0]) < 0.05
    assert float(nn.rmsnorm(nn.init_rmsnorm(None, 4), small)[0, 0]) > 0.99
    # bfloat16 in, bfloat16 out, and big values do not overflow the squares
    xb = jnp.asarray(x * 1e3, jnp.bfloat16)
    yb = nn.rmsnorm(nn.init_rmsnorm(None, 8), xb)
    assert yb.dtype == jnp.bfloat16 and np.all(np.isfinite(np.asarray(yb, np.float32)))
    np.testing.assert_allclose(
        np.asarray(yb, np.float32), nn.rmsnorm(nn.init_rmsnorm(None, 8), xb.astype(jnp.float32)), atol=2e-2
    )
    assert nn.layernorm(nn.init_layernorm(None, 8), xb).dtype == jnp.bfloat16


def test_activations():
    x = np.linspace(-4, 4, 41).astype(np.float32)
    erf = np.vectorize(math.erf)
    np.testing.assert_allclose(nn.gelu(jnp.asarray(x)), 0.5 * x * (1 + erf(x / math.sqrt(2))), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(
        nn.gelu(jnp.asarray(x), approximate=True), jax.nn.gelu(x, approximate=True), rtol=1e-5, atol=1e-6
    )
    assert not np.allclose(nn.gelu(jnp.asarray(x)), nn.gelu(jnp.asarray(x), approximate=True), atol=1e-5)
    np.testing.assert_allclose(nn.silu(jnp.asarray(x)), x / (1 + np.exp(-x)), rtol=1e-5, atol=1e-6)


def test_swiglu_matches_numpy():
    p = nn.init_swiglu(jax.random.key(0), 4, 6)
    x = _rand(1, 2, 3, 4)
    g, u = x @ np.asarray(p["w_gate"]), x @ np.asarray(p["w_up"])
    ref = (g / (1 + np.exp(-g)) * u) @ np.asarray(p["w_down"])
    np.testing.assert_allclose(nn.swiglu(p, jnp.asarray(x)), ref, rtol=1e-4, atol=1e-5)


def _np_attention(p, x, ctx, mask):
    q = np.einsum("bsd,dhk->bshk", x, p["wq"])
    k = np.einsum("bsd,dhk->bshk", ctx, p["wk"])
    v = np.einsum("bsd,dhk->bshk", ctx, p["wv"])
    logits = np.einsum("bqhk,bshk->bhqs", q, k) / np.sqrt(q.shape[-1])
    logits = np.where(mask[:, None], logits, -np.inf)
    w = np.exp(logits - logits.max(-1, keepdims=True))
    w = w / w.sum(-1, keepdims=True)
    return np.einsum("bshk,hkd->bsd", np.einsum("bhqs,bshk->bqhk", w, v), p["wo"]), w


def test_attention_with_mask_matches_numpy():
    cfg = nn.AttentionConfig(d_model=8, n_heads=2)
    p = nn.init_attention(jax.random.key(0), cfg)
    assert p["wq"].shape == (8, 2, 4) and p["wo"].shape == (2, 4, 8)
    x = _rand(1, 2, 5, 8)
    mask = np.random.default_rng(2).random((2, 5, 5)) > 0.4
    mask[:, :, 0] = True  # every query sees at least one key
    y = _attention(p, jnp.asarray(x), jnp.asarray(mask))
    ref, _ = _np_attention({k: np.asarray(v) for k, v in p.items()}, x, x, mask)
    assert y.shape == (2, 5, 8)
    np.testing.assert_allclose(y, ref, rtol=1e-4, atol=1e-5)
    # a 2-D mask broadcasts over the batch
    causal = np.asarray(nn.causal_mask(5))
    y2 = _attention(p, jnp.asarray(x), nn.causal_mask(5))
    ref2, _ = _np_attention({k: np.asarray(v) for k, v in p.items()}, x, x, np.broadcast_to(causal, (2, 5, 5)))
    np.testing.assert_allclose(y2, ref2, rtol=1e-4, atol=1e-5)


def test_masked_positions_get_no_weight():
    q, k, v = (jnp.asarray(_rand(i, 2, 4, 2, 3)) for i in range(3))
    mask = jnp.asarray(np.random.default_rng(5).random((2, 4, 4)) > 0.5)
    mask = mask.at[1, 2].set(False)  # a fully masked query row
    out, w = nn.dot_product_attention(q, k, v, mask)
    m4 = np.broadcast_to(np.asarray(mask)[:, None], w.shape)
    assert np.all(np.asarray(w)[~m4] == 0.0)
    np.testing.assert_allclose(np.asarray(w).sum(-1)[m4.any(-1)], 1.0, rtol=1e-5)
    np.testing.assert_array_equal(out[1, 2], 0.0)
    # changing a masked value leaves the output unchanged
    v2 = v.at[0, 1].add(100.0)
    out2, _ = nn.dot_product_attention(q, k, v2, mask)
    seen = np.asarray(mask)[0, :, 1]
    np.testing.assert_allclose(out2[0, ~seen], out[0, ~seen], rtol=1e-6)
    assert not np.allclose(out2[0, seen], out[0, seen])
    with pytest.raises(AssertionError, match="boolean"):
        nn.dot_product_attention(q, k, v, mask.astype(jnp.float32))


def test_cross_attention_shapes():
    cfg = nn.AttentionConfig(d_model=8, n_heads=2, head_dim=3, d_context=6, bias=True)
    p = nn.init_attention(jax.random.key(0), cfg)
    x, ctx = jnp.asarray(_rand(0, 2, 5, 8)), jnp.asarray(_rand(1, 2, 7, 6))
    mask = jnp.ones((2, 1, 7), jnp.bool_).at[:, :, 5:].set(False)  # padded context keys
    y = _attention(p, x, mask, context=ctx)
    assert y.shape == (2, 5, 8)
    y2 = _attention(p, x, mask, context=ctx.at[:, 5:].set(9.0))
    np.testing.assert_allclose(y, y2, rtol=1e-6)


def test_rope_preserves_norm_and_is_relative():
    k_dim = 8
    x = jnp.asarray(_rand(0, 1, 6, 2, k_dim))
    cos, sin = nn.rope_tables(jnp.arange(6), k_dim)
    assert cos.shape == (6, k_dim // 2)
    r = nn.apply_rope(x, cos, sin)
    np.testing.assert_allclose(jnp.linalg.norm(r, axis=-1), jnp.linalg.norm(x, axis=-1), rtol=1e-5)
    np.testing.assert_allclose(r[:, 0], x[:, 0], rtol=1e-6)  # position 0 is the identity

    qv, kv = jnp.asarray(_rand(1, k_dim)), jnp.asarray(_rand(2, k_dim))

    def score(m, n):
        tab = nn.rope_tables(jnp.asarray([m, n]), k_dim)
        rq = nn.apply_rope(qv.reshape(1, 1, 1, k_dim), *(t[:1] for t in tab))
        rk = nn.apply_rope(kv.reshape(1, 1, 1, k_dim), *(t[1:] for t in tab))
        return float(jnp.sum(rq * rk))

    for m, n, shift in [(3, 1, 5), (0, 4, 7), (10, 10, 3)]:
        assert score(m, n) == pytest.approx(score(m + shift, n + shift), rel=1e-4, abs=1e-4)
    assert abs(score(3, 1) - score(1, 3)) > 1e-3  # depends on the offset's sign, not only |m - n|
    # batched positions (B, S) give per-example tables
    cos_b, _ = nn.rope_tables(jnp.asarray([[0, 1], [5, 6]]), k_dim)
    assert cos_b.shape == (2, 2, k_dim // 2)
    np.testing.assert_allclose(cos_b[1], nn.rope_tables(jnp.asarray([5, 6]), k_dim)[0])


def test_rope_attention_cache_matches_full():
    """The last query attending a context of all frames (k/v given) equals the full causal pass."""
    p = nn.init_attention(jax.random.key(0), nn.AttentionConfig(d_model=8, n_heads=2))
    s = 6
    x = jnp.asarray(_rand(0, 2, s, 8))
    pos = jnp.arange(s)
    full = _attention(p, x, nn.causal_mask(s), rope=nn.rope_tables(pos, 4))
    last = _attention(
        p,
        x[:, -1:],
        jnp.ones((1, s), jnp.bool_),
        context=x,
        rope=nn.rope_tables(pos[-1:], 4),
        rope_context=nn.rope_tables(pos, 4),
    )
    np.testing.assert_allclose(last[:, 0], full[:, -1], rtol=1e-4, atol=1e-5)
    # and rope changes the result (so the test above exercises it)
    plain = _attention(p, x, nn.causal_mask(s))
    assert not np.allclose(plain, full)
    # causal: changing the last frame leaves earlier outputs unchanged
    full2 = _attention(p, x.at[:, -1].add(1.0), nn.causal_mask(s), rope=nn.rope_tables(pos, 4))
    np.testing.assert_allclose(full2[:, :-1], full[:, :-1], rtol=1e-6)


def test_attention_bfloat16():
    p = nn.init_attention(jax.random.key(0), nn.AttentionConfig(d_model=8, n_heads=2))
    x = jnp.asarray(_rand(0, 1, 4, 8))
    y = nn.attention(p, x.astype(jnp.bfloat16), nn.causal_mask(4))
    assert y.dtype == jnp.bfloat16
    np.testing.assert_allclose(np.asarray(y, np.float32), nn.attention(p, x, nn.causal_mask(4)), atol=0.1)


def test_jit_matches_eager():
    key_att, key_conv, key_mlp = jax.random.split(jax.random.key(0), 3)
    pa = nn.init_attention(key_att, nn.AttentionConfig(d_model=8, n_heads=2))
    pc = nn.init_conv1d(key_conv, 8, 8, 3)
    pm = nn.init_swiglu(key_mlp, 8, 16)
    pn = nn.init_rmsnorm(None, 8)

    def block(x):
        h = x + nn.attention(pa, nn.rmsnorm(pn, x), nn.causal_mask(x.shape[1]), rope=nn.rope_tables(jnp.arange(6), 4))
        h = h + nn.conv1d(pc, h, stride=1, dilation=2, padding="causal")
        return h + nn.swiglu(pm, nn.gelu(h))

    x = jnp.asarray(_rand(1, 2, 6, 8))
    np.testing.assert_allclose(jax.jit(block)(x), block(x), rtol=1e-5, atol=1e-5)
    conv = jax.jit(nn.conv1d, static_argnames=("stride", "dilation", "padding"))
    np.testing.assert_allclose(
        conv(pc, x, stride=2, padding="same"), nn.conv1d(pc, x, stride=2, padding="same"), rtol=1e-5, atol=1e-5
    )
