"""Loaders of real human-motion formats into canonical `HumanClip`s (22 SMPL joints, metres, z up, 30 fps).

One entry point, `iter_source(kind, path, **options)`, yields a `HumanClip` or a `Rejected` per clip
and never raises for one bad file. Three kinds, each following its reference format:

- "humanml3d": the HumanML3D release (Guo et al., CVPR 2022; github.com/EricGuo5513/HumanML3D).
  `new_joints/<id>.npy` (T, 22, 3) (or the un-normalised `joints/`, whose SMPL-H arrays hold 52
  joints of which the first 22 are used, as its motion_representation step does), y up, metres,
  20 fps; `texts/<id>.txt` lines `caption#tokens#start#end`. As the reference loader
  (`Text2MotionDataset`, text2motion's data/dataset.py), start/end of 0 or NaN mean the whole clip
  and a sub-span caption cuts `motion[int(start*20):int(end*20)]` into a clip of its own. Departures:
  the sub-clip id is `<id>_<start>_<end>` (not a random letter prefix), captions of one span share
  one clip, there is no 2-10 s length filter (the dataset builder's `check_clip` judges length),
  and the whole clip is yielded even when all its captions are sub-spans (uncaptioned).
- "bvh": Biovision hierarchy files (HIERARCHY/MOTION, as read by Blender's importer and LAFAN1's
  `extract.py`). Forward kinematics with per-joint Euler channel order, intrinsic: channels listed
  c1 c2 c3 give R = R_c1 @ R_c2 @ R_c3; a joint's global frame is its parent's times
  [R | offset]. Position channels replace the matching OFFSET component (LAFAN1 writes them on
  every joint, equal to the offsets; Blender treats the root's as its absolute position).
  Joint names map to the 22 canonical joints by `BVH_MAPS` (LAFAN1, Mixamo, CMU/cgspeed),
  detected from the names present; a namespace prefix such as `mixamorig:` is stripped.
- "joints": generic `(T, J, 3)` arrays in `.npy`/`.npz` with a JSON joint map
  (`{"fps", "up", "scale", "joints": {canonical: source name or index}, "names", "key"}`), for
  AMASS/SMPL-H joints exported by other tools, marker sets and other skeletons. Ready-made maps:
  `SMPL_H_52`, `SMPL_24`.

Axes: sources that are y up are turned z up by the proper rotation `Y_UP_TO_Z_UP`, (x, y, z) ->
(z, x, y), which takes a character facing +z with its left at +x (SMPL / HumanML3D, and the usual
BVH rest pose) to facing +x with its left at +y. The heading is otherwise left as recorded.
Canonical joints a source lacks are interpolated along the chain by the explicit `INTERPOLATION`
table (torso joints and collars); a missing head or toe joint is estimated from its neighbours
(`ESTIMATED`: the head on the line of the upper spine, a toe from its ankle, flat and along the hips'
facing) and the clip tagged `estimated:<joint>`; any other missing joint rejects the clip. Loaders do not run
`check_clip` (the dataset builder does); their own reasons are structural: shape, parse errors,
missing joints, unknown units, a mirrored (left-handed) skeleton.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from collections.abc import Iterator, Mapping
from pathlib import Path

import numpy as np

from jaxschur.human import skeleton as sk
from jaxschur.human.skeleton import FPS, JOINT_NAMES, HumanClip, Rejected

SOURCE_KINDS: tuple[str, ...] = ("humanml3d", "bvh", "joints")

# new = R @ old. Columns are the images of the old axes: +x (left) -> +y, +y (up) -> +z,
# +z (forward) -> +x. A cyclic permutation, so det = +1: a rotation, never a mirror.
Y_UP_TO_Z_UP = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
UP_AXES: dict[str, np.ndarray] = {"z": np.eye(3), "y": Y_UP_TO_Z_UP}

# Metres per file unit. CMU's ASF/AMC (`:length 0.45`) counts inches / 0.45, and cgspeed's BVH
# conversion of CMU keeps that unit.
UNITS: dict[str, float] = {"m": 1.0, "cm": 0.01, "mm": 0.001, "inch": 0.0254, "cmu": 0.0254 / 0.45}
TYPICAL_HEIGHT = 1.7  # metres; "auto" units pick the plausible unit nearest this stature

HUMANML3D_FPS = 20.0

# Canonical joints that may be missing from a source: rules tried in order, each (a, b, f) putting
# the joint at a + f * (b - a); a tuple for `a` means the mean of those joints. A rule may use a
# joint filled by another rule. Fractions are heights above the pelvis in the SMPL neutral rest pose
# (hips' midpoint -0.091, spine1 0.109, spine2 0.244, spine3 0.297, neck 0.511, head 0.576 m), so
# chained rules agree; the collar is SMPL's collar between the spine3-neck midpoint and the
# shoulder (0.7 cm off that line). Hips, knees, ankles, shoulders, elbows and wrists carry the pose
# and are never guessed; the head and toes are estimated (`ESTIMATED`), and the clip says so.
_HIPS = ("l_hip", "r_hip")
INTERPOLATION: dict[str, tuple[tuple[str | tuple[str, ...], str, float], ...]] = {
    "pelvis": ((_HIPS, "spine1", 0.455), (_HIPS, "spine2", 0.272), (_HIPS, "spine3", 0.234), (_HIPS, "neck", 0.151)),
    "spine1": (("pelvis", "spine2", 0.447), ("pelvis", "spine3", 0.367), ("pelvis", "neck", 0.213)),
    "spine2": (
        ("spine1", "spine3", 0.718),
        ("spine1", "neck", 0.336),
        ("pelvis", "spine3", 0.822),
        ("pelvis", "neck", 0.478),
    ),
    "spine3": (("spine2", "neck", 0.199), ("spine1", "neck", 0.468), ("pelvis", "neck", 0.582)),
    "neck": (("spine3", "head", 0.767), ("spine2", "head", 0.804)),
    "l_collar": ((("spine3", "neck"), "l_shoulder", 0.46), ("spine3", "l_shoulder", 0.62)),
    "r_collar": ((("spine3", "neck"), "r_shoulder", 0.46), ("spine3", "r_shoulder", 0.62)),
}

# Joints that carry pose but that some skeletons lack (15-joint sets without head or toes): estimated,
# and the clip tagged `estimated:<joint>`. The head continues the upper spine past the neck (SMPL rest
# heights, as above: spine3 0.297, spine2 0.244, neck 0.511, head 0.576 m); a toe joint sits in front of
# its ankle along the hips' horizontal facing and below it, the foot flat, at FOOT_FORWARD and
# FOOT_DOWN shin lengths (knee to ankle): the synthesiser's body (synth.py: 0.075 and 0.031 of the
# stature from ankle to toe joint) measured on its standing frames. A toe estimate cannot point the
# foot (a kick, a tiptoe) and so cannot reveal a mirrored skeleton either.
HEAD_RULES: tuple[tuple[str, str, float], ...] = (("spine3", "neck", 1.304), ("spine2", "neck", 1.243))
FOOT_FORWARD, FOOT_DOWN = 0.32, 0.135
ESTIMATED: tuple[str, ...] = ("head", "l_foot", "r_foot")
ESTIMATED_TAG = "estimated:"

# BVH joint name -> canonical joint, per skeleton family.
_LAFAN1 = {
    "pelvis": "Hips",
    "l_hip": "LeftUpLeg",
    "r_hip": "RightUpLeg",
    "l_knee": "LeftLeg",
    "r_knee": "RightLeg",
    "l_ankle": "LeftFoot",
    "r_ankle": "RightFoot",
    "l_foot": "LeftToe",
    "r_foot": "RightToe",
    "spine1": "Spine",
    "spine2": "Spine1",
    "spine3": "Spine2",
    "neck": "Neck",
    "head": "Head",
    "l_collar": "LeftShoulder",
    "r_collar": "RightShoulder",
    "l_shoulder": "LeftArm",
    "r_shoulder": "RightArm",
    "l_elbow": "LeftForeArm",
    "r_elbow": "RightForeArm",
    "l_wrist": "LeftHand",
    "r_wrist": "RightHand",
}
# CMU (cgspeed BVH): LowerBack and L/RHipJoint sit on the pelvis, Neck and both Shoulders on Spine1
# (zero offsets), so spine3 = Spine1 where the arms hang, neck = Neck1, and spine2 and the collars
# are interpolated rather than mapped to zero-length bones.
BVH_MAPS: dict[str, dict[str, str]] = {
    "lafan1": _LAFAN1,
    "mixamo": {**_LAFAN1, "l_foot": "LeftToeBase", "r_foot": "RightToeBase"},
    "cmu": {
        "pelvis": "Hips",
        "l_hip": "LeftUpLeg",
        "r_hip": "RightUpLeg",
        "l_knee": "LeftLeg",
        "r_knee": "RightLeg",
        "l_ankle": "LeftFoot",
        "r_ankle": "RightFoot",
        "l_foot": "LeftToeBase",
        "r_foot": "RightToeBase",
        "spine1": "Spine",
        "spine3": "Spine1",
        "neck": "Neck1",
        "head": "Head",
        "l_shoulder": "LeftArm",
        "r_shoulder": "RightArm",
        "l_elbow": "LeftForeArm",
        "r_elbow": "RightForeArm",
        "l_wrist": "LeftHand",
        "r_wrist": "RightHand",
    },
}

_SMPL_H_HANDS = tuple(
    f"{side}_{finger}{k}"
    for side in ("left", "right")
    for finger in ("index", "middle", "pinky", "ring", "thumb")
    for k in (1, 2, 3)
)
# Ready-made joint maps (the JSON map as a dict). AMASS convention: z up, metres; fps comes from the
# option, the map, or an `fps` / `mocap_framerate` array in the .npz.
SMPL_24: dict = {
    "up": "z",
    "scale": 1.0,
    "names": [*JOINT_NAMES, "l_hand", "r_hand"],
    "joints": {n: i for i, n in enumerate(JOINT_NAMES)},
}
SMPL_H_52: dict = {
    "up": "z",
    "scale": 1.0,
    "names": [*JOINT_NAMES, *_SMPL_H_HANDS],
    "joints": {n: i for i, n in enumerate(JOINT_NAMES)},
}
JOINT_MAPS: dict[str, dict] = {"smpl_24": SMPL_24, "smpl_h_52": SMPL_H_52}
_MAP_KEYS = ("fps", "up", "scale", "joints", "names", "key", "description")


class _Reject(ValueError):
    """A structural reason a file cannot become a clip; turned into `Rejected` by the loader."""


# --------------------------------------------------------------------------------------- shared


def _dedupe(items) -> tuple[str, ...]:
    return tuple(dict.fromkeys(i for i in items if i))


def _to_z_up(points: np.ndarray, up: str) -> np.ndarray:
    """(..., 3) in a frame with `up` as the vertical axis -> z up."""
    if up not in UP_AXES:
        raise _Reject(f"up must be one of {sorted(UP_AXES)}, got {up!r}")
    return points @ UP_AXES[up].T


def _estimate(name: str, have: dict, up: np.ndarray) -> np.ndarray | None:
    """An `ESTIMATED` joint from the joints in `have` (None while its neighbours are missing)."""
    if name == "head":
        for a, b, f in HEAD_RULES:
            if a in have and b in have:
                return have[a] + f * (have[b] - have[a])
        return None
    side = name[0]
    need = (f"{side}_ankle", f"{side}_knee", "l_hip", "r_hip")
    if not all(n in have for n in need):
        return None
    ankle, knee = have[f"{side}_ankle"], have[f"{side}_knee"]
    facing = np.cross(have["l_hip"] - have["r_hip"], up)  # (T, 3): forward for a person upright along `up`
    facing = facing / np.maximum(np.linalg.norm(facing, axis=-1, keepdims=True), 1e-9)
    shin = np.nanmedian(np.linalg.norm(knee - ankle, axis=-1))
    return ankle + shin * (FOOT_FORWARD * facing - FOOT_DOWN * up)


def fill_levelled(known: Mapping[str, np.ndarray], up: str, fps: float) -> tuple[np.ndarray, tuple[str, ...]]:
    """`fill_missing`, with a recorded spine1 first turned to where the canonical skeleton has it
    (`skeleton.lower_spine_offset`: the retargeter reads the pelvis' pitch from it), so the joints
    interpolated from it (spine2 where a map leaves it out) follow it."""
    joints, filled = fill_missing(known, up)
    angle = sk.lower_spine_offset(_to_z_up(joints, up), fps) if "spine1" in known else 0.0
    if angle == 0.0:
        return joints, filled
    return fill_missing(dict(known, spine1=sk.turn_about_hip_axis(joints, "spine1", -angle)), up)


def fill_missing(known: Mapping[str, np.ndarray], up: str = "z") -> tuple[np.ndarray, tuple[str, ...]]:
    """Canonical joints from a partial set, by `INTERPOLATION` and `ESTIMATED`.

    known: canonical name -> (T, 3), in axes whose vertical is `up` ("z" or "y"). Returns (joints
    (T, 22, 3), names that were filled in); raises `ValueError` naming the joints that are missing
    and can be neither interpolated nor estimated.
    """
    if up not in UP_AXES:
        raise _Reject(f"up must be one of {sorted(UP_AXES)}, got {up!r}")
    up_vec = UP_AXES[up].T @ np.array([0.0, 0.0, 1.0])  # the source's vertical axis
    have = dict(known)
    missing = [n for n in JOINT_NAMES if n not in have]
    filled = []
    progress = True
    while missing and progress:
        progress = False
        for name in list(missing):
            for a, b, f in INTERPOLATION.get(name, ()):
                ends = (a if isinstance(a, tuple) else (a,)) + (b,)
                if all(e in have for e in ends):
                    pa = np.mean([have[e] for e in ends[:-1]], axis=0)  # (T, 3)
                    have[name] = pa + f * (have[b] - pa)
                    break
            else:
                guess = _estimate(name, have, up_vec) if name in ESTIMATED else None
                if guess is None:
                    continue
                have[name] = guess
            missing.remove(name)
            filled.append(name)
            progress = True
    if missing:
        raise _Reject(
            f"missing joints {', '.join(missing)}: not in the joint map and not interpolable "
            f"(only {', '.join(INTERPOLATION)} can be interpolated and {', '.join(ESTIMATED)} estimated, "
            "from their neighbours)"
        )
    return np.stack([have[n] for n in JOINT_NAMES], axis=1), tuple(n for n in JOINT_NAMES if n in filled)


def estimated_tags(filled: tuple[str, ...]) -> tuple[str, ...]:
    """The clip tags saying which pose-carrying joints were estimated, not recorded."""
    return tuple(ESTIMATED_TAG + n for n in filled if n in ESTIMATED)


def _resolve_scale(scale, joints: np.ndarray) -> float:
    """Metres per unit from a number, a unit name in `UNITS`, or "auto". joints: (T, 22, 3), z up."""
    if isinstance(scale, str):
        if scale in UNITS:
            return UNITS[scale]
        if scale != "auto":
            raise _Reject(f"unknown scale {scale!r}: give metres per unit, 'auto' or one of {sorted(UNITS)}")
        finite = joints[np.isfinite(joints).all(axis=(1, 2))]
        if len(finite) == 0:
            raise _Reject("cannot tell the length unit: no frame with finite joint positions")
        heights = {u: sk.estimate_height(finite * s) for u, s in UNITS.items()}
        lo, hi = sk.HEIGHT_RANGE
        fits = [u for u, h in heights.items() if lo <= h <= hi]
        if not fits:
            seen = ", ".join(f"{h:.2f} m in {u}" for u, h in heights.items())
            raise _Reject(
                f"cannot tell the length unit: body height would be {seen}; none in {lo}-{hi} m (pass scale=)"
            )
        return UNITS[min(fits, key=lambda u: abs(math.log(heights[u] / TYPICAL_HEIGHT)))]
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not (math.isfinite(scale) and scale > 0):
        raise _Reject(f"scale must be a positive number of metres per unit, a unit name or 'auto', got {scale!r}")
    return float(scale)


def _facing(joints: np.ndarray) -> np.ndarray:
    """(T, 3) (left hip - right hip) x (neck - pelvis), unnormalised: +x for a person standing z up
    with the left hip at +y."""
    J = sk.J
    return np.cross(joints[:, J["l_hip"]] - joints[:, J["r_hip"]], joints[:, J["neck"]] - joints[:, J["pelvis"]])


def _mirrored(joints: np.ndarray) -> bool:
    """Whether left and right are swapped: the toes point backwards from the hips' facing.

    joints: (T, 22, 3). Facing = (left hip - right hip) x (neck - pelvis), which is +x for a
    person standing z up with the left hip at +y; the toes (foot - ankle) point the same way.
    """
    J = sk.J
    facing = _facing(joints)
    toes = joints[:, [J["l_foot"], J["r_foot"]]] - joints[:, [J["l_ankle"], J["r_ankle"]]]  # (T, 2, 3)
    agree = np.einsum("tc,tsc->t", facing, toes)
    agree = agree[np.isfinite(agree)]
    return bool(len(agree) and np.median(agree) < 0)


def _knees_backward(joints: np.ndarray) -> bool:
    """Whether left and right are swapped, read from the knees where the toes are estimated (and so
    always agree with the hips' facing): a bent knee lies in front of its hip-ankle line. Frames
    where a leg is straight (the hip-ankle distance over 95% of the leg) tell nothing; a clip with
    fewer than 5 bent-leg frames is not judged.

    joints: (T, 22, 3), z up."""
    J = sk.J
    facing = _facing(joints)
    facing /= np.maximum(np.linalg.norm(facing, axis=-1, keepdims=True), 1e-9)
    ahead = []
    for s in "lr":
        hip, knee, ankle = (joints[:, J[f"{s}_{n}"]] for n in ("hip", "knee", "ankle"))
        line = ankle - hip
        t = np.einsum("tc,tc->t", knee - hip, line) / np.maximum(np.einsum("tc,tc->t", line, line), 1e-12)
        off = knee - (hip + t[:, None] * line)  # from the hip-ankle line to the knee
        leg = np.linalg.norm(knee - hip, axis=-1) + np.linalg.norm(ankle - knee, axis=-1)
        bent = np.linalg.norm(line, axis=-1) < 0.95 * leg
        ahead.append(np.einsum("tc,tc->t", off, facing)[bent])
    ahead = np.concatenate(ahead)
    ahead = ahead[np.isfinite(ahead)]
    return bool(len(ahead) >= 5 and np.median(ahead) < 0)


def _finish(
    joints: np.ndarray, fps: float, scale, *, source: str, clip_id: str, path: Path, tags: tuple[str, ...] = ()
) -> HumanClip:
    """(T, 22, 3) z up in file units at `fps` -> a canonical clip: metres, 30 fps, handedness checked
    (by the toes, or by the knees where the toes are estimated)."""
    joints = joints * _resolve_scale(scale, joints)
    toes_estimated = any(t in tags for t in estimated_tags(("l_foot", "r_foot")))
    if _knees_backward(joints) if toes_estimated else _mirrored(joints):
        cue = "knees bend backwards" if toes_estimated else "toes point backwards"
        raise _Reject(
            f"left and right look mirrored ({cue} from the hips' facing): "
            "left-handed axes or swapped Left/Right joint names"
        )
    return HumanClip(
        joints=sk.resample(joints.astype(np.float64), fps, FPS).astype(np.float32),
        fps=FPS,
        source=source,
        tags=tags,
        clip_id=clip_id,
    )


def _snap_fps(fps: float) -> float:
    """1 / 0.0333333 -> 30: Frame Times are written rounded; snapping avoids a needless resample."""
    r = round(fps)
    return float(r) if r > 0 and abs(fps - r) < 1e-2 else float(fps)


def _rejected(clip_id: str, source: str, path: Path, err: BaseException) -> Rejected:
    reason = str(err) if isinstance(err, _Reject) else f"{type(err).__name__}: {err}"
    return Rejected(clip_id=clip_id, source=source, reason=reason, path=str(path))


# ------------------------------------------------------------------------------------ HumanML3D


def parse_humanml3d_text(text: str) -> list[tuple[str, float, float]]:
    """`caption#tokens#start#end` lines -> [(caption, start s, end s)]; (0, 0) means the whole clip.

    Tokens (`a/DET man/NOUN`) are dropped; NaN start/end read as 0 as the reference loader does.
    A line without tags, or with unreadable ones, is a whole-clip caption.
    """
    out = []
    for line in text.splitlines():
        parts = line.strip().split("#")
        caption = parts[0].strip()
        if not caption:
            continue
        try:
            start, end = (float(parts[2]), float(parts[3])) if len(parts) >= 4 else (0.0, 0.0)
        except ValueError:
            start, end = 0.0, 0.0
        out.append((caption, 0.0 if math.isnan(start) else start, 0.0 if math.isnan(end) else end))
    return out


def _humanml3d_file(path: Path, text_path: Path, fps: float) -> Iterator[HumanClip | Rejected]:
    name = path.stem
    try:
        joints = np.load(path, allow_pickle=False)
        if joints.ndim != 3 or joints.shape[2] != 3 or joints.shape[1] < sk.NUM_JOINTS or joints.shape[0] == 0:
            raise _Reject(f"joints must be (T, 22, 3) (or (T, 52, 3) SMPL-H), got {tuple(joints.shape)}")
        if not np.issubdtype(joints.dtype, np.number):
            raise _Reject(f"joints must be numeric, got dtype {joints.dtype}")
        lines = parse_humanml3d_text(text_path.read_text(encoding="utf-8")) if text_path.is_file() else []
    except Exception as e:  # one bad file never stops the folder
        yield _rejected(name, "humanml3d", path, e)
        return
    z = _to_z_up(joints[:, : sk.NUM_JOINTS].astype(np.float64), "y")  # (T, 22, 3)
    T = z.shape[0]

    def clip(frames: np.ndarray, captions, clip_id: str) -> HumanClip:
        return HumanClip(
            sk.resample(frames, fps, FPS).astype(np.float32), FPS, _dedupe(captions), "humanml3d", (), clip_id
        )

    yield clip(z, (c for c, s, e in lines if s == 0.0 and e == 0.0), name)
    spans: dict[tuple[float, float], list[str]] = {}
    for c, s, e in lines:
        if not (s == 0.0 and e == 0.0):
            spans.setdefault((s, e), []).append(c)
    for (s, e), captions in spans.items():
        sub_id = f"{name}_{s:g}_{e:g}"
        sub = z[int(s * fps) : int(e * fps)]  # the reference loader's slice, truncation included
        if len(sub) < 2:
            reason = f"caption span {s:g}-{e:g} s holds {len(sub)} frame(s) of a {T}-frame ({T / fps:.2f} s) clip"
            yield Rejected(sub_id, "humanml3d", reason, str(path))
        else:
            yield clip(sub, captions, sub_id)


def load_humanml3d(path, variant: str = "new_joints", fps: float = HUMANML3D_FPS) -> Iterator[HumanClip | Rejected]:
    """Clips of a HumanML3D root folder (`<path>/<variant>/*.npy`, `<path>/texts/*.txt`), sorted by id.

    path may also be one `.npy` inside `<root>/<variant>/`. variant: "new_joints" (normalised:
    frame 0 at the origin facing +z) or "joints" (as recorded). Sub-span captions yield extra clips.
    A missing folder raises at once; a bad file is a `Rejected`.
    """
    path = Path(path)
    if path.is_file():
        root, files = path.parent.parent, [path]
    else:
        root, folder = path, path / variant
        if not folder.is_dir():
            raise FileNotFoundError(f"{folder}: no such folder (a HumanML3D root holds {variant}/ and texts/)")
        files = sorted(folder.glob("*.npy"))
    return (c for f in files for c in _humanml3d_file(f, root / "texts" / f"{f.stem}.txt", fps))


# ------------------------------------------------------------------------------------------ BVH

BVH_CHANNELS = ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")


@dataclasses.dataclass(frozen=True, eq=False)
class BvhMotion:
    """A parsed BVH file. End Sites are joints named `<parent>/End` without channels."""

    names: tuple[str, ...]  # (K,) namespace prefixes (`mixamorig:`) stripped
    parents: tuple[int, ...]  # (K,) -1 for a root
    offsets: np.ndarray  # (K, 3) file units and axes
    channels: tuple[tuple[str, ...], ...]  # (K,) per joint, in file order
    frame_time: float  # seconds
    motion: np.ndarray  # (T, C) one row per frame, C = total channel count

    @property
    def fps(self) -> float:
        return _snap_fps(1.0 / self.frame_time)


def _strip_namespace(name: str) -> str:
    return name.rsplit(":", 1)[-1]


def _parse_hierarchy(tokens: list[str]):
    names, parents, offsets, channels = [], [], [], []
    stack: list[int] = []
    i = 0

    def need(k: int, what: str):
        if i + k >= len(tokens):
            raise _Reject(f"HIERARCHY ends inside {what} (truncated file?)")

    while i < len(tokens):
        tok = tokens[i]
        if tok == "HIERARCHY":
            i += 1
        elif tok in ("ROOT", "JOINT", "End"):
            need(2, tok)
            if tok != "ROOT" and not stack:
                raise _Reject(f"{tok} {tokens[i + 1]} outside any ROOT")
            if tokens[i + 2] != "{":
                raise _Reject(f"expected '{{' after {tok} {tokens[i + 1]}, got {tokens[i + 2]!r}")
            if tok == "End" and channels[stack[-1]] == "end":
                raise _Reject(f"End Site inside the End Site of {names[parents[stack[-1]]]}")
            names.append(f"{names[stack[-1]]}/End" if tok == "End" else _strip_namespace(tokens[i + 1]))
            parents.append(stack[-1] if stack else -1)
            offsets.append(None)
            channels.append("end" if tok == "End" else ())
            stack.append(len(names) - 1)
            i += 3
        elif tok == "OFFSET":
            need(3, "an OFFSET")
            if not stack:
                raise _Reject("OFFSET outside any joint")
            try:
                offsets[stack[-1]] = [float(t) for t in tokens[i + 1 : i + 4]]
            except ValueError:
                raise _Reject(
                    f"joint {names[stack[-1]]}: OFFSET is not three numbers: {tokens[i + 1 : i + 4]}"
                ) from None
            i += 4
        elif tok == "CHANNELS":
            need(1, "CHANNELS")
            if not stack or channels[stack[-1]] == "end":
                raise _Reject("CHANNELS outside a joint (End Sites have none)")
            j = stack[-1]
            try:
                n = int(tokens[i + 1])
            except ValueError:
                raise _Reject(f"joint {names[j]}: CHANNELS count {tokens[i + 1]!r} is not an integer") from None
            listed = tokens[i + 2 : i + 2 + n]
            good = next((q for q, c in enumerate(listed) if c not in BVH_CHANNELS), len(listed))
            if good < n:
                after = repr(listed[good]) if good < len(listed) else "the end of the file"
                raise _Reject(
                    f"joint {names[j]}: CHANNELS {n} but {good} channel name(s) {listed[:good]} are followed by "
                    f"{after} (wrong channel count?)"
                )
            if len(set(listed)) != n:
                raise _Reject(f"joint {names[j]}: CHANNELS repeats a channel: {listed}")
            channels[j] = tuple(listed)
            i += 2 + n
        elif tok == "}":
            if not stack:
                raise _Reject("unbalanced '}' in HIERARCHY")
            stack.pop()
            i += 1
        else:
            raise _Reject(f"unexpected {tok!r} in HIERARCHY" + (f" inside joint {names[stack[-1]]}" if stack else ""))
    if stack:
        raise _Reject(f"HIERARCHY ends with joint {names[stack[-1]]} still open (truncated file?)")
    if not names:
        raise _Reject("no ROOT in HIERARCHY")
    for name, off in zip(names, offsets):
        if off is None:
            raise _Reject(f"joint {name} has no OFFSET")
    channels = [() if c == "end" else c for c in channels]
    return tuple(names), tuple(parents), np.array(offsets, np.float64).reshape(-1, 3), tuple(channels)


def parse_bvh(text: str) -> BvhMotion:
    """BVH text -> `BvhMotion`; a malformed file raises `ValueError` saying what is wrong."""
    try:
        return _parse_bvh(text)
    except _Reject as e:
        raise ValueError(str(e)) from None


def _parse_bvh(text: str) -> BvhMotion:
    m = re.search(r"^\s*MOTION\s*$", text, re.M)
    if not m:
        raise _Reject("no MOTION section (truncated file?)")
    names, parents, offsets, channels = _parse_hierarchy(text[: m.start()].split())
    lines = text[m.end() :].splitlines()
    header: dict[str, str] = {}
    k = 0
    while k < len(lines) and len(header) < 2:
        s = lines[k].strip()
        k += 1
        if not s:
            continue
        key = "Frames" if s.startswith("Frames:") else "Frame Time" if s.startswith("Frame Time:") else None
        if key is None:
            raise _Reject(f"expected 'Frames:' and 'Frame Time:' after MOTION, got {s[:40]!r}")
        header[key] = s.split(":", 1)[1].strip()
    if len(header) < 2:
        raise _Reject("MOTION lacks 'Frames:' or 'Frame Time:' (truncated file?)")
    try:
        frames = int(header["Frames"])
        frame_time = float(header["Frame Time"])
    except ValueError:
        raise _Reject(
            f"unreadable MOTION header: Frames: {header['Frames']!r}, Frame Time: {header['Frame Time']!r}"
        ) from None
    if frames < 1:
        raise _Reject(f"Frames: {frames}, no motion")
    if not (math.isfinite(frame_time) and frame_time > 0):
        raise _Reject(f"Frame Time must be positive seconds, got {frame_time}")
    C = sum(len(c) for c in channels)
    rows = [ln.split() for ln in lines[k:] if ln.strip()]
    for r, row in enumerate(rows):
        if len(row) != C:
            if r == len(rows) - 1 and len(row) < C:
                raise _Reject(f"truncated: frame {r} has {len(row)} of {C} values")
            raise _Reject(f"frame {r} has {len(row)} values but the HIERARCHY declares {C} channels")
    if len(rows) != frames:
        what = "truncated" if len(rows) < frames else "inconsistent"
        raise _Reject(f"{what}: header says Frames: {frames}, file holds {len(rows)} frame(s)")
    try:
        motion = np.array([v for row in rows for v in row], dtype=np.float64).reshape(frames, C)  # (T, C)
    except ValueError as e:
        raise _Reject(f"non-numeric value in MOTION ({e})") from None
    return BvhMotion(names, parents, offsets, channels, frame_time, motion)


def _axis_rotations(axis: str, degrees: np.ndarray) -> np.ndarray:
    """(T,) angles about `axis` ("X", "Y" or "Z") -> (T, 3, 3) right-handed rotation matrices."""
    a = np.deg2rad(degrees)
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    rows = {
        "X": ((o, z, z), (z, c, -s), (z, s, c)),
        "Y": ((c, z, s), (z, o, z), (-s, z, c)),
        "Z": ((c, -s, z), (s, c, z), (z, z, o)),
    }[axis]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)  # (T, 3, 3)


def bvh_positions(bvh: BvhMotion) -> np.ndarray:
    """Global positions (T, K, 3) of every joint and End Site, in file units and axes.

    Vectorised over frames; joints are visited in file order, where parents precede children.
    """
    T, K = bvh.motion.shape[0], len(bvh.names)
    rot = np.empty((K, T, 3, 3))
    pos = np.empty((K, T, 3))
    col = 0
    for k in range(K):
        local_t = np.tile(bvh.offsets[k], (T, 1))  # (T, 3)
        local_r = None
        for ch in bvh.channels[k]:
            v = bvh.motion[:, col]
            col += 1
            if ch.endswith("position"):
                local_t[:, "XYZ".index(ch[0])] = v
            else:
                r = _axis_rotations(ch[0], v)
                local_r = r if local_r is None else local_r @ r  # R = R_c1 @ R_c2 @ R_c3
        if local_r is None:
            local_r = np.broadcast_to(np.eye(3), (T, 3, 3))
        p = bvh.parents[k]
        if p < 0:
            rot[k], pos[k] = local_r, local_t
        else:
            rot[k] = rot[p] @ local_r
            pos[k] = pos[p] + np.einsum("tij,tj->ti", rot[p], local_t)
    return np.moveaxis(pos, 0, 1)  # (T, K, 3)


def read_bvh_joint_map(path) -> dict[str, str]:
    """A BVH joint map from a JSON file, {canonical name: BVH joint name} (End Sites as `<parent>/End`).
    A name that is neither a `BVH_MAPS` key nor a readable map file raises ValueError saying so."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(
            f"unknown BVH joint map {str(path)!r}: not one of 'auto', {sorted(BVH_MAPS)}, "
            "nor a JSON file {canonical joint: BVH joint}"
        )
    try:
        mapping = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{p}: not a readable JSON joint map ({type(e).__name__}: {e})") from None
    if not isinstance(mapping, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in mapping.items()):
        raise ValueError(f"{p}: a BVH joint map is a JSON object of canonical joint name -> BVH joint name")
    unknown = sorted(set(mapping) - set(JOINT_NAMES))
    if unknown:
        raise ValueError(f"{p}: unknown canonical joints {unknown}; they are {list(JOINT_NAMES)}")
    return mapping


def _pick_bvh_map(names: tuple[str, ...], joint_map) -> tuple[str, Mapping[str, str]]:
    if isinstance(joint_map, Mapping):
        return "custom", joint_map
    if joint_map != "auto":
        return joint_map, BVH_MAPS[joint_map]
    # The map with the largest share of its names present (a bigger map is not a better fit: CMU
    # files hold 21 of Mixamo's 22 names but all 20 of CMU's), then the most names; ties: first.
    present = set(names)
    found = {k: sum(v in present for v in m.values()) for k, m in BVH_MAPS.items()}
    best = max(BVH_MAPS, key=lambda k: (found[k] / len(BVH_MAPS[k]), found[k]))
    return best, BVH_MAPS[best]


def load_bvh(path, scale="auto", up: str = "y", joint_map="auto") -> HumanClip | Rejected:
    """One BVH file -> a canonical clip, or `Rejected` with the reason.

    scale: metres per unit, a unit name in `UNITS`, or "auto" (the unit whose estimated stature
    is plausible and nearest 1.7 m). up: the file's vertical axis, "y" or "z". joint_map: "auto"
    (best-matching `BVH_MAPS` entry), a key of `BVH_MAPS`, or {canonical name: BVH joint name}
    (End Sites are `<parent>/End`; `iter_source` also takes the path of a JSON file of one).
    """
    path = Path(path)
    try:
        bvh = _parse_bvh(path.read_text(encoding="utf-8", errors="replace"))
        map_name, mapping = _pick_bvh_map(bvh.names, joint_map)
        index: dict[str, int] = {}
        dupes = set()
        for k, n in enumerate(bvh.names):
            if n in index:
                dupes.add(n)
            index.setdefault(n, k)
        unknown = sorted(set(mapping) - set(JOINT_NAMES))
        if unknown:
            raise _Reject(f"joint map names unknown canonical joints {unknown}")
        ambiguous = sorted(v for v in mapping.values() if v in dupes)
        if ambiguous:
            raise _Reject(f"BVH joint name(s) {ambiguous} occur more than once")
        positions = bvh_positions(bvh)  # (T, K, 3)
        known = {c: positions[:, index[n]] for c, n in mapping.items() if n in index}
        try:
            joints, filled = fill_levelled(known, up, bvh.fps)
        except _Reject as e:
            absent = ", ".join(f"{c} ({mapping[c]})" for c in JOINT_NAMES if c in mapping and mapping[c] not in index)
            raise _Reject(f"{map_name} skeleton: {e}" + (f"; BVH lacks {absent}" if absent else "")) from None
        return _finish(
            _to_z_up(joints, up),
            bvh.fps,
            scale,
            source="bvh",
            clip_id=path.stem,
            path=path,
            tags=estimated_tags(filled),
        )
    except Exception as e:  # one bad file never stops the folder
        return _rejected(path.stem, "bvh", path, e)


# --------------------------------------------------------------------------------- joint arrays


@dataclasses.dataclass(frozen=True)
class _JointMap:
    joints: dict  # canonical name -> source index (int) or name (str)
    names: tuple[str, ...] | None
    fps: float | None
    up: str
    scale: float | str
    key: str | None


def _parse_joint_map(d) -> _JointMap:
    if not isinstance(d, Mapping):
        raise _Reject(f"joint map must be a JSON object, got {type(d).__name__}")
    extra = sorted(set(d) - set(_MAP_KEYS))
    if extra:
        raise _Reject(f"joint map has unknown key(s) {extra}; allowed: {list(_MAP_KEYS)}")
    joints = d.get("joints")
    if not isinstance(joints, Mapping) or not joints:
        raise _Reject("joint map needs 'joints': {canonical name: source name or index}")
    unknown = sorted(set(joints) - set(JOINT_NAMES))
    if unknown:
        raise _Reject(f"joint map names unknown canonical joint(s) {unknown}; canonical: {list(JOINT_NAMES)}")
    for c, v in joints.items():
        if isinstance(v, bool) or not isinstance(v, (int, str)):
            raise _Reject(f"joint map: {c} -> {v!r} must be a source joint name or index")
    names = d.get("names")
    if names is not None and (not isinstance(names, (list, tuple)) or not all(isinstance(n, str) for n in names)):
        raise _Reject("joint map 'names' must be a list of source joint names")
    fps = d.get("fps")
    if fps is not None and (isinstance(fps, bool) or not isinstance(fps, (int, float)) or not fps > 0):
        raise _Reject(f"joint map 'fps' must be a positive number, got {fps!r}")
    up = d.get("up", "z")
    if up not in UP_AXES:
        raise _Reject(f"joint map 'up' must be one of {sorted(UP_AXES)}, got {up!r}")
    key = d.get("key")
    if key is not None and not isinstance(key, str):
        raise _Reject(f"joint map 'key' must be an array name, got {key!r}")
    return _JointMap(dict(joints), tuple(names) if names is not None else None, fps, up, d.get("scale", 1.0), key)


def _find_joint_map(path: Path, joint_map):
    """The map for one array file: a dict, a `JOINT_MAPS` name, a JSON path, or None (a sidecar)."""
    if isinstance(joint_map, Mapping):
        return joint_map
    if isinstance(joint_map, str) and joint_map in JOINT_MAPS:
        return JOINT_MAPS[joint_map]
    if joint_map is None:
        for cand in (path.with_suffix(".json"), path.parent / "joint_map.json"):
            if cand.is_file():
                joint_map = cand
                break
        else:
            raise _Reject(f"no joint map: pass joint_map= or put {path.stem}.json or joint_map.json beside the file")
    try:
        return json.loads(Path(joint_map).read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise _Reject(f"bad joint map {joint_map}: {type(e).__name__}: {e}") from None


def _read_array(path: Path, key: str | None):
    """-> (array, names from the file or None, fps from the file or None)."""
    if path.suffix.lower() == ".npy":
        return np.load(path, allow_pickle=False), None, None
    with np.load(path, allow_pickle=False) as z:
        files = list(z.files)
        if key is None:
            three = [f for f in files if z[f].ndim == 3]
            key = three[0] if len(three) == 1 else "joints" if "joints" in files else None
            if key is None:
                raise _Reject(f".npz holds {files}: name the (T, J, 3) array with key=")
        if key not in files:
            raise _Reject(f".npz has no array {key!r} (holds {files})")
        arr = z[key]
        names = next((tuple(str(n) for n in z[f].reshape(-1)) for f in ("joint_names", "names") if f in files), None)
        fps = next(
            (float(z[f].reshape(-1)[0]) for f in ("fps", "mocap_framerate") if f in files and z[f].size == 1), None
        )
    return arr, names, fps


def load_joints(
    path, joint_map=None, key: str | None = None, fps: float | None = None, up: str | None = None, scale=None
) -> HumanClip | Rejected:
    """One `(T, J, 3)` `.npy`/`.npz` -> a canonical clip by its joint map, or `Rejected`.

    joint_map: a dict or JSON path of the map, a `JOINT_MAPS` name, or None for `<stem>.json` or
    `joint_map.json` beside the file. key, fps, up, scale override the map's values; fps falls back
    to an `fps`/`mocap_framerate` array in the .npz, up to "z", scale to 1.0 (metres).
    """
    path = Path(path)
    try:
        jm = _parse_joint_map(_find_joint_map(path, joint_map))
        arr, file_names, file_fps = _read_array(path, key or jm.key)
        if arr.ndim != 3 or arr.shape[2] != 3 or arr.shape[0] == 0 or not np.issubdtype(arr.dtype, np.number):
            raise _Reject(f"joint array must be numeric (T, J, 3), got {tuple(arr.shape)} {arr.dtype}")
        names = jm.names if jm.names is not None else file_names
        source_index = {}
        for c, v in jm.joints.items():
            if isinstance(v, str):
                if names is None:
                    raise _Reject(f"joint map gives {c} -> {v!r} by name but has no 'names' list")
                if v not in names:
                    raise _Reject(f"joint map: {c} -> {v!r} is not among the source names")
                v = names.index(v)
            if not 0 <= v < arr.shape[1]:
                raise _Reject(f"joint map: {c} -> index {v} outside the array's {arr.shape[1]} joints")
            source_index[c] = v
        rate = fps or jm.fps or file_fps
        if rate is None:
            raise _Reject("fps unknown: give 'fps' in the joint map, fps=, or an 'fps' array in the .npz")
        if not (math.isfinite(rate) and rate > 0):
            raise _Reject(f"fps must be a positive number, got {rate!r}")
        a = arr.astype(np.float64)
        joints, filled = fill_levelled({c: a[:, i] for c, i in source_index.items()}, up or jm.up, float(rate))
        scale = scale if scale is not None else jm.scale
        return _finish(
            _to_z_up(joints, up or jm.up),
            float(rate),
            scale,
            source="joints",
            clip_id=path.stem,
            path=path,
            tags=estimated_tags(filled),
        )
    except Exception as e:  # one bad file never stops the folder
        return _rejected(path.stem, "joints", path, e)


# -------------------------------------------------------------------------------- entry point

_OPTIONS = {
    "humanml3d": ("variant", "fps"),
    "bvh": ("scale", "up", "joint_map"),
    "joints": ("joint_map", "key", "fps", "up", "scale"),
}
_SUFFIXES = {"bvh": (".bvh",), "joints": (".npy", ".npz")}


def _files(path: Path, suffixes: tuple[str, ...]) -> list[Path]:
    if path.is_file():
        return [path]
    return sorted(p for p in path.rglob("*") if p.is_file() and p.suffix.lower() in suffixes)


def iter_source(kind: str, path, **options) -> Iterator[HumanClip | Rejected]:
    """Every clip of a source as `HumanClip` or `Rejected`; path is a folder (files sorted) or a file.

    kind: one of `SOURCE_KINDS`. options: humanml3d (variant, fps), bvh (scale, up, joint_map),
    joints (joint_map, key, fps, up, scale); see `load_humanml3d`, `load_bvh`, `load_joints`.
    A wrong kind, option or path raises at once; a bad file is a `Rejected`.
    """
    if kind not in SOURCE_KINDS:
        raise ValueError(f"unknown source kind {kind!r}; choose from {SOURCE_KINDS}")
    bad = sorted(set(options) - set(_OPTIONS[kind]))
    if bad:
        raise TypeError(f"{kind} source takes options {_OPTIONS[kind]}, not {bad}")
    if options.get("up") not in (None, *UP_AXES):
        raise ValueError(f"up must be one of {sorted(UP_AXES)}, got {options['up']!r}")
    jm = options.get("joint_map")
    if kind == "bvh" and isinstance(jm, (str, Path)) and jm != "auto" and jm not in BVH_MAPS:
        options = {**options, "joint_map": read_bvh_joint_map(jm)}
    if options.get("variant", "new_joints") not in ("new_joints", "joints"):
        raise ValueError(f"HumanML3D variant must be 'new_joints' or 'joints', got {options['variant']!r}")
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file or folder")
    if kind == "humanml3d":
        return load_humanml3d(path, **options)
    load = load_bvh if kind == "bvh" else load_joints
    return (load(f, **options) for f in _files(path, _SUFFIXES[kind]))
