"""Reference clips on the device: one padded array of robot motions at the control rate, with lengths.

The tracking env and the curation rollout read the clips they follow from one bank (a dict of arrays,
the clip axis first), so every env can switch clips at reset without re-uploading anything:

    qpos     (C, T, 36)     root xyz, root quat wxyz, 29 DoF, at 1 / ctrl_dt (50 Hz)
    kpos     (C, T, N, 3)   virtual keypoints (world), by our FK of qpos
    length   (C,)           valid frames per clip; frames past it repeat the last one

Motions are resampled from their own fps to the control rate with `jaxschur.robot.motion.resample`
(linear, nlerp for the root quaternion, keypoints by FK). Velocities are not stored: `frame` takes
central differences of neighbouring frames inside jit (one-sided at the ends), which keeps the bank
at 87 floats a frame (one hour at 50 Hz is 63 MB). Following mujoco_playground's motion-tracking
envs, the bank is the task's data, not part of the env state; unlike them, curation passes it as a
jit argument (`TrackingEnv.step_with(bank, ...)`) so a dataset-sized bank never becomes an HLO constant.
`synthetic_motions` makes small feasible clips for tests and smoke runs.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxschur.robot import constants as RC
from jaxschur.robot import rotations as R
from jaxschur.robot.keypoints import NUM_KEYPOINTS
from jaxschur.robot.motion import Motion, keypoints_for, resample

from . import constants as C


@dataclasses.dataclass(frozen=True, eq=False)
class ReferenceClips:
    """Host-side bank (numpy) plus what maps results back to each motion's own frame rate."""

    qpos: np.ndarray  # (C, T, 36)
    kpos: np.ndarray  # (C, T, N, 3)
    length: np.ndarray  # (C,) int32
    fps: float  # control rate of the bank
    source_fps: np.ndarray  # (C,) each motion's own fps
    source_frames: np.ndarray  # (C,) each motion's own frame count

    @property
    def num_clips(self) -> int:
        return int(self.qpos.shape[0])

    @property
    def max_frames(self) -> int:
        return int(self.qpos.shape[1])

    @classmethod
    def from_motions(
        cls, motions, ctrl_dt: float = C.CTRL_DT, pad_to: int | None = None, min_frames: int = 2
    ) -> ReferenceClips:
        """Robot `Motion`s -> bank at 1 / ctrl_dt. pad_to fixes T (one compiled shape for many banks);
        clips longer than it are cut."""

        fps = 1.0 / ctrl_dt
        done: dict[int, object] = {}  # a motion listed several times (a padded chunk, a benchmark) is resampled once
        for m in motions:
            if id(m) not in done:
                done[id(m)] = resample(m, fps)
        res = [done[id(m)] for m in motions]
        if not res:
            raise ValueError("no motions to build a reference bank from")
        T = int(pad_to or max(m.num_frames for m in res))
        T = max(T, min_frames)
        qpos = np.zeros((len(res), T, RC.QPOS_SIZE), np.float32)
        kpos = np.zeros((len(res), T, NUM_KEYPOINTS, 3), np.float32)
        length = np.zeros(len(res), np.int32)
        for i, m in enumerate(res):
            n = min(m.num_frames, T)
            q = m.qpos[:n].astype(np.float32)
            q[:, 3:7] = R.quat_continuous(q[:, 3:7])
            qpos[i, :n], kpos[i, :n] = q, m.keypoint_pos[:n]
            qpos[i, n:], kpos[i, n:] = q[n - 1], m.keypoint_pos[n - 1]  # pad by holding the last frame
            length[i] = n
        return cls(
            qpos,
            kpos,
            length,
            fps,
            np.array([m.fps for m in motions], np.float32),
            np.array([m.num_frames for m in motions], np.int32),
        )

    def bank(self) -> dict[str, jax.Array]:
        """The device arrays the env reads (a pytree: pass it as a jit argument, or close over it)."""
        return {"qpos": jnp.asarray(self.qpos), "kpos": jnp.asarray(self.kpos), "length": jnp.asarray(self.length)}

    def take(self, index) -> ReferenceClips:
        """A sub-bank of the clips at `index` (numpy indices), same padding."""
        index = np.asarray(index)
        return dataclasses.replace(
            self,
            qpos=self.qpos[index],
            kpos=self.kpos[index],
            length=self.length[index],
            source_fps=self.source_fps[index],
            source_frames=self.source_frames[index],
        )


