"""Loaders of HumanML3D, BVH and joint-array files into canonical clips (jaxschur/human/formats.py).

Every file is written here from one synthetic person (1.67 m, z up, facing +x, walking with leg,
knee and arm swing and a slow yaw) with the source's own axes, units and frame rate; each loader
must give that person back to 1e-4 m. BVH positions are checked against an independent per-frame
4x4 loop (Rodrigues rotations) and the Euler convention against scipy where it is installed.
"""

import json

import numpy as np
import pytest

from jaxschur.human import formats as F
from jaxschur.human import skeleton as sk
from jaxschur.human.skeleton import JOINT_NAMES, HumanClip, J, Rejected

TOL = 1e-4  # metres


def _rest() -> np.ndarray:
    """(22, 3) canonical rest pose: z up, facing +x, left at +y, T-pose arms, metres.

    The spine is one vertical line from spine1 up, with spine2 and neck at the first `INTERPOLATION`
    fractions, so a joint map that omits them reproduces them exactly; pelvis -> spine1 has the
    canonical skeleton's lean (`skeleton.SPINE_REST_DIRS`), so importing keeps it as it is.
    """
    lean = np.arctan2(sk.SPINE_REST_DIRS[0][0], sk.SPINE_REST_DIRS[0][2])
    p = {
        "pelvis": (0, 0, 0.95),
        "spine1": (0.11 * np.sin(lean), 0, 0.95 + 0.11 * np.cos(lean)),
        "spine3": (0, 0, 1.26),
        "head": (0, 0, 1.56),
        "l_hip": (0, 0.09, 0.86),
        "l_knee": (0.01, 0.10, 0.48),
        "l_ankle": (-0.02, 0.10, 0.08),
        "l_foot": (0.12, 0.11, 0.02),
        "l_collar": (0, 0.07, 1.42),
        "l_shoulder": (0, 0.18, 1.44),
        "l_elbow": (0, 0.44, 1.44),
        "l_wrist": (0, 0.68, 1.44),
    }
    for n in list(p):
        if n.startswith("l_"):
            x, y, z = p[n]
            p["r_" + n[2:]] = (x, -y, z)
    p = {k: np.array(v, float) for k, v in p.items()}
    ((a, b, f),) = [r for r in F.INTERPOLATION["spine2"] if r[:2] == ("spine1", "spine3")]
    p["spine2"] = p[a] + f * (p[b] - p[a])
    ((a, b, f),) = [r for r in F.INTERPOLATION["neck"] if r[:2] == ("spine3", "head")]
    p["neck"] = p[a] + f * (p[b] - p[a])
    return np.stack([p[n] for n in JOINT_NAMES])


REST = _rest()


def _rodrigues(axis, angle) -> np.ndarray:
    """(3,) axis, scalar radians -> (3, 3), written independently of the module's matrices."""
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def walk(T: int, fps: float) -> np.ndarray:
    """(T, 22, 3) canonical walking-ish motion: rigid bones, 1 m/s forward, 1 Hz stride."""
    t = np.arange(T) / fps
    ph = 2 * np.pi * t
    P = np.tile(REST, (T, 1, 1))

    def turn(idx, pivot, axis, angles):
        R = np.stack([_rodrigues(axis, a) for a in angles])  # (T, 3, 3)
        P[:, idx] = P[:, [pivot]] + np.einsum("tij,tkj->tki", R, P[:, idx] - P[:, [pivot]])

    for s, sign in (("l", 1.0), ("r", -1.0)):
        turn([J[f"{s}_ankle"], J[f"{s}_foot"]], J[f"{s}_knee"], (0, 1, 0), 0.3 * (1 - np.cos(ph + (sign < 0) * np.pi)))
        turn([J[f"{s}_knee"], J[f"{s}_ankle"], J[f"{s}_foot"]], J[f"{s}_hip"], (0, 1, 0), sign * 0.4 * np.sin(ph))
        turn([J[f"{s}_elbow"], J[f"{s}_wrist"]], J[f"{s}_shoulder"], (1, 0, 0), sign * 0.3 * np.sin(ph))
    turn(list(range(22)), J["pelvis"], (0, 0, 1), 0.3 * np.sin(ph / 2))
    P += np.stack([1.0 * t, 0 * t, 0.02 * np.sin(2 * ph)], axis=-1)[:, None]
    return P


def to_y_up(canon: np.ndarray) -> np.ndarray:
    """Canonical (x forward, y left, z up) -> the HumanML3D / BVH frame (x left, y up, z forward)."""
    return canon[..., [1, 2, 0]]


def from_y_up(points: np.ndarray) -> np.ndarray:
    return points[..., [2, 0, 1]]


def _ok(results) -> dict[str, HumanClip]:
    return {r.clip_id: r for r in results if isinstance(r, HumanClip)}


def _rejected(results) -> dict[str, Rejected]:
    return {r.clip_id: r for r in results if isinstance(r, Rejected)}


# ---------------------------------------------------------------------------------- axes, table


def test_y_up_rotation_is_proper_and_turns_facing_z_into_facing_x():
    R = F.Y_UP_TO_Z_UP
    np.testing.assert_allclose(R @ R.T, np.eye(3))
    assert np.isclose(np.linalg.det(R), 1.0)
    np.testing.assert_array_equal(R @ [0, 1, 0], [0, 0, 1])  # up
    np.testing.assert_array_equal(R @ [0, 0, 1], [1, 0, 0])  # facing
    np.testing.assert_array_equal(R @ [1, 0, 0], [0, 1, 0])  # SMPL's left


