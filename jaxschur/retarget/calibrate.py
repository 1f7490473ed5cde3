"""From a human clip to G1 keypoint targets: keypoint correspondence and per-limb scale calibration.

Correspondence: the 17 virtual keypoints (Human3.6M topology) read off the 22 SMPL joints; the
pelvis keypoint is the midpoint of the hips, as the G1's pelvis keypoint is (`robot/keypoints.py`),
and the thorax is the midpoint of the shoulders, at the G1's shoulder height.

Calibration (paper Sec. III-C "recalibrate body-part scale"; the same idea as PHC/GMR's scaled
skeletons): every keypoint bone gets the factor `robot length / human length`, with the human's
median bone length over the clip (a T-pose is not needed and rarely present). Targets are rebuilt
down the keypoint tree from the root, `target[c] = target[p] + s_pc * (h[c] - h[p])`, so bone
directions are the human's and lengths are the robot's: every target is reachable. The root
(hip midpoint) trajectory is scaled by one factor, robot leg / human leg, about the ground origin,
so root height and stride scale together and a step lands where the scaled leg can reach.

Orientation targets from positions: the pelvis frame from the hips (y left) and the lower spine
(z up), the torso frame from the shoulders and upper spine, and each foot's heading from its
ankle-to-toe direction on the ground.
"""

from __future__ import annotations

import dataclasses
import functools

import jax.numpy as jnp
import numpy as np

from jaxschur.human import skeleton as S
from jaxschur.robot import constants as C
from jaxschur.robot.keypoints import BONES, KEYPOINT_NAMES, NUM_KEYPOINTS, keypoint_fk

KP = {n: i for i, n in enumerate(KEYPOINT_NAMES)}
J = S.J

# keypoint -> [(human joint, weight)]
CORRESPONDENCE: dict[str, tuple[tuple[str, float], ...]] = {
    "pelvis": (("l_hip", 0.5), ("r_hip", 0.5)),
    "right_hip": (("r_hip", 1.0),), "right_knee": (("r_knee", 1.0),), "right_ankle": (("r_ankle", 1.0),),
    "left_hip": (("l_hip", 1.0),), "left_knee": (("l_knee", 1.0),), "left_ankle": (("l_ankle", 1.0),),
    "spine": (("spine2", 1.0),),
    "thorax": (("l_shoulder", 0.5), ("r_shoulder", 0.5)),
    "neck": (("neck", 1.0),), "head": (("head", 1.0),),
    "left_shoulder": (("l_shoulder", 1.0),), "left_elbow": (("l_elbow", 1.0),), "left_wrist": (("l_wrist", 1.0),),
    "right_shoulder": (("r_shoulder", 1.0),), "right_elbow": (("r_elbow", 1.0),), "right_wrist": (("r_wrist", 1.0),),
}  # fmt: skip


def _correspondence_matrix() -> np.ndarray:
    W = np.zeros((NUM_KEYPOINTS, S.NUM_JOINTS), np.float32)
    for name, terms in CORRESPONDENCE.items():
        for joint, w in terms:
            W[KP[name], J[joint]] = w
    return W


W_HUMAN = _correspondence_matrix()  # (N, 22)


def human_keypoints(joints: np.ndarray) -> np.ndarray:
    """(T, 22, 3) human joints -> (T, N, 3) keypoint-topology points (a matmul: numpy's einsum
    without BLAS was most of the target building's time)."""
    return np.matmul(W_HUMAN, np.asarray(joints, np.float32))


_BONE_PARENT = np.array([p for p, _ in BONES])
_BONE_CHILD = np.array([c for _, c in BONES])


def bone_lengths(hk: np.ndarray) -> np.ndarray:
    """(T, N, 3) keypoint-topology points -> (T, len(BONES)) bone lengths."""
    return np.linalg.norm(hk[:, _BONE_CHILD] - hk[:, _BONE_PARENT], axis=-1)


