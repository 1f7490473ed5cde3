"""Side-by-side human | G1 videos (`render.side_by_side`, `render --human`, `render --store --clip`):
frame count from the longer duration and the output fps, width of two panels, each panel moving
exactly while its clip does (so the clips are on one clock), atomic writes and one-line errors."""

import itertools

import numpy as np
import pytest

from jaxschur import cli
from jaxschur.human import skeleton as S
from jaxschur.render import side_by_side
from jaxschur.robot.motion import Motion, save_motion
from tests.helpers import spinning_qpos, video_frames
from tests.test_dataset_store import fake_source, standing_joints

W, H = 128, 128  # one panel
BODY = slice(36, 100)  # rows below the time label and above the bottom caption


def waving_joints(T: int) -> np.ndarray:
    """(T, 22, 3): `standing_joints` raising the left arm sideways from hanging to level, twice, at
    constant speed, so every frame looks different from the one before."""
    joints = standing_joints(T).astype(np.float64)
    sh, el, wr = (S.J[n] for n in ("l_shoulder", "l_elbow", "l_wrist"))
    a = 1.5 * (2 * np.arange(T) / T % 1)  # (T,) radians
    c, s = np.cos(a)[:, None], np.sin(a)[:, None]
    for j in (el, wr):
        r = joints[:, j] - joints[:, sh]  # (T, 3), rotated about the shoulder's x axis: a sideways wave
        joints[:, j] = joints[:, sh] + np.concatenate(
            [r[:, :1], c * r[:, 1:2] - s * r[:, 2:], s * r[:, 1:2] + c * r[:, 2:]], -1
        )
    return joints.astype(np.float32)


def _change(frames, cols: slice) -> np.ndarray:
    """Pixels of one panel's body rows that change by more than mp4v's noise between consecutive frames (n - 1,)."""
    return np.array([(np.abs(b[BODY, cols] - a[BODY, cols]).max(-1) > 64).sum() for a, b in itertools.pairwise(frames)])


@pytest.fixture(scope="module")
def robot():
    return Motion.from_qpos(spinning_qpos(30))  # 1.0 s at 30 fps, turning all the time


@pytest.mark.parametrize("moving", [True, False])
def test_panels_on_one_clock(tmp_path, robot, moving):
    joints = waving_joints(15)  # 1.5 s at 10 fps
    if not moving:
        joints = np.repeat(joints[:1], len(joints), axis=0)
    human = S.HumanClip(joints, fps=10.0)
    out = tmp_path / "sbs.mp4"
    assert side_by_side(human, robot, out, fps=20.0, size=(W, H), backend="stick") == "stick"
    frames = video_frames(out)
    assert len(frames) == 30  # 1.5 s (the longer clip) at 20 fps
    assert frames[0].shape == (H, 2 * W, 3)
    assert [p.name for p in tmp_path.iterdir()] == ["sbs.mp4"]  # no temp file left
    left, right = _change(frames, slice(0, W - 2)), _change(frames, slice(W + 2, 2 * W))
    if moving:  # each output frame is a new instant of the human, up to its last frame (1.4 s, frame 28)
        assert left[:28].min() > 20 and left[28] < 5
    else:
        assert left.max() < 5
    # the robot turns until its last frame at 29 / 30 s (output frame 20 at 20 fps), then holds it
    assert right[:20].min() > 20 and right[20:].max() < 5


def test_cli_human_file_via_loader(tmp_path, robot):
    """`render MOTION --human FILE --format humanml3d`: the 20 fps HumanML3D file is read by the project's
    loader (y up -> z up, 20 -> 30 fps) and aligned with the 30 fps robot motion."""
    from jaxschur.human.formats import Y_UP_TO_Z_UP

    save_motion(tmp_path / "m.npz", robot)
    (tmp_path / "hml" / "new_joints").mkdir(parents=True)
    y_up = np.einsum("ba,tjb->tja", Y_UP_TO_Z_UP, waving_joints(40))  # read as 40 frames at 20 fps, y up
    np.save(tmp_path / "hml" / "new_joints" / "000001.npy", y_up)
    out = tmp_path / "x.mp4"
    argv = [
        "render",
        str(tmp_path / "m.npz"),
        "--human",
        str(tmp_path / "hml" / "new_joints" / "000001.npy"),
        "--format",
        "humanml3d",
        "--backend",
        "stick",
        "--width",
        str(W),
        "--height",
        str(H),
        "--out",
        str(out),
    ]
    assert cli.main(argv) == 0
    frames = video_frames(out)
    assert len(frames) == 59 and frames[0].shape == (H, 2 * W, 3)  # the loader's 59 frames at 30 fps (1.97 s)
    assert _change(frames, slice(0, W - 2)).min() > 20


def test_cli_bad_human_file(tmp_path, robot, capsys):
    save_motion(tmp_path / "m.npz", robot)
    (tmp_path / "h.npz").write_bytes(b"not a zip")
    out = tmp_path / "x.mp4"
    assert cli.main(["render", str(tmp_path / "m.npz"), "--human", str(tmp_path / "h.npz"), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "h.npz: not a readable human clip .npz" in err and len(err.strip().splitlines()) == 1
    assert cli.main(["render", str(tmp_path / "m.npz"), "--human", str(tmp_path / "nope.npz"), "--out", str(out)]) == 1
    assert "nope.npz: no such file" in capsys.readouterr().err
    assert not out.exists()


def test_cli_store_clip(tmp_path, capsys):
    from jaxschur.dataset import DatasetStore, build

    d = tmp_path / "ds"
    build(d, fake_source(2), shard_frames=200)
    with DatasetStore.open(d, write=True) as store:
        rec = store.record("fake-00000")
        store.add_robot([(rec.id, Motion.from_qpos(spinning_qpos(rec.num_frames)))])  # fake-00001 stays human only
    size = ["--backend", "stick", "--width", str(W), "--height", str(H)]
    out = tmp_path / "clip.mp4"
    assert cli.main(["render", "--store", str(d), "--clip", "fake-00000", *size, "--out", str(out)]) == 0
    frames = video_frames(out)
    assert len(frames) == rec.num_frames and frames[0].shape == (H, 2 * W, 3)  # side by side by default
    assert "side by side" in capsys.readouterr().out
    assert (
        cli.main(["render", "--store", str(d), "--clip", "fake-00000", "--no-side-by-side", *size, "--out", str(out)])
        == 0
    )
    assert video_frames(out)[0].shape == (H, W, 3)
    capsys.readouterr()
    assert cli.main(["render", "--store", str(d), "--clip", "nope", "--out", str(out)]) == 1
    assert "no clip 'nope'" in capsys.readouterr().err
    assert cli.main(["render", "--store", str(d), "--clip", "fake-00001", "--out", str(out)]) == 1
    assert "has no robot motion yet" in capsys.readouterr().err
    assert cli.main(["render", "--store", str(d), "--out", str(out)]) == 2  # --store without --clip
