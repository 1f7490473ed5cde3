"""experiments.retarget_checks: arms through the torso and feet below the floor, read from stored motion."""

import numpy as np
import pytest

from experiments import retarget_checks as RC
from jaxschur.robot import constants as C


def _pose(**dof):
    q = np.concatenate([[0.0, 0.0, 0.79], [1.0, 0.0, 0.0, 0.0], C.STAND_DOF]).astype(np.float64)
    for name, value in dof.items():
        q[7 + list(C.JOINT_NAMES).index(name)] = value
    return q


def test_arm_torso_overlap_is_zero_standing_and_deep_for_an_arm_swung_into_the_chest():
    stand = _pose()
    crossed = _pose(  # the left arm swung across the body (roll at its inward limit), forearm bent into the chest
        left_shoulder_roll_joint=C.JOINT_LIMITS[list(C.JOINT_NAMES).index("left_shoulder_roll_joint"), 0],
        left_shoulder_pitch_joint=-1.2,
        left_elbow_joint=1.5,
    )
    out = RC.arm_torso_overlap(np.stack([stand, crossed, stand]))
    assert out.shape == (3,) and out[0] == 0.0 and out[2] == 0.0
    assert out[1] > 0.03  # centimetres deep, far past the 1 cm tolerance


def test_check_store_reports_feet_and_arms():
    from types import SimpleNamespace

    q = np.stack([_pose()] * 6)
    q[3:, 2] -= 0.05  # three frames sunk 5 cm
    motion = SimpleNamespace(root_pos=q[:, :3], root_quat=q[:, 3:7], dof_pos=q[:, 7:])
    feet, arms = RC.clip_checks(q)
    assert (feet[:3] < 0.005).all() and np.allclose(feet[3:] - feet[:3], 0.05, atol=1e-4)  # the 5 cm, exactly
    assert (arms == 0).all()
    store = SimpleNamespace(
        root="mem",
        clips=lambda stream: [SimpleNamespace(id="c0", tags=("synth",))],
        load_robot=lambda cid, stream: motion,
    )
    row = RC.check_store(store, every=1)
    assert row["clips"] == 1 and row["frames_checked"] == 6 and row["feet"]["frames_past_1cm"] == 3
    assert row["arms_in_torso"]["clips_past_1cm"] == 0 and row["arms_in_torso"]["worst"][0]["clip"] == "c0"
    with pytest.raises(ValueError, match="tagged"):
        RC.check_store(store, tags=("real",))
