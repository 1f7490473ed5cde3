"""After the IK: temporal smoothing and PHC-style height correction.

Smoothing: a Gaussian filter over time (sigma in frames, edges held) on the root position and
DoF; root quaternions are sign-aligned, filtered and renormalised. It removes IK chatter without
moving quasi-static stance feet.

Height correction (PHC's idea: shift the motion so the lowest body point meets the ground): the
G1's lowest foot point per frame is the lowest of the 8 sole contact spheres of `g1.xml`'s ankle-roll
links. In frames where the human has a foot on the ground, the root is shifted so that point is at
z = 0; between contact frames (jumps) the shift is interpolated, so flight keeps its height above
the take-off; where the clip has no contact at all, one constant shift puts its lowest point on
the ground. Finally no frame may penetrate the floor.
"""

from __future__ import annotations

import functools

import numpy as np

from jaxschur.human import skeleton as S

CONTACT_HEIGHT = 0.05  # m above the clip's lowest foot height
CONTACT_SPEED = 0.4  # m/s, horizontal


def _clip_bounds(T: int, offsets) -> tuple[np.ndarray, np.ndarray]:
    """Per frame (T,) the first and one-past-last frame of its clip; offsets (n + 1,) are the clips'
    frame offsets when several clips lie back to back (None: one clip)."""
    offsets = np.array([0, T]) if offsets is None else np.asarray(offsets)
    n = np.diff(offsets)
    return np.repeat(offsets[:-1], n), np.repeat(offsets[1:], n)


def gaussian_smooth(x: np.ndarray, sigma: float, offsets=None) -> np.ndarray:
    """Filter (T, ...) along time with a Gaussian of `sigma` frames, edges held (each clip's own
    edges with `offsets`, see `_clip_bounds`; clips under 3 frames are left as they are)."""
    if sigma <= 0 or x.shape[0] < 3 and offsets is None:
        return x
    r = int(np.ceil(3 * sigma))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    T = x.shape[0]
    lo, hi = _clip_bounds(T, offsets)
    t = np.arange(T)
    pad = np.concatenate([np.repeat(x[:1], r, 0), x, np.repeat(x[-1:], r, 0)], axis=0)
    out = np.zeros_like(x, dtype=np.float64)
    for i, w in enumerate(k):  # contiguous slices over every clip at once ...
        out += w * pad[i : i + T]
    edge = np.flatnonzero((t - lo < r) | (hi - 1 - t < r))  # ... then the frames near a clip's edge again,
    acc = np.zeros((len(edge),) + x.shape[1:], np.float64)  # with the index clamped to the clip (edges held)
    for i, w in enumerate(k):
        acc += w * x[np.clip(edge + i - r, lo[edge], hi[edge] - 1)]
    out[edge] = acc
    short = hi - lo < 3
    if short.any():
        out[short] = x[short]
    return out.astype(x.dtype)


def smooth_qpos(qpos: np.ndarray, sigma: float = 1.0, offsets=None) -> np.ndarray:
    """(T, 36) -> (T, 36) smoothed root position, root rotation and DoF (per clip with `offsets`)."""
    from jaxschur.robot.rotations import quat_continuous

    q = qpos.astype(np.float64).copy()
    starts = np.zeros(len(q), bool)
    if offsets is not None:
        starts[np.asarray(offsets)[:-1][np.diff(offsets) > 0]] = True
    q[:, 3:7] = quat_continuous(q[:, 3:7], starts=starts)
    q = gaussian_smooth(q, sigma, offsets)
    q[:, 3:7] /= np.linalg.norm(q[:, 3:7], axis=-1, keepdims=True)
    return q.astype(np.float32)


@functools.cache
def _sole_spheres():
    """Body ids, local centres (8, 3) and radii (8,) of the G1's foot contact spheres."""
    import mujoco

    from jaxschur.robot import g1

    m = g1.load_model("g1")
    ids, centres, radii = [], [], []
    for side in ("left", "right"):
        b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"{side}_ankle_roll_link")
        for g in range(m.ngeom):
            if m.geom_bodyid[g] == b and m.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE:
                ids.append(b)
                centres.append(m.geom_pos[g])
                radii.append(m.geom_size[g][0])
    return np.array(ids), np.array(centres, np.float32), np.array(radii, np.float32)


