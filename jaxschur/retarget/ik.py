"""Batched, jitted Levenberg-Marquardt IK from keypoint targets to G1 configurations.

Per frame we minimise a weighted least-squares residual (paper Sec. III-C):
  - the 17 virtual keypoint positions against their targets,
  - keypoint frames (x and z axes) where the source defines them: pelvis and torso from a human
    skeleton, also feet and wrists from richer sources; the feet headings from toe directions,
  - a posture prior (DoF towards the standing pose, resolving redundancy such as arm twist),
  - closeness to the constant-velocity prediction from the two previous frames (root position, DoF),
over x = (root position 3, root rotation 3 as a world-frame rotation vector increment, 29 DoF).

Solver: damped Gauss-Newton with Marquardt scaling (`H + lam * diag(H)`), a fixed number of
iterations, and an accept/reject rule per frame (lam shrinks after a step that lowers the cost,
grows and the step is dropped otherwise), so every frame's cost is non-increasing and no NaN can
arise from a bad step. Joint limits are handled by projection: after each step the DoF are clipped
to `g1.xml`'s ranges. We chose projection over a smooth reparametrisation (dof = mid + half*sin(u))
because the latter's Jacobian vanishes at the limits, which stalls LM exactly where human poses
push the robot (elbows, knees), while projection keeps the problem a plain least squares and the
result exactly feasible.

The Jacobian is the geometric Jacobian of our FK, evaluated in closed form from one FK pass
(world joint axes and anchors: d p / d q_j = a_j x (p - o_j)); `residual_and_jacobian(...,
autodiff=True)` computes the same matrix with `jax.jacfwd` through `kinematics.forward_kinematics`,
and the tests check that the two agree. The closed form costs one FK instead of 35 tangent passes.

The normal equations are not formed densely (`residual_and_jacobian` + `_normal_equations` stay as
the reference the tests compare with). A keypoint moves only with the root and its own kinematic
chain, so J^T J is an arrow (`_arrow`): a 9-column hub (root and waist) coupled to four 7-column
branches (legs, arms) that never couple with each other. `_arrow_system` builds each block's rows
and their Gram matrices (~1/5 of the dense J^T J's flops), and `_arrow_step` solves by the Schur
complement of the branches (Cholesky of four 7x7 blocks, then a 9x9 one), unrolled into elementwise
ops over the batch instead of a LAPACK call per lane: the same step as the dense 35x35 solve to
float rounding, with fewer, larger kernels on CPU and GPU.

Frames are solved in time order with `lax.scan` (warm start from the previous frame's solution;
the first frame gets more iterations from the standing pose), and clips are `vmap`ped, padded and
masked, so a whole dataset goes through in large batches on CPU or GPU. The reported keypoint
errors need one more FK per frame, which runs after the scan over all frames of a window at once.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxschur.core.compile_cache import persistent
from jaxschur.robot import constants as C
from jaxschur.robot import rotations as R
from jaxschur.robot.keypoints import KEYPOINT_NAMES, NUM_KEYPOINTS, keypoints_from_bodies, load_keypoints
from jaxschur.robot.kinematics import forward_kinematics, g1_tree

NX = 6 + C.NUM_DOF  # 35 update variables
KP = {n: i for i, n in enumerate(KEYPOINT_NAMES)}


# Keypoints that can carry an orientation target (`IKConfig.rot_keypoints`): a human skeleton of
# joint positions defines the pelvis and torso frames; robot-to-robot targets also feet and wrists.
HUMAN_ROT_KEYPOINTS = ("pelvis", "thorax")
ALL_ROT_KEYPOINTS = ("pelvis", "thorax", "left_ankle", "right_ankle", "left_wrist", "right_wrist")


@dataclasses.dataclass(frozen=True)
class IKConfig:
    iters_first: int = 40  # first frame, from the standing pose
    iters: int = (
        2  # later frames, warm-started from the constant-velocity prediction (2 vs 4: same error on synthetic clips)
    )
    rot_keypoints: tuple[str, ...] = HUMAN_ROT_KEYPOINTS  # targets carry kaxes for exactly these
    lam_init: float = 1e-2
    line_search: bool = False  # accept/reject steps on warm-started frames (first frames always do)
    w_pos: float = 1.0  # keypoint positions (metres)
    w_rot: float = 0.2  # pelvis / torso axes (unitless, ~radians)
    w_heading: float = 0.05  # feet heading
    w_posture: float = 0.01  # DoF towards the standing pose (radians)
    w_smooth: float = 0.03  # root position and DoF towards the constant-velocity prediction
    unreachable_m: float = 0.08  # mean keypoint error above which a frame is flagged


# IK targets are a dict pytree; for one frame:
#   kpos (N, 3) keypoint positions, kweight (N,) their weights (0 = no target),
#   kaxes (R, 2, 3) x and z axes of the `IKConfig.rot_keypoints` frames, rot_weight (R,),
#   heading (2, 2) unit xy forward direction of the left and right foot, heading_weight (2,).
# `targets_from_motion` builds them from a robot motion (FK targets), `calibrate.make_targets` from
# a human clip.


def _joint_arrays():
    """Per DoF: the body it moves, its local axis and anchor; and the (N, 29) ancestor mask."""
    tree = g1_tree()
    kps = load_keypoints()
    body, axis, anchor = [], [], []
    for b in range(tree.nbody):
        for jtype, adr, ax, anc, _ in tree.joints[b]:
            if jtype == 3:  # hinge
                assert adr == 7 + len(body), "expected the 29 hinges in qpos order after the free root"
                body.append(b)
                axis.append(ax)
                anchor.append(anc)
    assert len(body) == C.NUM_DOF
    ancestors = []
    for b in range(tree.nbody):
        chain, p = set(), b
        while p > 0:
            chain.add(p)
            p = tree.parent[p]
        ancestors.append(chain)
    mask = np.array([[body[j] in ancestors[kb] for j in range(C.NUM_DOF)] for kb in kps.body_index], np.float32)
    return np.array(body), np.array(axis, np.float32), np.array(anchor, np.float32), mask


@functools.cache
def _statics():
    body, axis, anchor, mask = _joint_arrays()
    return {
        "jbody": body,
        "jaxis": axis,
        "janchor": anchor,
        "mask": mask,
        "lo": C.JOINT_LIMITS[:, 0],
        "hi": C.JOINT_LIMITS[:, 1],
        "rest": C.STAND_DOF,
    }


def _skew_cols(v):
    """(..., 3) -> (..., 3, 3) matrix M with M @ w = w x v (i.e. -[v]x)."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    zero = jnp.zeros_like(x)
    return jnp.stack([jnp.stack([zero, z, -y], -1), jnp.stack([-z, zero, x], -1), jnp.stack([y, -x, zero], -1)], -2)


