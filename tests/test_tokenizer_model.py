"""Tests for jaxschur.tokenizer (fsq, vq, conv): FSQ round trips and grid, STE gradients, the VQ EMA
step against a hand computation, dead-code reset, shapes, jit agreement, and a tiny overfit run."""

import dataclasses
import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxschur.core.optim import OptimConfig, make_optimizer
from jaxschur.tokenizer import conv, fsq, vq

MU = conv.PRESETS["mu"]

# Eager dispatch of every small op is slow on CPU; eager vs jit agreement is tested once below.
_encode = jax.jit(conv.encode, static_argnums=1)
_quantize = jax.jit(conv.quantize, static_argnums=(2, 5))
_apply = jax.jit(conv.apply, static_argnums=(2, 5))
_tokens_to_motion = jax.jit(conv.tokens_to_motion, static_argnums=2)
_vq_quantize = jax.jit(vq.vq_quantize, static_argnames=("train", "decay", "dead_threshold", "dead_steps"))
_fsq_quantize = jax.jit(fsq.quantize, static_argnums=1, static_argnames="bound_kind")


@functools.lru_cache(maxsize=None)
def _init_cached(quantizer, in_dim):
    return conv.init_tokenizer(jax.random.key(0), dataclasses.replace(MU, quantizer=quantizer, in_dim=in_dim))


def _init(cfg):
    """init_tokenizer(key 0, cfg), shared between tests (eager init costs seconds of CPU per call).
    Params depend only on quantizer, in_dim and the sizes, which the tests take from "mu"."""
    assert (cfg.width, cfg.depth, cfg.down, cfg.latent, cfg.fsq_levels, cfg.codebook_size) == (
        MU.width,
        MU.depth,
        MU.down,
        MU.latent,
        MU.fsq_levels,
        MU.codebook_size,
    ), cfg
    return _init_cached(cfg.quantizer, cfg.in_dim)


def _smooth_clip(seed, t=64, e=137):
    """A random smooth (1, T, E) sequence: a few low-frequency sinusoids per channel."""
    rng = np.random.default_rng(seed)
    time = np.linspace(0.0, 1.0, t)[:, None]  # (T, 1)
    x = np.zeros((t, e))
    for _ in range(3):
        freq, phase, amp = rng.uniform(0.5, 3.0, e), rng.uniform(0, 2 * np.pi, e), rng.normal(0, 1.0, e)
        x += amp[None] * np.sin(2 * np.pi * freq[None] * time + phase[None])
    return jnp.asarray(x[None], jnp.float32)


# --------------------------------------------------------------------------------------------- FSQ