@functools.cache
def robot_reference() -> dict:
    """G1 keypoints in the T-pose: bone lengths (in `BONES` order) and the hip-centre height."""
    import jax

    kpos = np.asarray(jax.jit(keypoint_fk)(jnp.asarray(C.t_pose_qpos()))[0])  # jitted: op by op it compiled ~100 tiny programs
    lengths = np.array([np.linalg.norm(kpos[c] - kpos[p]) for p, c in BONES], np.float32)
    leg = 0.5 * sum(
        np.linalg.norm(kpos[KP[f"{s}_hip"]] - kpos[KP[f"{s}_knee"]]) + np.linalg.norm(kpos[KP[f"{s}_knee"]] - kpos[KP[f"{s}_ankle"]])
        for s in ("left", "right")
    )  # fmt: skip
    return {"bone_lengths": lengths, "hip_height": float(kpos[KP["pelvis"], 2]), "leg": float(leg)}


@dataclasses.dataclass(frozen=True)
class Calibration:
    bone_scale: np.ndarray  # (len(BONES),) robot / human length per keypoint bone
    root_scale: float  # robot hip height / human standing hip height

    def to_dict(self) -> dict:
        return {"bone_scale": [round(float(v), 5) for v in self.bone_scale], "root_scale": round(self.root_scale, 5)}


def calibrate(joints: np.ndarray) -> Calibration:
    """Per-limb scale factors from a human clip's median bone lengths. joints: (T, 22, 3)."""
    return calibrate_clips(human_keypoints(joints), np.array([0, len(joints)]))[0]


def calibrate_clips(hk: np.ndarray, offsets: np.ndarray) -> list[Calibration]:
    """`calibrate` for many clips at once: hk (F, N, 3) the clips' keypoint-topology points
    (`human_keypoints`) back to back, clip i at frames offsets[i]:offsets[i + 1]."""
    lengths = bone_lengths(hk)  # (F, len(BONES)), one vectorised pass over every clip
    return [_calibration(np.median(lengths[a:b], axis=0)) for a, b in zip(offsets[:-1], offsets[1:])]


def _calibration(human: np.ndarray) -> Calibration:
    """Scale factors from the human's median bone lengths (len(BONES),)."""
    ref = robot_reference()
    scale = ref["bone_lengths"] / np.maximum(human, 1e-3)
    # Standing hip height of the human: straight leg plus the ankle-to-sole offset of skeleton.py;
    # the robot's: its keypoint leg plus its ankle keypoint height, i.e. its T-pose hip height.
    human_leg = 0.5 * sum(human[BONES.index((KP[f"{s}_hip"], KP[f"{s}_knee"]))] + human[BONES.index((KP[f"{s}_knee"], KP[f"{s}_ankle"]))] for s in ("left", "right"))  # fmt: skip
    root_scale = ref["hip_height"] / (human_leg + S.ANKLE_TO_SOLE)
    return Calibration(scale.astype(np.float32), float(root_scale))


def _unit(v, eps=1e-8):
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), eps)


def _frame_axes(y_dir, z_dir):
    """Right-handed frame from a left (y) and an up (z) direction: returns x and z axes (T, 2, 3)."""
    y = _unit(y_dir)
    z = _unit(z_dir - np.sum(z_dir * y, axis=-1, keepdims=True) * y)
    x = np.cross(y, z)
    return np.stack([x, z], axis=1)


FOOT_LATERAL = ("bone", "hip")


def place_feet_by_hip_width(tgt: np.ndarray, hk: np.ndarray, calib: Calibration) -> np.ndarray:
    """Ankle (and knee) targets moved sideways so that each ankle's offset from the pelvis across
    the hips is the human's scaled by that hip bone's factor, as a fraction of hip width rather
    than of leg length. With bone directions kept (`make_targets`' chain), a human standing on one
    leg, pelvis over the stance ankle, gives a robot whose hips are relatively wider and legs
    shorter (G1: hip bones x1.3, leg bones x0.7) an ankle target ~5 cm inside its pelvis, and a
    centre of mass outside its sole. Only the across-hips component changes; the knee moves half
    as far, so the leg stays straight where it was. tgt, hk: (T, N, 3); calib.bone_scale
    (len(BONES),) or per frame (T, len(BONES)); returns a new array."""
    out = tgt.copy()
    y = hk[:, KP["left_hip"]] - hk[:, KP["right_hip"]]
    y[:, 2] = 0.0
    y = _unit(y)  # (T, 3): the pelvis' left on the ground
    for side in ("left", "right"):
        s_hip = np.asarray(calib.bone_scale)[..., BONES.index((KP["pelvis"], KP[f"{side}_hip"]))]  # () or (T,)
        a, k = KP[f"{side}_ankle"], KP[f"{side}_knee"]
        want = s_hip * np.sum((hk[:, a] - hk[:, KP["pelvis"]]) * y, axis=-1)
        have = np.sum((tgt[:, a] - tgt[:, KP["pelvis"]]) * y, axis=-1)
        d = (want - have)[:, None] * y
        out[:, a] += d
        out[:, k] += 0.5 * d
    return out


