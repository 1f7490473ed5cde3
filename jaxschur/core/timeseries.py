"""Frame-rate conversion shared by human clips and robot motions."""

from __future__ import annotations

import numpy as np


def resample_linear(x: np.ndarray, fps: float, target_fps: float) -> np.ndarray:
    """Linear interpolation along time: x (T, ...) at `fps` -> (T', ...) at `target_fps`, same span.

    T' = round((T - 1) * target_fps / fps) + 1, so the first and last frames are kept.
    """
    if abs(fps - target_fps) < 1e-9:
        return x
    T = x.shape[0]
    n = max(1, int(round((T - 1) * target_fps / fps)) + 1)
    t = np.clip(np.arange(n) * fps / target_fps, 0, T - 1)  # in source frames
    i0 = np.floor(t).astype(int)
    i1 = np.minimum(i0 + 1, T - 1)
    w = (t - i0).reshape((n,) + (1,) * (x.ndim - 1))
    return ((1 - w) * x[i0] + w * x[i1]).astype(x.dtype)
