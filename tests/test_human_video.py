"""Video motion capture (jaxschur.human.video): rendered videos of a capsule person through BlazePose.

No real video ships, so the tests render one: a procedural 22-joint person (walking, waving,
squatting) drawn as skin / shirt / trouser capsules by MuJoCo's offscreen renderer on a plain floor,
written as a 320x240 mp4 by opencv. Thresholds that can fail: detection rate, elbow-angle
correlation with the rendered motion, constant bone lengths, forward root motion of the walk, and
a clear rejection (not a crash) for empty, corrupt, truncated and person-less videos.
"""

import os

from jaxschur.gl import configure_mujoco_gl  # noqa: E402

configure_mujoco_gl()  # before the first `import mujoco`

import numpy as np  # noqa: E402
import pytest  # noqa: E402

pytest.importorskip("mediapipe", reason="mediapipe not installed (make setup installs mediapipe==0.10.21 --no-deps)")
cv2 = pytest.importorskip("cv2")
mujoco = pytest.importorskip("mujoco")

from jaxschur.human import skeleton as S  # noqa: E402
from jaxschur.human import video as V  # noqa: E402
from jaxschur.human.skeleton import J  # noqa: E402


def _rot_y(a):  # pitch about the lateral axis (y is left)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def puppet_joints(action, T=60, fps=30.0):
    """Procedural 22-joint motion (T,22,3), z up, facing +x, left +y."""
    t = np.arange(T) / fps
    out = np.zeros((T, 22, 3))
    for k, tk in enumerate(t):
        ph = 2 * np.pi * 1.0 * tk
        root = np.array([0.0, 0.0, 0.93])
        hip_p = {"l": 0.0, "r": 0.0}
        knee = {"l": 0.05, "r": 0.05}
        sh = {"l": (0.1, 0.15), "r": (0.1, 0.15)}
        elb = {"l": 0.3, "r": 0.3}  # (pitch fwd, abduct), elbow bend
        if action == "walk":
            root = np.array([0.9 * tk, 0.0, 0.92 + 0.015 * np.cos(2 * ph)])
            hip_p = {"l": 0.45 * np.sin(ph), "r": -0.45 * np.sin(ph)}
            knee = {"l": 0.1 + 0.5 * max(0, np.sin(ph + 1.2)), "r": 0.1 + 0.5 * max(0, -np.sin(ph + 1.2))}
            sh = {"l": (-0.35 * np.sin(ph), 0.12), "r": (0.35 * np.sin(ph), 0.12)}
            elb = {"l": 0.35 + 0.2 * np.sin(ph), "r": 0.35 - 0.2 * np.sin(ph)}
        elif action == "wave":
            sh = {"l": (0.05, 0.15), "r": (0.0, 2.5)}
            elb = {"l": 0.2, "r": 1.2 + 0.6 * np.sin(2 * np.pi * 1.5 * tk)}  # forearm swings about 70 deg bend, 1.5 Hz
        elif action == "squat":
            d = 0.5 * (1 - np.cos(ph))  # 0..1..0 once per second
            hip_p = {"l": 1.3 * d, "r": 1.3 * d}
            knee = {"l": 2.0 * d + 0.05, "r": 2.0 * d + 0.05}
            sh = {"l": (1.4 * d, 0.1), "r": (1.4 * d, 0.1)}
            elb = {"l": 0.2, "r": 0.2}
            # keep the feet on the ground: pelvis height from the leg chain
            th, kn = 1.3 * d, 2.0 * d + 0.05
            root = np.array([0.1 * d, 0.0, 0.06 + 0.42 * np.cos(th) + 0.42 * np.cos(th - kn) + 0.02])
        out[k, J["pelvis"]] = root
        for s, sy in (("l", 1), ("r", -1)):
            hip = root + [0, sy * 0.09, -0.05]
            Rt = _rot_y(-hip_p[s])  # positive hip_p swings the thigh forward (+x)
            kn = hip + Rt @ [0, 0, -0.42]
            Rs = Rt @ _rot_y(knee[s])  # knee bends the shin backward
            an = kn + Rs @ [0, 0, -0.42]
            ft = an + np.array([0.13, 0, -0.05])
            out[k, J[f"{s}_hip"]], out[k, J[f"{s}_knee"]], out[k, J[f"{s}_ankle"]], out[k, J[f"{s}_foot"]] = (
                hip,
                kn,
                an,
                ft,
            )
        lean = 0.35 * (0.5 * (1 - np.cos(ph))) if action == "squat" else 0.0
        Rl = _rot_y(lean)
        for name, h in (("spine1", 0.10), ("spine2", 0.23), ("spine3", 0.36), ("neck", 0.52), ("head", 0.65)):
            out[k, J[name]] = root + Rl @ [0, 0, h]
        for s, sy in (("l", 1), ("r", -1)):
            out[k, J[f"{s}_collar"]] = root + Rl @ [0, sy * 0.07, 0.46]
            shp = root + Rl @ [0, sy * 0.18, 0.46]
            p, a = sh[s]
            # upper arm: hanging down, pitched forward by p, abducted sideways by a
            d0 = np.array([np.sin(p) * np.cos(a), sy * np.sin(a), -np.cos(p) * np.cos(a)])
            d0 /= np.linalg.norm(d0)
            el = shp + 0.28 * d0
            # forearm bends forward/up in the plane of upper arm and +x (or +z for raised arm)
            ref = np.array([1.0, 0, 0]) if a < 1.5 else np.array([0, 0, 1.0])
            perp = ref - d0 * (ref @ d0)
            perp /= np.linalg.norm(perp)
            d1 = np.cos(elb[s]) * d0 + np.sin(elb[s]) * perp
            wr = el + 0.26 * d1
            out[k, J[f"{s}_shoulder"]], out[k, J[f"{s}_elbow"]], out[k, J[f"{s}_wrist"]] = shp, el, wr
    return out