def make_targets(joints: np.ndarray, calib: Calibration | list[Calibration] | None = None, foot_lateral: str = "bone",
                 offsets: np.ndarray | None = None) -> dict:  # fmt: skip
    """Human joints (T, 22, 3) -> IK targets (see `ik.py`) with leading T axis, as numpy float32.
    foot_lateral: "bone" (every bone the human's direction at the robot's length) or "hip" (the
    feet then placed across the hips by hip width: `place_feet_by_hip_width`).

    Many clips in one vectorised pass: joints (F, 22, 3) back to back, clip i at frames
    offsets[i]:offsets[i + 1], and calib one Calibration per clip (default `calibrate_clips`);
    every target is per frame, so the result is each clip's targets back to back."""
    from jaxschur.retarget.ik import HUMAN_ROT_KEYPOINTS

    if foot_lateral not in FOOT_LATERAL:
        raise ValueError(f"foot_lateral {foot_lateral!r}: one of {FOOT_LATERAL}")
    joints = np.asarray(joints, np.float32)
    hk = human_keypoints(joints)  # (T, N, 3)
    T = joints.shape[0]
    if offsets is None:
        calib = calib or _calibration(np.median(bone_lengths(hk), axis=0))
        bone_scale, root_scale = calib.bone_scale, np.float32(calib.root_scale)
    else:
        calibs = calib or calibrate_clips(hk, offsets)
        n_frames = np.diff(offsets)
        bone_scale = np.repeat(np.stack([c.bone_scale for c in calibs]), n_frames, axis=0)  # (T, len(BONES))
        root_scale = np.repeat(np.array([c.root_scale for c in calibs], np.float32), n_frames)[:, None]  # (T, 1)
        calib = Calibration(bone_scale, root_scale)  # per frame, for place_feet_by_hip_width
    tgt = np.zeros_like(hk)
    tgt[:, KP["pelvis"]] = root_scale * hk[:, KP["pelvis"]]
    for b, (p, c) in enumerate(BONES):  # BONES is ordered parents-first from the pelvis
        tgt[:, c] = tgt[:, p] + bone_scale[..., b, None] * (hk[:, c] - hk[:, p])
    if foot_lateral == "hip":
        tgt = place_feet_by_hip_width(tgt, hk, calib)
    pelvis_axes = _frame_axes(joints[:, J["l_hip"]] - joints[:, J["r_hip"]], joints[:, J["spine1"]] - joints[:, J["pelvis"]])
    torso_axes = _frame_axes(joints[:, J["l_shoulder"]] - joints[:, J["r_shoulder"]], joints[:, J["neck"]] - joints[:, J["spine3"]])
    assert HUMAN_ROT_KEYPOINTS == ("pelvis", "thorax")
    kaxes = np.stack([pelvis_axes, torso_axes], axis=1).astype(np.float32)  # (T, 2, 2, 3)
    rot_weight = np.ones((T, 2), np.float32)
    toe = np.stack([joints[:, J["l_foot"]] - joints[:, J["l_ankle"]], joints[:, J["r_foot"]] - joints[:, J["r_ankle"]]], 1)
    heading = _unit(toe[..., :2])
    return {
        "kpos": tgt.astype(np.float32),
        "kweight": np.ones((T, NUM_KEYPOINTS), np.float32),
        "kaxes": kaxes,
        "rot_weight": rot_weight,
        "heading": heading.astype(np.float32),
        "heading_weight": np.ones((T, 2), np.float32),
    }