def test_interpolation_fractions_agree_with_the_smpl_spine_in_any_combination():
    """A vertical spine at SMPL heights: any interpolable subset comes back within 5 mm."""
    heights = {"pelvis": 0.0, "spine1": 0.109, "spine2": 0.244, "spine3": 0.297, "neck": 0.511, "head": 0.576}
    base = {n: np.array([[0.0, 0.0, 1.0]]) for n in JOINT_NAMES}
    for n, h in heights.items():
        base[n] = np.array([[0.0, 0.0, 1.0 + h]])
    base["l_hip"], base["r_hip"] = np.array([[0.0, 0.07, 0.909]]), np.array([[0.0, -0.07, 0.909]])
    for drop in (
        ("spine1",),
        ("spine2",),
        ("spine3",),
        ("neck",),
        ("spine1", "spine2"),
        ("spine2", "spine3"),
        ("spine1", "spine2", "spine3"),
        ("spine3", "neck"),
        ("pelvis",),
        ("pelvis", "spine1"),
    ):
        joints, filled = F.fill_missing({n: v for n, v in base.items() if n not in drop})
        assert set(filled) == set(drop)
        for n in drop:
            assert abs(joints[0, J[n], 2] - base[n][0, 2]) < 5e-3, (drop, n)
    with pytest.raises(ValueError, match="missing joints r_knee, l_wrist"):
        F.fill_missing({n: v for n, v in base.items() if n not in ("l_wrist", "r_knee")})


# ------------------------------------------------------------------------------------ HumanML3D


def _write_humanml3d(root, name, canon, lines=None, variant="new_joints"):
    (root / variant).mkdir(parents=True, exist_ok=True)
    (root / "texts").mkdir(exist_ok=True)
    np.save(root / variant / f"{name}.npy", to_y_up(canon).astype(np.float32))
    if lines is not None:
        (root / "texts" / f"{name}.txt").write_text("\n".join(lines) + "\n")


def test_humanml3d_round_trip_fps_captions_and_sub_spans(tmp_path):
    canon = walk(41, 20.0)  # 2 s at HumanML3D's 20 fps
    _write_humanml3d(
        tmp_path,
        "000001",
        canon,
        [
            "a man walks forward.#a/DET man/NOUN walk/VERB forward/ADV#0.0#0.0",
            "a person strolls ahead#a/DET person/NOUN stroll/VERB ahead/ADV#nan#nan",
            "a man walks forward.#a/DET man/NOUN walk/VERB forward/ADV#0.0#0.0",
            "he lifts his left leg#he/PRON lift/VERB his/DET left/ADJ leg/NOUN#0.5#1.5",
            "someone takes a step#someone/PRON take/VERB a/DET step/NOUN#0.5#1.5",
            "",
        ],
    )
    np.save(tmp_path / "new_joints" / "000002.npy", np.zeros((30, 22), np.float32))  # wrong shape
    _write_humanml3d(tmp_path, "000003", canon[:25])  # no text file: an uncaptioned clip
    results = list(F.iter_source("humanml3d", tmp_path))
    ok, bad = _ok(results), _rejected(results)
    assert list(ok) == ["000001", "000001_0.5_1.5", "000003"] and list(bad) == ["000002"]
    assert "(T, 22, 3)" in bad["000002"].reason and bad["000002"].source == "humanml3d"

    whole = ok["000001"]
    assert whole.captions == ("a man walks forward.", "a person strolls ahead")
    assert whole.source == "humanml3d" and whole.fps == 30.0 and whole.joints.dtype == np.float32
    assert whole.num_frames == 61  # 41 frames at 20 fps = 2 s = 61 frames at 30 fps
    np.testing.assert_allclose(whole.joints[::3], canon[::2], atol=1e-5)  # shared sample times
    np.testing.assert_allclose(whole.joints, sk.resample(canon, 20.0), atol=TOL)
    assert sk.check_clip(whole.joints, whole.fps) == []

    sub = ok["000001_0.5_1.5"]
    assert sub.captions == ("he lifts his left leg", "someone takes a step")
    np.testing.assert_allclose(sub.joints[::3], canon[10:30:2], atol=1e-5)  # motion[int(.5*20):int(1.5*20)]
    assert ok["000003"].captions == () and ok["000003"].num_frames == 37


def test_humanml3d_standing_person_ends_up_z_up_facing_plus_x(tmp_path):
    _write_humanml3d(tmp_path, "stand", np.tile(REST, (20, 1, 1)), ["stands still#stand/VERB#0#0"])
    (clip,) = F.iter_source("humanml3d", tmp_path / "new_joints" / "stand.npy")
    j = clip.joints[0]
    assert j[J["head"], 2] > j[J["pelvis"], 2] > j[J["l_ankle"], 2] > j[J["l_foot"], 2] - 0.1
    assert j[J["l_hip"], 1] > j[J["r_hip"], 1]  # left hip at +y: facing +x
    assert j[J["l_foot"], 0] > j[J["l_ankle"], 0] and j[J["r_foot"], 0] > j[J["r_ankle"], 0]  # toes forward
    np.testing.assert_allclose(j, REST, atol=1e-6)


