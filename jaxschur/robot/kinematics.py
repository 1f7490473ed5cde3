"""Pure-JAX forward kinematics built from a MuJoCo model's arrays.

Follows MuJoCo's `mj_kinematics` (engine_core_smooth.c): each body's frame is its parent's frame
composed with `(body_pos, body_quat)`; then each of its joints rotates (hinge) or translates (slide)
the frame about the joint anchor, using `qpos - qpos0`; a free joint sets the frame directly from
`qpos`; a ball joint applies its quaternion. The tree is read once into numpy (`KinematicTree`) and
the walk over bodies is unrolled at trace time, so the function is jittable, vmappable and
differentiable (the retargeting IK takes its Jacobian). Written for one configuration: vmap it.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxschur.robot import rotations as R

_FREE, _BALL, _SLIDE, _HINGE = 0, 1, 2, 3


@dataclasses.dataclass(frozen=True, eq=False)
class KinematicTree:
    """Static arrays of a body tree (numpy, never traced). Hashable by identity for jit statics."""

    body_names: tuple[str, ...]
    parent: np.ndarray  # (nbody,) parent body index, -1 for world
    body_pos: np.ndarray  # (nbody, 3) offset in the parent frame
    body_quat: np.ndarray  # (nbody, 4) rotation in the parent frame
    joints: tuple[tuple[tuple[int, int, np.ndarray, np.ndarray, float], ...], ...]
    # joints[b] = ((type, qpos_adr, axis (3,), anchor (3,), qpos0), ...) in MuJoCo's order
    nq: int

    @property
    def nbody(self) -> int:
        return len(self.body_names)

    def body_index(self, name: str) -> int:
        try:
            return self.body_names.index(name)
        except ValueError:
            raise KeyError(f"no body {name!r}; bodies are {list(self.body_names)}") from None


def tree_from_mujoco(model) -> KinematicTree:
    """Read the kinematic tree of a `mujoco.MjModel`."""
    import mujoco

    names = tuple(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) or f"body{b}" for b in range(model.nbody))
    joints = []
    for b in range(model.nbody):
        adr, num = model.body_jntadr[b], model.body_jntnum[b]
        js = []
        for j in range(adr, adr + num) if num > 0 else ():
            jtype, qadr = int(model.jnt_type[j]), int(model.jnt_qposadr[j])
            qpos0 = float(model.qpos0[qadr]) if jtype in (_SLIDE, _HINGE) else 0.0
            js.append((jtype, qadr, np.array(model.jnt_axis[j], np.float64), np.array(model.jnt_pos[j], np.float64), qpos0))
        joints.append(tuple(js))
    parent = np.array(model.body_parentid, np.int32)
    parent[0] = -1
    return KinematicTree(
        body_names=names,
        parent=parent,
        body_pos=np.array(model.body_pos, np.float64),
        body_quat=np.array(model.body_quat, np.float64),
        joints=tuple(joints),
        nq=int(model.nq),
    )


@functools.cache
def g1_tree() -> KinematicTree:
    """The kinematic tree of Menagerie's `g1.xml` (cached)."""
    from jaxschur.robot import g1

    return tree_from_mujoco(g1.load_model("g1"))


def forward_kinematics(tree: KinematicTree, qpos):
    """World positions and rotations of every body for one configuration.

    Args:
      tree: static kinematic tree.
      qpos: (Q,) generalised coordinates (for the G1, Q = 36: root xyz, root quat wxyz, 29 DoF).
    Returns:
      xpos (nbody, 3) and xquat (nbody, 4, wxyz); body 0 is the world.
    """
    assert qpos.shape == (tree.nq,), f"qpos must be ({tree.nq},), got {qpos.shape}"
    dtype = qpos.dtype if jnp.issubdtype(qpos.dtype, jnp.floating) else jnp.float32
    qpos = qpos.astype(dtype)
    xpos = [jnp.zeros(3, dtype)]
    xquat = [jnp.array([1.0, 0.0, 0.0, 0.0], dtype)]
    for b in range(1, tree.nbody):
        p = tree.parent[b]
        pos = xpos[p] + R.quat_rotate(xquat[p], jnp.asarray(tree.body_pos[b], dtype))
        quat = R.quat_mul(xquat[p], jnp.asarray(tree.body_quat[b], dtype))
        for jtype, adr, axis, anchor, qpos0 in tree.joints[b]:
            if jtype == _FREE:
                pos = qpos[adr : adr + 3]
                quat = R.quat_normalize(qpos[adr + 3 : adr + 7])
                continue
            axis = jnp.asarray(axis, dtype)
            anchor = jnp.asarray(anchor, dtype)
            xanchor = pos + R.quat_rotate(quat, anchor)
            if jtype == _SLIDE:
                pos = pos + R.quat_rotate(quat, axis) * (qpos[adr] - qpos0)
                continue
            if jtype == _HINGE:
                dq = R.quat_from_axis_angle(axis, qpos[adr] - qpos0)
            else:  # ball
                dq = R.quat_normalize(qpos[adr : adr + 4])
            quat = R.quat_normalize(R.quat_mul(quat, dq))
            pos = xanchor - R.quat_rotate(quat, anchor)
        xpos.append(pos)
        xquat.append(quat)
    return jnp.stack(xpos), jnp.stack(xquat)


def qpos_from_parts(root_pos, root_quat, dof):
    """Concatenate root position (3,), root quaternion (4,) and DoF (29,) into qpos (36,)."""
    return jnp.concatenate([root_pos, root_quat, dof], axis=-1)


@functools.partial(jax.jit, static_argnums=0)
def batched_forward_kinematics(tree: KinematicTree, qpos):
    """qpos (B, Q) -> xpos (B, nbody, 3), xquat (B, nbody, 4). Jitted vmap of `forward_kinematics`."""
    return jax.vmap(functools.partial(forward_kinematics, tree))(qpos)


def map_in_chunks(fn, x, chunk: int = 256):
    """Apply a jitted per-batch `fn` to x (T, ...) in fixed chunks (the last one padded by
    repetition), so inputs of any length reuse one compiled shape. Returns numpy outputs cut to T."""
    x = np.asarray(x)
    T = x.shape[0]
    pad = (-T) % chunk
    padded = np.concatenate([x, np.repeat(x[-1:], pad, axis=0)], axis=0) if pad else x
    outs = [jax.device_get(fn(jnp.asarray(padded[i : i + chunk]))) for i in range(0, padded.shape[0], chunk)]
    return jax.tree.map(lambda *parts: np.concatenate(parts, axis=0)[:T], *outs)