def _row(bank, clip, t):
    t = jnp.clip(t, 0, bank["length"][clip] - 1)
    return bank["qpos"][clip, t], bank["kpos"][clip, t]


def frame(bank: dict, clip, t, dt: float) -> dict:
    """Reference frame t of clip `clip` (scalars, traced), clipped to the clip's valid range.

    Returns qpos (36,), kpos (N, 3), root_lin_vel (3, world), root_ang_vel (3, world), dof_vel (29,),
    the velocities by central differences over the neighbouring frames.
    """
    last = bank["length"][clip] - 1
    t = jnp.clip(t, 0, last)
    t0, t1 = jnp.maximum(t - 1, 0), jnp.minimum(t + 1, last)
    q, k = _row(bank, clip, t)
    q0, _ = _row(bank, clip, t0)
    q1, _ = _row(bank, clip, t1)
    span = jnp.maximum(t1 - t0, 1).astype(q.dtype) * dt
    rel = R.quat_mul(q1[3:7], R.quat_conj(q0[3:7]))  # world-frame rotation from t0 to t1
    rel = rel * jnp.where(rel[0] < 0, -1.0, 1.0)
    ang = 2.0 * rel[1:] / span  # small-angle log map
    return {
        "qpos": q,
        "kpos": k,
        "root_lin_vel": (q1[:3] - q0[:3]) / span,
        "root_ang_vel": ang,
        "dof_vel": (q1[C.QPOS_DOF :] - q0[C.QPOS_DOF :]) / span,
    }


def synthetic_motions(n: int = 2, seconds: float = 1.0, fps: float = RC.DEFAULT_FPS, seed: int = 0) -> list:
    """Small feasible reference motions for tests and smoke runs: the stand keyframe with slow
    sinusoids on the arms, waist and (mildly) the knees, each clip its own amplitudes and phases.
    Clip i lasts `seconds * (1 + i / n)`, so lengths differ and padding is exercised."""

    rng = np.random.default_rng(seed)
    stand_ankle = keypoints_for(RC.stand_qpos()[None])[0][0, [C.LEFT_ANKLE_KEYPOINT, C.RIGHT_ANKLE_KEYPOINT], 2].min()
    names = RC.JOINT_NAMES
    arms = [
        names.index(j)
        for j in (
            "left_shoulder_pitch_joint",
            "right_shoulder_pitch_joint",
            "left_elbow_joint",
            "right_elbow_joint",
            "waist_yaw_joint",
        )
    ]
    legs = [
        names.index(j)
        for j in (
            "left_hip_pitch_joint",
            "right_hip_pitch_joint",
            "left_knee_joint",
            "right_knee_joint",
            "left_ankle_pitch_joint",
            "right_ankle_pitch_joint",
        )
    ]
    out = []
    for i in range(n):
        T = max(2, int(round(seconds * (1 + i / max(n, 1)) * fps)))
        t = np.arange(T) / fps
        q = np.tile(RC.stand_qpos().astype(np.float64), (T, 1))
        amp, freq, ph = (
            rng.uniform(0.1, 0.4, len(arms)),
            rng.uniform(0.3, 1.0, len(arms)),
            rng.uniform(0, 2 * np.pi, len(arms)),
        )
        for j, a, f, p in zip(arms, amp, freq, ph):
            q[:, 7 + j] += a * (np.sin(2 * np.pi * f * t + p) - np.sin(p))  # starts at the stand pose
        bend = 0.15 * rng.uniform(0, 1) * (1 - np.cos(2 * np.pi * 0.5 * t))  # a shallow knee bend
        for j, s in zip(legs, (-1, -1, 2, 2, -1, -1)):
            q[:, 7 + j] += s * bend
        q = q.astype(np.float32)
        kpos, _ = keypoints_for(q)  # keep the lower ankle at its standing height (feet on the floor)
        ankles = kpos[:, [C.LEFT_ANKLE_KEYPOINT, C.RIGHT_ANKLE_KEYPOINT], 2].min(axis=1)
        q[:, 2] -= ankles - stand_ankle
        out.append(Motion.from_qpos(q, fps=fps))
    return out