SKIN = (0.87, 0.68, 0.55, 1)
SHIRT = (0.2, 0.35, 0.75, 1)
PANTS = (0.2, 0.2, 0.25, 1)


def _limbs():
    L = []
    for s in "lr":
        L += [
            (f"{s}_hip", f"{s}_knee", 0.065, PANTS),
            (f"{s}_knee", f"{s}_ankle", 0.05, PANTS),
            (f"{s}_ankle", f"{s}_foot", 0.04, PANTS),
            (f"{s}_shoulder", f"{s}_elbow", 0.045, SHIRT),
            (f"{s}_elbow", f"{s}_wrist", 0.038, SKIN),
            (f"{s}_collar", f"{s}_shoulder", 0.06, SHIRT),
        ]
    L += [
        ("pelvis", "spine2", 0.13, SHIRT),
        ("spine2", "neck", 0.15, SHIRT),
        ("l_hip", "r_hip", 0.08, PANTS),
        ("neck", "head", 0.045, SKIN),
    ]
    return L


XML = """<mujoco><visual><global offwidth="640" offheight="480"/><headlight ambient="0.5 0.5 0.5" diffuse="0.6 0.6 0.6"/></visual>
<asset><texture name="g" type="2d" builtin="flat" rgb1="{floor}" width="8" height="8"/><material name="g" texture="g"/></asset>
<worldbody><geom type="plane" size="20 20 0.1" material="g"/></worldbody></mujoco>"""


def render_video(joints, path, width=320, height=240, fps=30.0, az=135.0, empty=False, floor="0.75 0.75 0.72"):
    import cv2
    import mujoco

    model = mujoco.MjModel.from_xml_string(XML.replace("{floor}", floor))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    r = mujoco.Renderer(model, height, width)
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.distance, cam.azimuth, cam.elevation = 3.6, az, -8.0
    cam.lookat[:] = [joints[:, 0, 0].mean(), joints[:, 0, 1].mean(), 0.9]
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
    I = np.eye(3).reshape(-1)
    for q in joints:
        r.update_scene(data, cam)
        scn = r.scene
        if not empty:
            for a, b, rad, rgba in _limbs():
                g = scn.geoms[scn.ngeom]
                mujoco.mjv_initGeom(
                    g, mujoco.mjtGeom.mjGEOM_CAPSULE, np.zeros(3), np.zeros(3), I, np.array(rgba, np.float32)
                )
                mujoco.mjv_connector(g, mujoco.mjtGeom.mjGEOM_CAPSULE, rad, q[J[a]], q[J[b]])
                scn.ngeom += 1
            head = q[J["head"]] + [0, 0, 0.05]
            fwd = np.array([1.0, 0, 0])
            for pos, size, rgba in [
                (head, 0.1, SKIN),
                (head + 0.09 * fwd + [0, 0.035, 0.02], 0.014, (0.1, 0.1, 0.1, 1)),
                (head + 0.09 * fwd + [0, -0.035, 0.02], 0.014, (0.1, 0.1, 0.1, 1)),
                (head + 0.1 * fwd - [0, 0, 0.01], 0.02, SKIN),
                (head - 0.03 * fwd + [0, 0, 0.06], 0.085, (0.25, 0.15, 0.1, 1)),
            ]:
                g = scn.geoms[scn.ngeom]
                mujoco.mjv_initGeom(
                    g,
                    mujoco.mjtGeom.mjGEOM_SPHERE,
                    np.array([size, 0, 0]),
                    np.asarray(pos, float),
                    I,
                    np.array(rgba, np.float32),
                )
                scn.ngeom += 1
            for s in "lr":  # hands
                g = scn.geoms[scn.ngeom]
                hp = q[J[f"{s}_wrist"]] + 0.06 * (q[J[f"{s}_wrist"]] - q[J[f"{s}_elbow"]]) / np.linalg.norm(
                    q[J[f"{s}_wrist"]] - q[J[f"{s}_elbow"]]
                )
                mujoco.mjv_initGeom(
                    g, mujoco.mjtGeom.mjGEOM_SPHERE, np.array([0.045, 0, 0]), hp, I, np.array(SKIN, np.float32)
                )
                scn.ngeom += 1
        w.write(cv2.cvtColor(r.render(), cv2.COLOR_RGB2BGR))
    w.release()
    r.close()


