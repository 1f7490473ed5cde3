"""Unitree G1 (29 DoF) constants: names in MuJoCo Menagerie order, limits, driven joints, poses.

Source: Menagerie `unitree_g1/g1.xml` (BSD-3-Clause, Unitree Robotics; notice kept in the installed
asset folder and quoted in README). The values are written out here so that code which only needs
names and limits does not have to load MuJoCo; `tests/test_robot_kinematics.py` checks every one
against the model file. Following the paper's 29 -> 23 reduction, the 6 wrist joints are held fixed
by the tracker and the other 23 are driven.
"""

from __future__ import annotations

import numpy as np

JOINT_NAMES: tuple[str, ...] = (
    "left_hip_pitch_joint",
    "left_hip_roll_joint",
    "left_hip_yaw_joint",
    "left_knee_joint",
    "left_ankle_pitch_joint",
    "left_ankle_roll_joint",
    "right_hip_pitch_joint",
    "right_hip_roll_joint",
    "right_hip_yaw_joint",
    "right_knee_joint",
    "right_ankle_pitch_joint",
    "right_ankle_roll_joint",
    "waist_yaw_joint",
    "waist_roll_joint",
    "waist_pitch_joint",
    "left_shoulder_pitch_joint",
    "left_shoulder_roll_joint",
    "left_shoulder_yaw_joint",
    "left_elbow_joint",
    "left_wrist_roll_joint",
    "left_wrist_pitch_joint",
    "left_wrist_yaw_joint",
    "right_shoulder_pitch_joint",
    "right_shoulder_roll_joint",
    "right_shoulder_yaw_joint",
    "right_elbow_joint",
    "right_wrist_roll_joint",
    "right_wrist_pitch_joint",
    "right_wrist_yaw_joint",
)
NUM_DOF = len(JOINT_NAMES)  # 29
QPOS_SIZE = 7 + NUM_DOF  # 36: root xyz, root quat wxyz, 29 hinge angles

# (29, 2) lower / upper joint limits in radians, Menagerie order.
JOINT_LIMITS = np.array(
    [
        [-2.5307, 2.8798],
        [-0.5236, 2.9671],
        [-2.7576, 2.7576],
        [-0.087267, 2.8798],
        [-0.87267, 0.5236],
        [-0.2618, 0.2618],
        [-2.5307, 2.8798],
        [-2.9671, 0.5236],
        [-2.7576, 2.7576],
        [-0.087267, 2.8798],
        [-0.87267, 0.5236],
        [-0.2618, 0.2618],
        [-2.618, 2.618],
        [-0.52, 0.52],
        [-0.52, 0.52],
        [-3.0892, 2.6704],
        [-1.5882, 2.2515],
        [-2.618, 2.618],
        [-1.0472, 2.0944],
        [-1.97222, 1.97222],
        [-1.61443, 1.61443],
        [-1.61443, 1.61443],
        [-3.0892, 2.6704],
        [-2.2515, 1.5882],
        [-2.618, 2.618],
        [-1.0472, 2.0944],
        [-1.97222, 1.97222],
        [-1.61443, 1.61443],
        [-1.61443, 1.61443],
    ],
    dtype=np.float32,
)

WRIST_JOINTS: tuple[str, ...] = tuple(n for n in JOINT_NAMES if "wrist" in n)  # 6, held fixed
DRIVEN_JOINTS: tuple[str, ...] = tuple(n for n in JOINT_NAMES if n not in WRIST_JOINTS)  # 23
DRIVEN_INDICES = np.array([JOINT_NAMES.index(n) for n in DRIVEN_JOINTS], dtype=np.int32)
WRIST_INDICES = np.array([JOINT_NAMES.index(n) for n in WRIST_JOINTS], dtype=np.int32)

# Left/right mirror of the DoF vector: index map and sign (roll and yaw flip, pitch keeps).
MIRROR_INDICES = np.array(
    [JOINT_NAMES.index(n.replace("left_", "@").replace("right_", "left_").replace("@", "right_")) for n in JOINT_NAMES],
    dtype=np.int32,
)
MIRROR_SIGNS = np.array([-1.0 if ("roll" in n or "yaw" in n) else 1.0 for n in JOINT_NAMES], dtype=np.float32)

# Menagerie's `stand` keyframe: pelvis at 0.79 m, shoulders pitched 0.2 and rolled 0.2 rad out,
# elbows at 1.28 rad (the G1's elbow is bent 90 degrees at zero; pi/2 straightens it).
STAND_ROOT_POS = np.array([0.0, 0.0, 0.79], dtype=np.float32)
STAND_DOF = np.zeros(NUM_DOF, dtype=np.float32)
STAND_DOF[JOINT_NAMES.index("left_shoulder_pitch_joint")] = 0.2
STAND_DOF[JOINT_NAMES.index("right_shoulder_pitch_joint")] = 0.2
STAND_DOF[JOINT_NAMES.index("left_shoulder_roll_joint")] = 0.2
STAND_DOF[JOINT_NAMES.index("right_shoulder_roll_joint")] = -0.2
STAND_DOF[JOINT_NAMES.index("left_elbow_joint")] = 1.28
STAND_DOF[JOINT_NAMES.index("right_elbow_joint")] = 1.28

# T-pose: arms straight out to the sides (elbow pi/2 straightens the G1 forearm), legs straight.
# The virtual keypoints' rotation offsets are defined so that every keypoint frame is the world
# frame (x forward, z up) in this pose, as a human skeleton's joints are in its rest T-pose.
T_POSE_DOF = np.zeros(NUM_DOF, dtype=np.float32)
T_POSE_DOF[JOINT_NAMES.index("left_shoulder_roll_joint")] = np.pi / 2
T_POSE_DOF[JOINT_NAMES.index("right_shoulder_roll_joint")] = -np.pi / 2
T_POSE_DOF[JOINT_NAMES.index("left_elbow_joint")] = np.pi / 2
T_POSE_DOF[JOINT_NAMES.index("right_elbow_joint")] = np.pi / 2
T_POSE_ROOT_POS = np.array([0.0, 0.0, 0.793], dtype=np.float32)

CONTROL_DT = 0.02  # 50 Hz policy, 5 substeps of MJX's 0.004 s
DEFAULT_FPS = 30.0


def stand_qpos() -> np.ndarray:
    """(36,) qpos of the standing keyframe."""
    return np.concatenate([STAND_ROOT_POS, [1.0, 0.0, 0.0, 0.0], STAND_DOF]).astype(np.float32)


def t_pose_qpos() -> np.ndarray:
    """(36,) qpos of the T-pose used to define keypoint frames."""
    return np.concatenate([T_POSE_ROOT_POS, [1.0, 0.0, 0.0, 0.0], T_POSE_DOF]).astype(np.float32)