@pytest.mark.parametrize("levels", [(3,), (4, 3), (8, 6, 5), (8, 5, 5, 5), (2, 7, 4)])
def test_fsq_indices_codes_round_trip_and_coverage(levels):
    n = fsq.codebook_size(levels)
    idx = jnp.arange(n, dtype=jnp.int32)
    codes = fsq.indices_to_codes(idx, levels)  # (n, C)
    np.testing.assert_array_equal(fsq.codes_to_indices(codes, levels), idx)
    # Enumerate the whole grid independently: every index in [0, n) is hit by exactly one code.
    half = np.array([lv // 2 for lv in levels], np.float32)
    grid = np.array(list(itertools.product(*[range(lv) for lv in levels])), np.float32)
    got = np.asarray(fsq.codes_to_indices(jnp.asarray((grid - half) / half), levels))
    assert sorted(got.tolist()) == list(range(n))
    # Mixed radix: index = sum digit_c * prod(levels[:c]).
    basis = np.concatenate([[1], np.cumprod(levels[:-1])])
    np.testing.assert_array_equal(got, (grid.astype(np.int64) * basis).sum(-1))


@pytest.mark.parametrize("bound_kind", ["tanh", "sigmoid"])
@pytest.mark.parametrize("levels", [(8, 6, 5), (8, 5, 5, 5), (3, 7, 4)])
def test_fsq_quantize_on_grid_and_valid_indices(bound_kind, levels):
    z = 3.0 * jax.random.normal(jax.random.key(0), (4, 50, len(levels)))
    codes = _fsq_quantize(z, levels, bound_kind=bound_kind)
    half = np.array([lv // 2 for lv in levels], np.float32)
    digits = np.asarray(codes) * half + half
    np.testing.assert_allclose(digits, np.round(digits), atol=1e-5)
    assert digits.min() >= 0 and (digits <= np.array(levels) - 1 + 1e-5).all()
    idx = np.asarray(fsq.codes_to_indices(codes, levels))
    assert idx.dtype == np.int32 and idx.min() >= 0 and idx.max() < fsq.codebook_size(levels)
    # Large inputs reach both ends of every channel's range (all L levels are reachable).
    ext = fsq.quantize(jnp.asarray([[-20.0] * len(levels), [20.0] * len(levels)]), levels, bound_kind=bound_kind)
    np.testing.assert_allclose(
        np.asarray(ext) * half + half, [[0] * len(levels), list(np.array(levels) - 1)], atol=1e-5
    )
    np.testing.assert_array_equal(fsq.indices_to_codes(jnp.asarray(idx), levels), codes)


def test_fsq_level_two_only_with_sigmoid():
    with pytest.raises(ValueError):
        fsq.quantize(jnp.zeros((1, 2)), (2, 5))
    codes = fsq.quantize(jnp.asarray([[-5.0, 0.0], [5.0, 0.0]]), (2, 5), bound_kind="sigmoid")
    np.testing.assert_array_equal(fsq.codes_to_indices(codes, (2, 5)), [4, 5])


def test_fsq_tanh_bound_matches_reference_formula():
    levels = (8, 5)
    z = jnp.linspace(-3, 3, 14).reshape(7, 2)
    eps = 1e-3
    lv = np.array(levels, np.float64)
    half_l = (lv - 1) * (1 - eps) / 2
    offset = np.where(lv % 2 == 0, 0.5, 0.0)
    ref = np.tanh(np.asarray(z) + np.arctanh(offset / half_l)) * half_l - offset
    np.testing.assert_allclose(fsq.bound(z, levels), ref, rtol=1e-5, atol=1e-5)
    # Zero maps to code 0 for both parities (the even-level offset centres the grid).
    np.testing.assert_allclose(fsq.quantize(jnp.zeros((1, 2)), levels), [[0.0, 0.0]], atol=1e-6)


@pytest.mark.parametrize("bound_kind", ["tanh", "sigmoid"])
def test_fsq_straight_through_gradient(bound_kind):
    levels = (8, 5, 5, 5)
    z = 0.5 * jax.random.normal(jax.random.key(1), (3, 4))
    g = jax.grad(lambda u: jnp.sum(fsq.quantize(u, levels, bound_kind=bound_kind)))(z)
    assert np.all(np.isfinite(g)) and np.all(np.asarray(g) > 0)
    # Through the rounding the gradient is exactly that of the (un-rounded) bound.
    half = jnp.asarray([4.0, 2.0, 2.0, 2.0])[None]
    if bound_kind == "tanh":
        smooth = lambda u: jnp.sum(fsq.bound(u, levels) / half)  # noqa: E731
    else:
        smooth = lambda u: jnp.sum((jnp.asarray([7.0, 4, 4, 4])[None] * jax.nn.sigmoid(u) - half) / half)  # noqa: E731
    np.testing.assert_allclose(g, jax.grad(smooth)(z), rtol=1e-5)
    # Pure round_ste is the identity gradient.
    np.testing.assert_allclose(jax.grad(lambda u: jnp.sum(fsq.round_ste(u)))(z), np.ones(z.shape))


def test_fsq_levels_for_and_num_codes():
    assert conv.fsq_levels_for(256) == (8, 6, 5)
    assert conv.fsq_levels_for(1024) == (8, 5, 5, 5)
    assert conv.fsq_levels_for(4096) == (7, 5, 5, 5, 5)
    assert conv.fsq_levels_for(16384) == (8, 8, 8, 6, 5)
    assert conv.fsq_levels_for(65536) == (8, 8, 8, 5, 5, 5)
    assert conv.fsq_levels_for(1000) == (8, 5, 5, 5)
    assert conv.num_codes(MU) == 1000
    assert conv.num_codes(dataclasses.replace(MU, levels=None, codebook_size=16384)) == 15360
    assert conv.num_codes(dataclasses.replace(MU, quantizer="vq", codebook_size=64)) == 64


# ---------------------------------------------------------------------------------------------- VQ


def _toy_state(cluster_size, embed_sum):
    cs = np.asarray(cluster_size, np.float32)
    es = np.asarray(embed_sum, np.float32)
    return {
        "codebook": jnp.asarray(es / cs[:, None]),
        "cluster_size": jnp.asarray(cs),
        "embed_sum": jnp.asarray(es),
        "unused": jnp.zeros((3,), jnp.int32),
        "initialised": jnp.ones((), jnp.bool_),
    }


def test_vq_ema_update_matches_hand_computation():
    state = _toy_state([2.0, 3.0, 4.0], [[0.0, 0.0], [3.0, 0.0], [0.0, 4.0]])  # codes (0,0), (1,0), (0,1)
    z = jnp.asarray([[[0.1, 0.0], [0.9, 0.1], [1.1, 0.0], [0.0, 0.8]]])  # (1, 4, 2) -> codes 0, 1, 1, 2
    decay, eps = 0.99, 1e-5
    zq, idx, aux, new = _vq_quantize(
        state, z, jax.random.key(0), train=True, decay=decay, dead_threshold=0.0, dead_steps=1000
    )
    np.testing.assert_array_equal(idx, [[0, 1, 1, 2]])
    np.testing.assert_allclose(zq, [[[0, 0], [1, 0], [1, 0], [0, 1]]], atol=1e-6)  # old codebook
    counts = np.array([1.0, 2.0, 1.0])
    sums = np.array([[0.1, 0.0], [2.0, 0.1], [0.0, 0.8]])
    cs = decay * np.array([2.0, 3.0, 4.0]) + (1 - decay) * counts
    es = decay * np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 4.0]]) + (1 - decay) * sums
    n = cs.sum()
    smoothed = (cs + eps) / (n + 3 * eps) * n
    np.testing.assert_allclose(new["cluster_size"], cs, rtol=1e-6)
    np.testing.assert_allclose(new["embed_sum"], es, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(new["codebook"], es / smoothed[:, None], rtol=1e-5, atol=1e-7)
    np.testing.assert_array_equal(new["unused"], [0, 0, 0])
    commit = np.mean((np.asarray(z)[0] - np.array([[0, 0], [1, 0], [1, 0], [0, 1]])) ** 2)
    np.testing.assert_allclose(aux["commit_loss"], commit, rtol=1e-5)
    assert int(aux["n_reset"]) == 0 and abs(float(aux["usage"]) - 1.0) < 1e-6
    # Straight-through: d sum(zq) / dz = 1; the commitment gradient pulls z toward its code.
    g = jax.grad(lambda u: jnp.sum(vq.vq_quantize(state, u)[0]))(z)
    np.testing.assert_allclose(g, np.ones(z.shape))
    # Eval mode leaves the state alone.
    _, _, _, same = _vq_quantize(state, z)
    jax.tree.map(np.testing.assert_array_equal, same, state)


def test_vq_dead_code_reset_by_steps_and_by_count():
    z = jnp.asarray([[[0.1, 0.0], [0.9, 0.1], [1.1, 0.0], [0.2, 0.1]]])  # never near code 2 = (0, 10)
    rows = np.asarray(z)[0]
    state = _toy_state([2.0, 3.0, 4.0], [[0.0, 0.0], [3.0, 0.0], [0.0, 40.0]])
    # By steps: unused for dead_steps=3 consecutive steps -> reset at the third.
    s = state
    for step in range(3):
        _, idx, aux, s = _vq_quantize(s, z, jax.random.key(step), train=True, dead_threshold=0.0, dead_steps=3)
        assert 2 not in np.asarray(idx)
        if step < 2:
            assert int(s["unused"][2]) == step + 1 and np.allclose(s["codebook"][2], [0.0, 10.0], atol=0.2)
    assert int(aux["n_reset"]) == 1
    assert np.min(np.abs(rows - np.asarray(s["codebook"][2])[None]).sum(-1)) < 1e-6  # a batch vector
    assert int(s["unused"][2]) == 0 and float(s["cluster_size"][2]) == 1.0
    np.testing.assert_allclose(s["embed_sum"][2], s["codebook"][2])
    # By count: EMA count below the threshold -> reset in one step, used codes kept.
    state = _toy_state([2.0, 3.0, 1e-3], [[0.0, 0.0], [3.0, 0.0], [0.0, 1e-2]])
    _, _, aux, s = _vq_quantize(state, z, jax.random.key(5), train=True, dead_threshold=0.5, dead_steps=1000)
    assert int(aux["n_reset"]) == 1
    assert np.min(np.abs(rows - np.asarray(s["codebook"][2])[None]).sum(-1)) < 1e-6
    assert np.allclose(s["codebook"][0], [0.0, 0.0], atol=0.01) and np.allclose(s["codebook"][1], [1.0, 0], atol=0.01)


def test_vq_reset_uses_encoder_outputs_and_first_batch_init():
    cfg = dataclasses.replace(MU, quantizer="vq")  # 64 codes
    params, qstate = _init(cfg)
    assert not bool(qstate["initialised"])
    x = jax.random.normal(jax.random.key(1), (2, 24, 137))  # same shapes as the shape test: reuses its compile
    z = _encode(params, cfg, x)  # (2, 6, 16)
    rows = np.asarray(z).reshape(-1, 16)
    _, idx, aux, s = _quantize(params, qstate, cfg, z, jax.random.key(1), True)
    assert bool(s["initialised"])
    # 12 vectors for 64 codes: most codes stay below count 1 and are reset; every codebook row is an
    # encoder output of this batch (either from the first-batch init or from a reset).
    d = np.abs(np.asarray(s["codebook"])[:, None] - rows[None]).sum(-1).min(-1)  # (V,)
    reset = ~np.isin(np.arange(64), np.asarray(idx))  # unused codes: EMA count 0.99 < 1 -> reset
    assert int(aux["n_reset"]) == reset.sum() >= 64 - 12
    assert np.all(d[reset] < 1e-5)
    np.testing.assert_array_equal(np.asarray(s["cluster_size"])[reset], 1.0)


# ------------------------------------------------------------------------------------------- model


@pytest.mark.parametrize("quantizer,in_dim", [("fsq", 137), ("vq", 137)])  # in_dim=35 only changes two convs
def test_model_shapes_and_tokens_to_motion(quantizer, in_dim):
    cfg = dataclasses.replace(MU, quantizer=quantizer, in_dim=in_dim)
    params, qstate = _init(cfg)
    x = jax.random.normal(jax.random.key(1), (2, 24, in_dim))
    z = _encode(params, cfg, x)
    assert z.shape == (2, 6, cfg.latent)
    recon, idx, aux, qs = _apply(params, qstate, cfg, x, jax.random.key(2), True)
    assert recon.shape == x.shape and idx.shape == (2, 6) and idx.dtype == jnp.int32
    assert int(idx.min()) >= 0 and int(idx.max()) < conv.num_codes(cfg)
    assert {"commit_loss", "usage", "perplexity"} <= set(aux)
    # Decoding the indices gives the same motion as the forward pass (with the state that produced them).
    rec_eval, idx_eval, _, _ = _apply(params, qs, cfg, x, None, False)
    np.testing.assert_allclose(_tokens_to_motion(params, qs, cfg, idx_eval), rec_eval, rtol=1e-4, atol=1e-4)
    np.testing.assert_array_equal(jax.jit(conv.motion_to_tokens, static_argnums=2)(params, qs, cfg, x), idx_eval)
    with pytest.raises(AssertionError):
        conv.encode(params, cfg, x[:, :22])  # T not divisible by 4


def test_fsq_model_codes_helpers_and_bounds():
    for bound_kind in ("tanh", "sigmoid"):
        cfg = dataclasses.replace(MU, fsq_bound=bound_kind)
        params, qstate = _init(cfg)
        x = _smooth_clip(2, t=32)
        _, idx, _, _ = _apply(params, qstate, cfg, x, None, False)
        codes = conv.indices_to_codes(cfg, idx)
        assert codes.shape == (1, 8, 4)
        np.testing.assert_array_equal(conv.codes_to_indices(cfg, codes), idx)
        assert int(idx.min()) >= 0 and int(idx.max()) < 1000


def test_presets():
    assert set(conv.PRESETS) == {"mu", "small", "2M", "t2m"}
    small = conv.PRESETS["2M"]  # the shipped size: under 2.5M parameters, 5 MB in bfloat16
    params, _ = jax.eval_shape(
        lambda: conv.init_tokenizer(jax.random.key(0), dataclasses.replace(small, levels=(8, 8, 8, 6, 5)))
    )
    assert sum(int(np.prod(a.shape)) for a in jax.tree.leaves(params)) < 2_500_000
    t2m = conv.PRESETS["t2m"]
    assert (t2m.width, t2m.depth, t2m.down, t2m.dilation_growth, t2m.stride) == (512, 3, 2, 3, 4)
    assert (t2m.commitment, t2m.ema_decay) == (0.02, 0.99)
    hash(t2m)


@pytest.mark.parametrize("quantizer", ["fsq", "vq"])
def test_jit_matches_eager(quantizer):
    cfg = dataclasses.replace(MU, quantizer=quantizer)
    params, qstate = _init(cfg)
    x = _smooth_clip(3, t=16)
    key = jax.random.key(4)
    eager = conv.tokenizer_loss(params, qstate, cfg, x, key)
    jitted = jax.jit(conv.tokenizer_loss, static_argnums=2)(params, qstate, cfg, x, key)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=2e-4, atol=2e-5), eager, jitted)


