"""Canonical human motion: 22 joints in the SMPL / HumanML3D order, metres, z up, 30 fps.

Every human source (mocap files, video, the synthesiser) is converted to a `HumanClip` of joint
positions `(T, 22, 3)` plus captions, source and tags; the retargeting stage reads nothing else.
`check_clip` gives the reasons a clip is unusable (non-finite frames, too short, bones that change
length, implausible body height, teleports) so builders can reject it with a report and go on.
The on-disk form is an `.npz` readable with numpy alone.
"""

from __future__ import annotations

import dataclasses
import io
from pathlib import Path

import numpy as np

from jaxschur.core.io import atomic_write_bytes, read_npz
from jaxschur.core.timeseries import resample_linear

JOINT_NAMES: tuple[str, ...] = (
    "pelvis",
    "l_hip",
    "r_hip",
    "spine1",
    "l_knee",
    "r_knee",
    "spine2",
    "l_ankle",
    "r_ankle",
    "spine3",
    "l_foot",
    "r_foot",
    "neck",
    "l_collar",
    "r_collar",
    "head",
    "l_shoulder",
    "r_shoulder",
    "l_elbow",
    "r_elbow",
    "l_wrist",
    "r_wrist",
)
NUM_JOINTS = len(JOINT_NAMES)  # 22
PARENTS: tuple[int, ...] = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19)
BONES: tuple[tuple[int, int], ...] = tuple((p, c) for c, p in enumerate(PARENTS) if p >= 0)
MIRROR: tuple[int, ...] = tuple(
    JOINT_NAMES.index(n.replace("l_", "@").replace("r_", "l_").replace("@", "r_")) if n[:2] in ("l_", "r_") else i
    for i, n in enumerate(JOINT_NAMES)
)
J = {n: i for i, n in enumerate(JOINT_NAMES)}  # name -> index
FPS = 30.0

# The canonical spine at rest, as the synthesiser builds it: the directions (x forward, z up) of
# pelvis -> spine1 -> spine2 -> spine3 -> neck -> head, and each segment's share of their length.
# Mocap skeletons place their first spine joint elsewhere (LAFAN1's ~26 degrees behind the hips);
# the importers map theirs to this one (`lower_spine_offset`).
SPINE_REST_DIRS = ((-0.05, 0.0, 1.0), (0.02, 0.0, 1.0), (0.03, 0.0, 1.0), (0.05, 0.0, 1.0), (0.12, 0.0, 1.0))
SPINE_REST_SHARE = (0.17, 0.23, 0.09, 0.36, 0.15)
UPRIGHT_TRUNK_DEG = 10.0  # frames whose pelvis -> neck line is this close to vertical, front to back
# A lower spine this close to the canonical lean is kept exactly as read: the offsets corrected are a
# template's (16-26 degrees on the mocap found), not the few degrees skeletons and people differ by.
SPINE_TOLERANCE_DEG = 5.0

# Limits of `check_clip` (issue #3).
MIN_SECONDS = 1.0
HEIGHT_RANGE = (1.0, 2.3)  # metres, estimated stature
MAX_JOINT_SPEED = 15.0  # m/s between consecutive frames: faster is a teleport
MAX_BONE_CHANGE = 0.10  # relative: (max - min) / median length of any bone over the clip
# Stature beyond the joint chain: ankle joint to the sole, and head joint to the crown.
ANKLE_TO_SOLE = 0.08
HEAD_TO_CROWN = 0.12


@dataclasses.dataclass(frozen=True, eq=False)
class HumanClip:
    joints: np.ndarray  # (T, 22, 3) metres, z up
    fps: float = FPS
    captions: tuple[str, ...] = ()
    source: str = ""
    tags: tuple[str, ...] = ()
    clip_id: str = ""

    @property
    def num_frames(self) -> int:
        return int(self.joints.shape[0])

    @property
    def duration(self) -> float:
        return self.num_frames / self.fps


def _sagittal_lean(joints: np.ndarray, joint: str) -> np.ndarray:
    """(T,) radians: the pelvis -> joint line's forward lean from vertical, in the plane facing the
    way the hips do (positive: forward)."""
    y = joints[:, J["l_hip"]] - joints[:, J["r_hip"]]
    fwd = np.stack([y[:, 1], -y[:, 0], np.zeros(len(y))], axis=-1)  # left x up, on the ground
    fwd /= np.maximum(np.linalg.norm(fwd, axis=-1, keepdims=True), 1e-9)
    u = joints[:, J[joint]] - joints[:, J["pelvis"]]
    return np.arctan2(np.sum(u * fwd, axis=-1), u[:, 2])


