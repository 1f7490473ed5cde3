"""The 137-number frame: round trips, unwrapping, canonicalisation, normalisation."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxschur.robot import representation as REP
from jaxschur.robot import rotations as R
from jaxschur.robot.motion import Motion
from tests.helpers import spinning_qpos


@pytest.fixture(scope="module")
def motion():
    return Motion.from_qpos(spinning_qpos(90), fps=30.0)


def parts(m):
    return [jnp.asarray(a) for a in (m.root_pos, m.root_quat, m.dof_pos, m.keypoint_pos, m.keypoint_quat)]


def test_dims():
    assert REP.FULL.dim == 137 and REP.NAIVE.dim == 35
    assert REP.FULL.slices["krpy"].stop == 137


def test_unpack_pack_round_trip(motion):
    frames = REP.pack(*parts(motion))
    assert frames.shape == (motion.num_frames, 137)
    out = REP.unpack(frames)
    np.testing.assert_allclose(out["root_pos"], motion.root_pos, atol=1e-6)
    np.testing.assert_allclose(out["dof"], motion.dof_pos, atol=1e-6)
    np.testing.assert_allclose(out["kpos"], motion.keypoint_pos, atol=1e-6)
    assert float(R.quat_angle(out["root_quat"], jnp.asarray(motion.root_quat)).max()) < 1e-3
    assert float(R.quat_angle(out["kquat"], jnp.asarray(motion.keypoint_quat)).max()) < 1e-3
    naive = REP.pack(*parts(motion)[:3], layout=REP.NAIVE)
    np.testing.assert_allclose(naive, frames[:, :35], atol=1e-6)
    assert float(R.quat_angle(REP.unpack(naive, REP.NAIVE)["root_quat"], jnp.asarray(motion.root_quat)).max()) < 1e-3


def test_yaw_is_unwrapped(motion):
    frames = np.asarray(REP.pack(*parts(motion)))
    yaw = frames[:, 5]
    assert np.abs(np.diff(yaw)).max() < 0.5  # the clip turns 1.5 revolutions: no 2*pi jumps
    assert yaw[-1] - yaw[0] > 2 * np.pi
    krpy = frames[:, REP.FULL.slices["krpy"]]
    assert np.abs(np.diff(krpy, axis=0)).max() < 1.0


def test_pack_jit_matches_eager(motion):
    a = REP.pack(*parts(motion))
    b = jax.jit(REP.pack)(*parts(motion))
    np.testing.assert_allclose(a, b, atol=1e-5)


def test_canonicalize(motion):
    rp, rq, _, kp, kq = parts(motion)
    yaw = 0.7
    turn = R.yaw_quat(jnp.asarray(yaw))
    shift = jnp.array([[2.0, -1.0, 0.0]])
    rp2 = R.quat_rotate(jnp.broadcast_to(turn, rq.shape), rp) + shift
    rq2 = R.quat_mul(jnp.broadcast_to(turn, rq.shape), rq)
    kp2 = R.quat_rotate(jnp.broadcast_to(turn, kq.shape), kp) + shift[None]
    kq2 = R.quat_mul(jnp.broadcast_to(turn, kq.shape), kq)
    c = REP.canonicalize(rp2, rq2, kp2, kq2)
    ref = REP.canonicalize(rp, rq, kp, kq)
    np.testing.assert_allclose(c[0][0, :2], 0.0, atol=1e-5)
    assert abs(float(R.heading(c[1][0]))) < 1e-5
    for a, b in zip(c, ref):  # invariant to where the clip started and which way it faced
        np.testing.assert_allclose(a, b, atol=1e-4)


def test_normalizer_round_trip(motion):
    frames = np.asarray(REP.pack(*parts(motion)))
    norm = REP.Normalizer.fit([frames[:40], frames[40:]])
    z = norm.normalize(jnp.asarray(frames))
    varying = frames.std(0) > 1e-2
    np.testing.assert_allclose(np.asarray(z).mean(0), 0.0, atol=1e-3)
    np.testing.assert_allclose(np.asarray(z).std(0)[varying], 1.0, atol=1e-3)
    np.testing.assert_allclose(norm.denormalize(z), frames, atol=1e-4)
    again = REP.Normalizer.from_arrays(norm.to_arrays())
    np.testing.assert_array_equal(again.mean, norm.mean)