def _kinematics(x, frames: tuple[int, ...] = ()):
    """x = (root_pos (3,), root_quat (4,), dof (29,)) -> keypoint positions (N, 3), the x and z axes
    (F, 2, 3) of the keypoints in `frames` (the only keypoint rotations the residual reads), and
    the world joint axes and anchors (29, 3)."""
    s = _statics()
    root_pos, root_quat, dof = x
    xpos, xquat = forward_kinematics(g1_tree(), jnp.concatenate([root_pos, root_quat, dof]))
    kpos, kquat = keypoints_from_bodies(load_keypoints(), xpos, xquat, rot=frames)
    bq = xquat[s["jbody"]]  # (29, 4)
    axes = R.quat_rotate(bq, jnp.asarray(s["jaxis"]))  # (29, 3)
    anchors = xpos[s["jbody"]]
    if s["janchor"].any():  # the G1's joint anchors are all at the body origins
        anchors = anchors + R.quat_rotate(bq, jnp.asarray(s["janchor"]))  # (29, 3)
    return kpos, _frame_axes(kquat), axes, anchors


def _frame_axes(q):
    """(..., 4) -> x and z axes (..., 2, 3)."""
    ex = jnp.broadcast_to(jnp.array([1.0, 0.0, 0.0], q.dtype), q.shape[:-1] + (3,))
    ez = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0], q.dtype), q.shape[:-1] + (3,))
    return jnp.stack([R.quat_rotate(q, ex), R.quat_rotate(q, ez)], axis=-2)


_FOOT_KP = (KP["left_ankle"], KP["right_ankle"])


def targets_from_keypoints(kpos, kquat, rot_keypoints: tuple[str, ...] = ALL_ROT_KEYPOINTS):
    """Exact targets from robot keypoint poses (T, N, 3), (T, N, 4): for tests and round trips."""
    axes = _frame_axes(kquat)  # (T, N, 2, 3)
    rot = jnp.array([KP[n] for n in rot_keypoints])
    foot_x = axes[:, jnp.array(_FOOT_KP), 0, :2]
    T = kpos.shape[0]
    return {
        "kpos": kpos,
        "kweight": jnp.ones((T, NUM_KEYPOINTS), kpos.dtype),
        "kaxes": axes[:, rot],
        "rot_weight": jnp.ones((T, len(rot_keypoints)), kpos.dtype),
        "heading": foot_x / jnp.linalg.norm(foot_x, axis=-1, keepdims=True),
        "heading_weight": jnp.ones((T, 2), kpos.dtype),
    }


