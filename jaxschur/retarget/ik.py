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

Frames are solved in time order with `lax.scan` (warm start from the previous frame's solution;
the first frame gets more iterations from the standing pose), and clips are `vmap`ped, padded and
masked, so a whole dataset goes through in large batches on CPU or GPU.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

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
    iters: int = 2  # later frames, warm-started from the constant-velocity prediction (2 vs 4: same error on synthetic clips)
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
    return {"jbody": body, "jaxis": axis, "janchor": anchor, "mask": mask,
            "lo": C.JOINT_LIMITS[:, 0], "hi": C.JOINT_LIMITS[:, 1], "rest": C.STAND_DOF}  # fmt: skip


def _skew_cols(v):
    """(..., 3) -> (..., 3, 3) matrix M with M @ w = w x v (i.e. -[v]x)."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    zero = jnp.zeros_like(x)
    return jnp.stack([jnp.stack([zero, z, -y], -1), jnp.stack([-z, zero, x], -1), jnp.stack([y, -x, zero], -1)], -2)


def _kinematics(x):
    """x = (root_pos (3,), root_quat (4,), dof (29,)) -> keypoint poses and world joint axes/anchors."""
    s = _statics()
    root_pos, root_quat, dof = x
    xpos, xquat = forward_kinematics(g1_tree(), jnp.concatenate([root_pos, root_quat, dof]))
    kpos, kquat = keypoints_from_bodies(load_keypoints(), xpos, xquat)
    bq = xquat[s["jbody"]]  # (29, 4)
    axes = R.quat_rotate(bq, jnp.asarray(s["jaxis"]))  # (29, 3)
    anchors = xpos[s["jbody"]] + R.quat_rotate(bq, jnp.asarray(s["janchor"]))  # (29, 3)
    return kpos, kquat, axes, anchors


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


def residual_and_jacobian(cfg: IKConfig, x, x_prev, tgt, *, autodiff: bool = False, jac: bool = True, full: bool = True):
    """Weighted residual r (M,) and Jacobian dr/d(update) (M, 35) for one frame.

    With `full=False` the Jacobian holds only the dense rows (keypoints, axes, headings), and the
    diagonal posture/smoothness rows are left to `_normal_equations`.
    """
    s = _statics()
    mask = jnp.asarray(s["mask"])  # (N, 29)
    root_pos, root_quat, dof = x
    kpos, kquat, axes, anchors = _kinematics(x)
    rot_kp = jnp.array([KP[n] for n in cfg.rot_keypoints])
    assert tgt["kaxes"].shape == (len(cfg.rot_keypoints), 2, 3), "targets and IKConfig.rot_keypoints disagree"
    rot_axes = _frame_axes(kquat[rot_kp])  # (R, 2, 3): keypoint x [x axis, z axis]
    foot_x = _frame_axes(kquat[jnp.array(_FOOT_KP)])[:, 0]  # (2, 3)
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
    m_rot = jnp.repeat(mask[rot_kp], 2, axis=0)  # (2R, 29)
    j_kp = jnp.concatenate([
        jnp.broadcast_to(jnp.eye(3, dtype=r.dtype), (n_kp, 3, 3)),
        _skew_cols(kpos - root_pos[None]),
        (cross[:n_kp] - a_x_o[None]) * mask[:, None, :],
    ], axis=-1) * w_kp[..., None]  # (N, 3, 35)  # fmt: skip
    u_rot = rot_axes.reshape(-1, 3)
    j_rot = jnp.concatenate([
        jnp.zeros((n_rot, 3, 3), r.dtype), _skew_cols(u_rot), cross[n_kp : n_kp + n_rot] * m_rot[:, None, :],
    ], axis=-1) * jnp.repeat(w_rot[:, 0], 2, axis=0)[:, None, :]  # (2R, 3, 35)  # fmt: skip
    j_foot = jnp.concatenate([
        jnp.zeros((2, 3, 3), r.dtype), _skew_cols(foot_x), cross[n_kp + n_rot :] * mask[jnp.array(_FOOT_KP)][:, None, :],
    ], axis=-1)[:, :2]  # (2, 2, 35)  # fmt: skip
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
    diag = jnp.concatenate([jnp.full(3, cfg.w_smooth**2), jnp.zeros(3), jnp.full(C.NUM_DOF, cfg.w_posture**2 + cfg.w_smooth**2)])
    g = g + jnp.concatenate([cfg.w_smooth * r_sm_root, jnp.zeros(3, r.dtype), cfg.w_posture * r_post + cfg.w_smooth * r_sm_dof])
    return H + jnp.diag(diag.astype(r.dtype)), g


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


def solve_frame(cfg: IKConfig, x0, x_anchor, tgt, iters, w_smooth=None, line_search: bool = True):
    """LM iterations for one frame from x0; `iters` and `w_smooth` may be traced.

    With `line_search` a step is kept only if it lowers the cost (lam adapts); without, every
    damped step is taken (half the FK work; used for warm-started frames, whose start is close).

    Returns (x, weighted mean keypoint error in metres).
    """
    if w_smooth is not None:
        cfg = dataclasses.replace(cfg, w_smooth=w_smooth)

    def body(_, carry):
        x, lam = carry
        r, J = residual_and_jacobian(cfg, x, x_anchor, tgt, full=False)
        H, g = _normal_equations(cfg, r, J)  # (35, 35), (35,)
        A = H + lam * jnp.diag(jnp.diag(H) + 1e-6)
        d = -jax.scipy.linalg.solve(A, g, assume_a="pos")
        x_new = apply_update(x, d)
        if not line_search:
            return x_new, lam
        r_new, _ = residual_and_jacobian(cfg, x_new, x_anchor, tgt, jac=False)
        better = jnp.sum(r_new**2) < jnp.sum(r**2)
        x = jax.tree.map(lambda a, b: jnp.where(better, a, b), x_new, x)
        lam = jnp.clip(jnp.where(better, lam * 0.3, lam * 5.0), 1e-6, 1e6)
        return x, lam

    x, _ = jax.lax.fori_loop(0, iters, body, (x0, jnp.asarray(cfg.lam_init, jnp.float32)))
    kpos = _kinematics(x)[0]
    w = tgt["kweight"]
    err = jnp.sum(jnp.linalg.norm(kpos - tgt["kpos"], axis=-1) * w) / jnp.maximum(jnp.sum(w), 1e-6)
    return x, err


def initial_guess(tgt):
    """Standing pose under the target pelvis, turned to the pelvis target's heading."""
    pelvis_x = tgt["kaxes"][0, 0]
    yaw = jnp.arctan2(pelvis_x[1], pelvis_x[0])
    offset = -jnp.asarray(load_keypoints().pos[KP["pelvis"]])  # pelvis body sits above its keypoint
    return tgt["kpos"][KP["pelvis"]] + offset, R.yaw_quat(yaw), jnp.asarray(C.STAND_DOF)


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


