"""Generator model and sampler: prefix-mask invariants, padding invariance, KV cache == recomputation,
classifier-free guidance limits, logit filters, context continuation and long-horizon generation."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxschur.core import nn
from jaxschur.core.nn import count_params
from jaxschur.generate import kernels as K
from jaxschur.generate import sample as S
from jaxschur.generate import transformer as G

MU = dataclasses.replace(G.PRESETS["mu"], codebook_size=32, d_text=16, compute_dtype="float32")
_apply = jax.jit(G.apply, static_argnums=1)
_forward = jax.jit(G.forward, static_argnums=(1, 4))
_prefill = jax.jit(G.prefill, static_argnums=(1, 6))
_decode = jax.jit(G.decode_step, static_argnums=1)


@functools.lru_cache(maxsize=None)
def _params():
    return jax.jit(G.init_generator, static_argnums=1)(jax.random.key(0), MU)


def _text(seed=0, b=3, s=6, valid=(6, 4, 2)):
    rng = np.random.default_rng(seed)
    states = rng.normal(size=(b, s, MU.d_text)).astype(np.float32)
    mask = np.arange(s)[None, :] < np.asarray(valid)[:, None]  # (B, S)
    return jnp.asarray(states), jnp.asarray(mask)


def _tokens(seed=0, b=3, t=7):
    return jnp.asarray(np.random.default_rng(seed).integers(0, MU.codebook_size, size=(b, t)), jnp.int32)


def test_shapes_sizes_and_jit():
    params = _params()
    states, mask = _text()
    tokens = _tokens()
    logits = _apply(params, MU, states, mask, tokens)
    assert logits.shape == (3, 8, MU.vocab) and logits.dtype == jnp.float32
    assert np.isfinite(np.asarray(logits)).all()
    np.testing.assert_allclose(G.apply(params, MU, states, mask, tokens), logits, atol=2e-5)
    assert params["layers"]["wqkv"].shape == (2, 64, 3, 4, 16) and params["layers"]["w_in"].shape == (2, 64, 2, 256)
    # LLaMA's FFN rule: 8/3 D rounded up to a multiple of 256
    assert [G.PRESETS[k].ffn_dim for k in ("44M", "111M", "343M", "775M", "1B")] == [1536, 2048, 2816, 3584, 4096]
    shapes = jax.eval_shape(
        lambda: G.init_generator(jax.random.key(0), dataclasses.replace(G.PRESETS["44M"], codebook_size=15360))
    )
    assert abs(count_params(shapes) / 1e6 - 43.2) < 0.1
    shipped = jax.eval_shape(
        lambda: G.init_generator(jax.random.key(0), dataclasses.replace(G.PRESETS["8M"], codebook_size=15360))
    )
    assert 2 * count_params(shipped) < 16e6  # bf16 beside the 3.9 MB tokenizer: under the 20 MB of assets
    assert G.compute_dtype(dataclasses.replace(MU, compute_dtype="auto")) == jnp.float32  # CPU
    assert G.resolve_attention(MU) == "xla"  # "auto" picks cuDNN only on GPU in bfloat16


def test_padding_for_cudnn_lengths_leaves_logits_unchanged(monkeypatch):
    params = _params()
    states, mask = _text()
    tokens = _tokens()
    lengths = jnp.array([tokens.shape[1], 3, 5][: tokens.shape[0]], jnp.int32)
    base = np.asarray(G.apply(params, MU, states, mask, tokens, lengths))
    monkeypatch.setattr(G, "_pad_slots", lambda cfg, n: 3)  # cuDNN's even-length pad, here 3 slots
    padded = np.asarray(G.apply(params, MU, states, mask, tokens, lengths))
    assert padded.shape == base.shape
    np.testing.assert_allclose(padded, base, atol=1e-5)


def test_changing_motion_token_leaves_earlier_logits_unchanged():
    params = _params()
    states, mask = _text()
    tokens = _tokens()
    base = np.asarray(_apply(params, MU, states, mask, tokens))
    for t in (0, 3, 6):
        changed = tokens.at[:, t].set((tokens[:, t] + 5) % MU.codebook_size)
        out = np.asarray(_apply(params, MU, states, mask, changed))
        # row j predicts token j from slots up to m_{j-1}: rows 0..t never see m_t
        np.testing.assert_array_equal(out[:, : t + 1], base[:, : t + 1])
        assert np.all(np.abs(out[:, t + 1 :] - base[:, t + 1 :]).max(axis=-1) > 1e-6)


def test_changing_any_text_token_changes_every_position():
    params = _params()
    states, mask = _text()
    tokens = _tokens()
    base = np.asarray(_apply(params, MU, states, mask, tokens))
    x, valid = G.embed_sequence(params, MU, states, mask, tokens, jnp.ones(tokens.shape, bool))
    h_base = np.asarray(_forward(params, MU, x, valid, 7)[0])
    for s in range(2):  # rows 0..2 have >= 2 valid text slots
        changed = states.at[:, s].add(1.0)
        out = np.asarray(_apply(params, MU, changed, mask, tokens))
        assert np.all(np.abs(out - base).max(axis=-1) > 1e-6), s  # every START / motion row of every example
        # bidirectional text: the first text slot sees the second and vice versa
        x2, _ = G.embed_sequence(params, MU, changed, mask, tokens, jnp.ones(tokens.shape, bool))
        h2 = np.asarray(_forward(params, MU, x2, valid, 7)[0])
        assert np.all(np.abs(h2[:, 1 - s] - h_base[:, 1 - s]).max(axis=-1) > 1e-6)
    # a padded (masked) text slot has no effect at all
    changed = states.at[2, 3].add(10.0)
    np.testing.assert_array_equal(np.asarray(_apply(params, MU, changed, mask, tokens))[2], base[2])


def test_output_does_not_depend_on_text_padding_amount():
    params = _params()
    states, mask = _text()
    tokens = _tokens()
    base = _apply(params, MU, states, mask, tokens)
    wide = jnp.concatenate([states, jnp.ones((3, 5, MU.d_text))], axis=1)  # 5 more masked slots
    wide_mask = jnp.concatenate([mask, jnp.zeros((3, 5), bool)], axis=1)
    np.testing.assert_allclose(_apply(params, MU, wide, wide_mask, tokens), base, atol=1e-5)


def _greedy_by_recomputation(params, states, mask, max_len, min_len):
    """Greedy decoding re-running the whole sequence for every token (no cache). The token buffer
    has a fixed length (one compile): row t of `apply` only sees tokens before t."""
    b = states.shape[0]
    seq = np.full((b, max_len), MU.pad_id, np.int32)
    out = np.full((b, max_len), MU.pad_id, np.int32)
    lengths = np.full((b,), max_len, np.int32)
    done = np.zeros((b,), bool)
    for t in range(max_len):
        logits = np.array(_apply(params, MU, states, mask, jnp.asarray(seq), jnp.full((b,), t, jnp.int32))[:, t])
        logits[:, MU.pad_id] = -np.inf
        if t < min_len:
            logits[:, MU.end_id] = -np.inf
        tok = logits.argmax(-1).astype(np.int32)
        for r in range(b):
            if not done[r]:
                if tok[r] == MU.end_id:
                    done[r], lengths[r] = True, t
                else:
                    out[r, t] = tok[r]
        seq[:, t] = np.where(done, MU.pad_id, tok)
        if done.all():
            break
    return out, lengths


GREEDY = S.SampleConfig(max_len=10, min_len=3, temperature=0.0, window=4)  # shared: one compile per shape


def test_kv_cache_matches_full_recomputation():
    params = _params()
    states, mask = _text()
    tokens = _tokens(t=5)
    # logits: prefill + decode steps == teacher-forced apply
    full = np.asarray(_apply(params, MU, states, mask, tokens))  # (B, 6, V)
    empty = jnp.zeros((3, 0), jnp.int32)
    logits, cache = _prefill(params, MU, states, mask, empty, jnp.zeros((3, 0), bool), 6 + 1 + 5)
    np.testing.assert_allclose(logits, full[:, 0], atol=1e-4)
    for t in range(5):
        logits, cache = _decode(params, MU, cache, tokens[:, t])
        np.testing.assert_allclose(logits, full[:, t + 1], atol=1e-4)
    # greedy sampling with the cache == greedy by recomputation, token for token
    toks, lens = S.generate_tokens(params, MU, states, mask, key=0, sample_cfg=GREEDY)
    ref_toks, ref_lens = _greedy_by_recomputation(params, states, mask, 10, 3)
    np.testing.assert_array_equal(lens, ref_lens)
    np.testing.assert_array_equal(toks, ref_toks)


def test_prefill_reads_per_layer_weights_as_the_stack():
    """The sampler's prefill layout (a tuple of per-layer dicts, run as straight-line code) gives the
    stacked scan's logits and cache."""
    params = _params()
    states, mask = _text()
    ctx = _tokens(seed=5, t=4)
    ctx_valid = jnp.arange(4)[None, :] < jnp.asarray([4, 2, 0])[:, None]
    ref_logits, ref_cache = _prefill(params, MU, states, mask, ctx, ctx_valid, 16)
    split = G.split_layers(params)
    assert isinstance(split["layers"], tuple) and len(split["layers"]) == MU.n_layers
    logits, cache = _prefill(split, MU, states, mask, ctx, ctx_valid, 16)
    np.testing.assert_allclose(logits, ref_logits, atol=1e-5)
    for name in ("k", "v"):
        assert len(cache[name]) == MU.n_layers
        for got, want in zip(cache[name], ref_cache[name]):
            np.testing.assert_allclose(got, want, atol=1e-5)
    np.testing.assert_array_equal(cache["valid"], ref_cache["valid"])