def residual_and_jacobian(
    cfg: IKConfig, x, x_prev, tgt, *, autodiff: bool = False, jac: bool = True, full: bool = True
):
    """Weighted residual r (M,) and Jacobian dr/d(update) (M, 35) for one frame.

    With `full=False` the Jacobian holds only the dense rows (keypoints, axes, headings), and the
    diagonal posture/smoothness rows are left to `_normal_equations`.
    """
    s = _statics()
    mask = jnp.asarray(s["mask"])  # (N, 29)
    root_pos, root_quat, dof = x
    rot_kp = tuple(KP[n] for n in cfg.rot_keypoints)
    kpos, frames, axes, anchors = _kinematics(x, rot_kp + _FOOT_KP)
    assert tgt["kaxes"].shape == (len(cfg.rot_keypoints), 2, 3), "targets and IKConfig.rot_keypoints disagree"
    rot_axes = frames[: len(rot_kp)]  # (R, 2, 3): keypoint x [x axis, z axis]
    foot_x = frames[len(rot_kp) :, 0]  # (2, 3)
    foot_xy = foot_x[:, :2]
    foot_len = jnp.sqrt(jnp.sum(foot_xy**2, axis=-1, keepdims=True) + 1e-8)  # (2, 1)
    foot_dir = foot_xy / foot_len  # heading is the direction of the toe axis on the ground
    w_kp = cfg.w_pos * tgt["kweight"][:, None]  # (N, 1)
    w_rot = cfg.w_rot * tgt["rot_weight"][:, None, None]  # (R, 1, 1)
    w_head = cfg.w_heading * tgt["heading_weight"][:, None]  # (2, 1)
    parts = [
        (w_kp * (kpos - tgt["kpos"])).reshape(-1),  # (3N,)
        (w_rot * (rot_axes - tgt["kaxes"])).reshape(-1),  # (6R,)
        (w_head * (foot_dir - tgt["heading"])).reshape(-1),  # (4,)
        cfg.w_posture * (dof - jnp.asarray(s["rest"])),  # (29,)
        cfg.w_smooth * (root_pos - x_prev[0]),  # (3,)
        cfg.w_smooth * (dof - x_prev[2]),  # (29,)
    ]
    r = jnp.concatenate(parts)
    if not jac:
        return r, None
    if autodiff:

        def res_of_update(d):
            return residual_and_jacobian(cfg, apply_update(x, d, clip=False), x_prev, tgt, jac=False)[0]

        return r, jax.jacfwd(res_of_update)(jnp.zeros(NX, r.dtype))

    # Closed-form geometric Jacobian of the dense rows (keypoints, axes, headings); the posture and
    # smoothness rows are diagonal and go straight into the normal equations (`_normal_equations`).
    # For hinge j with world axis a_j through anchor o_j: d p / d q_j = a_j x p - a_j x o_j and
    # d u / d q_j = a_j x u, so one small matmul with the axes' cross-product matrices gives all.
    vecs = jnp.concatenate([kpos, rot_axes.reshape(-1, 3), foot_x])  # (V = N + 2R + 2, 3)
    # elementwise cross products (XLA CPU runs these as one fused loop; batched tiny einsums are slow)
    cross = jnp.swapaxes(jnp.cross(axes[None], vecs[:, None]), 1, 2)  # (V, 3, 29)
    a_x_o = jnp.cross(axes, anchors).T  # (3, 29)
    n_kp, n_rot = kpos.shape[0], rot_axes.shape[0] * 2
    m_rot = jnp.repeat(mask[jnp.array(rot_kp)], 2, axis=0)  # (2R, 29)
    j_kp = (
        jnp.concatenate(
            [
                jnp.broadcast_to(jnp.eye(3, dtype=r.dtype), (n_kp, 3, 3)),
                _skew_cols(kpos - root_pos[None]),
                (cross[:n_kp] - a_x_o[None]) * mask[:, None, :],
            ],
            axis=-1,
        )
        * w_kp[..., None]
    )  # (N, 3, 35)
    u_rot = rot_axes.reshape(-1, 3)
    j_rot = (
        jnp.concatenate(
            [
                jnp.zeros((n_rot, 3, 3), r.dtype),
                _skew_cols(u_rot),
                cross[n_kp : n_kp + n_rot] * m_rot[:, None, :],
            ],
            axis=-1,
        )
        * jnp.repeat(w_rot[:, 0], 2, axis=0)[:, None, :]
    )  # (2R, 3, 35)
    j_foot = jnp.concatenate(
        [
            jnp.zeros((2, 3, 3), r.dtype),
            _skew_cols(foot_x),
            cross[n_kp + n_rot :] * mask[jnp.array(_FOOT_KP)][:, None, :],
        ],
        axis=-1,
    )[:, :2]  # (2, 2, 35)
    # d(v / |v|) = (I - n n^T) / |v| dv for the ground projection v of the toe axis
    proj = (jnp.eye(2, dtype=r.dtype)[None] - foot_dir[:, :, None] * foot_dir[:, None, :]) / foot_len[..., None]
    j_head = jnp.einsum("pij,pjk->pik", proj, j_foot) * w_head[..., None]  # (2, 2, 35)
    J = jnp.concatenate([j_kp.reshape(-1, NX), j_rot.reshape(-1, NX), j_head.reshape(-1, NX)])
    if not full:
        return r, J
    eye_dof = jnp.eye(C.NUM_DOF, dtype=r.dtype)
    z = lambda n, k: jnp.zeros((n, k), r.dtype)  # noqa: E731
    j_post = jnp.concatenate([z(C.NUM_DOF, 6), cfg.w_posture * eye_dof], axis=1)
    j_sm_root = jnp.concatenate([cfg.w_smooth * jnp.eye(3, dtype=r.dtype), z(3, 3 + C.NUM_DOF)], axis=1)
    j_sm_dof = jnp.concatenate([z(C.NUM_DOF, 6), cfg.w_smooth * eye_dof], axis=1)
    return r, jnp.concatenate([J, j_post, j_sm_root, j_sm_dof])


