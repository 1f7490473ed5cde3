"""The robot-motion file: round trip, FK consistency, imports, and clear errors on bad files."""

import numpy as np
import pytest

from jaxschur.robot import constants as C
from jaxschur.robot.motion import Motion, MotionFileError, import_motion, load_motion, resample, save_motion
from tests.helpers import spinning_qpos


@pytest.fixture(scope="module")
def motion():
    return Motion.from_qpos(spinning_qpos(40), fps=30.0, text=["a person turns around", "someone spins"])


def test_save_load_round_trip_and_fk_consistency(motion, tmp_path):
    path = save_motion(tmp_path / "m.npz", motion)
    back = load_motion(path)
    for k in ("root_pos", "root_quat", "dof_pos", "keypoint_pos", "keypoint_quat"):
        np.testing.assert_array_equal(getattr(back, k), getattr(motion, k))
    assert back.text == motion.text and back.fps == 30.0
    pos_err, rot_err = back.fk_error()
    assert pos_err < 1e-5 and rot_err < 1e-4
    # readable with numpy alone, no pickle
    with np.load(path, allow_pickle=False) as z:
        assert list(z["joint_names"]) == list(C.JOINT_NAMES)
        assert z["keypoint_pos"].shape == (40, 17, 3)
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_fk_error_detects_tampered_keypoints(motion):
    bad = Motion(
        motion.fps, motion.root_pos, motion.root_quat, motion.dof_pos, motion.keypoint_pos + 0.01, motion.keypoint_quat
    )
    assert bad.fk_error()[0] > 0.009


def _write(path, **arrays):
    np.savez(path, **arrays)
    return path


@pytest.fixture(scope="module")
def saved(motion, tmp_path_factory):
    return save_motion(tmp_path_factory.mktemp("saved") / "m.npz", motion)


def _arrays(path):
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def test_missing_key_is_named(saved, tmp_path):
    a = _arrays(saved)
    del a["dof_pos"]
    with pytest.raises(MotionFileError, match="missing key.*dof_pos"):
        load_motion(_write(tmp_path / "x.npz", **a))


def test_wrong_shape_is_named(saved, tmp_path):
    a = _arrays(saved)
    a["keypoint_pos"] = a["keypoint_pos"][:, :10]
    with pytest.raises(MotionFileError, match=r"keypoint_pos.*\(40, 10, 3\).*expected \(40, 17, 3\)"):
        load_motion(_write(tmp_path / "x.npz", **a))


def test_nan_is_named_with_frame(saved, tmp_path):
    a = _arrays(saved)
    a["root_pos"][7, 2] = np.nan
    with pytest.raises(MotionFileError, match="root_pos.*non-finite.*frame 7"):
        load_motion(_write(tmp_path / "x.npz", **a))


def test_not_an_npz(tmp_path):
    p = tmp_path / "x.npz"
    p.write_text("hello")
    with pytest.raises(MotionFileError, match="not a readable"):
        load_motion(p)


def test_import_qpos_and_g1csv_agree(tmp_path):
    q = spinning_qpos(33)
    np.save(tmp_path / "q.npy", q)
    a = import_motion(tmp_path / "q.npy", "qpos", fps=30)
    csv = np.concatenate([q[:, :3], q[:, [4, 5, 6, 3]], q[:, 7:]], axis=1)  # root quat as x y z w
    np.savetxt(tmp_path / "walk.csv", csv, delimiter=",", fmt="%.8f")
    b = import_motion(tmp_path / "walk.csv", "g1csv")
    assert b.fps == 30.0 and b.num_frames == 33
    np.testing.assert_allclose(a.keypoint_pos, b.keypoint_pos, atol=1e-5)
    np.testing.assert_allclose(np.abs((a.root_quat * b.root_quat).sum(-1)), 1.0, atol=1e-5)


def test_import_rejects_bad_tables(tmp_path):
    np.save(tmp_path / "short.npy", np.zeros((5, 30)))
    with pytest.raises(MotionFileError, match=r"\(T, 36\).*\(5, 30\)"):
        import_motion(tmp_path / "short.npy", "qpos")
    q = spinning_qpos(5).astype(np.float64)
    q[3, 10] = np.inf
    np.save(tmp_path / "inf.npy", q)
    with pytest.raises(MotionFileError, match="non-finite"):
        import_motion(tmp_path / "inf.npy", "qpos")
    with pytest.raises(MotionFileError, match="unknown import format"):
        import_motion(tmp_path / "inf.npy", "bvh")


def test_resample_keeps_duration_and_endpoints(motion):
    r = resample(motion, 60.0)
    assert r.fps == 60.0 and r.num_frames == 2 * (motion.num_frames - 1) + 1
    np.testing.assert_allclose(r.dof_pos[::2], motion.dof_pos, atol=1e-5)
    assert r.fk_error()[0] < 1e-5


def _continuous_loop(q):
    """quat_continuous's definition, frame by frame: flip frame t where its dot with frame t-1 (as
    already flipped) is negative."""
    q = np.array(q, copy=True)
    for t in range(1, q.shape[0]):
        flip = np.sum(q[t] * q[t - 1], axis=-1, keepdims=True) < 0
        q[t] = np.where(flip, -q[t], q[t])
    return q


def test_quat_continuous_equals_the_frame_by_frame_rule():
    from jaxschur.robot.rotations import quat_continuous

    rng = np.random.default_rng(0)
    smooth = np.cumsum(rng.normal(scale=0.1, size=(200, 3, 4)), axis=0) + [1.0, 0, 0, 0]
    smooth /= np.linalg.norm(smooth, axis=-1, keepdims=True)
    q = smooth * rng.choice([-1.0, 1.0], size=(200, 3, 1))  # random sign flips to undo
    q[50, 0] = [0.0, 1.0, 0.0, 0.0]  # orthogonal to its neighbours: a dot of 0 (no flip, sign afresh)
    q[49, 0], q[51, 0] = [1.0, 0.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.0]
    q[120, 1] = np.nan  # NaN dots: no flip either
    for dtype in (np.float32, np.float64):
        x = q.astype(dtype)
        got = quat_continuous(x)
        assert got.dtype == dtype
        np.testing.assert_array_equal(got, _continuous_loop(x))
        np.testing.assert_array_equal(quat_continuous(np.moveaxis(x, 0, 1), axis=1), np.moveaxis(got, 0, 1))
    ok = np.isfinite(got).all(-1)
    dots = np.sum(got[1:] * got[:-1], axis=-1)
    assert (dots[ok[1:] & ok[:-1]] >= 0).all() and (dots < 0).sum() == 0
    assert quat_continuous(q[:1]).shape == (1, 3, 4)


def test_quat_continuous_with_starts_treats_each_sequence_alone():
    # several clips back to back (the retargeting batch): no sign carried across a clip start
    from jaxschur.robot.rotations import quat_continuous

    rng = np.random.default_rng(1)
    q = rng.normal(size=(60, 4)).astype(np.float32)
    offsets = [0, 1, 7, 30, 60]
    starts = np.zeros(60, bool)
    starts[offsets[:-1]] = True
    got = quat_continuous(q, starts=starts)
    for a, b in zip(offsets[:-1], offsets[1:]):
        np.testing.assert_array_equal(got[a:b], quat_continuous(q[a:b]))