def test_prefill_with_padded_context_continues_the_sequence():
    params = _params()
    states, mask = _text()
    ctx = _tokens(seed=3, t=6)
    ctx_len = jnp.asarray([6, 3, 0], jnp.int32)  # right-padded context of different lengths
    full = np.asarray(_apply(params, MU, states, mask, ctx, ctx_len))  # row j predicts token j
    ctx_valid = jnp.arange(6)[None, :] < ctx_len[:, None]
    logits, cache = _prefill(params, MU, states, mask, ctx, ctx_valid, 6 + 1 + 6 + 2)
    for r, n in enumerate([6, 3, 0]):
        np.testing.assert_allclose(logits[r], full[r, n], atol=1e-4)
    # one more token after the context == teacher forcing with that token appended
    nxt = np.asarray([1, 2, 3], np.int32)
    logits, _ = _decode(params, MU, cache, jnp.asarray(nxt))
    seq = np.concatenate([np.asarray(ctx), np.zeros((3, 1), np.int32)], axis=1)  # (B, 7)
    seq[np.arange(3), np.asarray(ctx_len)] = nxt
    ref = np.asarray(_apply(params, MU, states, mask, jnp.asarray(seq), ctx_len + 1))
    for r, n in enumerate([6, 3, 0]):
        np.testing.assert_allclose(logits[r], ref[r, n + 1], atol=1e-4)