def _normal_equations(cfg: IKConfig, r, J_dense):
    """J^T J and J^T r with the diagonal posture / smoothness rows added in closed form."""
    n_dense = J_dense.shape[0]
    H = J_dense.T @ J_dense
    g = J_dense.T @ r[:n_dense]
    r_post = r[n_dense : n_dense + C.NUM_DOF]
    r_sm_root = r[n_dense + C.NUM_DOF : n_dense + C.NUM_DOF + 3]
    r_sm_dof = r[n_dense + C.NUM_DOF + 3 :]
    diag = jnp.concatenate(
        [jnp.full(3, cfg.w_smooth**2), jnp.zeros(3), jnp.full(C.NUM_DOF, cfg.w_posture**2 + cfg.w_smooth**2)]
    )
    g = g + jnp.concatenate(
        [cfg.w_smooth * r_sm_root, jnp.zeros(3, r.dtype), cfg.w_posture * r_post + cfg.w_smooth * r_sm_dof]
    )
    return H + jnp.diag(diag.astype(r.dtype)), g


@functools.cache
def _arrow(rot_keypoints: tuple[str, ...]):
    """The arrow structure of J^T J, read off the ancestor mask, as static index arrays.

    The DoF shared by several kinematic chains (the G1's waist) join the root in the "hub" (9
    columns); every other DoF lies on one "branch" (the legs, the arms: 6, 6, 7, 7), and a branch's
    rows (its keypoints, their axes, its foot heading) touch only the hub and that branch. So J^T J
    is an arrow: a 9x9 hub block, 7x7 branch blocks (padded) and hub-branch couplings, and the
    branches never couple with each other. Rows of the dense Jacobian are regrouped: hub-only
    vectors, then each branch's vectors padded to a common count.
    """
    mask = _statics()["mask"].astype(bool)  # (N, 29)
    sets = [frozenset(np.flatnonzero(m).tolist()) for m in mask]
    chains = [c for c in set(sets) if c and not any(c < o for o in sets)]  # maximal DoF chains
    shared = sorted(j for j in range(C.NUM_DOF) if sum(j in c for c in chains) > 1)
    branches = sorted((sorted(c - set(shared)) for c in chains if c - set(shared)), key=min)
    nb = max(len(b) for b in branches)
    assert sorted(shared + [j for b in branches for j in b]) == list(range(C.NUM_DOF)), (
        "every DoF in the hub or one branch"
    )

    def branch_of(k):
        own = [g for g, b in enumerate(branches) if sets[k] - set(shared) <= set(b)]
        assert sets[k] <= set(shared) or len(own) == 1, "a keypoint's chain must lie on one branch"
        return -1 if sets[k] <= set(shared) else own[0]

    # residual vectors: keypoint positions (N), then the x and z axes of each rotation keypoint
    vec_kp = list(range(NUM_KEYPOINTS)) + [KP[n] for n in rot_keypoints for _ in range(2)]
    groups = [[v for v, k in enumerate(vec_kp) if branch_of(k) == g] for g in range(-1, len(branches))]
    vg = max(len(v) for v in groups[1:])
    pad = len(vec_kp)  # index of the zero vector appended for padding
    order = groups[0] + [v for g in groups[1:] for v in g + [pad] * (vg - len(g))]
    branch_dof = np.array([b + [b[0]] * (nb - len(b)) for b in branches])  # (G, nb), padded by repetition
    branch_valid = np.array([[1.0] * len(b) + [0.0] * (nb - len(b)) for b in branches], np.float32)

    def vec_mask(v, cols):  # (len(cols),) ancestor mask of vector v, zero for the padding vector
        return mask[vec_kp[v]][cols].astype(np.float32) if v < pad else np.zeros(len(cols), np.float32)

    nt = len(groups[0])
    feet = [branch_of(k) for k in _FOOT_KP]
    assert len(set(feet)) == len(feet) and min(feet) >= 0, "each foot on its own branch"
    dof_cols = np.concatenate([shared, np.where(branch_valid > 0, branch_dof, -1).reshape(-1)])
    return {
        "shared": np.array(shared),  # (S,) hub DoF
        "branch_dof": branch_dof,
        "branch_valid": branch_valid,  # (G, nb)
        "n_hub_vecs": nt,
        "vecs_per_branch": vg,
        "order": np.array(order),  # (Vt + G vg,) into [vectors..., zero pad]
        "is_pos": np.array([v < NUM_KEYPOINTS for v in order], np.float32),
        "mask_shared": np.stack([vec_mask(v, shared) for v in order]),  # (V, S)
        "mask_branch": np.stack(
            [
                np.stack([vec_mask(v, branch_dof[g]) * branch_valid[g] for v in order[nt + g * vg : nt + (g + 1) * vg]])
                for g in range(len(branches))
            ]
        ),  # (G, vg, nb)
        "foot_branch": np.array(feet),  # (2,)
        "foot_mask_shared": mask[list(_FOOT_KP)][:, shared].astype(np.float32),  # (2, S)
        "foot_mask_branch": np.stack([mask[k][branch_dof[g]] * branch_valid[g] for k, g in zip(_FOOT_KP, feet)]).astype(
            np.float32
        ),
        "dof_inverse": np.argsort(dof_cols)[np.sum(dof_cols < 0) :],  # (29,) arrow layout -> DoF order
    }