def _elbow(q):
    """(T, 22, 3) -> (T, 2) left / right elbow angles."""
    out = []
    for s in "lr":
        a = q[:, J[f"{s}_shoulder"]] - q[:, J[f"{s}_elbow"]]
        b = q[:, J[f"{s}_wrist"]] - q[:, J[f"{s}_elbow"]]
        cos = (a * b).sum(-1) / np.linalg.norm(a, axis=-1) / np.linalg.norm(b, axis=-1)
        out.append(np.arccos(np.clip(cos, -1, 1)))
    return np.stack(out, 1)


# camera azimuth per clip: a three-quarter view; the wave nearer frontal, so its side-to-side swing lies
# mostly in the image plane rather than in depth (a single camera's weak axis)
VIEW = {"walk": 135.0, "wave": 160.0, "squat": 135.0}


@pytest.fixture(scope="module")
def videos(tmp_path_factory):
    d = tmp_path_factory.mktemp("videos")
    out = {}
    for act in ("walk", "wave", "squat"):
        q = puppet_joints(act)
        render_video(q, d / f"{act}.mp4", az=VIEW[act])
        track = V.read_track(d / f"{act}.mp4")
        out[act] = (d / f"{act}.mp4", q, track, V.load_video(d / f"{act}.mp4", track=track))
    return out


@pytest.mark.parametrize("act", ["walk", "wave", "squat"])
def test_detection_bones_and_axes(videos, act):
    path, q, track, items = videos[act]
    detected = np.isfinite(track.world).all((1, 2)).mean()
    assert detected >= 0.9, f"person detected in {100 * detected:.0f}% of frames"
    clips = [i for i in items if isinstance(i, V.VideoClip)]
    assert len(clips) == 1, items
    vc = clips[0]
    c = vc.clip
    assert c.joints.shape == (60, 22, 3) and vc.visibility.shape == (60, 22)
    assert c.source == "video" and c.tags == ("video",) and c.clip_id.startswith(act + "_")
    assert S.check_clip(c.joints, c.fps) == []
    L = S.bone_lengths(c.joints)
    assert np.abs(L - L[0]).max() < 1e-4  # bone lengths fixed to the clip medians
    assert (c.joints[:, J["head"], 2] > c.joints[:, J["pelvis"], 2] + 0.3).all()  # z up, not mirrored upside down
    assert (
        abs(np.percentile(np.minimum(c.joints[:, J["l_ankle"], 2], c.joints[:, J["r_ankle"], 2]), 10) - S.ANKLE_TO_SOLE)
        < 0.03
    )


def test_elbow_angle_follows_rendered(videos):
    _, q, _, items = videos["wave"]
    est, ref = _elbow(items[0].clip.joints), _elbow(q)
    r = np.corrcoef(est[:, 1], ref[:, 1])[0, 1]  # the waving (right) arm: its elbow swings 1.2 +- 0.6 rad
    assert r > 0.5, f"right elbow angle correlation {r:.2f}"