def test_classifier_free_guidance_limits():
    params = _params()
    states, mask = _text()
    key = jax.random.key(7)
    sc = S.SampleConfig(max_len=8, min_len=2, temperature=1.0, cfg_scale=1.0)
    cond = S.sample(key, params, MU, states, mask, sc, guided=False)
    guided = S.sample(key, params, MU, states, mask, sc, guided=True)  # the 2B-batch path at scale 1
    np.testing.assert_array_equal(cond[0], guided[0])
    np.testing.assert_array_equal(cond[1], guided[1])
    # scale 0 is unconditional: the same as sampling with all text masked
    sc0 = dataclasses.replace(sc, cfg_scale=0.0)
    uncond = S.sample(key, params, MU, states, jnp.zeros_like(mask), sc, guided=False)
    zero = S.sample(key, params, MU, states, mask, sc0)
    np.testing.assert_array_equal(uncond[0], zero[0])


def test_filter_logits_rules():
    cfg = MU
    v = cfg.vocab
    logits = jnp.full((1, v), -1e9).at[0, :4].set(jnp.log(jnp.asarray([0.5, 0.3, 0.15, 0.05])))
    logits = logits.at[0, cfg.pad_id].set(5.0).at[0, cfg.end_id].set(4.0)
    kept = lambda lg: set(np.flatnonzero(np.isfinite(np.asarray(lg[0]))).tolist())  # noqa: E731
    base = S.SampleConfig(min_len=1)
    assert cfg.pad_id not in kept(S.filter_logits(logits, base, 5, cfg))
    assert cfg.end_id not in kept(S.filter_logits(logits, base, 0, cfg))  # before min_len
    assert cfg.end_id in kept(S.filter_logits(logits, base, 1, cfg))
    no_end = logits.at[0, cfg.end_id].set(-1e9)
    assert kept(S.filter_logits(no_end, dataclasses.replace(base, top_k=2), 1, cfg)) == {0, 1}
    assert kept(S.filter_logits(no_end, dataclasses.replace(base, top_p=0.45), 1, cfg)) == {0}
    assert kept(S.filter_logits(no_end, dataclasses.replace(base, top_p=0.6), 1, cfg)) == {0, 1}
    assert kept(S.filter_logits(no_end, dataclasses.replace(base, top_p=0.9), 1, cfg)) == {0, 1, 2}


def test_sampling_stops_and_pads():
    params = _params()
    states, mask = _text()
    sc = S.SampleConfig(max_len=12, min_len=1, temperature=1.5, top_k=8, top_p=0.95)
    toks, lens = S.generate_tokens(params, MU, states, mask, key=3, sample_cfg=sc)
    assert toks.shape == (3, 12) and lens.shape == (3,)
    for r in range(3):
        assert (toks[r, : lens[r]] < MU.codebook_size).all()
        assert (toks[r, lens[r] :] == MU.pad_id).all()
    again, _ = S.generate_tokens(params, MU, states, mask, key=3, sample_cfg=sc)
    np.testing.assert_array_equal(toks, again)


@pytest.mark.parametrize("temperature", [0.0, 1.0])
def test_tokens_per_iter_and_fixed_trip_count_give_the_same_tokens(temperature):
    params = _params()
    states, mask = _text()
    base = S.SampleConfig(max_len=11, min_len=1, temperature=temperature)  # 11 = 3 * 4 - 1: a tail step
    # END's head column = 1.05 x the column of row 0's first greedy token, so rows end at different steps
    first = int(S.generate_tokens(params, MU, states, mask, key=0, sample_cfg=base)[0][0, 0])
    w = params["head"]["w"]
    params = dict(params, head={"w": w.at[:, MU.end_id].set(1.05 * w[:, first])})
    lengths = []
    for seed in (0, 1):
        ref_toks, ref_lens = S.generate_tokens(params, MU, states, mask, key=seed, sample_cfg=base)
        lengths.append(ref_lens)
        for k, early_exit in ((3, True), (3, False), (1, False)):
            sc = dataclasses.replace(base, tokens_per_iter=k, early_exit=early_exit)
            toks, lens = S.generate_tokens(params, MU, states, mask, key=seed, sample_cfg=sc)
            np.testing.assert_array_equal(lens, ref_lens, err_msg=f"k={k} early_exit={early_exit}")
            np.testing.assert_array_equal(toks, ref_toks, err_msg=f"k={k} early_exit={early_exit}")
    lengths = np.concatenate(lengths)
    assert (lengths < 11).any() and len(set(lengths.tolist())) > 1, lengths  # the per-row END logic was exercised