def _arrow_system(cfg: IKConfig, x, x_prev, tgt):
    """The normal equations (undamped) in the arrow layout of `_arrow`, from one FK pass.

    Returns hub (nh, nh + 1) = [H_hh | g_h] and branch (G, nb, nb + nh + 1) = [H_bb | H_bh | g_b] (padded
    branch DoF get identity rows and zero gradient): the entries of
    `_normal_equations(cfg, *residual_and_jacobian(cfg, x, x_prev, tgt, full=False))`, rearranged.
    """
    s, a = _statics(), _arrow(cfg.rot_keypoints)
    root_pos, _, dof = x
    rot_kp = tuple(KP[n] for n in cfg.rot_keypoints)
    kpos, frames, axes, anchors = _kinematics(x, rot_kp + _FOOT_KP)
    assert tgt["kaxes"].shape == (len(cfg.rot_keypoints), 2, 3), "targets and IKConfig.rot_keypoints disagree"
    rot_axes = frames[: len(rot_kp)].reshape(-1, 3)  # (2R, 3)
    dt = kpos.dtype
    zero = jnp.zeros((1, 3), dt)
    order = jnp.asarray(a["order"])
    vec = jnp.concatenate([kpos, rot_axes, zero])[order]  # (V, 3) grouped residual vectors
    target = jnp.concatenate([tgt["kpos"], tgt["kaxes"].reshape(-1, 3), zero])[order]
    w = jnp.concatenate([cfg.w_pos * tgt["kweight"], jnp.repeat(cfg.w_rot * tgt["rot_weight"], 2), jnp.zeros(1, dt)])[
        order
    ]
    is_pos = jnp.asarray(a["is_pos"])  # (V,)
    res = w[:, None] * (vec - target)  # (V, 3)
    # Rows d vec / d update, split into hub columns (root 6, shared DoF) and branch columns:
    # positions move with the root translation and about the joint anchors, axes only rotate.
    lever = vec - is_pos[:, None] * root_pos[None]  # (V, 3)
    sh = jnp.asarray(a["shared"])
    rel_sh = vec[:, None] - is_pos[:, None, None] * anchors[sh][None]  # (V, S, 3)
    j_sh = jnp.cross(axes[sh][None], rel_sh) * jnp.asarray(a["mask_shared"])[..., None]  # (V, S, 3)
    j_hub = (
        jnp.concatenate(
            [
                is_pos[:, None, None] * jnp.eye(3, dtype=dt)[None],
                _skew_cols(lever),
                jnp.swapaxes(j_sh, 1, 2),
            ],
            axis=-1,
        )
        * w[:, None, None]
    )  # (V, 3, nh)
    nt, G, vg = a["n_hub_vecs"], a["branch_dof"].shape[0], a["vecs_per_branch"]
    nh = 6 + len(a["shared"])  # hub columns
    bd = jnp.asarray(a["branch_dof"])  # (G, nb)
    vb = vec[nt:].reshape(G, vg, 3)  # (G, vg, 3)
    rel_b = vb[:, :, None] - is_pos[nt:].reshape(G, vg)[:, :, None, None] * anchors[bd][:, None]  # (G, vg, nb, 3)
    j_b = jnp.cross(axes[bd][:, None], rel_b) * jnp.asarray(a["mask_branch"])[..., None]  # (G, vg, nb, 3)
    j_b = jnp.swapaxes(j_b, 2, 3) * w[nt:].reshape(G, vg)[:, :, None, None]  # (G, vg, 3, nb)
    # Feet headings: the ground projection of the toe axis, normalised (see residual_and_jacobian).
    foot_x = frames[len(rot_kp) :, 0]  # (2, 3)
    foot_xy = foot_x[:, :2]
    foot_len = jnp.sqrt(jnp.sum(foot_xy**2, axis=-1, keepdims=True) + 1e-8)  # (2, 1)
    foot_dir = foot_xy / foot_len
    w_head = cfg.w_heading * tgt["heading_weight"][:, None]  # (2, 1)
    res_head = w_head * (foot_dir - tgt["heading"])  # (2, 2)
    proj = (
        (jnp.eye(2, dtype=dt)[None] - foot_dir[:, :, None] * foot_dir[:, None, :])
        / foot_len[..., None]
        * w_head[..., None]
    )
    fb = jnp.asarray(a["foot_branch"])
    f_sh = jnp.cross(axes[sh][None], foot_x[:, None]) * jnp.asarray(a["foot_mask_shared"])[..., None]  # (2, S, 3)
    f_b = jnp.cross(axes[bd[fb]], foot_x[:, None]) * jnp.asarray(a["foot_mask_branch"])[..., None]  # (2, nb, 3)
    f_hub = jnp.concatenate(
        [jnp.zeros((2, 3, 3), dt), _skew_cols(foot_x), jnp.swapaxes(f_sh, 1, 2)], axis=-1
    )  # (2, 3, nh)
    f_rows = jnp.concatenate([jnp.swapaxes(f_b, 1, 2), f_hub], axis=-1)  # (2, 3, nb + nh)
    h = (
        proj[..., 0:1] * f_rows[:, None, 0] + proj[..., 1:2] * f_rows[:, None, 1]
    )  # (2, 2, nb + nh): proj @ f_rows[:, :2]
    # Rows [J_branch | J_hub | r] per branch group (one Gram matrix gives H, g and the coupling)
    rows_b = jnp.concatenate([j_b, j_hub[nt:].reshape(G, vg, 3, nh), res[nt:].reshape(G, vg, 3, 1)], axis=-1)
    rows_b = rows_b.reshape(G, vg * 3, -1)  # (G, 3 vg, nb + nh + 1)
    rows_h = jnp.concatenate([h, res_head[..., None]], axis=-1)  # (2, 2, nb + nh + 1)
    rows_h = jnp.zeros((G, 2, rows_h.shape[-1]), dt).at[fb].set(rows_h)
    zz = _gram(jnp.concatenate([rows_b, rows_h], axis=1))  # (G, K, K)
    tt = _gram(jnp.concatenate([j_hub[:nt], res[:nt, :, None]], axis=-1).reshape(nt * 3, nh + 1))  # (nh + 1, nh + 1)
    nb = bd.shape[1]
    hub = tt[:nh] + jnp.sum(zz[:, nb:-1, nb:], axis=0)  # (nh, nh + 1): [H_hh | g_h]
    branch = zz[:, :nb]  # (G, nb, nb + nh + 1): [H_bb | H_bh | g_b]
    # Posture and smoothness rows are diagonal.
    valid = jnp.asarray(a["branch_valid"])
    post, sm = cfg.w_posture**2, cfg.w_smooth**2
    dgrad = post * (dof - jnp.asarray(s["rest"])) + sm * (dof - x_prev[2])  # (29,)
    diag_h = jnp.concatenate([jnp.full(3, sm), jnp.zeros(3), jnp.full(len(a["shared"]), post + sm)]).astype(dt)
    g_h = jnp.concatenate([sm * (root_pos - x_prev[0]), jnp.zeros(3, dt), dgrad[sh]])
    hub = hub + jnp.concatenate([jnp.diag(diag_h), g_h[:, None]], axis=1)
    diag_b = (post + sm) * valid + (1.0 - valid)  # padding: identity rows, zero gradient
    branch = branch + jnp.concatenate(
        [jax.vmap(jnp.diag)(diag_b), jnp.zeros((G, nb, nh), dt), (dgrad[bd] * valid)[..., None]], axis=-1
    )
    return hub, branch


