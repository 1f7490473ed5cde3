"""Rotation helpers in pure jax.numpy, for one rotation (vmap or broadcast for more).

Conventions follow MuJoCo: quaternions are `(w, x, y, z)`, Hamilton product, active rotations,
`quat_rotate(q, v) = q v q*`. Roll-pitch-yaw is the ZYX Tait-Bryan convention used by ROS and
Unitree (`R = Rz(yaw) @ Ry(pitch) @ Rx(roll)`). Every function works on trailing axes, so leading
batch axes broadcast: `quat_mul(q (..., 4), r (..., 4)) -> (..., 4)`.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def quat_mul(q, r):
    """Hamilton product `q * r` of (..., 4) wxyz quaternions."""
    w1, x1, y1, z1 = jnp.moveaxis(q, -1, 0)
    w2, x2, y2, z2 = jnp.moveaxis(r, -1, 0)
    return jnp.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


def quat_conj(q):
    """Conjugate (the inverse of a unit quaternion)."""
    return jnp.concatenate([q[..., :1], -q[..., 1:]], axis=-1)


def quat_normalize(q, eps: float = 1e-12):
    return q / jnp.sqrt(jnp.maximum(jnp.sum(q * q, axis=-1, keepdims=True), eps))


def quat_rotate(q, v):
    """Rotate vectors v (..., 3) by unit quaternions q (..., 4)."""
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * jnp.cross(u, v)
    return v + w * t + jnp.cross(u, t)


def quat_from_axis_angle(axis, angle):
    """axis (..., 3) unit, angle (...) radians -> (..., 4)."""
    half = 0.5 * angle
    return jnp.concatenate([jnp.cos(half)[..., None], jnp.sin(half)[..., None] * axis], axis=-1)


def quat_to_mat(q):
    """(..., 4) -> (..., 3, 3) rotation matrices."""
    w, x, y, z = jnp.moveaxis(q, -1, 0)
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def mat_to_quat(m):
    """(..., 3, 3) -> (..., 4) with w >= 0 (Shepperd's method, branch-free via the largest pivot)."""
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    tr = m00 + m11 + m22
    cands = jnp.stack(
        [
            jnp.stack(
                [1 + tr, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1
            ),
            jnp.stack(
                [
                    m[..., 2, 1] - m[..., 1, 2],
                    1 + m00 - m11 - m22,
                    m[..., 0, 1] + m[..., 1, 0],
                    m[..., 0, 2] + m[..., 2, 0],
                ],
                -1,
            ),
            jnp.stack(
                [
                    m[..., 0, 2] - m[..., 2, 0],
                    m[..., 0, 1] + m[..., 1, 0],
                    1 - m00 + m11 - m22,
                    m[..., 1, 2] + m[..., 2, 1],
                ],
                -1,
            ),
            jnp.stack(
                [
                    m[..., 1, 0] - m[..., 0, 1],
                    m[..., 0, 2] + m[..., 2, 0],
                    m[..., 1, 2] + m[..., 2, 1],
                    1 - m00 - m11 + m22,
                ],
                -1,
            ),
        ],
        axis=-2,
    )  # (..., 4 candidates, 4)
    pivots = jnp.stack([1 + tr, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    best = jnp.argmax(pivots, axis=-1)
    q = jnp.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    q = quat_normalize(q)
    return q * jnp.where(q[..., :1] < 0, -1.0, 1.0)


def quat_to_rpy(q):
    """(..., 4) -> (..., 3) roll, pitch, yaw (ZYX). Pitch is clipped to [-pi/2, pi/2]."""
    w, x, y, z = jnp.moveaxis(q, -1, 0)
    roll = jnp.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = jnp.arcsin(jnp.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return jnp.stack([roll, pitch, yaw], axis=-1)


def rpy_to_quat(rpy):
    """(..., 3) roll, pitch, yaw (ZYX) -> (..., 4) wxyz."""
    cr, sr = jnp.cos(rpy[..., 0] / 2), jnp.sin(rpy[..., 0] / 2)
    cp, sp = jnp.cos(rpy[..., 1] / 2), jnp.sin(rpy[..., 1] / 2)
    cy, sy = jnp.cos(rpy[..., 2] / 2), jnp.sin(rpy[..., 2] / 2)
    return jnp.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        axis=-1,
    )


def quat_angle(q, r):
    """Geodesic angle (radians) between the rotations q and r, sign-invariant.

    Uses atan2 of the relative rotation's vector and scalar parts: arccos of the dot product loses
    all precision near zero in float32 (an error of 1e-7 in the dot reads as 1e-3 rad).
    """
    rel = quat_mul(quat_conj(q), r)
    return 2.0 * jnp.arctan2(jnp.linalg.norm(rel[..., 1:], axis=-1), jnp.abs(rel[..., 0]))


def yaw_quat(yaw):
    """(...) heading angles -> (..., 4) rotations about +z."""
    z = jnp.zeros_like(yaw)
    return jnp.stack([jnp.cos(yaw / 2), z, z, jnp.sin(yaw / 2)], axis=-1)


def heading(q):
    """Yaw of the body's x axis projected on the ground plane, (..., 4) -> (...)."""
    fwd = quat_rotate(q, jnp.broadcast_to(jnp.array([1.0, 0.0, 0.0], q.dtype), q.shape[:-1] + (3,)))
    return jnp.arctan2(fwd[..., 1], fwd[..., 0])


def unwrap(angles, axis: int = 0):
    """Remove 2*pi jumps along `axis` (numpy's unwrap, in jnp so it can sit inside jit)."""
    d = jnp.diff(angles, axis=axis)
    d = d - 2 * jnp.pi * jnp.round(d / (2 * jnp.pi))
    first = jnp.take(angles, jnp.array([0]), axis=axis)
    return jnp.concatenate([first, first + jnp.cumsum(d, axis=axis)], axis=axis)


def quat_continuous(q, axis: int = 0, starts=None):
    """Flip quaternion signs along time so consecutive ones lie in the same hemisphere (numpy).
    starts (T,) bool, optional: frames that begin a new sequence (several clips back to back),
    compared with nothing before them, like the first frame."""
    q = np.array(q, dtype=np.float64 if np.asarray(q).dtype == np.float64 else np.float32, copy=True)
    q = np.moveaxis(q, axis, 0)
    if q.shape[0] < 2:
        return np.moveaxis(q, 0, axis)
    # Frame t is flipped when its dot with the (already flipped) frame t-1 is negative: the sign of
    # frame t is the previous sign, negated where the raw dot d_t is negative, and +1 afresh where d_t
    # is neither negative nor positive (0 or NaN: nothing to compare, no flip). So the sign is -1 to the
    # number of negative dots since the last such frame.
    d = np.sum(q[1:] * q[:-1], axis=-1)  # (T-1, ...)
    if starts is not None:
        d[np.asarray(starts)[1:]] = 0.0  # a new sequence: nothing to compare, no flip
    neg = np.cumsum(d < 0, axis=0)
    since = np.maximum.accumulate(np.where(~(d < 0) & ~(d > 0), neg, 0), axis=0)
    sign = np.where((neg - since) % 2 == 1, -1, 1).astype(q.dtype)
    q[1:] *= sign[..., None]
    return np.moveaxis(q, 0, axis)