def test_humanml3d_span_outside_the_clip_is_rejected_and_joints_variant_uses_first_22(tmp_path):
    canon = walk(30, 20.0)
    smplh = np.concatenate([canon, np.random.default_rng(0).normal(size=(30, 30, 3))], axis=1)  # (T, 52, 3)
    _write_humanml3d(tmp_path, "000007", smplh, ["walks#walk/VERB#0#0", "late#late/ADV#5.0#6.0"], variant="joints")
    results = list(F.iter_source("humanml3d", tmp_path, variant="joints"))
    ok, bad = _ok(results), _rejected(results)
    np.testing.assert_allclose(ok["000007"].joints[::3], canon[::2], atol=1e-5)
    assert "span 5-6 s holds 0 frame(s)" in bad["000007_5_6"].reason


def test_caption_parser_strips_tokens_and_reads_nan_as_whole():
    text = "A man waves.#a/DET man/NOUN wave/VERB#nan#nan\nkicks#kick/VERB#1.25#2.5\njust a caption\n\n"
    assert F.parse_humanml3d_text(text) == [
        ("A man waves.", 0.0, 0.0),
        ("kicks", 1.25, 2.5),
        ("just a caption", 0.0, 0.0),
    ]


# ------------------------------------------------------------------------------------------ BVH

ROOT6 = ("Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation")
ZXY = ("Zrotation", "Xrotation", "Yrotation")
XYZ = ("Xrotation", "Yrotation", "Zrotation")
YZX = ("Yrotation", "Zrotation", "Xrotation")
POS_ZYX = ("Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation")  # LAFAN1-style joint

# (name, parent, canonical joint it sits on or a fixed offset in cm, channels), depth-first.
LAFAN1 = [
    ("Hips", None, "pelvis", ROOT6),
    ("LeftUpLeg", "Hips", "l_hip", ZXY),
    ("LeftLeg", "LeftUpLeg", "l_knee", ZXY),
    ("LeftFoot", "LeftLeg", "l_ankle", ZXY),
    ("LeftToe", "LeftFoot", "l_foot", ZXY),
    ("RightUpLeg", "Hips", "r_hip", YZX),
    ("RightLeg", "RightUpLeg", "r_knee", YZX),
    ("RightFoot", "RightLeg", "r_ankle", YZX),
    ("RightToe", "RightFoot", "r_foot", YZX),
    ("Spine", "Hips", "spine1", POS_ZYX),
    ("Spine1", "Spine", "spine2", XYZ),
    ("Spine2", "Spine1", "spine3", XYZ),
    ("Neck", "Spine2", "neck", XYZ),
    ("Head", "Neck", "head", XYZ),
    ("LeftShoulder", "Spine2", "l_collar", XYZ),
    ("LeftArm", "LeftShoulder", "l_shoulder", XYZ),
    ("LeftForeArm", "LeftArm", "l_elbow", XYZ),
    ("LeftHand", "LeftForeArm", "l_wrist", XYZ),
    ("LeftHandThumb", "LeftHand", (3.0, 0.0, 3.0), ZXY),  # not mapped: must be ignored
    ("RightShoulder", "Spine2", "r_collar", ZXY),
    ("RightArm", "RightShoulder", "r_shoulder", ZXY),
    ("RightForeArm", "RightArm", "r_elbow", ZXY),
    ("RightHand", "RightForeArm", "r_wrist", ZXY),
]
CANON_OF = {name: at for name, _, at, _ in LAFAN1 if isinstance(at, str)}


def _offset_cm(joints, k) -> np.ndarray:
    name, parent, at, _ = joints[k]
    if not isinstance(at, str):
        return np.array(at, float)
    if parent is None:
        return np.zeros(3)
    pat = next(a for n, _, a, _ in joints if n == parent)
    return to_y_up(REST[J[at]] - REST[J[pat]]) * 100.0


def _bvh_motion(joints, T: int, fps: float, moving: bool = True) -> np.ndarray:
    """(T, C) channel values in cm / degrees, columns in file order."""
    rng = np.random.default_rng(1)
    t = np.arange(T) / fps
    cols = []
    for k, (name, parent, at, channels) in enumerate(joints):
        for ch in channels:
            if ch.endswith("position"):
                i = "XYZ".index(ch[0])
                v = (to_y_up(REST[J["pelvis"]]) * 100.0)[i] if parent is None else _offset_cm(joints, k)[i]
                cols.append(v + (100.0 * t if parent is None and ch == "Zposition" and moving else 0 * t))
            else:
                cols.append(25.0 * np.sin(2 * np.pi * 0.8 * t + rng.uniform(0, 2 * np.pi)) if moving else 0 * t)
    return np.stack(cols, axis=-1)