def _gram(rows):
    """rows (..., R, K) -> (..., K, K) sum of the rows' outer products: an elementwise loop that XLA
    fuses into one pass; at these sizes a batched dot (one tiny matmul per lane) is ~7x slower on CPU."""
    out = rows[..., 0, :, None] * rows[..., 0, None, :]
    for r in range(1, rows.shape[-2]):
        out = out + rows[..., r, :, None] * rows[..., r, None, :]
    return out


def _cholesky_forward(M, n):
    """[A | B] (..., n, n + m), A symmetric positive definite -> (L^T (..., n, n), L^-1 B (..., n, m)),
    A = L L^T, by a right-looking Cholesky on the augmented rows.

    Unrolled over the n columns; each step divides a row by its pivot's square root and subtracts
    that row's outer product, so every element depends on one element of the step before (XLA
    fuses such chains without recomputing them; Gauss-Jordan's two-element dependence it does not).
    """
    rows = []
    for j in range(n):
        l = M[..., 0, :] / jnp.sqrt(M[..., 0, :1])  # (..., n + m - j): row j of [L^T | L^-1 B]
        rows.append(jnp.concatenate([jnp.zeros(l.shape[:-1] + (j,), l.dtype), l], axis=-1))
        M = M[..., 1:, 1:] - l[..., 1 : n - j, None] * l[..., None, 1:]  # the trailing block's update
    U = jnp.stack(rows, axis=-2)  # (..., n, n + m)
    return U[..., :n], U[..., n:]


