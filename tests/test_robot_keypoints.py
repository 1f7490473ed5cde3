"""The keypoint table: consistent with its design, symmetric, world-aligned in the T-pose."""

import json

import jax.numpy as jnp
import numpy as np

from jaxschur.robot import constants as C
from jaxschur.robot import keypoints as KP
from jaxschur.robot import rotations as R


def test_asset_file_matches_design():
    rows = json.loads((KP.assets_dir() / KP.ASSET_FILE).read_text())["keypoints"]
    design = KP.design_table()
    assert [r["name"] for r in rows] == list(KP.KEYPOINT_NAMES)
    for a, b in zip(rows, design):
        assert a["body"] == b["body"]
        np.testing.assert_allclose(a["pos"], b["pos"], atol=1e-6)
        np.testing.assert_allclose(a["quat"], b["quat"], atol=1e-6)


def test_keypoints_symmetric_left_right():
    kps = KP.load_keypoints()
    for i, j in enumerate(KP.MIRROR):
        np.testing.assert_allclose(kps.pos[j], kps.pos[i] * np.array([1, -1, 1]), atol=1e-7)
        np.testing.assert_allclose(kps.quat[j], kps.quat[i] * np.array([1, -1, 1, -1]), atol=1e-7)
        swapped = kps.bodies[i].replace("left_", "@").replace("right_", "left_").replace("@", "right_")
        assert kps.bodies[j] == swapped


def test_t_pose_frames_are_world_aligned_and_human_shaped():
    kpos, kquat = KP.keypoint_fk(jnp.asarray(C.t_pose_qpos()))
    ident = jnp.broadcast_to(jnp.array([1.0, 0, 0, 0]), kquat.shape)
    assert float(R.quat_angle(kquat, ident).max()) < 1e-4
    kpos = np.asarray(kpos)
    idx = {n: i for i, n in enumerate(KP.KEYPOINT_NAMES)}
    # head above neck above thorax above spine above pelvis; ankles lowest; arms out sideways
    chain = ["pelvis", "spine", "thorax", "neck", "head"]
    assert all(kpos[idx[a], 2] < kpos[idx[b], 2] for a, b in zip(chain, chain[1:]))
    assert kpos[idx["left_ankle"], 2] < kpos[idx["left_knee"], 2] < kpos[idx["left_hip"], 2]
    assert kpos[idx["left_wrist"], 1] > kpos[idx["left_elbow"], 1] > kpos[idx["left_shoulder"], 1] > 0
    assert kpos[idx["right_wrist"], 1] < -0.4
    np.testing.assert_allclose(kpos[idx["pelvis"]], (kpos[idx["left_hip"]] + kpos[idx["right_hip"]]) / 2, atol=1e-6)
