"""The 17 virtual keypoints: a human (Human3.6M) topology bound to G1 bodies by fixed offsets.

Paper Sec. III-C binds virtual keypoints to the robot without listing them; the Human3.6M 17-joint
set is the standard human topology of that size, so that is what we use, in its usual order. Each
keypoint is `(body, pos offset in the body frame, quat offset)`:

    kpos = body_xpos + rotate(body_xquat, pos_offset)      kquat = body_xquat * quat_offset

The offsets are designed in the T-pose (`constants.T_POSE_DOF`): positions are chosen in world
coordinates (joint centres, head centre, spine points on the torso) and the rotation offsets make
every keypoint frame equal to the world frame (x forward, z up) in that pose, as a human skeleton's
joints are in its rest T-pose; a human joint's global orientation therefore maps onto its keypoint.
The right side is the exact mirror (y -> -y) of the left. The table is data, `assets/keypoints.json`;
`python -m jaxschur.robot.keypoints` regenerates it from the design below.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from jaxschur.robot import constants, g1
from jaxschur.robot import rotations as R
from jaxschur.robot.kinematics import forward_kinematics, g1_tree

KEYPOINT_NAMES: tuple[str, ...] = (
    "pelvis",
    "right_hip",
    "right_knee",
    "right_ankle",
    "left_hip",
    "left_knee",
    "left_ankle",
    "spine",
    "thorax",
    "neck",
    "head",
    "left_shoulder",
    "left_elbow",
    "left_wrist",
    "right_shoulder",
    "right_elbow",
    "right_wrist",
)  # (Human3.6M order)
NUM_KEYPOINTS = len(KEYPOINT_NAMES)  # 17

# Bones for drawing and bone-length statistics: (parent, child) keypoint indices.
BONES: tuple[tuple[int, int], ...] = (
    (0, 1),
    (1, 2),
    (2, 3),
    (0, 4),
    (4, 5),
    (5, 6),
    (0, 7),
    (7, 8),
    (8, 9),
    (9, 10),
    (8, 11),
    (11, 12),
    (12, 13),
    (8, 14),
    (14, 15),
    (15, 16),
)
MIRROR = tuple(
    KEYPOINT_NAMES.index(n.replace("left_", "@").replace("right_", "left_").replace("@", "right_"))
    for n in KEYPOINT_NAMES
)

# Design: keypoint -> (G1 body, offset from the body origin in WORLD axes, in the T-pose).
# Left and centre only; the right side is mirrored. Torso points sit on the torso's centre line.
_DESIGN: dict[str, tuple[str, tuple[float, float, float]]] = {
    "pelvis": ("pelvis", (0.0, 0.0, -0.133165)),  # midway between the hip keypoints, as H36M's root
    "left_hip": ("left_hip_roll_link", (0.0, 0.0, 0.0)),
    "left_knee": ("left_knee_link", (0.0, 0.0, 0.0)),
    "left_ankle": ("left_ankle_roll_link", (0.0, 0.0, 0.0)),
    "spine": ("torso_link", (0.004, 0.0, 0.10)),
    "thorax": ("torso_link", (0.004, 0.0, 0.245)),  # shoulder height
    "neck": ("torso_link", (0.004, 0.0, 0.30)),
    "head": ("torso_link", (0.008, 0.0, 0.385)),  # centre of the head mesh
    "left_shoulder": ("left_shoulder_roll_link", (0.0, 0.0, 0.0)),
    "left_elbow": ("left_elbow_link", (0.0, 0.0, 0.0)),
    "left_wrist": ("left_wrist_yaw_link", (0.0, 0.0, 0.0)),  # the hand body: its rotation is the hand's
}

ASSET_FILE = "keypoints.json"


def assets_dir() -> Path:
    """The repository's `assets/` folder (JAXSCHUR_ASSETS overrides)."""
    env = os.environ.get("JAXSCHUR_ASSETS")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "assets"


@dataclasses.dataclass(frozen=True, eq=False)
class KeypointSet:
    names: tuple[str, ...]
    bodies: tuple[str, ...]
    body_index: np.ndarray  # (N,) body ids in the kinematic tree
    pos: np.ndarray  # (N, 3) offsets in the body frame
    quat: np.ndarray  # (N, 4) rotation offsets, wxyz


def _mirror_name(name: str) -> str:
    return name.replace("left_", "right_")


