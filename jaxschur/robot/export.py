"""Robot motion out to the formats real-robot stacks read, and BeyondMimic-style files back in.

    g1csv        Unitree's LAFAN1 G1 CSV: one line a frame at 30 fps, root xyz, root quaternion
                 x y z w, 29 DoF in Menagerie order (what `motion import --format g1csv` reads).
    beyondmimic  BeyondMimic-style motion .npz at 50 Hz (its csv_to_npz output): fps, joint_pos (T, 29),
                 joint_vel (T, 29), body_pos_w (T, nb, 3), body_quat_w (T, nb, 4, w x y z),
                 body_lin_vel_w (T, nb, 3), body_ang_vel_w (T, nb, 3), plus body_names and joint_names
                 so a consumer can reorder to its own robot's body order. Bodies are the G1's MuJoCo
                 bodies except the world (body 0 = pelvis); velocities are central finite differences.
    npz          our own motion file (robot/motion.py).

Every writer is atomic. Reading a BeyondMimic-style file back is `robot.motion.import_motion`'s
(`import_beyondmimic`): imports live with the file format, so it needs nothing from here.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxschur.core.io import atomic_write, atomic_write_text
from jaxschur.robot import constants as C
from jaxschur.robot import rotations as R
from jaxschur.robot.kinematics import batched_forward_kinematics, g1_tree
from jaxschur.robot.motion import Motion, MotionFileError, resample, save_motion

EXPORT_FORMATS = ("g1csv", "beyondmimic", "npz")
G1CSV_FPS = 30.0
BEYONDMIMIC_FPS = 50.0


def export_g1csv(motion: Motion, path) -> Path:
    """Motion -> Unitree G1 CSV at 30 fps (resampled if needed)."""
    m = resample(motion, G1CSV_FPS)
    q = m.qpos.astype(np.float64)
    table = np.concatenate([q[:, :3], q[:, [4, 5, 6, 3]], q[:, 7:]], axis=1)  # wxyz -> xyzw
    lines = [",".join(f"{v:.7g}" for v in row) for row in table]
    return atomic_write_text(path, "\n".join(lines) + "\n")


def _angular_velocity(quat: np.ndarray, dt: float) -> np.ndarray:
    """World-frame angular velocity (T, ..., 3) of quaternions (T, ..., 4 wxyz), central differences."""
    q = np.asarray(quat, np.float64)

    T = q.shape[0]
    if T < 2:
        return np.zeros(q.shape[:-1] + (3,))
    lo, hi = np.r_[0, np.arange(T - 2), T - 2], np.r_[1, np.arange(2, T), T - 1]
    span = (hi - lo).astype(np.float64) * dt  # (T,)
    d = np.asarray(R.quat_mul(q[hi], R.quat_conj(q[lo])), np.float64)  # world-frame step rotation
    d = d * np.where(d[..., :1] < 0, -1.0, 1.0)
    vec = d[..., 1:]
    s = np.linalg.norm(vec, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, d[..., :1])
    axis = np.where(s > 1e-12, vec / np.maximum(s, 1e-12), 0.0)
    return axis * angle / span.reshape((T,) + (1,) * (q.ndim - 1))


def beyondmimic_arrays(motion: Motion, fps: float = BEYONDMIMIC_FPS) -> dict[str, np.ndarray]:
    m = resample(motion, fps)
    tree = g1_tree()
    xpos, xquat = batched_forward_kinematics(tree, m.qpos)  # (T, nbody, 3), (T, nbody, 4)
    xpos, xquat = np.asarray(xpos, np.float64)[:, 1:], np.asarray(xquat, np.float64)[:, 1:]
    dt = 1.0 / fps
    grad = (lambda a: np.gradient(a, dt, axis=0)) if m.num_frames > 1 else (lambda a: np.zeros_like(a))
    return {
        "fps": np.array([fps], np.float64),
        "joint_pos": m.dof_pos.astype(np.float32),
        "joint_vel": grad(m.dof_pos.astype(np.float64)).astype(np.float32),
        "body_pos_w": xpos.astype(np.float32),
        "body_quat_w": xquat.astype(np.float32),
        "body_lin_vel_w": grad(xpos).astype(np.float32),
        "body_ang_vel_w": _angular_velocity(xquat, dt).astype(np.float32),
        "body_names": np.array(tree.body_names[1:], dtype=str),
        "joint_names": np.array(C.JOINT_NAMES, dtype=str),
    }


def export_beyondmimic(motion: Motion, path, fps: float = BEYONDMIMIC_FPS) -> Path:
    arrays = beyondmimic_arrays(motion, fps)

    def write(tmp):
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)

    return atomic_write(path, write)


def export_motion(motion: Motion, fmt: str, path) -> Path:
    if fmt == "g1csv":
        return export_g1csv(motion, path)
    if fmt == "beyondmimic":
        return export_beyondmimic(motion, path)
    if fmt == "npz":
        return save_motion(path, motion)
    raise MotionFileError(f"unknown export format {fmt!r}; choose from {EXPORT_FORMATS}")
