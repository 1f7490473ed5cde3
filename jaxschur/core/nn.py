"""Neural-network layers as pairs of pure functions over nested dicts of arrays.

Every layer is `init_x(key, dims_or_cfg) -> params` plus `x(params, ...)`, the `jax.example_libraries.stax`
pattern; params hold arrays only, never hyperparameters (stride, eps, masks are call arguments). The
layers follow the LLaMA family (Touvron et al. 2023): RMSNorm, SwiGLU MLP (Shazeer 2020), rotary
position embedding (Su et al. 2021). Departures and choices:
  * RoPE uses the half-split ("rotate_half") layout of the Hugging Face LLaMA port, not Meta's
    interleaved pairs; the two are the same rotation up to a fixed permutation of the head dims.
  * Norms and the attention softmax run in float32 and cast back, so bfloat16 inputs are safe
    (MaxText's RMSNorm habit); matmuls run in the input dtype.
  * Masked attention weights are set to exactly zero after the softmax, so a fully masked query
    row outputs zeros instead of NaN or a uniform average.
Shapes use the letters of `jaxschur/__init__.py`; all broadcasting is explicit (the tests run with
`jax_numpy_rank_promotion="raise"`).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

Params = dict


def count_params(params) -> int:
    """Total number of scalars in a pytree of arrays."""
    return int(sum(np.prod(np.shape(x), dtype=np.int64) for x in jax.tree.leaves(params)))


def _last(v: jax.Array, ndim: int) -> jax.Array:
    """Reshape a (C,) vector to (1, ..., 1, C) so it combines with a rank-`ndim` array."""
    return v.reshape((1,) * (ndim - 1) + v.shape)


def _normal(key, shape, std: float) -> jax.Array:
    return std * jax.random.normal(key, shape, jnp.float32)


# ----------------------------------------------------------------------------------------- dense


def init_dense(key, d_in: int, d_out: int, *, bias: bool = True, std: float | None = None) -> Params:
    """Params {"w": (d_in, d_out), "b": (d_out,) if bias}; w ~ N(0, std^2), std = d_in^-1/2 (LeCun)."""
    std = d_in**-0.5 if std is None else std
    p = {"w": _normal(key, (d_in, d_out), std)}
    if bias:
        p["b"] = jnp.zeros((d_out,), jnp.float32)
    return p


def dense(params: Params, x: jax.Array) -> jax.Array:
    """x (..., d_in) -> (..., d_out), computed in x's dtype."""
    w = params["w"]
    assert x.shape[-1] == w.shape[0], (x.shape, w.shape)
    y = jnp.einsum("...d,df->...f", x, w.astype(x.dtype))
    if "b" in params:
        y = y + _last(params["b"].astype(x.dtype), y.ndim)
    return y


# ---------------------------------------------------------------------------------------- conv1d


def init_conv1d(key, c_in: int, c_out: int, kernel_size: int, *, bias: bool = True) -> Params:
    """Params {"w": (kernel_size, c_in, c_out), "b": (c_out,) if bias}; fan-in scaled normal init."""
    p = {"w": _normal(key, (kernel_size, c_in, c_out), (kernel_size * c_in) ** -0.5)}
    if bias:
        p["b"] = jnp.zeros((c_out,), jnp.float32)
    return p


