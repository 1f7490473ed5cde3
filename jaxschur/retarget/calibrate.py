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

Everything here is jax, for many clips back to back (`segments`): `batch_targets` calibrates a
whole batch (per-clip medians by one sort) and builds its targets in one compiled call on the
device, where the IK reads them; `calibrate`, `calibrate_clips` and `make_targets` are its numpy
entry points.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxschur.human import skeleton as S
from jaxschur.retarget import segments
from jaxschur.retarget.ik import HUMAN_ROT_KEYPOINTS
from jaxschur.robot import constants as C
from jaxschur.robot.keypoints import BONES, KEYPOINT_NAMES, NUM_KEYPOINTS, keypoint_fk

KP = {n: i for i, n in enumerate(KEYPOINT_NAMES)}
J = S.J

# keypoint -> [(human joint, weight)]
CORRESPONDENCE: dict[str, tuple[tuple[str, float], ...]] = {
    "pelvis": (("l_hip", 0.5), ("r_hip", 0.5)),
    "right_hip": (("r_hip", 1.0),),
    "right_knee": (("r_knee", 1.0),),
    "right_ankle": (("r_ankle", 1.0),),
    "left_hip": (("l_hip", 1.0),),
    "left_knee": (("l_knee", 1.0),),
    "left_ankle": (("l_ankle", 1.0),),
    "spine": (("spine2", 1.0),),
    "thorax": (("l_shoulder", 0.5), ("r_shoulder", 0.5)),
    "neck": (("neck", 1.0),),
    "head": (("head", 1.0),),
    "left_shoulder": (("l_shoulder", 1.0),),
    "left_elbow": (("l_elbow", 1.0),),
    "left_wrist": (("l_wrist", 1.0),),
    "right_shoulder": (("r_shoulder", 1.0),),
    "right_elbow": (("r_elbow", 1.0),),
    "right_wrist": (("r_wrist", 1.0),),
}


def _correspondence_matrix() -> np.ndarray:
    W = np.zeros((NUM_KEYPOINTS, S.NUM_JOINTS), np.float32)
    for name, terms in CORRESPONDENCE.items():
        for joint, w in terms:
            W[KP[name], J[joint]] = w
    return W


W_HUMAN = _correspondence_matrix()  # (N, 22)


def human_keypoints(joints):
    """(T, 22, 3) human joints -> (T, N, 3) keypoint-topology points (jax)."""
    return jnp.einsum("nj,tjc->tnc", W_HUMAN, jnp.asarray(joints, jnp.float32))


_BONE_PARENT = np.array([p for p, _ in BONES])
_BONE_CHILD = np.array([c for _, c in BONES])


def _path_matrix() -> np.ndarray:
    """(N, len(BONES)): 1 where the bone lies on the path from the pelvis to the keypoint."""
    P = np.zeros((NUM_KEYPOINTS, len(BONES)), np.float32)
    for b, (p, c) in enumerate(BONES):  # BONES is ordered parents-first from the pelvis
        P[c] = P[p]
        P[c, b] = 1.0
    return P


_PATH = _path_matrix()


def bone_lengths(hk):
    """(T, N, 3) keypoint-topology points -> (T, len(BONES)) bone lengths (jax)."""
    return jnp.linalg.norm(hk[:, _BONE_CHILD] - hk[:, _BONE_PARENT], axis=-1)


@functools.cache
def robot_reference() -> dict:
    """G1 keypoints in the T-pose: bone lengths (in `BONES` order) and the hip-centre height."""
    kpos = np.asarray(
        jax.jit(keypoint_fk)(jnp.asarray(C.t_pose_qpos()))[0]
    )  # jitted: op by op it compiled ~100 tiny programs
    lengths = np.array([np.linalg.norm(kpos[c] - kpos[p]) for p, c in BONES], np.float32)
    leg = 0.5 * sum(
        np.linalg.norm(kpos[KP[f"{s}_hip"]] - kpos[KP[f"{s}_knee"]])
        + np.linalg.norm(kpos[KP[f"{s}_knee"]] - kpos[KP[f"{s}_ankle"]])
        for s in ("left", "right")
    )
    return {"bone_lengths": lengths, "hip_height": float(kpos[KP["pelvis"], 2]), "leg": float(leg)}


@dataclasses.dataclass(frozen=True)
class Calibration:
    bone_scale: np.ndarray  # (len(BONES),) robot / human length per keypoint bone
    root_scale: float  # robot hip height / human standing hip height

    def to_dict(self) -> dict:
        return {"bone_scale": [round(float(v), 5) for v in self.bone_scale], "root_scale": round(self.root_scale, 5)}