def test_walk_moves_forward(videos):
    _, q, _, items = videos["walk"]
    j = items[0].clip.joints
    disp = j[-1, 0, :2] - j[0, 0, :2]
    left = (j[:, J["l_hip"]] - j[:, J["r_hip"]]).mean(0)
    fwd = np.cross(left, [0.0, 0.0, 1.0])[:2]
    fwd /= np.linalg.norm(fwd)
    assert np.linalg.norm(disp) > 0.8, disp  # rendered: 1.77 m in 2 s
    assert disp @ fwd > 0.7 * np.linalg.norm(disp), (disp, fwd)


def test_wave_caption(videos):
    pytest.importorskip("jaxschur.human.captioner")
    _, _, _, items = videos["wave"]
    assert items[0].clip.captions, "no caption"
    assert "wave" in items[0].clip.captions[0], items[0].clip.captions


def test_refuses_downloading_models():
    for c in (0, 2):
        with pytest.raises(ValueError, match="download"):
            V.MediaPipePose(model_complexity=c)


def test_bad_videos_rejected_and_folder_build_resumes(videos, tmp_path):
    from jaxschur.dataset import DatasetStore, build

    folder = tmp_path / "in"
    folder.mkdir()
    good = videos["wave"][0]
    (folder / "a_good.mp4").write_bytes(good.read_bytes())
    (folder / "b_empty.mp4").write_bytes(b"")
    (folder / "c_corrupt.mp4").write_bytes(os.urandom(5000))
    data = good.read_bytes()
    (folder / "d_truncated.mp4").write_bytes(data[: len(data) // 2])
    render_video(puppet_joints("wave", T=40), folder / "e_nobody.mp4", empty=True)
    reasons = {}
    for f in sorted(folder.iterdir()):
        items = V.load_video(f)
        rej = [i for i in items if isinstance(i, S.Rejected)]
        reasons[f.stem] = " ".join(r.reason for r in rej)
    assert reasons["a_good"] == ""
    assert "empty" in reasons["b_empty"]
    assert "corrupt" in reasons["c_corrupt"]
    assert "truncated" in reasons["d_truncated"]
    assert "nobody" in reasons["e_nobody"]

    store_dir = tmp_path / "store"
    rep = build(store_dir, "video", folder)
    assert rep.added == 1 and rep.rejected == 4 and rep.complete
    with DatasetStore.open(store_dir) as store:
        assert [r.source for r in store.clips()] == ["video"]
    assert len(list((store_dir / "video_cache").glob("*.npz"))) == 2  # the good and the person-less video
    again = build(store_dir, "video", folder)  # a rerun (or a resumed kill) reads the cache, adds nothing
    assert again.added == 0 and again.rejected == 0 and again.skipped == 5


def test_cli_video(videos, tmp_path):
    from jaxschur.cli import main

    out = tmp_path / "clip.npz"
    assert main(["video", str(videos["squat"][0]), "--out", str(out), "--quiet"]) == 0
    with np.load(out) as z:
        assert z["joints"].shape == (60, 22, 3) and z["visibility"].shape == (60, 22)
    assert S.load_clip(out).source == "video"
    assert main(["video", str(videos["squat"][0]), "--out", str(out), "--model-complexity", "2"]) == 1


def test_shot_change_and_lost_person_cut(videos, tmp_path):
    """The walk, 1.3 s of empty floor, then a hard cut to the squat on another floor: three pieces cut, two clips."""
    q1, q2 = videos["walk"][1], videos["squat"][1]
    render_video(q1, tmp_path / "a.mp4")
    render_video(q2[:40], tmp_path / "b.mp4", empty=True)
    render_video(q2, tmp_path / "c.mp4", az=200.0)
    render_video(q2, tmp_path / "d.mp4", floor="0.35 0.55 0.3")
    w = cv2.VideoWriter(str(tmp_path / "cat.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (320, 240))
    for part in ("a", "b", "c", "d"):
        cap = cv2.VideoCapture(str(tmp_path / f"{part}.mp4"))
        while True:
            ok, f = cap.read()
            if not ok:
                break
            w.write(f)
    w.release()
    track = V.read_track(tmp_path / "cat.mp4")
    assert np.flatnonzero(track.shot_start).tolist() == [160]  # only the floor change is a shot change
    items = V.load_video(tmp_path / "cat.mp4", track=track)
    clips = [i.clip for i in items if isinstance(i, V.VideoClip)]
    assert len(clips) == 3, items
    assert all(55 <= c.num_frames <= 60 for c in clips), [c.num_frames for c in clips]
    assert [c.clip_id for c in clips][::2] == ["cat_0000.00-0002.00", "cat_0005.33-0007.33"], [c.clip_id for c in clips]