def _back_substitute(U, Y):
    """U (..., n, n) upper triangular, Y (..., n, m) -> U^-1 Y, one row at a time from the bottom."""
    n = U.shape[-1]
    xs = [None] * n
    for i in reversed(range(n)):
        t = Y[..., i, :]
        for k in range(i + 1, n):
            t = t - U[..., i, k : k + 1] * xs[k]
        xs[i] = t / U[..., i, i : i + 1]
    return jnp.stack(xs, axis=-2)


def _arrow_step(cfg: IKConfig, x, x_prev, tgt, lam):
    """The damped Gauss-Newton step d (35,) = -(H + lam (diag(H) + 1e-6))^-1 g by block elimination.

    Cholesky of each damped branch block A_b = L_b L_b^T gives Y_b = L_b^-1 [H_bh | g_b]; the hub's
    Schur complement and reduced gradient are then [A_hh | g_h] - sum_b Y_bh^T [Y_bh | y_bg] (a Gram
    matrix, no back-substitution), an nh x nh system (9 for the G1); the branches follow by
    back-substitution, d_b = L_b^-T (y_bg - Y_bh d_h).
    """
    a = _arrow(cfg.rot_keypoints)
    hub, branch = _arrow_system(cfg, x, x_prev, tgt)  # (nh, nh + 1), (G, nb, nb + nh + 1)
    nh, nb = hub.shape[0], branch.shape[1]
    eye_b, eye_h = jnp.eye(nb, dtype=bool), jnp.eye(nh, dtype=bool)
    A_bb = jnp.where(eye_b, branch[..., :nb] * (1.0 + lam) + lam * 1e-6, branch[..., :nb])
    U_b, Y = _cholesky_forward(jnp.concatenate([A_bb, branch[..., nb:]], axis=-1), nb)  # (G, nb, nb), (G, nb, nh + 1)
    A_hh = jnp.where(eye_h, hub[:, :nh] * (1.0 + lam) + lam * 1e-6, hub[:, :nh])
    schur = jnp.concatenate([A_hh, hub[:, nh:]], axis=-1) - _gram(Y.reshape(-1, nh + 1))[:nh]  # (nh, nh + 1)
    U_h, z = _cholesky_forward(schur, nh)
    d_h = _back_substitute(U_h, z)[:, 0]  # (nh,)
    y_b = Y[..., nh:] - jnp.sum(Y[..., :nh] * d_h[None, None], axis=-1, keepdims=True)  # (G, nb, 1)
    d_b = _back_substitute(U_b, y_b)[..., 0]  # (G, nb)
    d_dof = jnp.concatenate([d_h[6:], d_b.reshape(-1)])[jnp.asarray(a["dof_inverse"])]
    return -jnp.concatenate([d_h[:6], d_dof])


def apply_update(x, d, clip: bool = True):
    """x (root_pos, root_quat, dof) + update d (35,) -> new x; DoF projected onto the limits."""
    s = _statics()
    root_pos, root_quat, dof = x
    angle = jnp.sqrt(jnp.sum(d[3:6] ** 2) + 1e-20)
    dq = R.quat_from_axis_angle(d[3:6] / angle, angle)
    new_dof = dof + d[6:]
    if clip:
        new_dof = jnp.clip(new_dof, jnp.asarray(s["lo"]), jnp.asarray(s["hi"]))
    return root_pos + d[:3], R.quat_normalize(R.quat_mul(dq, root_quat)), new_dof