def write_bvh(path, joints, motion, fps, unit_scale=1.0, rename=lambda n: n):
    """BVH text; offsets and positions are given in cm and written times `unit_scale`."""
    children = {n: [c for c, p, _, _ in joints if p == n] for n, _, _, _ in joints}
    index = {n: k for k, (n, _, _, _) in enumerate(joints)}
    out = ["HIERARCHY"]

    def emit(name, depth):
        pad = "\t" * depth
        k = index[name]
        _, parent, _, channels = joints[k]
        out.append(f"{pad}{'ROOT' if parent is None else 'JOINT'} {rename(name)}")
        out.append(pad + "{")
        off = _offset_cm(joints, k) * unit_scale
        out.append(f"{pad}\tOFFSET {off[0]:.6f} {off[1]:.6f} {off[2]:.6f}")
        out.append(f"{pad}\tCHANNELS {len(channels)} {' '.join(channels)}")
        for c in children[name]:
            emit(c, depth + 1)
        if not children[name]:
            end = f"{3 * unit_scale:.6f}"
            out.extend([f"{pad}\tEnd Site", pad + "\t{", f"{pad}\t\tOFFSET 0.0 {end} {end}", pad + "\t}"])
        out.append(pad + "}")

    emit(joints[0][0], 0)
    is_pos = np.array([ch.endswith("position") for _, _, _, chs in joints for ch in chs])
    values = np.where(is_pos, motion * unit_scale, motion)
    out += ["MOTION", f"Frames: {len(motion)}", f"Frame Time: {1.0 / fps:.7f}"]
    out += [" ".join(f"{v:.6f}" for v in row) for row in values]
    path.write_text("\n".join(out) + "\n")
    return path


def fk_loop(joints, motion) -> np.ndarray:
    """(T, K, 3) by a per-frame loop of 4x4 transforms: channels applied left to right as listed."""
    T, K = len(motion), len(joints)
    index = {n: k for k, (n, _, _, _) in enumerate(joints)}
    out = np.zeros((T, K, 3))
    for t in range(T):
        col, G = 0, [None] * K
        for k, (name, parent, _, channels) in enumerate(joints):
            M = np.eye(4)
            M[:3, 3] = _offset_cm(joints, k)
            for ch in channels:
                v = motion[t, col]
                col += 1
                if ch.endswith("position"):
                    M["XYZ".index(ch[0]), 3] = v
                else:
                    M[:3, :3] = M[:3, :3] @ _rodrigues(np.eye(3)["XYZ".index(ch[0])], np.deg2rad(v))
            G[k] = M if parent is None else G[index[parent]] @ M
            out[t, k] = G[k][:3, 3]
    return out


def _expected_canonical(joints, motion) -> np.ndarray:
    """(T, 22, 3) metres, z up, of a LAFAN1-named hierarchy by `fk_loop`."""
    pos = fk_loop(joints, motion)  # (T, K, 3) cm, y up
    names = [n for n, _, _, _ in joints]
    bvh_name = {c: n for n, c in CANON_OF.items()}
    return np.stack([from_y_up(pos[:, names.index(bvh_name[c])]) * 0.01 for c in JOINT_NAMES], axis=1)


def test_bvh_all_zero_rotations_give_the_offsets_summed(tmp_path):
    motion = _bvh_motion(LAFAN1, 3, 30.0, moving=False)
    path = write_bvh(tmp_path / "rest.bvh", LAFAN1, motion, 30.0)
    bvh = F.parse_bvh(path.read_text())
    pos = F.bvh_positions(bvh)  # (T, K, 3) file units and axes
    summed = {}
    for k, (name, parent, _, _) in enumerate(LAFAN1):
        summed[name] = to_y_up(REST[J["pelvis"]]) * 100 if parent is None else summed[parent] + _offset_cm(LAFAN1, k)
        np.testing.assert_allclose(pos[:, bvh.names.index(name)], np.tile(summed[name], (3, 1)), atol=1e-5)
    assert "LeftToe/End" in bvh.names and bvh.fps == 30.0
    clip = F.load_bvh(path)
    assert isinstance(clip, HumanClip), clip
    np.testing.assert_allclose(clip.joints[0], REST, atol=1e-6)  # metres, z up, facing +x, LAFAN1 map


@pytest.mark.parametrize("unit", ["cm", "m", "inch"])
def test_bvh_round_trip_against_independent_fk(tmp_path, unit):
    motion = _bvh_motion(LAFAN1, 61, 60.0)  # 1 s at 60 fps, five Euler orders
    path = write_bvh(tmp_path / "walk.bvh", LAFAN1, motion, 60.0, unit_scale=0.01 / F.UNITS[unit])
    clip = F.load_bvh(path)  # scale="auto" must find the unit
    assert isinstance(clip, HumanClip), clip
    assert clip.source == "bvh" and clip.clip_id == "walk" and clip.captions == () and clip.num_frames == 31
    expected = _expected_canonical(LAFAN1, motion)  # (61, 22, 3)
    np.testing.assert_allclose(clip.joints, expected[::2], atol=TOL)
    lengths = sk.bone_lengths(clip.joints)
    np.testing.assert_allclose(lengths, np.tile(sk.bone_lengths(REST[None])[0], (31, 1)), atol=TOL)
    assert sk.check_clip(clip.joints, clip.fps) == []
    explicit = F.load_bvh(path, scale=F.UNITS[unit])
    np.testing.assert_allclose(explicit.joints, clip.joints, atol=1e-6)


def test_bvh_euler_channels_are_intrinsic_as_scipy_says(tmp_path):
    Rotation = pytest.importorskip("scipy.spatial.transform").Rotation
    angles = np.array([[30.0, -50.0, 70.0], [-10.0, 80.0, 5.0]])
    for order in ("ZXY", "XYZ", "YZX", "ZYX"):
        chans = " ".join(f"{a}rotation" for a in order)
        rows = "\n".join(" ".join(["1 2 3"] + [f"{v}" for v in a]) for a in angles)
        text = f"""HIERARCHY
ROOT A
{{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition {chans}
  End Site
  {{
    OFFSET 0.3 0.5 0.7
  }}
}}
MOTION
Frames: 2
Frame Time: 0.05
{rows}
"""
        pos = F.bvh_positions(F.parse_bvh(text))
        for t in range(2):
            R = Rotation.from_euler(order, angles[t], degrees=True).as_matrix()  # upper case: intrinsic
            np.testing.assert_allclose(pos[t, 1], np.array([1, 2, 3]) + R @ [0.3, 0.5, 0.7], atol=1e-9)