def calibrate(joints: np.ndarray) -> Calibration:
    """Per-limb scale factors from a human clip's median bone lengths. joints: (T, 22, 3)."""
    return calibrate_clips(joints, np.array([0, len(joints)]))[0]


def calibrate_clips(joints: np.ndarray, offsets: np.ndarray) -> list[Calibration]:
    """`calibrate` for many clips at once: joints (F, 22, 3) back to back, clip i at frames
    offsets[i]:offsets[i + 1]."""
    return calibrations(*_padded_batch(joints, offsets, None)[1], len(offsets) - 1)


def calibrations(bone_scale, root_scale, n: int) -> list[Calibration]:
    """The first n clips' Calibrations from `batch_targets`' scales (nb, len(BONES)), (nb,)."""
    bone_scale, root_scale = jax.device_get((bone_scale, root_scale))
    return [Calibration(bone_scale[i], float(root_scale[i])) for i in range(n)]


def _scales(human):
    """Scale factors from the humans' median bone lengths (n, len(BONES)): bone_scale (n, len(BONES))
    and root_scale (n,)."""
    ref = robot_reference()
    scale = jnp.asarray(ref["bone_lengths"])[None] / jnp.maximum(human, 1e-3)
    # Standing hip height of the human: straight leg plus the ankle-to-sole offset of skeleton.py;
    # the robot's: its keypoint leg plus its ankle keypoint height, i.e. its T-pose hip height.
    leg = {
        s: human[:, BONES.index((KP[f"{s}_hip"], KP[f"{s}_knee"]))]
        + human[:, BONES.index((KP[f"{s}_knee"], KP[f"{s}_ankle"]))]
        for s in ("left", "right")
    }
    human_leg = 0.5 * (leg["left"] + leg["right"])
    return scale, ref["hip_height"] / (human_leg + S.ANKLE_TO_SOLE)


def _unit(v, eps=1e-8):
    return v / jnp.maximum(jnp.linalg.norm(v, axis=-1, keepdims=True), eps)


def _frame_axes(y_dir, z_dir):
    """Right-handed frame from a left (y) and an up (z) direction: returns x and z axes (T, 2, 3)."""
    y = _unit(y_dir)
    z = _unit(z_dir - jnp.sum(z_dir * y, axis=-1, keepdims=True) * y)
    x = jnp.cross(y, z)
    return jnp.stack([x, z], axis=1)


FOOT_LATERAL = ("bone", "hip")


def place_feet_by_hip_width(tgt, hk, bone_scale):
    """Ankle (and knee) targets moved sideways so that each ankle's offset from the pelvis across
    the hips is the human's scaled by that hip bone's factor, as a fraction of hip width rather
    than of leg length. With bone directions kept (`make_targets`' chain), a human standing on one
    leg, pelvis over the stance ankle, gives a robot whose hips are relatively wider and legs
    shorter (G1: hip bones x1.3, leg bones x0.7) an ankle target ~5 cm inside its pelvis, and a
    centre of mass outside its sole. Only the across-hips component changes; the knee moves half
    as far, so the leg stays straight where it was. tgt, hk: (T, N, 3); bone_scale (len(BONES),)
    or per frame (T, len(BONES)); returns a new array (jax)."""
    y = hk[:, KP["left_hip"]] - hk[:, KP["right_hip"]]
    y = _unit(y.at[:, 2].set(0.0))  # (T, 3): the pelvis' left on the ground
    out = tgt
    for side in ("left", "right"):
        s_hip = bone_scale[..., BONES.index((KP["pelvis"], KP[f"{side}_hip"]))]  # () or (T,)
        a, k = KP[f"{side}_ankle"], KP[f"{side}_knee"]
        want = s_hip * jnp.sum((hk[:, a] - hk[:, KP["pelvis"]]) * y, axis=-1)
        have = jnp.sum((tgt[:, a] - tgt[:, KP["pelvis"]]) * y, axis=-1)
        d = (want - have)[:, None] * y
        out = out.at[:, a].add(d).at[:, k].add(0.5 * d)
    return out


