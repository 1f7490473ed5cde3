"""Many clips' frames back to back in one table, clip i at rows offsets[i]:offsets[i + 1].

Tables go to the device padded to a few shapes (`layout`): the rows to `bucket(F)`, and the rows
past the last clip's form one more clip (the padding clip) so that every row belongs to a clip and
per-clip filters, medians and scans need no mask; `bounds` gives each row its clip and the clip's
first and one-past-last row, on the device, from the offsets alone.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def bucket(n: int) -> int:
    """n rounded up to 3 significant bits (8, 9, ..., 15 x a power of two): the tables' sizes take few
    distinct values, so a stream of batches compiles a handful of shapes, padding < 12.5%."""
    if n <= 8:
        return 8
    shift = n.bit_length() - 4
    return -(-n >> shift) << shift


def layout(lengths, multiple: int = 1, rows: int = 0, slots: int = 0) -> tuple[np.ndarray, int]:
    """Clip lengths (n,) -> (offsets (S + 1,) int32, rows R): R is `bucket(F)` rounded up to a multiple
    of `multiple` (at least `rows`), S = bucket(n + 1) clip slots (at least `slots`), offsets[:n + 1]
    the clips' and every later one R, so rows F:R are one more clip and the slots past it are empty.
    Batches laid out with the largest one's (rows, slots) share one shape."""
    lengths = np.asarray(lengths, np.int64)
    n, F = len(lengths), int(lengths.sum())
    rows = max(rows, -(-bucket(F) // multiple) * multiple)
    offsets = np.full(max(slots, bucket(n + 1)) + 1, rows, np.int32)
    offsets[0] = 0
    offsets[1 : n + 1] = np.cumsum(lengths)
    return offsets, rows


def pad_rows(x: np.ndarray, rows: int) -> np.ndarray:
    """x (T, ...) -> (rows, ...), the last row repeated (x itself where T >= rows)."""
    return np.concatenate([x, np.repeat(x[-1:], rows - len(x), axis=0)]) if len(x) < rows else x


def concat_rows(arrays, rows: int) -> np.ndarray:
    """Arrays (T_i, ...) back to back in a float32 (rows, ...) table, the last row repeated past them."""
    F = sum(len(a) for a in arrays)
    out = np.empty((rows,) + arrays[0].shape[1:], np.float32)
    np.concatenate(arrays, out=out[:F], casting="same_kind")
    out[F:] = out[F - 1]
    return out


def bounds(offsets, T: int):
    """Per row t < T (jax, traceable): its clip, and that clip's first and one-past-last row (T,) each.
    offsets (n + 1,) non-decreasing from 0 with offsets[-1] >= T."""
    t = jnp.arange(T, dtype=jnp.int32)
    offsets = jnp.asarray(offsets, jnp.int32)
    clip = jnp.searchsorted(offsets, t, side="right").astype(jnp.int32) - 1
    return clip, offsets[clip], offsets[clip + 1]


def median(x, offsets, clip):
    """Per clip median of rows x (T, K) (jax, traceable): (n, K), the mean of the two middle values
    for an even count, as `np.median` (empty clips: any value). clip (T,) from `bounds`."""
    _, s = jax.lax.sort((jnp.broadcast_to(clip[:, None], x.shape), x), dimension=0, num_keys=2)
    start, count = offsets[:-1], offsets[1:] - offsets[:-1]
    a = jnp.clip(start + (count - 1) // 2, 0, x.shape[0] - 1)
    b = jnp.clip(start + count // 2, 0, x.shape[0] - 1)
    return 0.5 * (s[a] + s[b])