def conv1d_out_len(t: int, kernel_size: int, *, stride: int = 1, dilation: int = 1, padding: str = "same") -> int:
    """Output length of `conv1d` for input length t: ceil(t/stride) for 'same'/'causal'."""
    if padding in ("same", "causal"):
        return -(-t // stride)
    span = dilation * (kernel_size - 1) + 1
    return max(0, (t - span) // stride + 1)


def conv1d(params: Params, x: jax.Array, *, stride: int = 1, dilation: int = 1, padding: str = "same") -> jax.Array:
    """1-D convolution over time. x (B, T, C_in) -> (B, T', C_out).

    padding: 'same' (TF/XLA SAME: T' = ceil(T/stride), extra pad on the right), 'causal' (all
    dilation*(kernel-1) zeros on the left, so output t sees only inputs <= t*stride), or 'valid'.
    """
    w = params["w"]
    kernel_size, c_in, _ = w.shape
    assert x.ndim == 3 and x.shape[-1] == c_in, (x.shape, w.shape)
    if padding == "same":
        pad = "SAME"
    elif padding == "causal":
        pad = [(dilation * (kernel_size - 1), 0)]
    elif padding == "valid":
        pad = "VALID"
    else:
        raise ValueError(f"padding must be 'same', 'causal' or 'valid', got {padding!r}")
    y = jax.lax.conv_general_dilated(
        x,
        w.astype(x.dtype),
        window_strides=(stride,),
        padding=pad,
        rhs_dilation=(dilation,),
        dimension_numbers=("NWC", "WIO", "NWC"),
    )  # (B, T', C_out)
    if "b" in params:
        y = y + _last(params["b"].astype(x.dtype), 3)
    return y


def upsample_nearest(x: jax.Array, factor: int) -> jax.Array:
    """Nearest-neighbour upsampling over time, x (B, T, C) -> (B, T*factor, C).

    Decoders follow it with a 'same' conv1d (resize-then-convolve avoids the checkerboard
    artefacts of transposed convolutions, Odena et al. 2016).
    """
    assert x.ndim == 3, x.shape
    return jnp.repeat(x, factor, axis=1)  # (B, T*factor, C)


# ------------------------------------------------------------------------------------- embedding


def init_embedding(key, vocab: int, dim: int, *, std: float = 0.02) -> Params:
    """Params {"table": (V, D)}, N(0, std^2) as GPT-2."""
    return {"table": _normal(key, (vocab, dim), std)}


def embedding(params: Params, ids: jax.Array) -> jax.Array:
    """Integer ids (...) -> vectors (..., D)."""
    assert jnp.issubdtype(ids.dtype, jnp.integer), ids.dtype
    return jnp.take(params["table"], ids, axis=0)


def tied_logits(params: Params, x: jax.Array) -> jax.Array:
    """Output logits sharing the embedding table: x (..., D) -> (..., V) = x @ table.T."""
    table = params["table"]
    assert x.shape[-1] == table.shape[1], (x.shape, table.shape)
    return jnp.einsum("...d,vd->...v", x, table.astype(x.dtype))


# ----------------------------------------------------------------------------------------- norms


def init_rmsnorm(key, dim: int) -> Params:
    """Params {"scale": ones (D,)}. key is unused (uniform init signature)."""
    del key
    return {"scale": jnp.ones((dim,), jnp.float32)}


def rmsnorm(params: Params, x: jax.Array, *, eps: float = 1e-5) -> jax.Array:
    """x (..., D) -> x / sqrt(mean(x^2) + eps) * scale, in float32, returned in x's dtype."""
    assert x.shape[-1] == params["scale"].shape[0], (x.shape, params["scale"].shape)
    h = x.astype(jnp.float32)
    h = h * jax.lax.rsqrt(jnp.mean(h * h, axis=-1, keepdims=True) + eps)
    return (h * _last(params["scale"].astype(jnp.float32), x.ndim)).astype(x.dtype)


def init_layernorm(key, dim: int) -> Params:
    """Params {"scale": ones (D,), "bias": zeros (D,)}. key is unused."""
    del key
    return {"scale": jnp.ones((dim,), jnp.float32), "bias": jnp.zeros((dim,), jnp.float32)}


def layernorm(params: Params, x: jax.Array, *, eps: float = 1e-5) -> jax.Array:
    """x (..., D) -> (x - mean) / sqrt(var + eps) * scale + bias (biased var), float32 inside."""
    assert x.shape[-1] == params["scale"].shape[0], (x.shape, params["scale"].shape)
    h = x.astype(jnp.float32)
    h = h - jnp.mean(h, axis=-1, keepdims=True)
    h = h * jax.lax.rsqrt(jnp.mean(h * h, axis=-1, keepdims=True) + eps)
    h = h * _last(params["scale"].astype(jnp.float32), x.ndim) + _last(params["bias"].astype(jnp.float32), x.ndim)
    return h.astype(x.dtype)


# ----------------------------------------------------------------------------------- activations


def gelu(x: jax.Array, *, approximate: bool = False) -> jax.Array:
    """GELU (Hendrycks & Gimpel 2016): exact x*Phi(x) via erf, or the tanh approximation of GPT-2."""
    if approximate:
        return 0.5 * x * (1.0 + jnp.tanh(math.sqrt(2.0 / math.pi) * (x + 0.044715 * x**3)))
    return 0.5 * x * (1.0 + jax.lax.erf(x / math.sqrt(2.0)))


def silu(x: jax.Array) -> jax.Array:
    """SiLU / swish: x * sigmoid(x)."""
    return x * jax.nn.sigmoid(x)


# ---------------------------------------------------------------------------------------- SwiGLU


def init_swiglu(key, d_model: int, d_ff: int) -> Params:
    """Params {"w_gate": (D, F), "w_up": (D, F), "w_down": (F, D)}, no biases (LLaMA)."""
    k_gate, k_up, k_down = jax.random.split(key, 3)
    del key
    return {
        "w_gate": _normal(k_gate, (d_model, d_ff), d_model**-0.5),
        "w_up": _normal(k_up, (d_model, d_ff), d_model**-0.5),
        "w_down": _normal(k_down, (d_ff, d_model), d_ff**-0.5),
    }


def swiglu(params: Params, x: jax.Array) -> jax.Array:
    """x (..., D) -> (silu(x W_gate) * (x W_up)) W_down, (..., D)."""
    assert x.shape[-1] == params["w_gate"].shape[0], (x.shape, params["w_gate"].shape)
    gate = jnp.einsum("...d,df->...f", x, params["w_gate"].astype(x.dtype))
    up = jnp.einsum("...d,df->...f", x, params["w_up"].astype(x.dtype))
    return jnp.einsum("...f,fd->...d", silu(gate) * up, params["w_down"].astype(x.dtype))


# ------------------------------------------------------------------------------------------ RoPE


def rope_tables(positions: jax.Array, head_dim: int, *, base: float = 10000.0) -> tuple[jax.Array, jax.Array]:
    """cos, sin tables for rotary embedding, each (..., S, K/2) float32.

    positions (S,) or (B, S), integer or float; frequency i is base^(-2i/K) (LLaMA).
    """
    assert head_dim % 2 == 0, head_dim
    inv_freq = base ** (-jnp.arange(0, head_dim, 2, dtype=jnp.float32) / head_dim)  # (K/2,)
    pos = jnp.asarray(positions, jnp.float32)
    angles = pos[..., None] * inv_freq.reshape((1,) * pos.ndim + inv_freq.shape)  # (..., S, K/2)
    return jnp.cos(angles), jnp.sin(angles)


def apply_rope(x: jax.Array, cos: jax.Array, sin: jax.Array) -> jax.Array:
    """Rotate x (B, S, H, K) by the tables (S, K/2) or (B, S, K/2) from `rope_tables`.

    Half-split layout: dims (j, j + K/2) form the rotated pair; float32 inside, x's dtype out.
    """
    b, s, _, k = x.shape
    assert cos.shape == sin.shape and cos.shape[-2:] == (s, k // 2), (x.shape, cos.shape)
    if cos.ndim == 2:
        cos, sin = cos[None], sin[None]  # (1, S, K/2)
    cos, sin = cos[:, :, None, :], sin[:, :, None, :]  # (B|1, S, 1, K/2)
    h = x.astype(jnp.float32)
    x1, x2 = h[..., : k // 2], h[..., k // 2 :]
    out = jnp.concatenate([x1 * cos - x2 * sin, x2 * cos + x1 * sin], axis=-1)  # (B, S, H, K)
    return out.astype(x.dtype)


# ------------------------------------------------------------------------------------- attention


@dataclasses.dataclass(frozen=True)
class AttentionConfig:
    """Multi-head attention sizes. d_context: width of the k/v source (cross attention), default D."""

    d_model: int
    n_heads: int
    head_dim: int | None = None  # default d_model // n_heads
    d_context: int | None = None
    bias: bool = False


def init_attention(key, cfg: AttentionConfig) -> Params:
    """Params {"wq": (D, H, K), "wk": (Dc, H, K), "wv": (Dc, H, K), "wo": (H, K, D)} (+ "bq".."bo")."""
    h = cfg.n_heads
    k = cfg.head_dim or cfg.d_model // cfg.n_heads
    d, dc = cfg.d_model, cfg.d_context or cfg.d_model
    kq, kk, kv, ko = jax.random.split(key, 4)
    del key
    p = {
        "wq": _normal(kq, (d, h, k), d**-0.5),
        "wk": _normal(kk, (dc, h, k), dc**-0.5),
        "wv": _normal(kv, (dc, h, k), dc**-0.5),
        "wo": _normal(ko, (h, k, d), (h * k) ** -0.5),
    }
    if cfg.bias:
        p |= {
            "bq": jnp.zeros((h, k), jnp.float32),
            "bk": jnp.zeros((h, k), jnp.float32),
            "bv": jnp.zeros((h, k), jnp.float32),
            "bo": jnp.zeros((d,), jnp.float32),
        }
    return p


def _mask4(mask: jax.Array) -> jax.Array:
    """Boolean mask (Sq, Sk), (B, Sq, Sk) or (B, H, Sq, Sk), any axis of size 1 -> rank 4."""
    assert mask.dtype == jnp.bool_, f"attention mask must be boolean (True = attend), got {mask.dtype}"
    if mask.ndim == 2:
        return mask[None, None]
    if mask.ndim == 3:
        return mask[:, None]
    assert mask.ndim == 4, mask.shape
    return mask


def dot_product_attention(
    q: jax.Array, k: jax.Array, v: jax.Array, mask: jax.Array | None = None
) -> tuple[jax.Array, jax.Array]:
    """softmax(q k^T / sqrt(K)) v with a boolean mask (True = attend).

    q (B, Sq, H, K), k and v (B, Sk, H, K); mask broadcastable as in `_mask4`.
    Returns (out (B, Sq, H, K) in v's dtype, weights (B, H, Sq, Sk) float32, exactly 0 where masked).
    """
    assert q.ndim == 4 and k.shape == v.shape and q.shape[0] == k.shape[0] and q.shape[2:] == k.shape[2:], (
        q.shape,
        k.shape,
        v.shape,
    )
    logits = jnp.einsum("bqhk,bshk->bhqs", q, k, preferred_element_type=jnp.float32)  # (B, H, Sq, Sk)
    logits = logits * (q.shape[-1] ** -0.5)
    if mask is not None:
        m = _mask4(mask)
        assert all(a in (1, b) for a, b in zip(m.shape, logits.shape)), (m.shape, logits.shape)
        logits = jnp.where(m, logits, jnp.finfo(jnp.float32).min)
        weights = jnp.where(m, jax.nn.softmax(logits, axis=-1), 0.0)
    else:
        weights = jax.nn.softmax(logits, axis=-1)
    out = jnp.einsum("bhqs,bshk->bqhk", weights.astype(v.dtype), v)  # (B, Sq, H, K)
    return out, weights


def attention(
    params: Params,
    x: jax.Array,
    mask: jax.Array | None = None,
    *,
    context: jax.Array | None = None,
    rope: tuple[jax.Array, jax.Array] | None = None,
    rope_context: tuple[jax.Array, jax.Array] | None = None,
) -> jax.Array:
    """Multi-head attention. x (B, Sq, D) -> (B, Sq, D).

    context (B, Sk, Dc): source of keys/values (cross attention, or a cache of past frames);
    default x. mask: boolean, True = attend, (Sq, Sk), (B, Sq, Sk) or (B, H, Sq, Sk), size-1 axes allowed.
    rope: (cos, sin) from `rope_tables` for the query positions; rope_context for the key
    positions, defaulting to rope when context is None (self attention). No rope -> no rotation.
    """
    ctx = x if context is None else context
    assert x.ndim == 3 and ctx.ndim == 3 and x.shape[0] == ctx.shape[0], (x.shape, ctx.shape)
    assert x.shape[-1] == params["wq"].shape[0] and ctx.shape[-1] == params["wk"].shape[0], (
        x.shape,
        ctx.shape,
        params["wq"].shape,
        params["wk"].shape,
    )
    dt = x.dtype
    q = jnp.einsum("bsd,dhk->bshk", x, params["wq"].astype(dt))  # (B, Sq, H, K)
    k = jnp.einsum("bsd,dhk->bshk", ctx, params["wk"].astype(dt))  # (B, Sk, H, K)
    v = jnp.einsum("bsd,dhk->bshk", ctx, params["wv"].astype(dt))  # (B, Sk, H, K)
    if "bq" in params:
        q = q + params["bq"].astype(dt)[None, None]
        k = k + params["bk"].astype(dt)[None, None]
        v = v + params["bv"].astype(dt)[None, None]
    if rope_context is None and context is None:
        rope_context = rope
    if rope is not None:
        q = apply_rope(q, *rope)
    if rope_context is not None:
        k = apply_rope(k, *rope_context)
    out, _ = dot_product_attention(q, k, v, mask)
    y = jnp.einsum("bshk,hkd->bsd", out, params["wo"].astype(dt))  # (B, Sq, D)
    if "bo" in params:
        y = y + _last(params["bo"].astype(dt), 3)
    return y


def causal_mask(s: int) -> jax.Array:
    """Lower-triangular boolean mask (S, S): query i attends to keys j <= i."""
    return jnp.tril(jnp.ones((s, s), jnp.bool_))