def test_pallas_decode_attention_matches_xla():
    # the fused RoPE + cache-write + attention kernel (Pallas' interpreter on CPU) against the XLA
    # path: the op itself on a masked cache, with and without RoPE, then whole sampled sequences (its
    # cache is rounded up to 2^k)
    rng = np.random.default_rng(3)
    qkv = jnp.asarray(rng.normal(size=(2, 3, 4, 16)), jnp.float32)
    ck, cv = (jnp.asarray(rng.normal(size=(2, 16, 4, 16)), jnp.float32) for _ in range(2))
    valid = jnp.asarray(rng.random((2, 16)) < 0.6).at[:, 9].set(True)
    cos, sin = nn.rope_tables(jnp.asarray([5, 11]), 16)  # (2, 8): each row its own position
    for rope in (None, (cos, sin)):
        ref = K.decode_attention("xla", qkv, ck, cv, valid, jnp.int32(9), rope=rope)
        got = K.decode_attention("pallas", qkv, ck, cv, valid, jnp.int32(9), rope=rope)
        np.testing.assert_allclose(got[0], ref[0], atol=1e-5)
        k_new = qkv[:, 1] if rope is None else nn.apply_rope(qkv[:, None, 1], cos[:, None], sin[:, None])[:, 0]
        keep = np.arange(16) != 9
        for g, r, new, before in ((got[1], ref[1], k_new, ck), (got[2], ref[2], qkv[:, 2], cv)):
            np.testing.assert_allclose(g, r, atol=1e-6)
            np.testing.assert_allclose(g[:, 9], new, atol=1e-6)  # the new (rotated) row is written
            np.testing.assert_array_equal(np.asarray(g)[:, keep], np.asarray(before)[:, keep])  # the others kept
    assert not np.allclose(
        got[0], K.decode_attention("xla", qkv, ck, cv, valid, jnp.int32(9))[0], atol=1e-3
    )  # RoPE matters
    with pytest.raises(ValueError, match="power-of-two"):
        K.decode_attention("pallas", qkv, ck[:, :12], cv[:, :12], valid[:, :12], jnp.int32(3))
    params = _params()
    states, mask = _text()
    for sc in (GREEDY, S.SampleConfig(max_len=9, temperature=1.0, cfg_scale=2.0)):
        ref_toks, ref_lens = S.generate_tokens(params, MU, states, mask, key=2, sample_cfg=sc)
        for kw in (
            {"attention": "pallas"},
            {"attention": "pallas", "matvec": "pallas"},
            {"attention": "pallas", "matvec": "pallas", "mlp": "pallas"},
            {"attention": "pallas", "matvec": "pallas", "mlp": "pallas", "attention_out": "pallas"},
        ):
            toks, lens = S.generate_tokens(params, MU, states, mask, key=2, sample_cfg=dataclasses.replace(sc, **kw))
            np.testing.assert_array_equal(lens, ref_lens, err_msg=str(kw))
            np.testing.assert_array_equal(toks, ref_toks, err_msg=str(kw))


@pytest.mark.parametrize("prologue", ["none", "rmsnorm", "swiglu"])
@pytest.mark.parametrize("rows", [1, 3])
def test_pallas_matvec_matches_xla(prologue, rows):
    # prologue(x) @ w_t.T + residual, the kernel (interpreted) against jnp; N = 96 needs BN = 32 /
    # fewer than 128 programs, D = 48 a 16-wide chunk loop of 3
    rng = np.random.default_rng(rows)
    d, n = 48, 96
    x = jnp.asarray(rng.normal(size=(rows, 2 * d if prologue == "swiglu" else d)), jnp.float32)
    w_t = jnp.asarray(rng.normal(size=(n, d)), jnp.float32)
    res = jnp.asarray(rng.normal(size=(rows, n)), jnp.float32)
    kw = {"norm": jnp.asarray(rng.normal(size=(d,)), jnp.float32)} if prologue == "rmsnorm" else {}
    kw["swiglu"] = prologue == "swiglu"
    # the default tiling, then per-chunk reduction unrolled (weights loaded as used, or all first) and a
    # looped one with wide tiles
    tilings = (
        None,
        K.Tiling(8, 16, reduce="chunk", unroll=True),
        K.Tiling(8, 16, "chunk", True, preload=True),
        K.Tiling(4, 16, reduce="chunk"),
    )
    for residual in (None, res):
        ref = K.matvec("xla", x, w_t, residual=residual, **kw)
        for tiling in tilings:
            got = K.matvec("pallas", x, w_t, residual=residual, tiling=tiling, **kw)
            np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-4, err_msg=str(tiling))
    with pytest.raises(ValueError, match="does not divide"):
        K.matvec("pallas", x, w_t, tiling=K.Tiling(64, 16), **kw)
    h = x.astype(jnp.float32)
    if prologue == "swiglu":
        h = jax.nn.silu(h[:, :d]) * h[:, d:]
    elif prologue == "rmsnorm":
        h = h / jnp.sqrt(jnp.mean(h * h, axis=-1, keepdims=True) + 1e-5) * kw["norm"][None, :]
    np.testing.assert_allclose(K.matvec("xla", x, w_t, **kw), h @ w_t.T, rtol=1e-5, atol=1e-4)  # the reference itself