def test_bvh_mixamo_and_cmu_names_are_detected(tmp_path):
    motion = _bvh_motion(LAFAN1, 31, 30.0)
    lafan = F.load_bvh(write_bvh(tmp_path / "lafan.bvh", LAFAN1, motion, 30.0))
    rename = {"LeftToe": "LeftToeBase", "RightToe": "RightToeBase"}
    mixamo = F.load_bvh(
        write_bvh(tmp_path / "mixamo.bvh", LAFAN1, motion, 30.0, rename=lambda n: "mixamorig:" + rename.get(n, n))
    )
    np.testing.assert_allclose(mixamo.joints, lafan.joints, atol=1e-6)

    # CMU (cgspeed): LHipJoint and LowerBack on the pelvis, Neck and Shoulders on Spine1, CMU units.
    cmu = [
        ("Hips", None, "pelvis", ROOT6),
        ("LHipJoint", "Hips", "pelvis", ZXY),
        ("LeftUpLeg", "LHipJoint", "l_hip", ZXY),
        ("LeftLeg", "LeftUpLeg", "l_knee", ZXY),
        ("LeftFoot", "LeftLeg", "l_ankle", ZXY),
        ("LeftToeBase", "LeftFoot", "l_foot", ZXY),
        ("RHipJoint", "Hips", "pelvis", ZXY),
        ("RightUpLeg", "RHipJoint", "r_hip", ZXY),
        ("RightLeg", "RightUpLeg", "r_knee", ZXY),
        ("RightFoot", "RightLeg", "r_ankle", ZXY),
        ("RightToeBase", "RightFoot", "r_foot", ZXY),
        ("LowerBack", "Hips", "pelvis", ZXY),
        ("Spine", "LowerBack", "spine1", ZXY),
        ("Spine1", "Spine", "spine3", ZXY),
        ("Neck", "Spine1", "spine3", ZXY),
        ("Neck1", "Neck", "neck", ZXY),
        ("Head", "Neck1", "head", ZXY),
        ("LeftShoulder", "Spine1", "spine3", ZXY),
        ("LeftArm", "LeftShoulder", "l_shoulder", ZXY),
        ("LeftForeArm", "LeftArm", "l_elbow", ZXY),
        ("LeftHand", "LeftForeArm", "l_wrist", ZXY),
        ("RightShoulder", "Spine1", "spine3", ZXY),
        ("RightArm", "RightShoulder", "r_shoulder", ZXY),
        ("RightForeArm", "RightArm", "r_elbow", ZXY),
        ("RightHand", "RightForeArm", "r_wrist", ZXY),
    ]
    path = write_bvh(
        tmp_path / "cmu.bvh", cmu, _bvh_motion(cmu, 31, 30.0, moving=False), 30.0, unit_scale=0.01 / F.UNITS["cmu"]
    )
    clip = F.load_bvh(path)
    assert isinstance(clip, HumanClip), clip
    j = clip.joints[0]
    collars = [J["l_collar"], J["r_collar"]]
    others = [i for i in range(22) if i not in collars]
    np.testing.assert_allclose(j[others], REST[others], atol=TOL)  # spine2 interpolated onto the line
    mid = 0.5 * (REST[J["spine3"]] + REST[J["neck"]])
    np.testing.assert_allclose(j[J["l_collar"]], mid + 0.46 * (REST[J["l_shoulder"]] - mid), atol=TOL)


