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
