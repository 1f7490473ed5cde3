"""The command line end to end: help, motion import/info, render, and the demo's scripted motion."""

import numpy as np
import pytest

from jaxschur import cli
from jaxschur.demo import scripted_qpos
from jaxschur.render import render_motion
from jaxschur.robot import constants as C
from jaxschur.robot.keypoints import KEYPOINT_NAMES
from jaxschur.robot.motion import Motion, keypoints_for, load_motion
from tests.helpers import spinning_qpos, video_frames


def test_help_lists_subcommands(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for verb in ("motion", "render", "demo", "data", "retarget", "tokenizer", "generate", "curate", "evaluate"):
        assert verb in out


def test_motion_import_and_info(tmp_path, capsys):
    q = spinning_qpos(12)
    csv = np.concatenate([q[:, :3], q[:, [4, 5, 6, 3]], q[:, 7:]], axis=1)
    np.savetxt(tmp_path / "clip.csv", csv, delimiter=",")
    out = tmp_path / "clip.npz"
    assert (
        cli.main(
            ["motion", "import", str(tmp_path / "clip.csv"), "--format", "g1csv", "--text", "turns", "--out", str(out)]
        )
        == 0
    )
    m = load_motion(out)
    assert m.num_frames == 12 and m.text == ("turns",)
    assert cli.main(["motion", "info", str(out)]) == 0
    assert "frames 12" in capsys.readouterr().out


def test_bad_file_gives_error_exit(tmp_path, capsys):
    bad = tmp_path / "bad.npz"
    np.savez(bad, fps=30.0)
    assert cli.main(["motion", "info", str(bad)]) == 1
    assert "missing key" in capsys.readouterr().err


@pytest.mark.parametrize("backend", ["stick", "auto"])
def test_render_writes_playable_mp4(tmp_path, backend):
    m = Motion.from_qpos(spinning_qpos(8), text="spins")
    out = tmp_path / "clip.mp4"
    used = render_motion(m, out, width=160, height=120, backend=backend)
    assert used in ("mujoco", "stick")
    frames = video_frames(out)
    assert len(frames) == 8 and frames[0].shape == (120, 160, 3)
    assert np.std(frames[0]) > 5  # something was drawn
    assert [p.name for p in tmp_path.iterdir()] == ["clip.mp4"]  # no temp files left


def test_scripted_motion_keeps_feet_on_floor():
    q = scripted_qpos(seconds=1.0)
    kpos, _ = keypoints_for(q)
    ankles = [KEYPOINT_NAMES.index("left_ankle"), KEYPOINT_NAMES.index("right_ankle")]
    stand = keypoints_for(C.stand_qpos()[None])[0][0, ankles, 2].min()
    np.testing.assert_allclose(kpos[:, ankles, 2].min(axis=1), stand, atol=1e-4)
    assert q[:, 2].min() < C.STAND_ROOT_POS[2] - 0.05  # it does squat


def test_gl_backend_only_egl_where_libegl_exists(monkeypatch):
    import ctypes.util

    from jaxschur.gl import configure_mujoco_gl

    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.setattr(ctypes.util, "find_library", lambda name: None)
    assert configure_mujoco_gl() is None  # no libEGL: leave mujoco importable, render falls back
    monkeypatch.setattr(ctypes.util, "find_library", lambda name: "libEGL.so.1")
    assert configure_mujoco_gl() == "egl"
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    assert configure_mujoco_gl() == "osmesa"  # the user's choice wins