def design_table() -> list[dict]:
    """Compute the keypoint table from `_DESIGN` with MuJoCo's FK of the T-pose (needs mujoco)."""
    import mujoco

    model = g1.load_model("g1")
    data = mujoco.MjData(model)
    data.qpos[:] = constants.t_pose_qpos()
    mujoco.mj_kinematics(model, data)
    left = {}
    for name, (body, offset_world) in _DESIGN.items():
        b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)
        inv, pos = np.zeros(4), np.zeros(3)
        mujoco.mju_negQuat(inv, data.xquat[b])
        mujoco.mju_rotVecQuat(pos, np.asarray(offset_world, np.float64), inv)
        left[name] = (body, pos, inv)
    table = {}
    for name, (body, pos, quat) in left.items():
        table[name] = (body, pos, quat)
        if name.startswith("left_"):
            # Mirror across the xz plane: positions (x, -y, z), quaternions (w, -x, y, -z).
            table[_mirror_name(name)] = (
                body.replace("left_", "right_"),
                pos * np.array([1.0, -1.0, 1.0]),
                quat * np.array([1.0, -1.0, 1.0, -1.0]),
            )
    rows = []
    for name in KEYPOINT_NAMES:
        body, pos, quat = table[name]
        rows.append(
            {
                "name": name,
                "body": body,
                "pos": [round(float(v), 7) + 0.0 for v in pos],
                "quat": [round(float(v), 7) + 0.0 for v in quat],
            }
        )
    return rows


def write_table(path: Path | None = None) -> Path:
    path = Path(path) if path else assets_dir() / ASSET_FILE
    doc = {
        "about": "17 virtual keypoints (Human3.6M order) bound to Unitree G1 bodies: kpos = body_pos + "
        "rotate(body_quat, pos); kquat = body_quat * quat (wxyz). Frames equal the world frame in the T-pose. "
        "Generated by `python -m jaxschur.robot.keypoints`.",
        "keypoints": design_table(),
    }
    tmp = path.with_suffix(".json.tmp")
    rows = ",\n".join("  " + json.dumps(r) for r in doc["keypoints"])
    text = "{\n" + f' "about": {json.dumps(doc["about"])},\n "keypoints": [\n{rows}\n ]\n}}\n'
    json.loads(text)  # the hand-laid layout must stay valid JSON
    tmp.write_text(text)
    os.replace(tmp, path)
    return path


@functools.cache
def load_keypoints(path: str | None = None) -> KeypointSet:
    """Read `assets/keypoints.json` and resolve body names against the G1 tree."""

    path = Path(path) if path else assets_dir() / ASSET_FILE
    if not path.is_file():
        raise FileNotFoundError(
            f"keypoint table {path} is missing; regenerate it with `python -m jaxschur.robot.keypoints`"
        )
    rows = json.loads(path.read_text())["keypoints"]
    names = tuple(r["name"] for r in rows)
    if names != KEYPOINT_NAMES:
        raise ValueError(f"{path}: keypoint names {names} differ from the expected {KEYPOINT_NAMES}")
    tree = g1_tree()
    return KeypointSet(
        names=names,
        bodies=tuple(r["body"] for r in rows),
        body_index=np.array([tree.body_index(r["body"]) for r in rows], np.int32),
        pos=np.array([r["pos"] for r in rows], np.float32),
        quat=np.array([r["quat"] for r in rows], np.float32),
    )


def keypoints_from_bodies(kps: KeypointSet, xpos, xquat, rot=None):
    """Body poses (nbody, 3), (nbody, 4) -> keypoint positions (N, 3) and rotations (N, 4), or the
    rotations of the keypoints `rot` (a static index sequence) only, (len(rot), 4)."""
    bpos = xpos[kps.body_index]  # (N, 3)
    bquat = xquat[kps.body_index]  # (N, 4)
    kpos = bpos + R.quat_rotate(bquat, jnp.asarray(kps.pos, xpos.dtype))
    r = slice(None) if rot is None else np.asarray(rot, int)
    kquat = R.quat_normalize(R.quat_mul(bquat[r], jnp.asarray(kps.quat[r], xquat.dtype)))
    return kpos, kquat


def keypoint_fk(qpos):
    """One G1 configuration qpos (36,) -> keypoint positions (17, 3) and rotations (17, 4)."""

    xpos, xquat = forward_kinematics(g1_tree(), qpos)
    return keypoints_from_bodies(load_keypoints(), xpos, xquat)


if __name__ == "__main__":
    print(f"wrote {write_table()}")