def solve_frame(
    cfg: IKConfig, x0, x_anchor, tgt, iters, w_smooth=None, line_search: bool = True, with_err: bool = True
):
    """LM iterations for one frame from x0; `iters` and `w_smooth` may be traced.

    With `line_search` a step is kept only if it lowers the cost (lam adapts); without, every
    damped step is taken (half the FK work; used for warm-started frames, whose start is close).

    Returns (x, weighted mean keypoint error in metres, or None without `with_err`).
    """
    if w_smooth is not None:
        cfg = dataclasses.replace(cfg, w_smooth=w_smooth)

    def cost(x):
        return jnp.sum(residual_and_jacobian(cfg, x, x_anchor, tgt, jac=False)[0] ** 2)

    def body(_, carry):
        x, lam, c = carry
        x_new = apply_update(x, _arrow_step(cfg, x, x_anchor, tgt, lam))
        if not line_search:
            return x_new, lam, c
        c_new = cost(x_new)
        better = c_new < c
        x = jax.tree.map(lambda a, b: jnp.where(better, a, b), x_new, x)
        lam = jnp.clip(jnp.where(better, lam * 0.3, lam * 5.0), 1e-6, 1e6)
        return x, lam, jnp.where(better, c_new, c)

    c0 = cost(x0) if line_search else jnp.zeros((), jnp.float32)
    carry = (x0, jnp.asarray(cfg.lam_init, jnp.float32), c0)
    if isinstance(iters, int) and iters <= 4:  # a few static iterations: unrolled, one loop level less
        for i in range(iters):
            carry = body(i, carry)
        x = carry[0]
    else:
        x, _, _ = jax.lax.fori_loop(0, iters, body, carry)
    return x, keypoint_error(jnp.concatenate(x), tgt) if with_err else None


def keypoint_error(q, tgt):
    """Weighted mean keypoint distance (metres) of qpos (36,) to its targets."""
    kpos = _kinematics(_split(q))[0]
    w = tgt["kweight"]
    return jnp.sum(jnp.linalg.norm(kpos - tgt["kpos"], axis=-1) * w) / jnp.maximum(jnp.sum(w), 1e-6)


def initial_guess(tgt):
    """Standing pose under the target pelvis, turned to the pelvis target's heading."""
    pelvis_x = tgt["kaxes"][0, 0]
    yaw = jnp.arctan2(pelvis_x[1], pelvis_x[0])
    offset = -jnp.asarray(load_keypoints().pos[KP["pelvis"]])  # pelvis body sits above its keypoint
    return tgt["kpos"][KP["pelvis"]] + offset, R.yaw_quat(yaw), jnp.asarray(C.STAND_DOF)


@persistent
@functools.partial(jax.jit, static_argnums=0)
def solve_first(cfg: IKConfig, tgt):
    """First frames of clips, from the standing pose: tgt leaves (B, ...) -> qpos (B, 36), err (B,)."""

    def one(t):
        x0 = initial_guess(t)
        x, err = solve_frame(cfg, x0, x0, t, cfg.iters_first, w_smooth=0.0)
        return jnp.concatenate(x), err

    return jax.vmap(one)(tgt)


def _split(q):
    return q[..., :3], q[..., 3:7], q[..., 7:]


def stream_step(cfg: IKConfig, carry, inputs, with_err: bool = True):
    """One frame of one lane. carry = (x1, x2) previous two solutions as qpos (36,) each.

    inputs = (targets, reset, valid, q_first): at a clip's first frame (`reset`) the lane restarts
    from that clip's separately solved first frame `q_first`; padding frames (`valid` false) keep
    the last pose. Otherwise the start and the smoothness anchor are the constant-velocity
    prediction of the two previous solutions (anchoring on the previous frame itself would make
    the solution lag behind fast motion). Returns carry, (qpos, error; None without `with_err`).
    """
    q1, q2 = carry
    tgt, reset, valid, q_first = inputs
    x1 = _split(q1)
    pred = (2 * q1[:3] - q2[:3], x1[1], apply_update(x1, jnp.concatenate([jnp.zeros(6, q1.dtype), q1[7:] - q2[7:]]))[2])
    start = jax.tree.map(lambda a, b: jnp.where(reset, a, b), _split(q_first), pred)
    x, err = solve_frame(
        cfg,
        start,
        start,
        tgt,
        cfg.iters,
        w_smooth=jnp.where(reset, 0.0, cfg.w_smooth),
        line_search=cfg.line_search,
        with_err=with_err,
    )
    q = jnp.where(valid, jnp.concatenate(x), q1)
    q_prev = jnp.where(reset, q, q1)
    return (q, q_prev), (q, jnp.where(valid, err, 0.0) if with_err else None)


@persistent
@functools.partial(jax.jit, static_argnums=0, donate_argnums=1)
def solve_window(cfg: IKConfig, carry, tgt, reset, valid, q_first):
    """W frames of B lanes: carry (B, 36) x 2; tgt leaves (B, W, ...); reset, valid (B, W);
    q_first (B, W, 36), at each reset frame the clip's solved first frame the lane restarts from
    (read only where reset). Returns carry, qpos (B, W, 36), err (B, W). Compiled once per (B, W).

    The errors need one more FK per frame; it runs after the scan, batched over all B x W frames,
    not inside the frame recurrence.
    """

    def lane(c, t, r, v, qf):
        c, (q, _) = jax.lax.scan(functools.partial(stream_step, cfg, with_err=False), c, (t, r, v, qf))
        return c, q

    carry, q = jax.vmap(lane)(carry, tgt, reset, valid, q_first)
    err = jax.vmap(jax.vmap(keypoint_error))(q, tgt)  # (B, W)
    return carry, (q, jnp.where(valid, err, 0.0))
