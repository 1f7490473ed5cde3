"""Tests for jaxschur.core.optim: AdamW against a hand-computed numpy step, convergence, clipping, schedule."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxschur.core import optim


def _np_adamw(p, m, v, g, t, lr, b1, b2, eps, wd):
    m = b1 * m + (1 - b1) * g
    v = b2 * v + (1 - b2) * g * g
    step = (m / (1 - b1**t)) / (np.sqrt(v / (1 - b2**t)) + eps)
    if p.ndim >= 2:
        step = step + wd * p
    return p - lr * step, m, v


def test_adamw_two_steps_match_closed_form():
    """Quadratic loss 0.5 * |p - target|^2, so grad = p - target; two steps exercise bias correction."""
    rng = np.random.default_rng(0)
    params = {"w": rng.standard_normal((2, 3)).astype(np.float32), "b": rng.standard_normal(3).astype(np.float32)}
    target = {k: rng.standard_normal(v.shape).astype(np.float32) for k, v in params.items()}
    hp = dict(b1=0.9, b2=0.95, eps=1e-8, weight_decay=0.3)
    lr = 0.1
    state = optim.adamw_init(params)
    assert set(state) == {"mu", "nu", "count"} and int(state["count"]) == 0
    p_j = jax.tree.map(jnp.asarray, params)
    ref = {
        k: (v.astype(np.float64), np.zeros_like(v, np.float64), np.zeros_like(v, np.float64)) for k, v in params.items()
    }
    for t in (1, 2):
        grads = jax.tree.map(lambda p, y: p - y, p_j, target)
        p_j, state = optim.adamw_update(grads, state, p_j, lr, **hp)
        ref = {
            k: _np_adamw(pv, m, v, pv - target[k], t, lr, hp["b1"], hp["b2"], hp["eps"], hp["weight_decay"])
            for k, (pv, m, v) in ref.items()
        }
        for k in params:
            np.testing.assert_allclose(p_j[k], ref[k][0], rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(state["mu"][k], ref[k][1], rtol=1e-5, atol=1e-7)
            np.testing.assert_allclose(state["nu"][k], ref[k][2], rtol=1e-5, atol=1e-8)
    assert int(state["count"]) == 2
    # first step with bias correction moves every coordinate by ~lr (+ decay on the matrix only)
    p1, _ = optim.adamw_update(
        jax.tree.map(lambda p, y: p - y, params, target), optim.adamw_init(params), params, lr, **hp
    )
    g = params["b"] - target["b"]
    np.testing.assert_allclose(p1["b"], params["b"] - lr * np.sign(g), rtol=1e-5, atol=1e-6)
    gw = params["w"] - target["w"]
    np.testing.assert_allclose(p1["w"], params["w"] - lr * (np.sign(gw) + 0.3 * params["w"]), rtol=1e-5, atol=1e-6)


def test_weight_decay_only_on_matrices():
    params = {"w": jnp.ones((2, 2)), "b": jnp.ones((2,)), "k": jnp.ones((1, 2, 2))}
    zeros = jax.tree.map(jnp.zeros_like, params)
    new, _ = optim.adamw_update(zeros, optim.adamw_init(params), params, 0.1, weight_decay=0.5)
    np.testing.assert_allclose(new["w"], 0.95)
    np.testing.assert_allclose(new["k"], 0.95)
    np.testing.assert_array_equal(new["b"], 1.0)


def test_adamw_minimises_quadratic():
    target = {"w": jnp.asarray([[1.0, -2.0], [3.0, 0.5]]), "b": jnp.asarray([-1.0, 2.0, 0.25])}
    params = jax.tree.map(jnp.zeros_like, target)
    loss = lambda p: sum(jnp.sum((a - b) ** 2) for a, b in zip(jax.tree.leaves(p), jax.tree.leaves(target)))  # noqa

    @jax.jit
    def run(params):
        def step(carry, _):
            p, s = carry
            p, s = optim.adamw_update(jax.grad(loss)(p), s, p, 0.05, b2=0.999)
            return (p, s), None

        (p, _), _ = jax.lax.scan(step, (params, optim.adamw_init(params)), None, length=600)
        return p

    assert float(loss(params)) > 10
    assert float(loss(run(params))) < 1e-4


def test_clip_by_global_norm():
    grads = {"a": jnp.asarray([3.0, 0.0]), "b": [jnp.asarray([[4.0]])]}
    assert float(optim.global_norm(grads)) == pytest.approx(5.0)
    clipped, norm = optim.clip_by_global_norm(grads, 2.0)
    assert float(norm) == pytest.approx(5.0)
    assert float(optim.global_norm(clipped)) == pytest.approx(2.0, rel=1e-6)
    np.testing.assert_allclose(clipped["a"], [1.2, 0.0], rtol=1e-6)
    same, _ = optim.clip_by_global_norm(grads, 10.0)
    np.testing.assert_array_equal(same["a"], grads["a"])
    z, zn = optim.clip_by_global_norm({"a": jnp.zeros(3)}, 1.0)
    assert float(zn) == 0.0 and np.all(np.isfinite(z["a"]))


def test_warmup_cosine():
    base, warm, total = 1e-3, 10, 110
    f = lambda s: float(optim.warmup_cosine(s, base, warm, total, final_lr_frac=0.1))  # noqa: E731
    assert f(0) == pytest.approx(base / warm)
    assert f(warm - 1) == pytest.approx(base)
    assert f(warm) == pytest.approx(base)
    assert f(60) == pytest.approx(0.55 * base, rel=1e-5)  # half way through the cosine
    assert f(total) == pytest.approx(0.1 * base, rel=1e-5)
    assert f(total + 50) == pytest.approx(0.1 * base, rel=1e-5)
    vals = [f(s) for s in range(warm, total + 1)]
    assert all(a >= b - 1e-12 for a, b in zip(vals, vals[1:]))
    jitted = jax.jit(lambda s: optim.warmup_cosine(s, base, warm, total))
    assert float(jitted(jnp.asarray(5))) == pytest.approx(f(5))
    assert float(optim.warmup_cosine(0, base, 0, total)) == pytest.approx(base)


def test_make_optimizer_composes_and_jits():
    cfg = optim.OptimConfig(lr=0.1, warmup_steps=2, total_steps=10, clip_norm=0.5, weight_decay=0.0)
    init_fn, update_fn = optim.make_optimizer(cfg)
    params = {"w": jnp.ones((2, 2)), "b": jnp.zeros(2)}
    grads = {"w": jnp.full((2, 2), 10.0), "b": jnp.zeros(2)}
    state = init_fn(params)
    p_eager, s_eager, st = update_fn(grads, state, params)
    p_jit, s_jit, st_jit = jax.jit(update_fn)(grads, state, params)
    np.testing.assert_allclose(p_jit["w"], p_eager["w"], rtol=1e-6)
    assert float(st["grad_norm"]) == pytest.approx(20.0)
    assert float(st["lr"]) == pytest.approx(0.05)  # step 0 of a 2-step warmup
    # same result as clipping by hand then adamw with the scheduled lr
    clipped, _ = optim.clip_by_global_norm(grads, 0.5)
    ref, _ = optim.adamw_update(clipped, state, params, 0.05, b1=cfg.b1, b2=cfg.b2, eps=cfg.eps)
    np.testing.assert_allclose(p_eager["w"], ref["w"], rtol=1e-6)
    assert int(s_jit["count"]) == 1
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.lr = 1.0


def test_bfloat16_params_keep_dtype():
    params = {"w": jnp.ones((2, 2), jnp.bfloat16)}
    new, state = optim.adamw_update({"w": jnp.ones((2, 2), jnp.bfloat16)}, optim.adamw_init(params), params, 0.01)
    assert new["w"].dtype == jnp.bfloat16 and state["mu"]["w"].dtype == jnp.float32
