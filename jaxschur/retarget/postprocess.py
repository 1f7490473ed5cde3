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


def gaussian_smooth(x: np.ndarray, sigma: float) -> np.ndarray:
    """Filter (T, ...) along time with a Gaussian of `sigma` frames, edges held."""
    if sigma <= 0 or x.shape[0] < 3:
        return x
    r = int(np.ceil(3 * sigma))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    pad = np.concatenate([np.repeat(x[:1], r, 0), x, np.repeat(x[-1:], r, 0)], axis=0)
    out = np.zeros_like(x, dtype=np.float64)
    for i, w in enumerate(k):
        out += w * pad[i : i + x.shape[0]]
    return out.astype(x.dtype)


def smooth_qpos(qpos: np.ndarray, sigma: float = 1.0) -> np.ndarray:
    """(T, 36) -> (T, 36) smoothed root position, root rotation and DoF."""
    from jaxschur.robot.rotations import quat_continuous

    q = qpos.astype(np.float64).copy()
    q[:, 3:7] = quat_continuous(q[:, 3:7])
    q = gaussian_smooth(q, sigma)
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
    from jaxschur.robot.kinematics import map_in_chunks

    return map_in_chunks(_lowest_point_batch(), np.asarray(qpos, np.float32))


@functools.cache
def _lowest_point_batch():
    import jax
    import jax.numpy as jnp

    from jaxschur.robot import rotations as R
    from jaxschur.robot.kinematics import forward_kinematics, g1_tree

    ids, centres, radii = _sole_spheres()

    def one(q):
        xpos, xquat = forward_kinematics(g1_tree(), q)
        world = xpos[ids] + R.quat_rotate(xquat[ids], jnp.asarray(centres))  # (8, 3)
        return jnp.min(world[:, 2] - jnp.asarray(radii))

    return jax.jit(jax.vmap(one))


def human_contacts(joints: np.ndarray, fps: float) -> np.ndarray:
    """(T, 22, 3) -> (T,) bool: some foot is low and (nearly) still."""
    feet = joints[:, [S.J["l_ankle"], S.J["l_foot"], S.J["r_ankle"], S.J["r_foot"]]]  # (T, 4, 3)
    h = feet[..., 2]
    low = h < h.min(axis=0, keepdims=True) + CONTACT_HEIGHT
    v = np.zeros(h.shape)
    v[1:] = np.linalg.norm(np.diff(feet[..., :2], axis=0), axis=-1) * fps
    v[0] = v[1] if len(v) > 1 else 0.0
    return np.any(low & (v < CONTACT_SPEED), axis=1)


def correct_height(qpos: np.ndarray, contact: np.ndarray) -> np.ndarray:
    """Shift the root height so the feet meet the ground in contact frames and never go below it."""
    low = lowest_foot_point(qpos)
    T = len(low)
    t = np.arange(T)
    if contact.any():
        shift = np.interp(t, t[contact], -low[contact])
    else:
        shift = np.full(T, -low.min())
    shift = np.maximum(shift, -low)  # no penetration anywhere
    out = qpos.copy()
    out[:, 2] += shift.astype(out.dtype)
    return out
