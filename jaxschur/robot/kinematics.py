"""Pure-JAX forward kinematics built from a MuJoCo model's arrays.

Follows MuJoCo's `mj_kinematics` (engine_core_smooth.c): each body's frame is its parent's frame
composed with `(body_pos, body_quat)`; then each of its joints rotates (hinge) or translates (slide)
the frame about the joint anchor, using `qpos - qpos0`; a free joint sets the frame directly from
`qpos`; a ball joint applies its quaternion. The tree is read once into numpy (`KinematicTree`) and
the walk is unrolled at trace time, one step per tree depth with the bodies of that depth batched
(MuJoCo walks body by body; the per-body arithmetic is the same), so the function is jittable,
vmappable and differentiable (the retargeting IK takes its Jacobian). Written for one
configuration: vmap it.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxschur.robot import g1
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
            js.append(
                (jtype, qadr, np.array(model.jnt_axis[j], np.float64), np.array(model.jnt_pos[j], np.float64), qpos0)
            )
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

    return tree_from_mujoco(g1.load_model("g1"))


@functools.cache
def _levels(tree: KinematicTree):
    """Bodies grouped by depth and joint signature, as static index arrays, for `forward_kinematics`.

    Bodies at one depth only need their parents (one level up), so each group is computed at once
    with batched quaternion ops: the walk has as many steps as the tree is deep (11 for the G1, not
    30 bodies), which is what XLA's op count and a GPU's kernel count follow.
    """
    depth = np.zeros(tree.nbody, int)
    for b in range(1, tree.nbody):
        depth[b] = depth[tree.parent[b]] + 1 if tree.parent[b] > 0 else 1
    slot = {0: (0, 0)}  # body -> (level, index in that level's arrays); level 0 is the world
    levels = []
    for d in range(1, depth.max() + 1 if tree.nbody > 1 else 1):
        bodies = [b for b in range(1, tree.nbody) if depth[b] == d]
        sigs = sorted({tuple(j[0] for j in tree.joints[b]) for b in bodies})
        groups = []
        for sig in sigs:
            bs = [b for b in bodies if tuple(j[0] for j in tree.joints[b]) == sig]
            groups.append(
                {
                    "bodies": bs,
                    "parent": np.array([slot[tree.parent[b]][1] for b in bs]),
                    "pos": tree.body_pos[bs],
                    "quat": tree.body_quat[bs],
                    "joints": [
                        (
                            t,
                            np.array([tree.joints[b][i][1] for b in bs]),
                            np.stack([tree.joints[b][i][2] for b in bs]),
                            np.stack([tree.joints[b][i][3] for b in bs]),
                            np.array([tree.joints[b][i][4] for b in bs]),
                        )
                        for i, t in enumerate(sig)
                    ],
                }
            )
        order = [b for g in groups for b in g["bodies"]]
        for i, b in enumerate(order):
            slot[b] = (d, i)
        levels.append(groups)
    flat = [(0, 0)] + [slot[b] for b in range(1, tree.nbody)]
    offsets = np.cumsum([0, 1] + [sum(len(g["bodies"]) for g in gs) for gs in levels])
    return levels, np.array([offsets[lv] + i for lv, i in flat])  # (nbody,) into the levels' concatenation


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
    levels, body_order = _levels(tree)
    xpos = [jnp.zeros((1, 3), dtype)]
    xquat = [jnp.array([[1.0, 0.0, 0.0, 0.0]], dtype)]
    for groups in levels:
        ppos_all, pquat_all = xpos[-1], xquat[-1]
        level_pos, level_quat = [], []
        for g in groups:  # bodies of one depth with the same joint types, each op batched over them
            ppos, pquat = ppos_all[g["parent"]], pquat_all[g["parent"]]  # (k, 3), (k, 4)
            # Terms that are exactly zero (a zero offset or anchor, an identity rotation) are skipped:
            # adding them changes no bit of the result, and most G1 joints have them.
            pos = ppos if not g["pos"].any() else ppos + R.quat_rotate(pquat, jnp.asarray(g["pos"], dtype))
            quat = pquat if (g["quat"] == [1, 0, 0, 0]).all() else R.quat_mul(pquat, jnp.asarray(g["quat"], dtype))
            for jtype, adr, axis, anchor, qpos0 in g["joints"]:
                if jtype == _FREE:
                    pos = qpos[adr[:, None] + np.arange(3)]
                    quat = R.quat_normalize(qpos[adr[:, None] + 3 + np.arange(4)])
                    continue
                has_anchor = anchor.any()
                axis = jnp.asarray(axis, dtype)
                anchor = jnp.asarray(anchor, dtype)
                xanchor = pos + R.quat_rotate(quat, anchor) if has_anchor else pos
                if jtype == _SLIDE:
                    pos = pos + R.quat_rotate(quat, axis) * (qpos[adr] - jnp.asarray(qpos0, dtype))[:, None]
                    continue
                if jtype == _HINGE:
                    dq = R.quat_from_axis_angle(axis, qpos[adr] - jnp.asarray(qpos0, dtype))
                else:  # ball
                    dq = R.quat_normalize(qpos[adr[:, None] + np.arange(4)])
                quat = R.quat_normalize(R.quat_mul(quat, dq))
                pos = xanchor - R.quat_rotate(quat, anchor) if has_anchor else xanchor
            level_pos.append(pos)
            level_quat.append(quat)
        xpos.append(jnp.concatenate(level_pos) if len(level_pos) > 1 else level_pos[0])
        xquat.append(jnp.concatenate(level_quat) if len(level_quat) > 1 else level_quat[0])
    order = jnp.asarray(body_order)
    return jnp.concatenate(xpos)[order], jnp.concatenate(xquat)[order]


def qpos_from_parts(root_pos, root_quat, dof):
    """Concatenate root position (3,), root quaternion (4,) and DoF (29,) into qpos (36,)."""
    return jnp.concatenate([root_pos, root_quat, dof], axis=-1)


@functools.partial(jax.jit, static_argnums=0)
def batched_forward_kinematics(tree: KinematicTree, qpos):
    """qpos (B, Q) -> xpos (B, nbody, 3), xquat (B, nbody, 4). Jitted vmap of `forward_kinematics`."""
    return jax.vmap(functools.partial(forward_kinematics, tree))(qpos)


def map_in_chunks(fn, x, chunk: int = 256):
    """Apply a jitted per-batch `fn` to x (T, ...) in fixed chunks (the last one padded by
    repetition), so inputs of any length reuse one compiled shape. Returns numpy outputs cut to T.
    Every chunk is dispatched before any result is fetched, so the device runs them back to back
    (one wait, not one per chunk)."""
    x = np.asarray(x)
    T = x.shape[0]
    pad = (-T) % chunk
    padded = np.concatenate([x, np.repeat(x[-1:], pad, axis=0)], axis=0) if pad else x
    outs = jax.device_get([fn(jnp.asarray(padded[i : i + chunk])) for i in range(0, padded.shape[0], chunk)])
    return jax.tree.map(lambda *parts: np.concatenate(parts, axis=0)[:T], *outs)