def test_pallas_attention_with_output_projection():
    # acc + attention @ wo from the (row, head, column block) kernel that adds by atomics (interpreted),
    # against XLA's attention then product; the caches are written once whatever the split
    rng = np.random.default_rng(4)
    b, s, h, k, d = 2, 16, 4, 16, 64
    qkv = jnp.asarray(rng.normal(size=(b, 3, h, k)), jnp.float32)
    ck, cv = (jnp.asarray(rng.normal(size=(b, s, h, k)), jnp.float32) for _ in range(2))
    valid = jnp.asarray(rng.random((b, s)) < 0.6).at[:, 9].set(True)
    rope = nn.rope_tables(jnp.asarray([5, 11]), k)
    wo = jnp.asarray(rng.normal(size=(h * k, d)), jnp.float32)
    acc = jnp.asarray(rng.normal(size=(b, d)), jnp.float32)
    attn, ref_k, ref_v = K.decode_attention("xla", qkv, ck, cv, valid, jnp.int32(9), rope=rope)
    want = acc + attn.reshape(b, -1) @ wo
    assert K.attention_out_split(h, d) == 2 and K.attention_out_split(16, 1024) == 8  # >= 32 columns per block
    for split in (None, 1, 2):
        got, got_k, got_v = K.decode_attention(
            "pallas", qkv, ck, cv, valid, jnp.int32(9), rope=rope, wo=wo, acc=acc, split=split
        )
        assert got.dtype == jnp.float32
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-4, err_msg=str(split))
        np.testing.assert_allclose(got_k, ref_k, atol=1e-6)
        np.testing.assert_allclose(got_v, ref_v, atol=1e-6)
    np.testing.assert_allclose(
        K.decode_attention("xla", qkv, ck, cv, valid, jnp.int32(9), rope=rope, wo=wo, acc=acc)[0],
        want,
        rtol=1e-5,
        atol=1e-4,
    )
    with pytest.raises(
        ValueError, match="split 3"
    ):  # a split asked for that does not divide D: an error, not XLA's path
        K.decode_attention("pallas", qkv, ck, cv, valid, jnp.int32(9), rope=rope, wo=wo, acc=acc, split=3)
    # the qkv kernel's side outputs: the attention's accumulator (x) and the MLP's (zeros)
    x = jnp.asarray(rng.normal(size=(b, 48)), jnp.float32)
    w_t = jnp.asarray(rng.normal(size=(96, 48)), jnp.float32)
    for impl in ("pallas", "xla"):
        y, xs, zs = K.matvec(impl, x, w_t, side=("x", "zeros"))
        np.testing.assert_allclose(y, x @ w_t.T, rtol=1e-5, atol=1e-4)
        np.testing.assert_array_equal(xs, x)
        assert zs.shape == x.shape and not np.asarray(zs).any()
    with pytest.raises(ValueError, match="side outputs"):
        K.matvec("xla", x, w_t, side=("ones",))