def lower_spine_offset(joints: np.ndarray, fps: float) -> float:
    """Radians by which a skeleton's pelvis -> spine1 line leans forward of the canonical one
    (`SPINE_REST_DIRS`), read in the frames where the trunk (pelvis -> neck) is within
    `UPRIGHT_TRUNK_DEG` of vertical: the median of its front-to-back lean there. 0 where the clip
    has under a second of such frames or the offset is within `SPINE_TOLERANCE_DEG`. joints
    (T, 22, 3), z up.

    The retargeter reads the pelvis' pitch from that line, whose rest direction is the skeleton's own
    (where a capture's template puts its lumbar joint): read as is, LAFAN1's pitches the robot's
    pelvis back ~30 degrees in every frame. The importers (`formats.fill_levelled`) turn spine1 about
    the hip axis by this offset (`turn_about_hip_axis`), before interpolating the joints a map
    leaves out. The joints above stay: turned about the pelvis too, they would stretch the bones to
    the neck whenever the trunk bends (18% on a kneeling MocapBank take)."""
    trunk = joints[:, J["neck"]] - joints[:, J["pelvis"]]
    tilt = np.arccos(np.clip(trunk[:, 2] / np.maximum(np.linalg.norm(trunk, axis=-1), 1e-9), -1.0, 1.0))
    upright = tilt < np.radians(UPRIGHT_TRUNK_DEG)  # NaN frames compare False
    if upright.sum() < fps:
        return 0.0
    rest = np.arctan2(SPINE_REST_DIRS[0][0], SPINE_REST_DIRS[0][2])
    angle = float(np.nanmedian(_sagittal_lean(joints, "spine1")[upright]) - rest)
    return angle if abs(angle) >= np.radians(SPINE_TOLERANCE_DEG) else 0.0


def turn_about_hip_axis(joints: np.ndarray, name: str, angle: float) -> np.ndarray:
    """(T, 3): joint `name` turned by `angle` radians about the hip axis (right hip -> left hip)
    through the pelvis, in every frame: positive turns an up direction forward. Any right-handed
    axes (the rotation needs no vertical)."""
    axis = joints[:, J["l_hip"]] - joints[:, J["r_hip"]]
    axis = axis / np.maximum(np.linalg.norm(axis, axis=-1, keepdims=True), 1e-9)
    v = joints[:, J[name]] - joints[:, J["pelvis"]]
    c, s = np.cos(angle), np.sin(angle)
    return joints[:, J["pelvis"]] + v * c + np.cross(axis, v) * s + axis * np.sum(axis * v, -1, keepdims=True) * (1 - c)


def bone_lengths(joints: np.ndarray) -> np.ndarray:
    """(T, 22, 3) -> (T, 21) length of each bone in `BONES` order."""
    p = np.array([b[0] for b in BONES])
    c = np.array([b[1] for b in BONES])
    return np.linalg.norm(joints[:, c] - joints[:, p], axis=-1)


def estimate_height(joints: np.ndarray) -> float:
    """Stature in metres from median bone lengths, independent of pose.

    Leg (hip-knee-ankle, mean of both sides) + the pelvis-to-hip drop (pelvis joint to the hips'
    midpoint, a distance, so a pelvis that tilts does not shorten it) + spine chain up to the head
    joint + fixed sole and crown offsets.
    """
    L = dict(zip(BONES, np.median(bone_lengths(joints), axis=0)))
    leg = 0.5 * sum(L[(J[f"{s}_hip"], J[f"{s}_knee"])] + L[(J[f"{s}_knee"], J[f"{s}_ankle"])] for s in "lr")
    mid = 0.5 * (joints[:, J["l_hip"]] + joints[:, J["r_hip"]])
    drop = np.median(np.linalg.norm(joints[:, J["pelvis"]] - mid, axis=-1))
    chain = ("pelvis", "spine1", "spine2", "spine3", "neck", "head")
    spine = sum(L[(J[a], J[b])] for a, b in zip(chain, chain[1:]))
    return float(leg + drop + spine + ANKLE_TO_SOLE + HEAD_TO_CROWN)


