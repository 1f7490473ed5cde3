"""Hand-written AdamW, global-norm clipping and a warmup-cosine schedule over pytrees.

AdamW follows Loshchilov & Hutter 2019 ("Decoupled Weight Decay Regularization") as implemented by
PyTorch's `torch.optim.AdamW`: bias-corrected moments, eps added after the square root, and the decay
`lr * weight_decay * p` subtracted from the parameter rather than added to the gradient. As in
nanoGPT, decay applies only to arrays with ndim >= 2 (matrices, embeddings, conv kernels), never
to biases, norm scales or other vectors. Moments are kept in float32 whatever the param dtype.
All functions are pure and jittable; the optimiser state is a plain dict {"mu", "nu", "count"}.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import jax
import jax.numpy as jnp


def global_norm(tree) -> jax.Array:
    """sqrt of the sum of squares of every leaf, float32 scalar."""
    return jnp.sqrt(sum(jnp.sum(jnp.square(x.astype(jnp.float32))) for x in jax.tree.leaves(tree)))


def clip_by_global_norm(grads, max_norm: float):
    """Scale grads so their global norm is at most max_norm. Returns (clipped grads, norm before)."""
    norm = global_norm(grads)
    scale = jnp.where(norm > max_norm, max_norm / jnp.maximum(norm, 1e-30), 1.0)
    return jax.tree.map(lambda g: (g * scale).astype(g.dtype), grads), norm


def warmup_cosine(step, base_lr: float, warmup_steps: int, total_steps: int, final_lr_frac: float = 0.1) -> jax.Array:
    """Linear warmup then cosine decay; jittable in `step`.

    lr(step) = base_lr * (step + 1) / warmup_steps for step < warmup_steps (so step 0 already
    trains), base_lr at step == warmup_steps, cosine down to final_lr_frac * base_lr at total_steps
    and constant after.
    """
    step = jnp.asarray(step, jnp.float32)
    warm = base_lr * jnp.minimum(1.0, (step + 1.0) / max(warmup_steps, 1))
    progress = jnp.clip((step - warmup_steps) / max(total_steps - warmup_steps, 1), 0.0, 1.0)
    final = base_lr * final_lr_frac
    decay = final + (base_lr - final) * 0.5 * (1.0 + jnp.cos(math.pi * progress))
    return jnp.where(step < warmup_steps, warm, decay)


def adamw_init(params) -> dict:
    """State {"mu": zeros like params (f32), "nu": same, "count": int32 0}."""
    zeros = lambda p: jnp.zeros(jnp.shape(p), jnp.float32)  # noqa: E731
    return {"mu": jax.tree.map(zeros, params), "nu": jax.tree.map(zeros, params), "count": jnp.zeros((), jnp.int32)}


def adamw_update(
    grads, state: dict, params, lr, *, b1: float = 0.9, b2: float = 0.999, eps: float = 1e-8, weight_decay: float = 0.0
):
    """One AdamW step. Returns (new_params, new_state); lr may be a traced scalar.

    p <- p - lr * (m_hat / (sqrt(v_hat) + eps) + wd * p * [p.ndim >= 2]),
    m_hat = m / (1 - b1^t), v_hat = v / (1 - b2^t), t = count + 1.
    """
    count = state["count"] + 1
    t = count.astype(jnp.float32)
    c1, c2 = 1.0 - b1**t, 1.0 - b2**t
    mu = jax.tree.map(lambda m, g: b1 * m + (1.0 - b1) * g.astype(jnp.float32), state["mu"], grads)
    nu = jax.tree.map(lambda v, g: b2 * v + (1.0 - b2) * jnp.square(g.astype(jnp.float32)), state["nu"], grads)

    def step(p, m, v):
        delta = (m / c1) / (jnp.sqrt(v / c2) + eps)
        p32 = p.astype(jnp.float32)
        if p.ndim >= 2 and weight_decay:
            delta = delta + weight_decay * p32
        return (p32 - lr * delta).astype(p.dtype)

    new_params = jax.tree.map(step, params, mu, nu)
    return new_params, {"mu": mu, "nu": nu, "count": count}


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    """AdamW + clipping + warmup-cosine. clip_norm=None (or <= 0) disables clipping."""

    lr: float = 3e-4
    b1: float = 0.9
    b2: float = 0.95
    eps: float = 1e-8
    weight_decay: float = 0.1
    clip_norm: float | None = 1.0
    warmup_steps: int = 100
    total_steps: int = 10_000
    final_lr_frac: float = 0.1


def make_optimizer(cfg: OptimConfig) -> tuple[Callable, Callable]:
    """(init_fn(params) -> state, update_fn(grads, state, params) -> (params, state, stats)).

    update_fn clips grads to cfg.clip_norm, takes lr = warmup_cosine(state["count"], ...) and
    applies `adamw_update`; stats = {"grad_norm": norm before clipping, "lr": lr used}. Jittable.
    """

    def update_fn(grads, state, params):
        if cfg.clip_norm is not None and cfg.clip_norm > 0:
            grads, norm = clip_by_global_norm(grads, cfg.clip_norm)
        else:
            norm = global_norm(grads)
        lr = warmup_cosine(state["count"], cfg.lr, cfg.warmup_steps, cfg.total_steps, cfg.final_lr_frac)
        params, state = adamw_update(
            grads, state, params, lr, b1=cfg.b1, b2=cfg.b2, eps=cfg.eps, weight_decay=cfg.weight_decay
        )
        return params, state, {"grad_norm": norm, "lr": lr}

    return adamw_init, update_fn