def batch_targets(joints, offsets, foot_lateral: str = "bone", scales=None):
    """IK targets (see `ik.py`) of many clips in one compiled call on the device: joints (R, 22, 3)
    and offsets from `segments.layout` (the padding rows one more clip). scales: per clip
    (bone_scale (nb, len(BONES)), root_scale (nb,)), by default each clip's own calibration from its
    median bone lengths. foot_lateral: "bone" (every bone the human's direction at the robot's
    length) or "hip" (the feet then placed across the hips by hip width: `place_feet_by_hip_width`).
    Returns (targets, leaves (R, ...) on the device; scales), as jax arrays."""
    if foot_lateral not in FOOT_LATERAL:
        raise ValueError(f"foot_lateral {foot_lateral!r}: one of {FOOT_LATERAL}")
    robot_reference()  # computed (and cached) here: inside the trace its FK would be traced too
    return _batch_targets(joints, offsets, scales, foot_lateral)


@functools.partial(jax.jit, static_argnums=3)
def _batch_targets(joints, offsets, scales, foot_lateral):
    joints = jnp.asarray(joints, jnp.float32)
    T = joints.shape[0]
    hk = human_keypoints(joints)  # (T, N, 3)
    clip, _, _ = segments.bounds(offsets, T)
    if scales is None:
        scales = _scales(segments.median(bone_lengths(hk), offsets, clip))
    bone_scale, root_scale = scales[0][clip], scales[1][clip]  # (T, len(BONES)), (T,)
    bones = bone_scale[..., None] * (hk[:, _BONE_CHILD] - hk[:, _BONE_PARENT])  # (T, len(BONES), 3) scaled
    pelvis = root_scale[:, None] * hk[:, KP["pelvis"]]  # (T, 3)
    tgt = pelvis[:, None] + jnp.einsum("nb,tbc->tnc", _PATH, bones)  # (T, N, 3): down the tree from the pelvis
    if foot_lateral == "hip":
        tgt = place_feet_by_hip_width(tgt, hk, bone_scale)
    pelvis_axes = _frame_axes(
        joints[:, J["l_hip"]] - joints[:, J["r_hip"]], joints[:, J["spine1"]] - joints[:, J["pelvis"]]
    )
    torso_axes = _frame_axes(
        joints[:, J["l_shoulder"]] - joints[:, J["r_shoulder"]], joints[:, J["neck"]] - joints[:, J["spine3"]]
    )
    assert HUMAN_ROT_KEYPOINTS == ("pelvis", "thorax")
    toe = jnp.stack(
        [joints[:, J["l_foot"]] - joints[:, J["l_ankle"]], joints[:, J["r_foot"]] - joints[:, J["r_ankle"]]], 1
    )
    targets = {
        "kpos": tgt,
        "kweight": jnp.ones((T, NUM_KEYPOINTS), jnp.float32),
        "kaxes": jnp.stack([pelvis_axes, torso_axes], axis=1),  # (T, 2, 2, 3)
        "rot_weight": jnp.ones((T, 2), jnp.float32),
        "heading": _unit(toe[..., :2]),
        "heading_weight": jnp.ones((T, 2), jnp.float32),
    }
    return targets, scales


def _padded_batch(joints, offsets, calib, foot_lateral: str = "bone"):
    """`batch_targets` of numpy clips back to back, padded to a few shapes (rows to multiples of 256)."""
    joints = np.asarray(joints, np.float32)
    padded, rows = segments.layout(np.diff(offsets), multiple=256)
    scales = None
    if calib is not None:
        nb = len(padded) - 1
        bone_scale = np.ones((nb, len(BONES)), np.float32)
        root_scale = np.ones(nb, np.float32)
        bone_scale[: len(calib)] = [c.bone_scale for c in calib]
        root_scale[: len(calib)] = [c.root_scale for c in calib]
        scales = (bone_scale, root_scale)
    return batch_targets(segments.pad_rows(joints, rows), padded, foot_lateral, scales)


def make_targets(
    joints: np.ndarray,
    calib: Calibration | list[Calibration] | None = None,
    foot_lateral: str = "bone",
    offsets: np.ndarray | None = None,
) -> dict:
    """Human joints (T, 22, 3) -> IK targets (see `ik.py`) with leading T axis, as numpy float32
    (`batch_targets`; calib by default `calibrate`'s).

    Many clips in one pass: joints (F, 22, 3) back to back, clip i at frames offsets[i]:offsets[i + 1],
    and calib one Calibration per clip (default `calibrate_clips`); every target is per frame, so the
    result is each clip's targets back to back."""
    T = len(joints)
    offsets = np.array([0, T]) if offsets is None else np.asarray(offsets)
    calib = [calib] if isinstance(calib, Calibration) else calib
    targets, _ = _padded_batch(joints, offsets, calib, foot_lateral)
    return {k: np.asarray(v)[:T] for k, v in targets.items()}