def check_clip(joints: np.ndarray, fps: float) -> list[str]:
    """Reasons the clip cannot be used (empty list: usable). joints: (T, 22, 3)."""
    if joints.ndim != 3 or joints.shape[1:] != (NUM_JOINTS, 3):
        return [f"joints must be (T, {NUM_JOINTS}, 3), got {tuple(joints.shape)}"]
    reasons = []
    T = joints.shape[0]
    bad = ~np.isfinite(joints)
    if bad.any():
        frames = np.unique(np.argwhere(bad)[:, 0])
        return [f"non-finite values in {len(frames)} frame(s), first at frame {int(frames[0])}"]
    if T < MIN_SECONDS * fps:
        reasons.append(f"too short: {T} frames = {T / fps:.2f} s < {MIN_SECONDS:.0f} s")
        if T < 2:
            return reasons
    lengths = bone_lengths(joints)
    med = np.median(lengths, axis=0)
    change = (lengths.max(0) - lengths.min(0)) / np.maximum(med, 1e-6)
    worst = int(np.argmax(change))
    if change[worst] > MAX_BONE_CHANGE:
        p, c = BONES[worst]
        reasons.append(
            f"bone {JOINT_NAMES[p]}-{JOINT_NAMES[c]} changes length by {100 * change[worst]:.0f}% over the clip"
        )
    height = estimate_height(joints)
    if not HEIGHT_RANGE[0] <= height <= HEIGHT_RANGE[1]:
        reasons.append(f"body height {height:.2f} m outside {HEIGHT_RANGE[0]}-{HEIGHT_RANGE[1]} m (wrong units?)")
    speed = np.linalg.norm(np.diff(joints, axis=0), axis=-1) * fps  # (T-1, 22)
    if speed.max() > MAX_JOINT_SPEED:
        t, j = np.unravel_index(int(np.argmax(speed)), speed.shape)
        reasons.append(
            f"teleport: {JOINT_NAMES[j]} moves at {speed[t, j]:.1f} m/s at frame {int(t) + 1} (> {MAX_JOINT_SPEED:.0f})"
        )
    return reasons


def resample(joints: np.ndarray, fps: float, target_fps: float = FPS) -> np.ndarray:
    """Linear resampling along time: (T, ..., 3) at `fps` -> (T', ..., 3) at `target_fps`."""

    return resample_linear(joints, fps, target_fps)


def clip_to_arrays(clip: HumanClip) -> dict[str, np.ndarray]:
    return {
        "joints": clip.joints.astype(np.float32),
        "fps": np.float32(clip.fps),
        "joint_names": np.array(JOINT_NAMES),
        "captions": np.array(clip.captions, dtype=str),
        "source": np.array(clip.source),
        "tags": np.array(clip.tags, dtype=str),
        "clip_id": np.array(clip.clip_id),
    }


def clip_from_arrays(d) -> HumanClip:
    names = tuple(str(n) for n in d["joint_names"]) if "joint_names" in d else JOINT_NAMES
    if names != JOINT_NAMES:
        raise ValueError(f"joint_names differ from the canonical 22-joint order {JOINT_NAMES}")
    return HumanClip(
        joints=np.asarray(d["joints"], np.float32),
        fps=float(np.asarray(d["fps"]).reshape(())) if "fps" in d else FPS,
        captions=tuple(str(c) for c in np.asarray(d.get("captions", [])).reshape(-1)),
        source=str(np.asarray(d.get("source", "")).reshape(())),
        tags=tuple(str(t) for t in np.asarray(d.get("tags", [])).reshape(-1)),
        clip_id=str(np.asarray(d.get("clip_id", "")).reshape(())),
    )


def save_clip(path, clip: HumanClip) -> Path:
    """Write a human clip `.npz` atomically."""

    buf = io.BytesIO()
    np.savez(buf, **clip_to_arrays(clip))
    atomic_write_bytes(Path(path), buf.getvalue())
    return Path(path)


def load_clip(path) -> HumanClip:
    """Our human clip .npz (`data export`, `video`); a damaged file is a ValueError naming it."""

    d = read_npz(path, "human clip .npz", "export it again with `python -m jaxschur data export` or `video`")
    try:
        return clip_from_arrays(d)
    except KeyError as e:
        raise ValueError(f"{path}: not a human clip .npz (no {e.args[0]!r} array)") from e


@dataclasses.dataclass(frozen=True)
class Rejected:
    """A clip a source could not turn into a usable HumanClip, with the reason (for rejected.jsonl)."""

    clip_id: str
    source: str
    reason: str
    path: str = ""
