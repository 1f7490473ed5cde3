"""FK parity with MuJoCo, constants against the model file, jit/vmap/grad behaviour."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from jaxschur.robot import constants as C
from jaxschur.robot import g1
from jaxschur.robot import kinematics as K
from jaxschur.robot import rotations as R


def random_qpos(rng, n):
    q = np.zeros((n, C.QPOS_SIZE))
    q[:, :3] = rng.normal(size=(n, 3))
    quat = rng.normal(size=(n, 4))
    q[:, 3:7] = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    q[:, 7:] = rng.uniform(C.JOINT_LIMITS[:, 0], C.JOINT_LIMITS[:, 1], size=(n, C.NUM_DOF))
    return q


def test_constants_match_model():
    m = g1.load_model("g1")
    names = tuple(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(1, m.njnt))
    assert names == C.JOINT_NAMES
    np.testing.assert_allclose(m.jnt_range[1:], C.JOINT_LIMITS, atol=1e-6)
    assert m.nq == C.QPOS_SIZE
    np.testing.assert_allclose(m.key_qpos[0], C.stand_qpos(), atol=1e-6)
    assert len(C.DRIVEN_JOINTS) == 23 and len(C.WRIST_JOINTS) == 6
    # mirror map is an involution and pairs left with right
    assert np.all(C.MIRROR_INDICES[C.MIRROR_INDICES] == np.arange(C.NUM_DOF))
    assert C.JOINT_NAMES[C.MIRROR_INDICES[0]] == "right_hip_pitch_joint"


def test_fk_matches_mujoco_on_100_random_configurations():
    m = g1.load_model("g1")
    d = mujoco.MjData(m)
    tree = K.g1_tree()
    q = random_qpos(np.random.default_rng(0), 100)
    xpos, xquat = K.batched_forward_kinematics(tree, jnp.asarray(q, jnp.float32))
    for i in range(len(q)):
        d.qpos[:] = q[i]
        mujoco.mj_kinematics(m, d)
        np.testing.assert_allclose(np.asarray(xpos[i]), d.xpos, atol=1e-5)
        ang = np.asarray(R.quat_angle(xquat[i], jnp.asarray(d.xquat, jnp.float32)))
        assert ang.max() < 1e-5, ang.max()


def test_fk_jit_matches_eager_and_is_differentiable():
    tree = K.g1_tree()
    q = jnp.asarray(random_qpos(np.random.default_rng(1), 1)[0], jnp.float32)
    eager = K.forward_kinematics(tree, q)
    jitted = jax.jit(lambda x: K.forward_kinematics(tree, x))(q)
    np.testing.assert_allclose(eager[0], jitted[0], atol=1e-6)
    hand = tree.body_index("left_wrist_yaw_link")

    def hand_pos(x):
        return K.forward_kinematics(tree, x)[0][hand]

    J = jax.jacfwd(hand_pos)(q)  # (3, 36)
    eps = 1e-3
    for j in (7 + C.JOINT_NAMES.index("left_elbow_joint"), 7 + C.JOINT_NAMES.index("left_shoulder_pitch_joint")):
        dq = jnp.zeros_like(q).at[j].set(eps)
        fd = (hand_pos(q + dq) - hand_pos(q - dq)) / (2 * eps)
        np.testing.assert_allclose(J[:, j], fd, atol=2e-3)
    # right-leg joints cannot move the left hand
    assert float(jnp.abs(J[:, 7 + C.JOINT_NAMES.index("right_knee_joint")]).max()) == 0.0


def test_rotation_round_trips():
    rng = np.random.default_rng(2)
    q = rng.normal(size=(64, 4)).astype(np.float32)
    q = jnp.asarray(q / np.linalg.norm(q, axis=1, keepdims=True))
    assert float(R.quat_angle(R.mat_to_quat(R.quat_to_mat(q)), q).max()) < 1e-3
    assert float(R.quat_angle(R.rpy_to_quat(R.quat_to_rpy(q)), q).max()) < 1e-3
    v = jnp.asarray(rng.normal(size=(64, 3)).astype(np.float32))
    np.testing.assert_allclose(R.quat_rotate(q, v), jnp.einsum("bij,bj->bi", R.quat_to_mat(q), v), atol=1e-5)


def test_missing_assets_error_names_setup(monkeypatch, tmp_path):
    monkeypatch.setenv("JAXSCHUR_G1_DIR", str(tmp_path))
    g1.g1_dir.cache_clear()
    try:
        with pytest.raises(g1.AssetsMissingError, match="make setup"):
            g1.g1_dir()
    finally:
        monkeypatch.delenv("JAXSCHUR_G1_DIR")
        g1.g1_dir.cache_clear()