def test_bvh_joint_map_from_a_json_file(tmp_path):
    """`--joint-map MAP.json` (iter_source's joint_map as a path): renamed joints load as the built-in
    map's would; a missing file, bad JSON or unknown canonical names are clear errors before any file."""
    import json

    motion = _bvh_motion(LAFAN1, 31, 30.0)
    lafan = F.load_bvh(write_bvh(tmp_path / "lafan.bvh", LAFAN1, motion, 30.0))
    (tmp_path / "x").mkdir()
    renamed = write_bvh(tmp_path / "x" / "renamed.bvh", LAFAN1, motion, 30.0, rename=lambda n: "J_" + n)
    mapping = {k: "J_" + v for k, v in F.BVH_MAPS["lafan1"].items()}
    (tmp_path / "map.json").write_text(json.dumps(mapping))
    (clip,) = F.iter_source("bvh", renamed.parent, joint_map=tmp_path / "map.json")
    np.testing.assert_allclose(clip.joints, lafan.joints, atol=1e-6)
    (clip,) = F.iter_source("bvh", renamed, joint_map=str(tmp_path / "map.json"))
    assert isinstance(clip, HumanClip)
    with pytest.raises(ValueError, match="unknown BVH joint map"):
        F.iter_source("bvh", renamed, joint_map="nosuch.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="not a readable JSON joint map"):
        F.iter_source("bvh", renamed, joint_map=tmp_path / "bad.json")
    (tmp_path / "odd.json").write_text(json.dumps({"tail": "J_Hips"}))
    with pytest.raises(ValueError, match="unknown canonical joints"):
        F.iter_source("bvh", renamed, joint_map=tmp_path / "odd.json")


def test_malformed_bvh_files_are_rejected_and_the_rest_still_load(tmp_path):
    good = write_bvh(tmp_path / "a_good.bvh", LAFAN1, _bvh_motion(LAFAN1, 31, 30.0), 30.0).read_text()
    lines = good.splitlines()
    (tmp_path / "b_truncated.bvh").write_text("\n".join(lines[:-5]) + "\n" + lines[-5][: len(lines[-5]) // 2])
    (tmp_path / "c_few_frames.bvh").write_text("\n".join(lines[:-5]) + "\n")
    zxy = "Zrotation Xrotation Yrotation"
    (tmp_path / "d_channels.bvh").write_text(good.replace(f"CHANNELS 3 {zxy}", f"CHANNELS 4 {zxy}", 1))
    row = lines[-3].split()
    (tmp_path / "e_nonnumeric.bvh").write_text(
        "\n".join(lines[:-3] + [" ".join(row[:1] + ["abc"] + row[2:])] + lines[-2:])
    )
    (tmp_path / "f_no_motion.bvh").write_text(good.split("MOTION")[0][:-40])
    tiny = write_bvh(tmp_path / "g_units.bvh", LAFAN1, _bvh_motion(LAFAN1, 31, 30.0), 30.0, unit_scale=1e-4)
    (tmp_path / "h_extra_values.bvh").write_text(good.replace(lines[-1], lines[-1] + " 1.0"))
    (tmp_path / "i_no_wrist.bvh").write_text(good.replace("LeftHand\n", "LeftPalm\n").replace("LeftHand ", "LeftPalm "))
    C = sum(len(chs) for _, _, _, chs in LAFAN1)
    results = list(F.iter_source("bvh", tmp_path))
    assert [r.clip_id for r in results] == sorted(p.stem for p in tmp_path.glob("*.bvh"))
    ok, bad = _ok(results), _rejected(results)
    assert list(ok) == ["a_good"] and tiny.stem in bad
    expect = {
        "b_truncated": "truncated: frame 26 has",
        "c_few_frames": "truncated: header says Frames: 31, file holds 26",
        "d_channels": "CHANNELS 4 but 3 channel name(s)",
        "e_nonnumeric": "non-numeric value in MOTION",
        "f_no_motion": "no MOTION section",
        "g_units": "cannot tell the length unit",
        "h_extra_values": f"frame 30 has {C + 1} values but the HIERARCHY declares {C} channels",
        "i_no_wrist": "l_wrist (LeftHand)",
    }
    for name, words in expect.items():
        assert words in bad[name].reason, (name, bad[name].reason)
        assert bad[name].source == "bvh" and bad[name].path.endswith(f"{name}.bvh")


# --------------------------------------------------------------------------------- joint arrays

SOURCE_NAMES = ["nose", *[f"src_{n}" for n in reversed(JOINT_NAMES)], "l_tip", "r_tip"]  # foreign order, extras


def _foreign(canon: np.ndarray) -> np.ndarray:
    """Canonical (T, 22, 3) -> a y-up millimetre skeleton in `SOURCE_NAMES` order."""
    T = canon.shape[0]
    out = np.zeros((T, len(SOURCE_NAMES), 3))
    for i, n in enumerate(JOINT_NAMES):
        out[:, SOURCE_NAMES.index(f"src_{n}")] = canon[:, i]
    out[:, 0] = canon[:, J["head"]] + [0.1, 0, 0]
    out[:, -2:] = canon[:, [J["l_wrist"], J["r_wrist"]]] + [0, 0, -0.1]
    return to_y_up(out) * 1000.0


def _map(omit=(), by_index=("l_knee",), **kw):
    joints = {
        n: (SOURCE_NAMES.index(f"src_{n}") if n in by_index else f"src_{n}") for n in JOINT_NAMES if n not in omit
    }
    return {"fps": 60, "up": "y", "scale": 0.001, "names": SOURCE_NAMES, "joints": joints, **kw}


def test_joint_arrays_with_maps_interpolation_and_rejections(tmp_path):
    canon = walk(61, 60.0)
    src = _foreign(canon).astype(np.float32)
    np.save(tmp_path / "a_walk.npy", src)
    (tmp_path / "a_walk.json").write_text(json.dumps(_map(omit=("spine2", "neck"))))
    np.savez(tmp_path / "b_walk.npz", positions=src, fps=np.float32(60.0))
    (tmp_path / "b_walk.json").write_text(json.dumps({k: v for k, v in _map().items() if k != "fps"}))
    np.save(tmp_path / "c_no_wrist.npy", src)
    (tmp_path / "c_no_wrist.json").write_text(json.dumps(_map(omit=("l_wrist",))))
    np.save(tmp_path / "d_shape.npy", src[:, :, :2])
    np.save(tmp_path / "e_bad_json.npy", src)
    (tmp_path / "e_bad_json.json").write_text('{"fps": 60, "joints": {')
    np.save(tmp_path / "f_typo.npy", src)
    (tmp_path / "f_typo.json").write_text(json.dumps(_map(omit=("pelvis",)) | {"joints": {"pelvsi": "src_pelvis"}}))
    np.save(tmp_path / "g_no_map.npy", src)
    np.save(tmp_path / "h_mirrored.npy", src * [-1.0, 1.0, 1.0])  # x is the left axis of the y-up source
    (tmp_path / "h_mirrored.json").write_text(json.dumps(_map()))
    (tmp_path / "d_shape.json").write_text(json.dumps(_map()))

    results = list(F.iter_source("joints", tmp_path))
    ok, bad = _ok(results), _rejected(results)
    assert list(ok) == ["a_walk", "b_walk"]
    for clip in ok.values():
        assert clip.source == "joints" and clip.num_frames == 31 and clip.fps == 30.0
        np.testing.assert_allclose(clip.joints, canon[::2], atol=TOL)  # spine2, neck rebuilt in a_walk
        assert sk.check_clip(clip.joints, clip.fps) == []
    expect = {
        "c_no_wrist": "missing joints l_wrist",
        "d_shape": "(T, J, 3), got (61, 25, 2)",
        "e_bad_json": "bad joint map",
        "f_typo": "unknown canonical joint(s) ['pelvsi']",
        "g_no_map": "no joint map",
        "h_mirrored": "mirrored",
    }
    assert set(bad) == set(expect)
    for name, words in expect.items():
        assert words in bad[name].reason, (name, bad[name].reason)


FIFTEEN = ("pelvis", "l_hip", "r_hip", "l_knee", "r_knee", "l_ankle", "r_ankle", "spine3", "neck")
FIFTEEN += ("l_shoulder", "r_shoulder", "l_elbow", "r_elbow", "l_wrist", "r_wrist")


def test_fifteen_joints_without_head_or_toes_are_estimated_and_tagged(tmp_path):
    """A 15-joint skeleton (no head, toes, collars or lower spine; y up, millimetres) loads: the head
    continues the spine3 -> neck line by `HEAD_RULES`, each toe sits FOOT_FORWARD shins ahead of its
    ankle along the hips' facing and FOOT_DOWN shins below it, the clip is tagged with the estimated
    joints, and the recorded joints come through untouched; a mirrored one is refused (by its knees),
    and a skeleton that lacks a wrist still fails."""
    canon = walk(61, 60.0)
    np.save(tmp_path / "fifteen.npy", _foreign(canon).astype(np.float32))
    omit = tuple(n for n in JOINT_NAMES if n not in FIFTEEN)
    assert len(FIFTEEN) == 15 and set(omit) >= {"head", "l_foot", "r_foot"}
    (tmp_path / "fifteen.json").write_text(json.dumps(_map(omit=omit)))
    (clip,) = F.iter_source("joints", tmp_path)
    assert isinstance(clip, HumanClip), clip
    assert set(clip.tags) == {"estimated:head", "estimated:l_foot", "estimated:r_foot"}  # not the torso joints
    j, ref = clip.joints.astype(np.float64), canon[::2]
    for n in FIFTEEN:
        np.testing.assert_allclose(j[:, J[n]], ref[:, J[n]], atol=TOL)
    ((a, b, f), *_) = F.HEAD_RULES
    np.testing.assert_allclose(j[:, J["head"]], ref[:, J[a]] + f * (ref[:, J[b]] - ref[:, J[a]]), atol=TOL)
    facing = np.cross(ref[:, J["l_hip"]] - ref[:, J["r_hip"]], [0.0, 0.0, 1.0])
    facing /= np.linalg.norm(facing, axis=-1, keepdims=True)
    for s in "lr":
        toe = j[:, J[f"{s}_foot"]] - ref[:, J[f"{s}_ankle"]]
        shin = np.median(np.linalg.norm(ref[:, J[f"{s}_knee"]] - ref[:, J[f"{s}_ankle"]], axis=-1))
        np.testing.assert_allclose(np.einsum("tc,tc->t", toe, facing), F.FOOT_FORWARD * shin, atol=TOL)
        np.testing.assert_allclose(toe[:, 2], -F.FOOT_DOWN * shin, atol=TOL)  # flat, below the ankle
    assert sk.check_clip(clip.joints, clip.fps) == []
    # z-up input gives the same clip (the estimate follows the source's vertical axis)
    (tmp_path / "fifteen.json").write_text(json.dumps(_map(omit=omit, up="z", scale=1.0)))
    np.save(tmp_path / "fifteen.npy", (from_y_up(_foreign(canon)) / 1000.0).astype(np.float32))
    (again,) = F.iter_source("joints", tmp_path)
    np.testing.assert_allclose(again.joints, clip.joints, atol=TOL)
    with pytest.raises(ValueError, match="missing joints l_wrist"):
        F.fill_missing({n: ref[:, J[n]] for n in FIFTEEN if n != "l_wrist"})
    # the handedness is still checked, by the knees (estimated toes always agree with the hips)
    np.save(tmp_path / "fifteen.npy", (from_y_up(_foreign(canon)) / 1000.0 * [1.0, -1.0, 1.0]).astype(np.float32))
    (mirrored,) = F.iter_source("joints", tmp_path)
    assert isinstance(mirrored, Rejected) and "knees bend backwards" in mirrored.reason, mirrored


def test_joint_map_options_override_and_ready_made_smpl_maps(tmp_path):
    canon = walk(31, 30.0)
    smplh = np.concatenate([canon, np.zeros((31, 30, 3))], axis=1)  # (T, 52, 3) z up, metres
    np.save(tmp_path / "amass.npy", smplh)
    clip = F.load_joints(tmp_path / "amass.npy", joint_map="smpl_h_52", fps=30)
    np.testing.assert_allclose(clip.joints, canon, atol=1e-6)
    np.savez(tmp_path / "smpl24.npz", joints=smplh[:, :24], mocap_framerate=np.array(60.0), betas=np.zeros(10))
    clip = F.load_joints(tmp_path / "smpl24.npz", joint_map=F.SMPL_24)
    assert clip.num_frames == 16  # fps from the file's mocap_framerate
    np.testing.assert_allclose(clip.joints, canon[::2], atol=1e-6)
    # a y-up millimetre file under a z-up metre map: options win
    np.save(tmp_path / "yup.npy", to_y_up(smplh) * 1000)
    clip = F.load_joints(tmp_path / "yup.npy", joint_map=F.SMPL_H_52, fps=30, up="y", scale="auto")
    np.testing.assert_allclose(clip.joints, canon, atol=1e-5)
    assert "fps unknown" in F.load_joints(tmp_path / "amass.npy", joint_map="smpl_h_52").reason


def test_iter_source_rejects_bad_calls_at_once(tmp_path):
    with pytest.raises(ValueError, match="unknown source kind"):
        F.iter_source("fbx", tmp_path)
    with pytest.raises(TypeError, match="not \\['fps'\\]"):
        F.iter_source("bvh", tmp_path, fps=30)
    with pytest.raises(FileNotFoundError):
        F.iter_source("bvh", tmp_path / "nope")
    with pytest.raises(FileNotFoundError, match="new_joints"):
        F.iter_source("humanml3d", tmp_path)
    with pytest.raises(ValueError, match="up must be"):
        F.iter_source("joints", tmp_path, up="x")
    assert list(F.iter_source("joints", tmp_path, up=None, fps=None)) == []  # None: the map decides
    path = write_bvh(tmp_path / "rest.bvh", LAFAN1, _bvh_motion(LAFAN1, 2, 30.0, moving=False), 30.0)
    assert "up must be one of" in F.load_bvh(path, up="x").reason  # a direct call: Rejected, no raise
    assert F.SOURCE_KINDS == ("humanml3d", "bvh", "joints")


def _turn_spine(joints: np.ndarray, degrees: dict) -> np.ndarray:
    """Spine joints turned about the hip axis through the pelvis (positive: forward), written here
    with `_rodrigues`, independently of the module."""
    out = joints.copy()
    for t in range(len(joints)):
        for name, deg in degrees.items():
            R = _rodrigues(joints[t, J["l_hip"]] - joints[t, J["r_hip"]], np.radians(deg))
            out[t, J[name]] = joints[t, J["pelvis"]] + R @ (joints[t, J[name]] - joints[t, J["pelvis"]])
    return out


def test_a_skeletons_lower_spine_is_levelled_to_the_canonical_one(tmp_path):
    """A capture whose first spine joint sits 25 degrees behind the canonical one (LAFAN1's ~26)
    comes in with it where the canonical skeleton has it, every other joint untouched; a clip that
    never stands upright is left as it is; so is a canonical one."""
    canon = walk(90, 30.0)
    back = _turn_spine(canon, {"spine1": -25.0})
    angle = sk.lower_spine_offset(back, 30.0)
    assert np.degrees(angle) == pytest.approx(-25.0, abs=0.5)
    np.testing.assert_allclose(sk.turn_about_hip_axis(back, "spine1", -angle), canon[:, J["spine1"]], atol=3e-3)
    assert sk.lower_spine_offset(canon, 30.0) == 0.0
    # bent forward 30 degrees at the hips all clip long: no upright frame to read the offset from
    bent = canon.copy()
    upper = [
        J[n] for n in JOINT_NAMES if n not in ("pelvis", "l_hip", "r_hip") and n[2:] not in ("knee", "ankle", "foot")
    ]
    R = _rodrigues((0, 1, 0), np.radians(30.0))
    bent[:, upper] = bent[:, [J["pelvis"]]] + (bent[:, upper] - bent[:, [J["pelvis"]]]) @ R.T
    bent = _turn_spine(bent, {"spine1": -25.0})
    assert sk.lower_spine_offset(bent, 30.0) == 0.0
    # through an importer (the joint-array reader; BVH files take the same step), also with a map that
    # leaves spine2 out: interpolated after the levelling, it follows the levelled spine1
    np.save(tmp_path / "back.npy", _foreign(back).astype(np.float32))
    (tmp_path / "back.json").write_text(json.dumps(_map() | {"fps": 30}))
    np.save(tmp_path / "back_no_spine2.npy", _foreign(back).astype(np.float32))
    (tmp_path / "back_no_spine2.json").write_text(json.dumps(_map(omit=("spine2",)) | {"fps": 30}))
    np.save(tmp_path / "bent.npy", _foreign(bent).astype(np.float32))
    (tmp_path / "bent.json").write_text(json.dumps(_map() | {"fps": 30}))
    got = _ok(F.iter_source("joints", tmp_path))
    for name in ("back", "back_no_spine2"):
        np.testing.assert_allclose(got[name].joints, canon, atol=5e-3)
    np.testing.assert_allclose(got["bent"].joints, bent, atol=1e-5)  # read as it is
    # a trunk leaning sideways is not upright: it gives no offset
    side = canon.copy()
    R = _rodrigues((1, 0, 0), np.radians(30.0))
    side[:, upper] = side[:, [J["pelvis"]]] + (side[:, upper] - side[:, [J["pelvis"]]]) @ R.T
    assert sk.lower_spine_offset(_turn_spine(side, {"spine1": -25.0}), 30.0) == 0.0
