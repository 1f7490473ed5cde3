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

All of it is jax, for many clips back to back (`segments`: each clip filtered, scanned and
interpolated on its own), so a batch is post-processed on the device where the IK left it.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxschur.core.compile_cache import persistent
from jaxschur.human import skeleton as S
from jaxschur.retarget import segments
from jaxschur.robot import g1
from jaxschur.robot import rotations as R
from jaxschur.robot.keypoints import keypoints_from_bodies, load_keypoints
from jaxschur.robot.kinematics import forward_kinematics, g1_tree, map_in_chunks

CONTACT_HEIGHT = 0.05  # m above the clip's lowest foot height
CONTACT_SPEED = 0.4  # m/s, horizontal


def _bounds(T: int, offsets):
    """`segments.bounds` of offsets (n + 1,), or of one clip (None), and the number of clips n."""
    offsets = jnp.array([0, T]) if offsets is None else offsets
    return *segments.bounds(offsets, T), offsets.shape[0] - 1


def gaussian_smooth(x, sigma: float, lo, hi):
    """Filter (T, ...) along time with a Gaussian of `sigma` frames, each frame's clip (rows lo:hi,
    (T,) each) on its own with its edges held; clips under 3 frames are left as they are."""
    if sigma <= 0:
        return x
    r = int(np.ceil(3 * sigma))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    t = jnp.arange(x.shape[0])
    out = sum(np.float32(w) * x[jnp.clip(t + i - r, lo, hi - 1)] for i, w in enumerate(k))
    return jnp.where((hi - lo < 3).reshape((-1,) + (1,) * (x.ndim - 1)), x, out)


def _quat_continuous(q, starts):
    """Quaternion signs flipped along time so consecutive ones lie in the same hemisphere, each
    sequence from a `starts` (T,) frame on its own: `robot.rotations.quat_continuous`'s rule (the
    sign is -1 to the number of negative dots since the last frame whose dot is neither negative
    nor positive), as jax."""
    d = jnp.sum(q[1:] * q[:-1], axis=-1)  # (T-1,)
    d = jnp.where(starts[1:], 0.0, d)  # a new sequence: nothing to compare, no flip
    neg = jnp.cumsum(d < 0)
    since = jax.lax.cummax(jnp.where(~(d < 0) & ~(d > 0), neg, 0))
    sign = jnp.where((neg - since) % 2 == 1, -1.0, 1.0).astype(q.dtype)
    return q.at[1:].multiply(sign[:, None])


@functools.partial(jax.jit, static_argnums=1)
def smooth_qpos(qpos, sigma: float = 1.0, offsets=None):
    """(T, 36) -> (T, 36) smoothed root position, root rotation and DoF, root quaternions sign-aligned
    before and normalised after (per clip with `offsets`, (n + 1,))."""
    q = jnp.asarray(qpos, jnp.float32)
    _, lo, hi, _ = _bounds(q.shape[0], offsets)
    q = q.at[:, 3:7].set(_quat_continuous(q[:, 3:7], jnp.arange(q.shape[0]) == lo))
    q = gaussian_smooth(q, sigma, lo, hi)
    return q.at[:, 3:7].divide(jnp.linalg.norm(q[:, 3:7], axis=-1, keepdims=True))