def lowest_foot_point(qpos: np.ndarray) -> np.ndarray:
    """(T, 36) -> (T,) height of the lowest point of the G1's feet."""
    return keypoints_and_lowest(qpos)[2]


def keypoints_and_lowest(qpos: np.ndarray, chunk: int = 256) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(T, 36) -> keypoint positions (T, N, 3), rotations (T, N, 4) and the lowest foot point (T,),
    all from one FK pass (the pipeline needs all three; `chunk` frames per compiled call)."""
    from jaxschur.robot.kinematics import map_in_chunks

    return map_in_chunks(_fk_batch(), np.asarray(qpos, np.float32), chunk)


@functools.cache
def _fk_batch():
    import jax
    import jax.numpy as jnp

    from jaxschur.robot import rotations as R
    from jaxschur.robot.keypoints import keypoints_from_bodies, load_keypoints
    from jaxschur.robot.kinematics import forward_kinematics, g1_tree

    ids, centres, radii = _sole_spheres()

    def one(q):
        xpos, xquat = forward_kinematics(g1_tree(), q)
        world = xpos[ids] + R.quat_rotate(xquat[ids], jnp.asarray(centres))  # (8, 3)
        kpos, kquat = keypoints_from_bodies(load_keypoints(), xpos, xquat)
        return kpos, kquat, jnp.min(world[:, 2] - jnp.asarray(radii))

    return jax.jit(jax.vmap(one))


def human_contacts(joints: np.ndarray, fps: float, offsets=None) -> np.ndarray:
    """(T, 22, 3) -> (T,) bool: some foot is low (for its clip, with `offsets`) and (nearly) still;
    fps a number or (T,) per frame."""
    feet = joints[:, [S.J["l_ankle"], S.J["l_foot"], S.J["r_ankle"], S.J["r_foot"]]]  # (T, 4, 3)
    h = feet[..., 2]
    lo, hi = _clip_bounds(len(h), offsets)
    first = np.flatnonzero(lo == np.arange(len(h)))  # each clip's first frame
    low = h < np.minimum.reduceat(h, first, axis=0)[np.searchsorted(first, lo)] + CONTACT_HEIGHT
    v = np.zeros(h.shape)
    rate = np.broadcast_to(np.asarray(fps, np.float64), h.shape[:1])[1:, None]  # fps: one, or per frame (T,)
    v[1:] = np.linalg.norm(np.diff(feet[..., :2], axis=0), axis=-1) * rate
    v[first] = np.where((hi[first] - lo[first] > 1)[:, None], v[np.minimum(first + 1, len(v) - 1)], 0.0)
    return np.any(low & (v < CONTACT_SPEED), axis=1)


def height_shift(low: np.ndarray, contact: np.ndarray, offsets=None) -> np.ndarray:
    """(T,) root height shifts: the lowest foot point `low` at z = 0 in contact frames, interpolated
    between them (held before the first and after the last), one constant shift where a clip has no
    contact at all, and never a frame below the ground; each clip on its own with `offsets`."""
    T = len(low)
    t = np.arange(T)
    lo, hi = _clip_bounds(T, offsets)
    first = np.flatnonzero(lo == t)
    neg = -low.astype(np.float64)
    prev = np.maximum.accumulate(np.where(contact, t, -1))  # last contact at or before t
    nxt = np.minimum.accumulate(np.where(contact, t, T)[::-1])[::-1]  # first contact at or after t
    has_prev, has_next = prev >= lo, nxt < hi
    p, n = np.where(has_prev, prev, t), np.where(has_next, nxt, t)
    gap = np.maximum(n - p, 1)
    between = neg[p] + (neg[n] - neg[p]) / gap * (t - p)  # np.interp's slope form
    none = np.maximum.reduceat(neg, first)[np.searchsorted(first, lo)]  # -min(low) of the clip
    shift = np.where(has_prev & has_next, between, np.where(has_prev, neg[p], np.where(has_next, neg[n], none)))
    return np.maximum(shift, neg).astype(np.float32)  # no penetration anywhere


def correct_height(qpos: np.ndarray, contact: np.ndarray, offsets=None) -> np.ndarray:
    """Shift the root height so the feet meet the ground in contact frames and never go below it."""
    out = qpos.copy()
    out[:, 2] += height_shift(lowest_foot_point(qpos), contact, offsets)
    return out
