"""Decode-time attention for one new query per row: the KV-cache write and the attention in one op.

`decode_attention(impl, q, k_new, v_new, ck, cv, bias, idx)` writes k_new / v_new into the caches at
slot idx and attends q over the updated caches. Two implementations with one contract:
  * "xla": two dynamic_update_slices and `jax.nn.dot_product_attention`'s XLA path (float32 softmax);
    XLA fuses what it can, several kernels per layer and token on a GPU.
  * "pallas": one Pallas kernel (Triton on GPU) per layer and token. Each program owns one (row,
    head): it stores the new key and value row in place (the caches are aliased to the outputs, so
    nothing else is copied), reads that head's cache column (S, K), and computes the scores, the
    softmax and the weighted sum in float32 registers with elementwise products and reductions (a
    single query row is too small for a matrix unit). Off GPU it runs in Pallas' interpreter, which
    is how the CPU tests check it against "xla"; that is slow, so "auto" picks it only on GPU.

Shapes: q, k_new, v_new (B, H, K); ck, cv (B, S, H, K) (the cache layout of `transformer.prefill`);
valid (B, S) bool, the slots a row may attend to (slot idx included); idx scalar int32. Returns (out (B, H, K) in q's dtype, ck, cv). "pallas" needs S
and K to be powers of two (Triton's block shapes); the sampler rounds its cache length up.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

IMPLS = ("auto", "xla", "pallas")
MASKED = -1e30  # the pallas kernel's score bias of a masked slot; exp underflows to exactly 0


def resolve(impl: str) -> str:
    if impl not in IMPLS:
        raise ValueError(f"decode attention must be one of {IMPLS}, got {impl!r}")
    if impl == "auto":
        return "pallas" if jax.default_backend() == "gpu" else "xla"
    return impl


def decode_attention(impl: str, q, k_new, v_new, ck, cv, valid, idx):
    impl = resolve(impl)
    if impl == "xla":
        return _xla(q, k_new, v_new, ck, cv, valid, idx)
    bias = jnp.where(valid, 0.0, MASKED).astype(jnp.float32)
    return _pallas(q, k_new, v_new, ck, cv, bias, jnp.asarray(idx, jnp.int32).reshape(1),
                   interpret=jax.default_backend() != "gpu")


def _xla(q, k_new, v_new, ck, cv, valid, idx):
    zero = jnp.zeros((), jnp.int32)
    ck = jax.lax.dynamic_update_slice(ck, k_new[:, None].astype(ck.dtype), (zero, idx, zero, zero))
    cv = jax.lax.dynamic_update_slice(cv, v_new[:, None].astype(cv.dtype), (zero, idx, zero, zero))
    out = jax.nn.dot_product_attention(q[:, None], ck, cv, mask=valid[:, None, None, :], implementation="xla")
    return out[:, 0], ck, cv


def _is_pow2(n: int) -> bool:
    return n > 0 and n & (n - 1) == 0


def _kernel(idx_ref, q_ref, kn_ref, vn_ref, bias_ref, ck_ref, cv_ref, o_ref, ck_out, cv_out, *, scale):
    i = idx_ref[0]
    kn, vn = kn_ref[...], vn_ref[...]  # (K,)
    s_len = ck_ref.shape[0]
    new_row = (jax.lax.broadcasted_iota(jnp.int32, (s_len, 1), 0) == i)  # (S, 1)
    k = jnp.where(new_row, kn[None, :], ck_ref[...]).astype(jnp.float32)  # (S, K): the cache after the write
    v = jnp.where(new_row, vn[None, :], cv_ref[...]).astype(jnp.float32)
    ck_out[pl.ds(i, 1), :] = kn[None, :].astype(ck_out.dtype)  # in place: the outputs alias the caches
    cv_out[pl.ds(i, 1), :] = vn[None, :].astype(cv_out.dtype)
    s = jnp.sum(k * q_ref[...].astype(jnp.float32)[None, :], axis=1) * scale + bias_ref[...]  # (S,)
    p = jnp.exp(s - jnp.max(s))
    o_ref[...] = (jnp.sum(p[:, None] * v, axis=0) / jnp.sum(p)).astype(o_ref.dtype)


@functools.partial(jax.jit, static_argnames=("interpret",))
def _pallas(q, k_new, v_new, ck, cv, bias, idx, *, interpret: bool):
    b, s, h, k = ck.shape
    if not (_is_pow2(s) and _is_pow2(k)):
        raise ValueError(f"pallas decode attention needs power-of-two cache length and head dim, got S={s}, K={k}")
    sq = pl.squeezed
    vec = pl.BlockSpec((sq, sq, k), lambda i, j: (i, j, 0))  # one (row, head) vector of (B, H, K)
    col = pl.BlockSpec((sq, s, sq, k), lambda i, j: (i, 0, j, 0))  # one (row, head) column of a cache
    return pl.pallas_call(
        functools.partial(_kernel, scale=1.0 / float(k) ** 0.5),
        grid=(b, h),
        in_specs=[pl.BlockSpec((1,), lambda i, j: (0,)), vec, vec, vec,
                  pl.BlockSpec((sq, s), lambda i, j: (i, 0)), col, col],
        out_specs=[vec, col, col],
        out_shape=[jax.ShapeDtypeStruct(q.shape, q.dtype), jax.ShapeDtypeStruct(ck.shape, ck.dtype),
                   jax.ShapeDtypeStruct(cv.shape, cv.dtype)],
        input_output_aliases={5: 1, 6: 2},
        interpret=interpret,
        name="decode_attention",
    )(idx, q, k_new.astype(ck.dtype), v_new.astype(cv.dtype), bias, ck, cv)