@functools.cache
def _sole_spheres():
    """Body ids, local centres (8, 3) and radii (8,) of the G1's foot contact spheres."""
    import mujoco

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
    all from one FK pass (`fk_batch`, `chunk` frames per compiled call), as numpy."""

    return map_in_chunks(fk_batch(), np.asarray(qpos, np.float32), chunk)


def _sole_z(xpos, xquat):
    """Body positions and rotations of one frame -> (8,) the height of each foot sphere's lowest point
    (`_sole_spheres` order: left foot first)."""
    ids, centres, radii = _sole_spheres()
    return (xpos[ids] + R.quat_rotate(xquat[ids], jnp.asarray(centres)))[:, 2] - jnp.asarray(radii)


def sole_heights(qpos: np.ndarray, chunk: int = 256) -> np.ndarray:
    """(T, 36) -> (T, 2) the height of the lowest point of the left and right foot."""
    return map_in_chunks(_sole_heights_batch(), np.asarray(qpos, np.float32), chunk)


@functools.cache
def _sole_heights_batch():
    ids = _sole_spheres()[0]
    left = jnp.asarray(ids == ids[0])

    def one(q):
        z = _sole_z(*forward_kinematics(g1_tree(), q))
        return jnp.stack([jnp.min(jnp.where(left, z, jnp.inf)), jnp.min(jnp.where(left, jnp.inf, z))])

    return jax.jit(jax.vmap(one))


@functools.cache
def fk_batch():
    """Jitted qpos (B, 36) -> keypoint positions (B, N, 3), rotations (B, N, 4), lowest foot point (B,)."""

    def one(q):
        xpos, xquat = forward_kinematics(g1_tree(), q)
        kpos, kquat = keypoints_from_bodies(load_keypoints(), xpos, xquat)
        return kpos, kquat, jnp.min(_sole_z(xpos, xquat))

    return persistent(jax.jit(jax.vmap(one)), static_argnums=(), name="retarget.postprocess.fk_batch")


@jax.jit
def human_contacts(joints, fps, offsets=None):
    """(T, 22, 3) -> (T,) bool: some foot is low (for its clip, with `offsets`) and (nearly) still;
    fps a number or (T,) per frame."""
    return foot_contacts(
        jnp.asarray(joints, jnp.float32)[:, jnp.array([S.J["l_ankle"], S.J["l_foot"], S.J["r_ankle"], S.J["r_foot"]])],
        fps,
        offsets,
    )


@jax.jit
def foot_contacts(feet, fps, offsets=None):
    """(T, K, 3) foot points (a human's ankles and toes, or the G1's ankle keypoints) -> (T,) bool:
    some point is within CONTACT_HEIGHT of its clip's lowest and moves slower than CONTACT_SPEED."""
    feet = jnp.asarray(feet, jnp.float32)
    h = feet[..., 2]
    T = h.shape[0]
    clip, lo, hi, n = _bounds(T, offsets)
    low = h < jax.ops.segment_min(h, clip, num_segments=n)[clip] + CONTACT_HEIGHT
    rate = jnp.broadcast_to(jnp.asarray(fps, jnp.float32), (T,))[1:, None]  # fps: one, or per frame (T,)
    v = jnp.concatenate(
        [jnp.zeros((1, feet.shape[1])), jnp.linalg.norm(jnp.diff(feet[..., :2], axis=0), axis=-1) * rate]
    )  # (T, K)
    t = jnp.arange(T)
    first = (t == lo)[:, None]  # a clip's first frame takes its second frame's speed
    v = jnp.where(first, jnp.where((hi - lo > 1)[:, None], v[jnp.minimum(t + 1, T - 1)], 0.0), v)
    return jnp.any(low & (v < CONTACT_SPEED), axis=1)


@jax.jit
def height_shift(low, contact, offsets=None):
    """(T,) root height shifts: the lowest foot point `low` at z = 0 in contact frames, interpolated
    between them (held before the first and after the last), one constant shift where a clip has no
    contact at all, and never a frame below the ground; each clip on its own with `offsets`."""
    T = low.shape[0]
    t = jnp.arange(T)
    clip, lo, hi, n_clips = _bounds(T, offsets)
    neg = -jnp.asarray(low, jnp.float32)
    prev = jax.lax.cummax(jnp.where(contact, t, -1))  # last contact at or before t
    nxt = jax.lax.cummin(jnp.where(contact, t, T), reverse=True)  # first contact at or after t
    has_prev, has_next = prev >= lo, nxt < hi
    p, n = jnp.where(has_prev, prev, t), jnp.where(has_next, nxt, t)
    gap = jnp.maximum(n - p, 1)
    between = neg[p] + (neg[n] - neg[p]) / gap * (t - p)  # np.interp's slope form
    none = jax.ops.segment_max(neg, clip, num_segments=n_clips)[clip]  # -min(low) of the clip
    shift = jnp.where(has_prev & has_next, between, jnp.where(has_prev, neg[p], jnp.where(has_next, neg[n], none)))
    return jnp.maximum(shift, neg)  # no penetration anywhere


def correct_height(qpos: np.ndarray, contact: np.ndarray, offsets=None, low=None) -> np.ndarray:
    """Shift the root height so the feet meet the ground in contact frames and never go below it.
    low: the frames' lowest foot point where the caller has it already (else one FK pass here)."""
    out = np.array(qpos, np.float32)
    low = lowest_foot_point(qpos) if low is None else low
    out[:, 2] += np.asarray(height_shift(low, contact, offsets))
    return out
