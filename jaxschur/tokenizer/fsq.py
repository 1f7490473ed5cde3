"""Finite scalar quantisation (FSQ; Mentzer et al. 2023, "Finite Scalar Quantization: VQ-VAE Made Simple").

Each of the C = len(levels) latent channels is bounded to a finite range, rounded to an integer with a
straight-through estimator and rescaled, so channel c takes levels[c] values in [-1, 1]; the implicit
codebook is the product grid of prod(levels) codes and a code's index is a mixed-radix number with basis
[1, L0, L0*L1, ...].

Follows the authors' reference implementation (google-research/finite_scalar_quantization), which bounds
with `tanh` and an offset for even levels:
    half_l = (L-1)(1-eps)/2,  offset = 0.5 if L even else 0,  shift = atanh(offset / half_l),
    bound(z) = tanh(z + shift) * half_l - offset,  code = round_ste(bound(z)) / (L // 2).
(The reference notes its `tan` -> `atanh` fix for the shift; we use atanh.) For comparison the paper's
sigmoid bound is offered as `bound="sigmoid"`: q = round_ste((L-1) * sigmoid(z)) in {0..L-1}, then
code = (q - L//2) / (L//2), which lands on exactly the same grid as the tanh bound, so indices mean the
same thing under both. The tanh bound needs levels >= 3 (for L = 2 the reference's shift is atanh of
a number > 1, NaN), so it raises there; the sigmoid bound handles L = 2. The projections in/out of the C-dim FSQ space live with the model (conv.py).
Shapes: z (..., C) with C = len(levels); indices (...) int32.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

# Levels recommended by the FSQ paper (Table 1) for target codebook sizes 2^8 .. 2^16.
FSQ_LEVELS: dict[int, tuple[int, ...]] = {
    2**8: (8, 6, 5),  # 240 codes
    2**10: (8, 5, 5, 5),  # 1000
    2**12: (7, 5, 5, 5, 5),  # 4375
    2**14: (8, 8, 8, 6, 5),  # 15360
    2**16: (8, 8, 8, 5, 5, 5),  # 64000
}


def fsq_levels_for(codebook_size: int) -> tuple[int, ...]:
    """Recommended FSQ levels for the listed target size nearest to codebook_size (in log2)."""
    assert codebook_size >= 2, codebook_size
    target = min(FSQ_LEVELS, key=lambda k: (abs(np.log2(k) - np.log2(codebook_size)), k))
    return FSQ_LEVELS[target]


def codebook_size(levels: Sequence[int]) -> int:
    """Number of codes, prod(levels)."""
    return int(np.prod(levels, dtype=np.int64))


def _vec(v, ndim: int) -> jax.Array:
    """A (C,) constant as (1, ..., 1, C) of rank ndim (explicit broadcasting; rank promotion raises)."""
    v = jnp.asarray(v)
    return v.reshape((1,) * (ndim - 1) + v.shape)


def _basis(levels: Sequence[int]) -> np.ndarray:
    """Mixed-radix basis [1, L0, L0*L1, ...], (C,) int64."""
    return np.concatenate([[1], np.cumprod(levels[:-1], dtype=np.int64)]).astype(np.int64)


def round_ste(x: jax.Array) -> jax.Array:
    """round(x) in the forward pass, identity gradient in the backward pass."""
    return x + jax.lax.stop_gradient(jnp.round(x) - x)


def bound(z: jax.Array, levels: Sequence[int], *, eps: float = 1e-3) -> jax.Array:
    """Reference tanh bound, z (..., C) -> (..., C) with channel c in (-L_c/2, L_c/2 - 1] (even) or
    [-(L_c-1)/2, (L_c-1)/2] (odd) after rounding."""
    if min(levels) < 3:
        # L = 2: offset 0.5 > half_l = 0.5(1-eps), so the reference's atanh shift is undefined (NaN).
        raise ValueError(f"the tanh bound needs every level >= 3 (use bound='sigmoid' for 2), got {levels}")
    lv = np.asarray(levels, np.float64)
    half_l = (lv - 1.0) * (1.0 - eps) / 2.0
    offset = np.where(np.asarray(levels) % 2 == 0, 0.5, 0.0)
    shift = np.arctanh(offset / half_l)
    f = lambda a: _vec(a.astype(np.float32), z.ndim)  # noqa: E731
    return jnp.tanh(z + f(shift)) * f(half_l) - f(offset)


def quantize(z: jax.Array, levels: Sequence[int], *, bound_kind: str = "tanh", eps: float = 1e-3) -> jax.Array:
    """FSQ codes for z (..., C): values on the grid {(k - L//2) / (L//2) : k = 0..L-1} per channel, in
    [-1, 1], float32, with straight-through gradients through the rounding."""
    assert z.shape[-1] == len(levels), (z.shape, levels)
    z = z.astype(jnp.float32)
    half_width = _vec(np.asarray([lv // 2 for lv in levels], np.float32), z.ndim)
    if bound_kind == "tanh":
        return round_ste(bound(z, levels, eps=eps)) / half_width
    if bound_kind == "sigmoid":
        lm1 = _vec(np.asarray(levels, np.float32) - 1.0, z.ndim)
        q = round_ste(lm1 * jax.nn.sigmoid(z))  # integers 0..L-1
        return (q - half_width) / half_width
    raise ValueError(f"bound must be 'tanh' or 'sigmoid', got {bound_kind!r}")


def codes_to_indices(codes: jax.Array, levels: Sequence[int]) -> jax.Array:
    """Grid codes (..., C) -> indices (...) int32 in [0, prod(levels))."""
    assert codes.shape[-1] == len(levels), (codes.shape, levels)
    half_width = _vec(np.asarray([lv // 2 for lv in levels], np.float32), codes.ndim)
    digits = jnp.round(codes * half_width + half_width).astype(jnp.int32)  # (..., C) in 0..L-1
    return jnp.sum(digits * _vec(_basis(levels).astype(np.int32), codes.ndim), axis=-1).astype(jnp.int32)


def indices_to_codes(indices: jax.Array, levels: Sequence[int]) -> jax.Array:
    """Indices (...) int -> grid codes (..., C) float32; inverse of `codes_to_indices`."""
    assert jnp.issubdtype(indices.dtype, jnp.integer), indices.dtype
    idx = indices.astype(jnp.int32)[..., None]  # (..., 1)
    basis = _vec(_basis(levels).astype(np.int32), idx.ndim)
    lv = _vec(np.asarray(levels, np.int32), idx.ndim)
    digits = (idx // basis) % lv  # (..., C)
    half_width = _vec(np.asarray([v // 2 for v in levels], np.float32), idx.ndim)
    return (digits.astype(jnp.float32) - half_width) / half_width


def all_codes(levels: Sequence[int]) -> jax.Array:
    """Every code of the grid, (prod(levels), C), row i = indices_to_codes(i)."""
    return indices_to_codes(jnp.arange(codebook_size(levels), dtype=jnp.int32), levels)
