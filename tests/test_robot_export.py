"""Exports: G1 CSV and BeyondMimic npz round-trip through our importers; velocities are right."""

import numpy as np
import pytest

from jaxschur.cli import main
from jaxschur.robot import rotations as R
from jaxschur.robot.export import _angular_velocity, export_motion
from jaxschur.robot.motion import Motion, MotionFileError, import_motion, save_motion
from tests.helpers import spinning_qpos


def test_g1csv_round_trip(tmp_path):
    m = Motion.from_qpos(spinning_qpos(45), fps=30.0)
    export_motion(m, "g1csv", tmp_path / "m.csv")
    back = import_motion(tmp_path / "m.csv", "g1csv")
    assert back.num_frames == 45 and back.fps == 30.0
    np.testing.assert_allclose(back.root_pos, m.root_pos, atol=1e-5)
    np.testing.assert_allclose(back.dof_pos, m.dof_pos, atol=1e-5)
    assert float(R.quat_angle(back.root_quat, m.root_quat).max()) < 1e-4
    first = (tmp_path / "m.csv").read_text().splitlines()[0].split(",")
    assert len(first) == 36
    np.testing.assert_allclose([float(v) for v in first[3:7]], m.root_quat[0, [1, 2, 3, 0]], atol=1e-6)  # x y z w


def test_g1csv_resamples_to_30fps(tmp_path):
    m = Motion.from_qpos(spinning_qpos(61), fps=60.0)
    export_motion(m, "g1csv", tmp_path / "m.csv")
    assert import_motion(tmp_path / "m.csv", "g1csv").num_frames == 31


def test_beyondmimic_round_trip_and_velocities(tmp_path):
    m = Motion.from_qpos(spinning_qpos(100), fps=50.0)
    out = tmp_path / "bm.npz"
    assert main(["motion", "export", _save(m, tmp_path), "--format", "beyondmimic", "--out", str(out)]) == 0
    with np.load(out) as z:
        d = {k: z[k] for k in z.files}
    T = 100
    assert d["joint_pos"].shape == (T, 29) and d["body_pos_w"].shape[0] == T and d["body_pos_w"].shape[2] == 3
    assert d["body_quat_w"].shape[-1] == 4 and str(d["body_names"][0]) == "pelvis" and float(d["fps"][0]) == 50.0
    np.testing.assert_allclose(d["body_pos_w"][:, 0], m.root_pos, atol=1e-5)  # body 0 is the root
    # finite-difference velocities agree with the positions they come from
    np.testing.assert_allclose(d["joint_vel"][1:-1], (d["joint_pos"][2:] - d["joint_pos"][:-2]) * 25.0, atol=1e-3)
    back = import_motion(out, "beyondmimic")
    assert back.fps == 50.0
    np.testing.assert_allclose(back.dof_pos, m.dof_pos, atol=1e-6)
    np.testing.assert_allclose(back.root_pos, m.root_pos, atol=1e-6)


def test_angular_velocity_of_a_constant_spin():
    w = np.array([0.3, -1.2, 2.0])
    t = np.arange(20) / 50.0
    angle = np.linalg.norm(w) * t
    axis = w / np.linalg.norm(w)
    q = np.concatenate([np.cos(angle / 2)[:, None], np.sin(angle / 2)[:, None] * axis], axis=1)
    q[5] *= -1  # a sign flip in the data must not matter
    np.testing.assert_allclose(
        _angular_velocity(q, 1 / 50.0), np.tile(w, (20, 1)), atol=1e-5
    )  # float32 quaternion product


def test_beyondmimic_import_errors(tmp_path):
    bad = tmp_path / "bad.npz"
    np.savez(
        bad,
        fps=np.array([50.0]),
        joint_pos=np.zeros((4, 28)),
        body_pos_w=np.zeros((4, 1, 3)),
        body_quat_w=np.tile([1.0, 0, 0, 0], (4, 1, 1)),
    )
    with pytest.raises(MotionFileError, match="joint_pos"):
        import_motion(bad, "beyondmimic")
    np.savez(bad, fps=np.array([50.0]))
    with pytest.raises(MotionFileError, match="needs"):
        import_motion(bad, "beyondmimic")


def _save(m, tmp_path):
    p = tmp_path / "m.npz"
    save_motion(p, m)
    return str(p)
