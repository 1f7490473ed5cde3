"""The 137-number frame: round trips to the canonical clip, invariance to shift and turn, windows,
unwrapping, canonicalisation, normalisation."""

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


def moved(parts_, yaw=0.7, shift=(2.0, -1.0, 0.0)):
    """The same clip turned by yaw about +z and shifted on the ground."""
    rp, rq, dof, kp, kq = parts_
    turn = R.yaw_quat(jnp.asarray(yaw))
    shift = jnp.array([shift])
    rp2 = R.quat_rotate(jnp.broadcast_to(turn, rq.shape), rp) + shift
    rq2 = R.quat_mul(jnp.broadcast_to(turn, rq.shape), rq)
    kp2 = R.quat_rotate(jnp.broadcast_to(turn, kq.shape), kp) + shift[None]
    kq2 = R.quat_mul(jnp.broadcast_to(turn, kq.shape), kq)
    return rp2, rq2, dof, kp2, kq2


def check_canonical(out, canon, dof):
    rp, rq, kp, kq = canon
    np.testing.assert_allclose(out["root_pos"], rp, atol=1e-5)
    np.testing.assert_allclose(out["dof"], dof, atol=1e-6)
    np.testing.assert_allclose(out["kpos"], kp, atol=1e-5)
    assert float(R.quat_angle(out["root_quat"], rq).max()) < 1e-3
    assert float(R.quat_angle(out["kquat"], kq).max()) < 1e-3


def test_unpack_pack_round_trip(motion):
    """unpack(pack(clip)) is the canonical clip: first root at the xy origin facing +x, heights kept."""
    p = parts(motion)
    frames = REP.pack(*p)
    assert frames.shape == (motion.num_frames, 137)
    out = REP.unpack(frames)
    check_canonical(out, REP.canonicalize(p[0], p[1], p[3], p[4]), motion.dof_pos)
    np.testing.assert_allclose(out["root_pos"][:, 2], motion.root_pos[:, 2], atol=1e-6)
    naive = REP.pack(*p[:3], layout=REP.NAIVE)
    np.testing.assert_allclose(naive, frames[:, :35], atol=1e-6)
    canon_q = REP.canonicalize(p[0], p[1])[1]
    assert float(R.quat_angle(REP.unpack(naive, REP.NAIVE)["root_quat"], canon_q).max()) < 1e-3


def test_frames_ignore_where_the_clip_is(motion):
    """A shifted and turned clip packs to the same frames, so a window needs no canonicalising."""
    np.testing.assert_allclose(REP.pack(*moved(parts(motion))), REP.pack(*parts(motion)), atol=2e-5)


def test_a_window_unpacks_canonical(motion):
    """Frames cut from the middle of a clip integrate to that stretch of motion, canonicalised."""
    p = parts(motion)
    frames = REP.pack(*p)
    a, b = 23, 71
    sub = [x[a:b] for x in p]
    check_canonical(REP.unpack(frames[a:b]), REP.canonicalize(sub[0], sub[1], sub[3], sub[4]), motion.dof_pos[a:b])


def test_yaw_is_a_rate_without_jumps(motion):
    frames = np.asarray(REP.pack(*parts(motion)))
    dyaw = frames[:, 5]
    assert dyaw[0] == 0.0 and np.abs(dyaw).max() < 0.5  # the clip turns 1.5 revolutions: no 2*pi jumps
    assert dyaw.sum() > 2 * np.pi
    krpy = frames[:, REP.FULL.slices["krpy"]]
    assert np.abs(np.diff(krpy, axis=0)).max() < 1.0


def test_pack_jit_matches_eager(motion):
    a = REP.pack(*parts(motion))
    b = jax.jit(REP.pack)(*parts(motion))
    np.testing.assert_allclose(a, b, atol=1e-5)


def test_canonicalize(motion):
    rp, rq, _, kp, kq = parts(motion)
    rp2, rq2, _, kp2, kq2 = moved(parts(motion))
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