@pytest.mark.parametrize("rows", [1, 3])
def test_pallas_decode_mlp_matches_xla(rows):
    # acc + swiglu(rmsnorm(x) * norm @ w_in_t.T) @ w_out: the one-kernel MLP (hidden units split over
    # programs adding into acc by atomics, interpreted here) against the two-product path and against
    # the formula; F = 96 splits into programs of 4 hidden units (< 128 programs), D = 48 into chunks of 16
    rng = np.random.default_rng(10 + rows)
    d, f = 48, 96
    x = jnp.asarray(rng.normal(size=(rows, d)), jnp.float32)
    w_in_t = jnp.asarray(rng.normal(size=(2 * f, d)) * 0.3, jnp.float32)
    w_out = jnp.asarray(rng.normal(size=(f, d)) * 0.3, jnp.float32)
    norm = jnp.asarray(rng.normal(size=(d,)), jnp.float32)
    acc = jnp.asarray(rng.normal(size=(rows, d)), jnp.float32)
    h = x / jnp.sqrt(jnp.mean(x * x, axis=-1, keepdims=True) + 1e-5) * norm[None, :]
    gu = h @ w_in_t.T
    want = acc + (jax.nn.silu(gu[:, :f]) * gu[:, f:]) @ w_out
    for tiling in (
        None,
        K.MlpTiling(8, 16, 48),
        K.MlpTiling(32, 48, 16),
        K.MlpTiling(8, 16, 16, prefetch=True),
        K.MlpTiling(8, 16, 16, prefetch=True, preload=True),
    ):
        got = K.decode_mlp("pallas", x, w_in_t, w_out, norm, acc=acc, tiling=tiling)
        assert got.dtype == jnp.float32 and got.shape == (rows, d)
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-4, err_msg=str(tiling))
    np.testing.assert_allclose(K.decode_mlp("xla", x, w_in_t, w_out, norm, acc=acc), want, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(K.decode_mlp("pallas", x, w_in_t, w_out, norm), want - acc + x, rtol=1e-5, atol=1e-4)
    for impl in ("pallas", "xla"):  # a zeroed accumulator, the input added by the kernel (program 0)
        got = K.decode_mlp(impl, x, w_in_t, w_out, norm, acc=jnp.zeros_like(acc), add_input=True)
        np.testing.assert_allclose(got, want - acc + x, rtol=1e-5, atol=1e-4, err_msg=impl)
    with pytest.raises(ValueError, match="does not divide"):
        K.decode_mlp("pallas", x, w_in_t, w_out, norm, tiling=K.MlpTiling(64, 16, 16))
    # the accumulator matvec writes beside its output: two equal buffers from one kernel
    y, y2 = K.matvec("pallas", x, w_in_t, norm=norm, out_dtype=jnp.float32, copies=2)
    np.testing.assert_array_equal(y, y2)
    np.testing.assert_allclose(y, h @ w_in_t.T, rtol=1e-5, atol=1e-4)


def test_padding_rows_change_no_row():
    # batch 1 padded to 2 or 4 rows (the GPU default pads to 2), and one row sampled beside others:
    # each row draws with its own index's key, so its tokens are those it gets alone
    params = _params()
    states, mask = _text()
    sc = S.SampleConfig(max_len=12, min_len=1, temperature=1.0, min_rows=1)
    full, full_lens = S.generate_tokens(params, MU, states, mask, key=5, sample_cfg=sc)
    for rows in (2, 4):
        padded = dataclasses.replace(sc, min_rows=rows)
        toks, lens = S.generate_tokens(params, MU, states[:1], mask[:1], key=5, sample_cfg=padded)
        assert toks.shape == (1, 12) and lens.shape == (1,)
        np.testing.assert_array_equal(toks[0], full[0])
        assert lens[0] == full_lens[0]
    other, _ = S.generate_tokens(params, MU, states, mask, key=6, sample_cfg=sc)
    assert (other != full).any()  # the key matters: the comparison above could fail


def test_long_horizon_parts_are_concatenated():
    params = _params()
    parts = [_text(seed=i) for i in range(3)]
    sc = GREEDY
    toks, lens = S.generate_long(params, MU, parts, key=0, sample_cfg=sc)
    assert toks.shape == (3, 30)
    first, first_len = S.generate_tokens(
        params, MU, *parts[0], key=jax.random.fold_in(jax.random.key(0), 0), sample_cfg=sc
    )
    for r in range(3):
        assert lens[r] >= 3 * 3 and (toks[r, lens[r] :] == MU.pad_id).all()
        np.testing.assert_array_equal(toks[r, : first_len[r]], first[r, : first_len[r]])
    # part 2 continues from the last <= 4 tokens of part 1 (greedy: reproducible by hand)
    ctx = np.full((3, 4), MU.pad_id, np.int32)
    ctx_len = np.minimum(first_len, 4)
    for r in range(3):
        ctx[r, : ctx_len[r]] = first[r, : first_len[r]][-4:]
    second, second_len = S.generate_tokens(
        params, MU, *parts[1], key=0, sample_cfg=sc, context=ctx, context_lengths=ctx_len
    )
    for r in range(3):
        np.testing.assert_array_equal(toks[r, first_len[r] : first_len[r] + second_len[r]], second[r, : second_len[r]])


@pytest.mark.parametrize(
    "prompt,parts",
    [
        ("walk forward, then turn left, then sit down", ["walk forward", "turn left", "sit down"]),
        ("jump. Then wave and then bow", ["jump", "wave", "bow"]),
        ("a person runs in a circle", ["a person runs in a circle"]),
    ],
)
def test_split_horizon(prompt, parts):
    assert S.split_horizon(prompt) == parts


def test_bfloat16_and_remat_paths():
    params = _params()
    states, mask = _text()
    tokens = _tokens()
    ref = _apply(params, MU, states, mask, tokens)
    bf16 = _apply(params, dataclasses.replace(MU, compute_dtype="bfloat16"), states, mask, tokens)
    assert bf16.dtype == jnp.float32  # logits (and the loss) stay float32
    assert float(jnp.max(jnp.abs(bf16 - ref))) < 0.1
    # rematerialisation and unrolling the layer scan change memory and schedule, not values
    loss = lambda p, c: jnp.mean(G.apply(p, c, states, mask, tokens) ** 2)  # noqa: E731
    g_ref = jax.jit(jax.grad(loss), static_argnums=1)(params, MU)
    variants = (
        {"remat": "full"},
        {"remat": "dots_attn"},  # dots_attn == dots under XLA attention
        {"remat": "dots", "scan_unroll": MU.n_layers},
        {"split_products": True},
        {"head_pad": 0},
        {"head_grad": "autodiff"},
        {"head_pad": 0, "head_grad": "autodiff"},
    )
    for kw in variants:
        g = jax.jit(jax.grad(loss), static_argnums=1)(params, dataclasses.replace(MU, **kw))
        for a, b in zip(jax.tree.leaves(g_ref), jax.tree.leaves(g), strict=True):
            np.testing.assert_allclose(a, b, atol=1e-6)


def test_head_nll_in_chunks_matches_the_logits():
    """The training loss's head, run over chunks of slots (8 slots in 3 chunks of 3, padded) and
    recomputed in the backward, gives the full logits' NLL, argmax hits and gradients; in bf16 its
    head gradient is no further from the float32 one than the unchunked head's."""
    params = _params()
    states, mask = _text()
    tokens = _tokens()
    lengths = jnp.asarray([7, 5, 2], jnp.int32)
    targets = jnp.asarray(np.random.default_rng(3).integers(0, MU.vocab, size=(3, 8)), jnp.int32)

    def from_logits(p, c):
        logits = G.apply(p, c, states, mask, tokens, lengths)
        nll = jax.nn.logsumexp(logits, -1) - jnp.take_along_axis(logits, targets[..., None], -1)[..., 0]
        return nll, jnp.argmax(logits, -1) == targets

    def chunked(p, c):
        return G.apply_nll(p, c, states, mask, tokens, targets, lengths)

    width = MU.vocab + -MU.vocab % MU.head_pad
    small = {"logit_chunk_bytes": 4 * width * 3 * 3}  # 3 slots of the 3 sequences a chunk
    maps = []
    for prec in ("float32", "bfloat16"):
        cfg = dataclasses.replace(MU, compute_dtype=prec)
        loops = [
            str(jax.make_jaxpr(lambda p, c=c: chunked(p, c))(params)).count("scan[")
            for c in (cfg, dataclasses.replace(cfg, **small))
        ]
        maps.append(loops[1] - loops[0])  # the chunks' loop beside the layer scan
        (n_ref, c_ref), (n, c) = (
            from_logits(params, cfg),
            jax.jit(chunked, static_argnums=1)(params, dataclasses.replace(cfg, **small)),
        )
        np.testing.assert_allclose(n, n_ref, rtol=1e-5, atol=1e-5 if prec == "float32" else 1e-2)
        assert np.mean(np.asarray(c) == np.asarray(c_ref)) > (0.99 if prec == "float32" else 0.9)

        def grad(f, c):
            return jax.jit(jax.grad(lambda p: jnp.mean(f(p, c)[0])))(params)

        g_ref, g = grad(from_logits, cfg), grad(chunked, dataclasses.replace(cfg, **small))
        g32 = grad(from_logits, MU)
        for a, b, r in zip(jax.tree.leaves(g_ref), jax.tree.leaves(g), jax.tree.leaves(g32), strict=True):
            if prec == "float32":
                np.testing.assert_allclose(a, b, atol=1e-6)
            else:  # each no further from float32 than bf16 rounding of the unchunked head allows
                tol = 2 * float(jnp.max(jnp.abs(a - r))) + 1e-6
                assert float(jnp.max(jnp.abs(b - r))) <= tol
    assert maps == [1, 1]  # one loop over the chunks, in either precision


def test_training_head_in_bfloat16():
    """The padded head gives the unpadded head's logits, and its bf16 backward (the cotangent cast to
    bf16 before both products) the gradients of jax's float32-product transpose, to bf16 rounding."""
    params = _params()
    states, mask = _text()
    tokens = _tokens()
    bf = dataclasses.replace(MU, compute_dtype="bfloat16")
    assert MU.vocab % bf.head_pad  # the padding is exercised
    plain = dataclasses.replace(bf, head_pad=0, head_grad="autodiff")
    np.testing.assert_array_equal(_apply(params, bf, states, mask, tokens), _apply(params, plain, states, mask, tokens))
    loss = lambda p, c: jnp.mean(jax.nn.logsumexp(G.apply(p, c, states, mask, tokens), axis=-1))  # noqa: E731
    grad = jax.jit(jax.grad(loss), static_argnums=1)
    g_ref, g = grad(params, plain), grad(params, bf)
    for a, b in zip(jax.tree.leaves(g_ref), jax.tree.leaves(g), strict=True):
        assert a.dtype == b.dtype == jnp.float32
        scale = float(jnp.max(jnp.abs(a))) + 1e-12
        assert float(jnp.max(jnp.abs(a - b))) < 0.02 * scale
    # the products over the padded vocabulary: all bf16 x bf16 with the compute-dtype backward; jax's
    # transpose (autodiff) multiplies a float32 cotangent
    padded = MU.vocab + -MU.vocab % bf.head_pad

    def vocab_dot_dtypes(c):
        found = []

        def walk(jaxpr):
            for eqn in jaxpr.eqns:
                if eqn.primitive.name == "dot_general" and any(padded in v.aval.shape for v in eqn.invars):
                    found.append(tuple(str(v.aval.dtype) for v in eqn.invars))
                for p in eqn.params.values():
                    for sub in p if isinstance(p, (tuple, list)) else (p,):
                        if isinstance(sub, jax.extend.core.ClosedJaxpr):
                            walk(sub.jaxpr)
                        elif isinstance(sub, jax.extend.core.Jaxpr):
                            walk(sub)

        walk(jax.make_jaxpr(jax.grad(loss), static_argnums=1)(params, c).jaxpr)
        return found

    fast = vocab_dot_dtypes(bf)
    assert len(fast) >= 3 and all(d == ("bfloat16", "bfloat16") for d in fast), fast  # forward + two backward
    slow = vocab_dot_dtypes(dataclasses.replace(bf, head_grad="autodiff"))
    assert any("float32" in d for d in slow), slow
    with pytest.raises(ValueError, match="head_grad"):
        _apply(params, dataclasses.replace(MU, head_grad="f32"), states, mask, tokens)
    with pytest.raises(ValueError, match="head_pad"):
        _apply(params, dataclasses.replace(MU, head_pad=-1), states, mask, tokens)


def test_prepared_prefill_layout_follows_the_layer_loop():
    """An unrolled model's prefill weights are L per-layer dicts (the straight-line prefill reads each
    where it is); a model with a rolled layer scan keeps the stack its scan slices. Both in the compute
    dtype, and the two layouts prefill to the same logits."""
    params = _params()
    sc = S.SampleConfig(attention="xla", matvec="xla", mlp="xla", attention_out="xla")
    unrolled = dataclasses.replace(MU, scan_unroll=MU.n_layers)
    rolled = dataclasses.replace(MU, scan_unroll=1)
    layers = S.prepared(params, unrolled, sc)[1]
    assert isinstance(layers, tuple) and len(layers) == MU.n_layers
    assert all(lp["wqkv"].shape == params["layers"]["wqkv"].shape[1:] for lp in layers)
    stack = S.prepared(params, rolled, sc)[1]
    assert isinstance(stack, dict) and stack["wqkv"].shape == params["layers"]["wqkv"].shape
    states, mask = _text()
    ctx = jnp.zeros((3, 0), jnp.int32), jnp.zeros((3, 0), bool)
    a = _prefill(dict(params, layers=layers), unrolled, states, mask, *ctx, 8)[0]
    b = _prefill(dict(params, layers=stack), rolled, states, mask, *ctx, 8)[0]
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


def test_kernel_check_falls_back_with_a_warning(monkeypatch):
    # "auto" on a GPU runs each Pallas kernel once on a small case before using it; here (Pallas'
    # interpreter) both pass, also when asked while a jit traces, and a kernel that fails to lower
    # makes the check say no, with a warning naming why, instead of failing the sampler
    check = K.kernel_works.__wrapped__  # uncached
    assert check("attention") and check("matvec") and check("mlp") and check("attention_out")
    assert jax.jit(lambda x: x + check("attention"))(1.0) == 2.0
    assert K.resolve("auto") == "xla" and K.resolve("pallas") == "pallas"  # no GPU here: no check

    def broken(*a, **k):
        raise RuntimeError("Triton refused the block shape")

    monkeypatch.setattr(K, "_pallas", broken)
    with pytest.warns(UserWarning, match="attention kernel does not work here.*Triton refused"):
        assert not check("attention")
    with pytest.raises(ValueError, match="unknown decode kernel"):
        check("softmax")


def test_auto_decode_products(monkeypatch):
    # "auto" products: the fused kernels only for a one-row decode on a GPU whose check passed (where
    # they were measured faster), XLA's for more rows, for CFG's doubled batch, and off the GPU
    from jaxschur.generate.transformer import decode_fusion

    assert S.decode_matvec(S.SampleConfig(), 1) == "xla"  # CPU
    assert decode_fusion("pallas", "auto", "auto") == 5 and decode_fusion("xla", "pallas", "pallas") == 0
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    monkeypatch.setattr(K, "kernel_works", lambda op: True)
    assert S.decode_matvec(S.SampleConfig(), 1) == "pallas"
    sc = S.SampleConfig()  # a layer's token in 3 kernels where every check passes, fewer levels where one fails
    assert decode_fusion(S.decode_matvec(sc, 1), sc.mlp, sc.attention_out) == 3
    monkeypatch.setattr(K, "kernel_works", lambda op: op != "attention_out")
    assert decode_fusion(S.decode_matvec(sc, 1), sc.mlp, sc.attention_out) == 4
    monkeypatch.setattr(K, "kernel_works", lambda op: True)
    assert S.decode_matvec(S.SampleConfig(), 2) == "xla"
    assert S.decode_matvec(S.SampleConfig(matvec="pallas"), 4) == "pallas"
    monkeypatch.setattr(K, "kernel_works", lambda op: False)
    assert S.decode_matvec(S.SampleConfig(), 1) == "xla"


def test_prepared_decode_params_are_kept_per_parameter_set():
    # the decode layout is built once per parameter set and reused; another set (or a freed one) is not
    # confused with it, and sampling with the kept layout gives the same tokens as a fresh build
    S._prepared_cache.clear()
    params = _params()
    sc = dataclasses.replace(GREEDY, matvec="xla", mlp="xla", attention_out="xla", attention="xla")
    a = S.prepared(params, MU, sc)
    assert S.prepared(params, MU, sc) is a and len(S._prepared_cache) == 1
    other = jax.tree.map(lambda x: x + 0, params)  # equal values, new arrays
    assert S.prepared(other, MU, sc) is not a and len(S._prepared_cache) == 2
    S.prepared(jax.tree.map(lambda x: x * 1, params), MU, sc)
    assert len(S._prepared_cache) == S.PREPARED_CACHE  # the oldest dropped
    states, mask = _text()
    first = S.generate_tokens(params, MU, states, mask, key=0, sample_cfg=GREEDY)
    S._prepared_cache.clear()
    np.testing.assert_array_equal(S.generate_tokens(params, MU, states, mask, key=0, sample_cfg=GREEDY)[0], first[0])
    traced = jax.jit(lambda p: jax.tree.leaves(S.prepared(p, MU, sc))[0])(params)  # under a trace: built, not kept
    assert traced is not None and len(S._prepared_cache) == 1
    S.prepared(jax.tree.map(lambda x: x * 1, params), MU, sc)  # a set freed right away ...
    S.prepared(params, MU, sc)
    assert len(S._prepared_cache) == 1  # ... drops out on the next call


def test_decode_step_refuses_params_prepared_for_another_fusion_level():
    # weights laid out for 4 kernels a layer cannot run a 3-kernel step (or XLA's): a clear error, not a KeyError
    params = _params()
    states, mask = _text()
    _, cache = _prefill(params, MU, states, mask, jnp.zeros((3, 0), jnp.int32), jnp.zeros((3, 0), bool), 8)
    prep = G.prepare_decode(params, MU, "pallas", "pallas", "xla")
    tokens = jnp.zeros((3,), jnp.int32)
    for levels in (("pallas", "pallas", "pallas"), ("xla", "xla", "xla")):
        with pytest.raises(ValueError, match="prepared for 4 kernels"):
            G.decode_step(prep, MU, cache, tokens, "xla", *levels)
