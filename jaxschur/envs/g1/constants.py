"""G1 constants for the MJX tracking environment (issue #8 builds `base.py` and `tracking.py`).

Names, limits and the 23 driven joints come from `jaxschur.robot.constants`, the single source;
this file adds what only simulation needs. Menagerie's `scene_mjx.xml` has the floor and 49 contact
pairs, a 0.004 s physics step and kp 75 / kv 2 position actuators; the policy runs at 50 Hz.
"""

from jaxschur.robot.constants import (  # noqa: F401  (re-exported for the env modules)
    DRIVEN_INDICES,
    DRIVEN_JOINTS,
    JOINT_LIMITS,
    JOINT_NAMES,
    NUM_DOF,
    WRIST_INDICES,
    WRIST_JOINTS,
    stand_qpos,
)

SCENE_VARIANT = "scene_mjx"  # jaxschur.robot.g1.model_path(SCENE_VARIANT)
SIM_DT = 0.004
CTRL_DT = 0.02
N_SUBSTEPS = int(round(CTRL_DT / SIM_DT))  # 5

# ----------------------------------------------------------------------------- tracking task
# Bodies in Menagerie order (scene_mjx.xml and g1.xml share the tree: world = 0, pelvis = 1), so
# `jaxschur.robot.keypoints.keypoints_from_bodies` reads MJX's `data.xpos`/`data.xquat` directly.
PELVIS_BODY = 1
TORSO_BODY = 16
NUM_DRIVEN = len(DRIVEN_INDICES)  # 23: the policy's action size
QPOS_DOF = 7  # qpos[7:] are the 29 hinges; qvel[6:] their velocities
QVEL_DOF = 6

# Keypoints (Human3.6M order, jaxschur.robot.keypoints) used for foot contact: the ankle keypoint
# sits at the ankle-roll body origin, 0.033 m above the floor in the stand pose, so a foot counts as
# on the ground below FOOT_CONTACT_HEIGHT (the same rule for reference and simulation).
LEFT_ANKLE_KEYPOINT = 6
RIGHT_ANKLE_KEYPOINT = 3
FOOT_CONTACT_HEIGHT = 0.065

# PHC's termination: mean keypoint distance to the reference above 0.5 m.
MAX_KEYPOINT_ERROR = 0.5