def stream_step(cfg: IKConfig, carry, inputs):
    """One frame of one lane. carry = (x1, x2) previous two solutions as qpos (36,) each.

    inputs = (targets, reset, valid, q_first): at a clip's first frame (`reset`) the lane restarts
    from that clip's separately solved first frame `q_first`; padding frames (`valid` false) keep
    the last pose. Otherwise the start and the smoothness anchor are the constant-velocity
    prediction of the two previous solutions (anchoring on the previous frame itself would make
    the solution lag behind fast motion).
    """
    q1, q2 = carry
    tgt, reset, valid, q_first = inputs
    x1 = _split(q1)
    pred = (2 * q1[:3] - q2[:3], x1[1], apply_update(x1, jnp.concatenate([jnp.zeros(6, q1.dtype), q1[7:] - q2[7:]]))[2])
    start = jax.tree.map(lambda a, b: jnp.where(reset, a, b), _split(q_first), pred)
    x, err = solve_frame(cfg, start, start, tgt, cfg.iters, w_smooth=jnp.where(reset, 0.0, cfg.w_smooth),
                         line_search=cfg.line_search)  # fmt: skip
    q = jnp.where(valid, jnp.concatenate(x), q1)
    q_prev = jnp.where(reset, q, q1)
    return (q, q_prev), (q, jnp.where(valid, err, 0.0))


@functools.partial(jax.jit, static_argnums=0, donate_argnums=1)
def solve_window(cfg: IKConfig, carry, tgt, reset, valid, q_first):
    """W frames of B lanes: carry (B, 36) x 2; tgt leaves (B, W, ...); reset, valid (B, W);
    q_first (B, W, 36). Returns carry, qpos (B, W, 36), err (B, W)."""

    def lane(c, t, r, v, qf):
        return jax.lax.scan(functools.partial(stream_step, cfg), c, (t, r, v, qf))

    return jax.vmap(lane)(carry, tgt, reset, valid, q_first)