@pytest.mark.parametrize("quantizer", ["fsq", "vq"])
def test_mu_model_overfits_one_clip(quantizer):
    cfg = dataclasses.replace(MU, quantizer=quantizer, recon="l1")
    params, qstate = _init(cfg)
    x = _smooth_clip(7)  # (1, 64, 137)
    steps = 150  # reaches ~27x (fsq) and ~9x (vq) lower L1 here; 5x leaves margin for other seeds/BLAS
    opt_init, opt_update = make_optimizer(OptimConfig(lr=3e-3, weight_decay=0.0, warmup_steps=10, total_steps=steps))
    opt = opt_init(params)

    @jax.jit
    def train_step(params, qstate, opt, key):
        (loss, (aux, qstate)), grads = jax.value_and_grad(conv.tokenizer_loss, has_aux=True)(
            params, qstate, cfg, x, key
        )
        params, opt, _ = opt_update(grads, opt, params)
        enc_grad = jnp.sum(jnp.abs(grads["encoder"]["conv_in"]["w"]))  # nonzero: gradient crosses the bottleneck
        finite = jnp.all(jnp.asarray([jnp.all(jnp.isfinite(g)) for g in jax.tree.leaves(grads)]))
        return params, qstate, opt, dict(aux, enc_grad=enc_grad, finite=finite)

    key = jax.random.key(1)
    first = None
    for step in range(steps):
        params, qstate, opt, aux = train_step(params, qstate, opt, jax.random.fold_in(key, step))
        if first is None:
            first = float(aux["recon_l1"])
            assert float(aux["enc_grad"]) > 0 and bool(aux["finite"])
    _, (aux, _) = jax.jit(conv.tokenizer_loss, static_argnums=(2, 5))(params, qstate, cfg, x, None, False)
    final = float(aux["recon_l1"])
    assert final < first / 5, (first, final)
