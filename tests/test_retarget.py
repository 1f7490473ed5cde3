"""Retargeting: IK recovers FK-generated poses, respects limits, batch == loop, calibration invariance."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxschur.human.skeleton import HumanClip
from jaxschur.retarget import calibrate, ik, pipeline
from jaxschur.robot import constants as C
from jaxschur.robot.keypoints import KEYPOINT_NAMES
from jaxschur.robot.motion import Motion
from tests.helpers import spinning_qpos
from tests.test_dataset_store import standing_joints

CFG = pipeline.RetargetConfig(lanes=2, window=16, first_chunk=4)


def robot_targets(q):
    m = Motion.from_qpos(q)
    return {
        k: np.asarray(v)
        for k, v in ik.targets_from_keypoints(jnp.asarray(m.keypoint_pos), jnp.asarray(m.keypoint_quat)).items()
    }


# Weak priors: reaching exact FK targets is the solver's test; the priors trade accuracy for smoothness.
EXACT = pipeline.RetargetConfig(
    ik=ik.IKConfig(w_posture=1e-3, w_smooth=0.02, rot_keypoints=ik.ALL_ROT_KEYPOINTS), lanes=2, window=16, first_chunk=4
)


@pytest.fixture(scope="module")
def fk_solution():
    q = spinning_qpos(40)
    ((qs, err),) = pipeline.solve_targets([robot_targets(q)], EXACT)
    return q, qs, err


def test_closed_form_jacobian_equals_autodiff():
    q = spinning_qpos(10)
    tgt = jax.tree.map(lambda a: jnp.asarray(a[3]), robot_targets(q))
    x = (jnp.asarray(q[3, :3]), jnp.asarray(q[3, 3:7]), jnp.asarray(q[3, 7:]) + 0.1)
    cfg = ik.IKConfig(rot_keypoints=ik.ALL_ROT_KEYPOINTS)
    r1, j1 = ik.residual_and_jacobian(cfg, x, x, tgt)
    r2, j2 = ik.residual_and_jacobian(cfg, x, x, tgt, autodiff=True)
    np.testing.assert_allclose(j1, j2, atol=1e-5)


def _frame_problem(rot_keypoints):
    """One frame's x, smoothness anchor and targets (a zero and a half keypoint weight among them)."""
    q = spinning_qpos(10)
    tgt = jax.tree.map(lambda a: jnp.asarray(a[3]), robot_targets(q))
    n = len(rot_keypoints)  # ALL_ROT_KEYPOINTS starts with HUMAN_ROT_KEYPOINTS
    tgt = {**tgt, "kaxes": tgt["kaxes"][:n], "rot_weight": tgt["rot_weight"][:n]}
    tgt["kweight"] = tgt["kweight"].at[4].set(0.5).at[9].set(0.0)
    x = (jnp.asarray(q[3, :3]), jnp.asarray(q[3, 3:7]), jnp.asarray(q[3, 7:]) + 0.1)
    x_prev = (x[0] + 0.01, x[1], x[2] - 0.05)
    return x, x_prev, tgt


@pytest.mark.parametrize("rot_keypoints", [ik.HUMAN_ROT_KEYPOINTS, ik.ALL_ROT_KEYPOINTS])
def test_arrow_normal_equations_equal_dense(rot_keypoints):
    cfg = ik.IKConfig(rot_keypoints=rot_keypoints)
    x, x_prev, tgt = _frame_problem(rot_keypoints)
    H, g = ik._normal_equations(cfg, *ik.residual_and_jacobian(cfg, x, x_prev, tgt, full=False))
    hub, branch = ik._arrow_system(cfg, x, x_prev, tgt)
    a = ik._arrow(rot_keypoints)
    h = np.r_[0:6, 6 + a["shared"]]
    nb = branch.shape[1]
    np.testing.assert_allclose(hub, np.c_[H[np.ix_(h, h)], g[h]], atol=2e-6)
    for b, (dof, valid) in enumerate(zip(a["branch_dof"], a["branch_valid"])):
        cols, n = 6 + dof[valid > 0], int(valid.sum())
        np.testing.assert_allclose(branch[b, :n, :n], H[np.ix_(cols, cols)], atol=2e-6)
        np.testing.assert_allclose(branch[b, :n, nb : nb + len(h)], H[np.ix_(cols, h)], atol=2e-6)
        np.testing.assert_allclose(branch[b, :n, -1], g[cols], atol=2e-6)
    # every column of H is in the hub or in exactly one branch, and branches never couple
    blocks = [h] + [6 + d[v > 0] for d, v in zip(a["branch_dof"], a["branch_valid"])]
    assert sorted(np.concatenate(blocks)) == list(range(ik.NX))
    for i in range(1, len(blocks)):
        for j in range(i + 1, len(blocks)):
            assert np.abs(H[np.ix_(blocks[i], blocks[j])]).max() == 0.0


@pytest.mark.parametrize("lam", [1e-2, 1.0])
def test_arrow_step_equals_dense_damped_solve(lam):
    cfg = ik.IKConfig(rot_keypoints=ik.ALL_ROT_KEYPOINTS)
    x, x_prev, tgt = _frame_problem(cfg.rot_keypoints)
    H, g = ik._normal_equations(cfg, *ik.residual_and_jacobian(cfg, x, x_prev, tgt, full=False))
    A = np.asarray(H + lam * jnp.diag(jnp.diag(H) + 1e-6), np.float64)
    d_dense = -np.linalg.solve(A, np.asarray(g, np.float64))
    d = jax.jit(lambda x, xp, t: ik._arrow_step(cfg, x, xp, t, lam))(x, x_prev, tgt)
    np.testing.assert_allclose(d, d_dense, atol=2e-5 * np.abs(d_dense).max())


def test_fk_targets_are_reached_and_angles_recovered(fk_solution):
    q, qs, err = fk_solution
    assert err.mean() < 1e-3 and err.max() < 3e-3  # mean keypoint error under 1 mm
    legs = [7 + C.JOINT_NAMES.index(n) for n in C.JOINT_NAMES if "hip" in n or "knee" in n or "ankle" in n]
    np.testing.assert_allclose(qs[:, legs], q[:, legs], atol=0.05)
    np.testing.assert_allclose(qs[:, :3], q[:, :3], atol=0.01)


def test_batch_equals_per_frame_loop(fk_solution):
    q, qs, _ = fk_solution
    tgt = robot_targets(q)
    cfg = EXACT.ik
    first = {k: jnp.asarray(v[:1]) for k, v in tgt.items()}
    q0 = np.asarray(ik.solve_first(cfg, first)[0][0])
    carry = (jnp.asarray(q0), jnp.asarray(q0))
    step = jax.jit(lambda c, inp: ik.stream_step(cfg, c, inp))
    loop = []
    for t in range(len(q)):
        inp = ({k: jnp.asarray(v[t]) for k, v in tgt.items()}, jnp.asarray(t == 0), jnp.asarray(True), jnp.asarray(q0))
        carry, (qt, _) = step(carry, inp)
        loop.append(np.asarray(qt))
    np.testing.assert_allclose(np.stack(loop), qs, atol=2e-4)


def test_clips_packed_on_lanes_equal_each_clip_alone():
    # 5 clips on 2 lanes: clips start mid-window and restart from their own first frame (read from
    # the first-frame table), windows are pipelined; each result must be that clip's solve alone
    # The 2 lanes are split over the suite's 2 CPU devices (each writes its own output slice), the
    # single clips run on one device: the split matches the unsplit solve.
    assert pipeline.lane_sharding(EXACT.lanes) is not None and pipeline.lane_sharding(1) is None
    q = spinning_qpos(70)
    clips = [robot_targets(q[a:b]) for a, b in ((0, 23), (5, 40), (30, 37), (10, 70), (50, 61))]
    packed = pipeline.solve_targets(clips, EXACT)
    for tgt, (qs, err) in zip(clips, packed, strict=True):
        ((alone, err_alone),) = pipeline.solve_targets([tgt], EXACT)
        assert qs.shape == (len(tgt["kpos"]), 36)
        np.testing.assert_allclose(qs, alone, atol=2e-5)
        np.testing.assert_allclose(err, err_alone, atol=2e-6)


def test_window_errors_are_the_frames_keypoint_errors(fk_solution):
    # solve_window computes the errors after its scan, batched; they must still belong to their frames
    q, qs, err = fk_solution
    tgt = {k: jnp.asarray(v) for k, v in robot_targets(q).items()}
    np.testing.assert_allclose(err, jax.jit(jax.vmap(ik.keypoint_error))(jnp.asarray(qs), tgt), atol=1e-6)


def test_limits_hold_and_unreachable_targets_are_flagged():
    q = spinning_qpos(20)
    far = robot_targets(q)
    rng = np.random.default_rng(0)
    far["kpos"] = far["kpos"] + rng.normal(scale=1.0, size=far["kpos"].shape).astype(np.float32)
    ((qs, err),) = pipeline.solve_targets([far], EXACT)
    assert np.isfinite(qs).all() and np.isfinite(err).all()
    dof = qs[:, 7:]
    assert (dof >= C.JOINT_LIMITS[:, 0] - 1e-6).all() and (dof <= C.JOINT_LIMITS[:, 1] + 1e-6).all()
    assert err.mean() > EXACT.ik.unreachable_m


def test_calibration_makes_tall_and_short_humans_step_alike():
    base = standing_joints(45, 3)
    tall = HumanClip(base * (1.9 / 1.7), clip_id="tall")
    short = HumanClip(base * (1.5 / 1.7), clip_id="short")
    assert calibrate.calibrate(tall.joints).root_scale < calibrate.calibrate(short.joints).root_scale
    a, b = pipeline.retarget_clips([tall, short], CFG)
    feet = [KEYPOINT_NAMES.index("left_ankle"), KEYPOINT_NAMES.index("right_ankle")]
    np.testing.assert_allclose(a.motion.keypoint_pos[:, feet], b.motion.keypoint_pos[:, feet], atol=0.01)
    for r in (a, b):
        assert not r.unreachable and r.motion.limit_violations() == 0
        assert r.motion.fk_error()[0] < 1e-5
        low = pipeline.postprocess.lowest_foot_point(r.motion.qpos)
        assert low.min() > -1e-3  # no penetration


def test_hip_foot_lateral_keeps_the_pelvis_over_the_stance_ankle():
    from jaxschur.human import synth

    clip, _ = synth.make_action_clip(synth.SynthConfig(seed=0), 3, ("balance",))
    calib = calibrate.calibrate(clip.joints)
    bone = calibrate.make_targets(clip.joints, calib)["kpos"]
    hip = calibrate.make_targets(clip.joints, calib, foot_lateral="hip")["kpos"]
    KP = calibrate.KP
    hk = np.asarray(calibrate.human_keypoints(clip.joints))
    y = hk[:, KP["left_hip"]] - hk[:, KP["right_hip"]]
    y[:, 2] = 0
    y /= np.linalg.norm(y, axis=-1, keepdims=True)
    lat = lambda k, a: np.sum((k[:, KP[a]] - k[:, KP["pelvis"]]) * y, axis=-1)  # noqa: E731
    ankles = ("left_ankle", "right_ankle")
    lift = hk[:, KP["left_ankle"], 2] - hk[:, KP["right_ankle"], 2]
    t = int(np.argmax(np.abs(lift)))  # mid-hold: one foot at its highest
    stance = ankles[1] if lift[t] > 0 else ankles[0]
    assert abs(lat(hk, stance)[t]) < 0.02  # the human's pelvis is over its stance ankle
    assert abs(lat(bone, stance)[t]) > 0.03  # bone directions kept: the robot's ankle ends up inside
    assert abs(lat(hip, stance)[t]) < 0.03  # by hip width: still over it
    for a in ankles:  # across the hips the ankle is the human's times the hip bones' factor, at every frame
        s_hip = calib.bone_scale[calibrate.BONES.index((KP["pelvis"], KP[a.replace("ankle", "hip")]))]
        np.testing.assert_allclose(lat(hip, a), s_hip * lat(hk, a), atol=1e-5)
    moved = hip - bone
    np.testing.assert_allclose(
        np.sum(moved * y[:, None], axis=-1)[:, :, None] * y[:, None], moved, atol=1e-6
    )  # sideways only
    legs = [KP[n] for n in ("left_ankle", "right_ankle", "left_knee", "right_knee")]
    np.testing.assert_allclose(
        np.delete(moved, legs, axis=1), 0.0, atol=1e-6
    )  # the rest of the body is untouched (float32 rounding)
    with pytest.raises(ValueError, match="foot_lateral"):
        calibrate.make_targets(clip.joints, calib, foot_lateral="wide")


def test_store_refuses_to_resume_with_another_foot_lateral(tmp_path, capsys):
    from jaxschur.dataset import DatasetStore, build
    from tests.test_dataset_store import fake_source

    build(tmp_path / "ds", fake_source(2))
    pipeline.retarget_store(tmp_path / "ds", CFG, progress=False)
    rec = next(iter(DatasetStore.open(tmp_path / "ds").clips()))
    assert rec.extra["retarget"]["foot_lateral"] == "bone"
    with pytest.raises(ValueError, match="foot_lateral"):
        pipeline.retarget_store(
            tmp_path / "ds",
            pipeline.RetargetConfig(lanes=2, window=16, first_chunk=4, foot_lateral="hip"),
            progress=False,
        )
    assert pipeline.retarget_store(tmp_path / "ds", CFG, progress=False)["already_done"] == 2  # same setting: resumes
    from jaxschur import cli

    assert cli.main(["data", "retarget", str(tmp_path / "ds"), "--foot-lateral", "hip"]) == 1
    assert "foot_lateral=['bone']" in capsys.readouterr().err  # a clear error from the CLI, no traceback


def _human_clips():
    """Short clips of unequal lengths (one of a single frame) from the synthetic walker."""
    return [HumanClip(standing_joints(T, seed), clip_id=f"c{seed}") for seed, T in enumerate((30, 1, 17, 44))]


@pytest.mark.parametrize("foot_lateral", calibrate.FOOT_LATERAL)
def test_targets_of_clips_back_to_back_equal_each_clip_alone(foot_lateral):
    # the pipeline calibrates and builds targets for a whole batch in one vectorised pass
    clips = _human_clips()
    offsets = np.concatenate([[0], np.cumsum([c.num_frames for c in clips])])
    joints = np.concatenate([c.joints for c in clips])
    calibs = calibrate.calibrate_clips(joints, offsets)
    together = calibrate.make_targets(joints, calibs, foot_lateral, offsets)
    for i, clip in enumerate(clips):
        alone = calibrate.calibrate(clip.joints)
        np.testing.assert_array_equal(calibs[i].bone_scale, alone.bone_scale)
        assert calibs[i].root_scale == alone.root_scale
        for k, v in calibrate.make_targets(clip.joints, alone, foot_lateral).items():
            np.testing.assert_array_equal(together[k][offsets[i] : offsets[i + 1]], v, err_msg=k)


def test_postprocessing_with_offsets_treats_each_clip_alone():
    from jaxschur.retarget import postprocess as P
    from jaxschur.retarget import segments

    rng = np.random.default_rng(0)
    lengths = (1, 2, 3, 9, 40)
    offsets, rows = segments.layout(lengths, multiple=64)  # as the pipeline pads: rows 55:64 one more clip
    q = rng.normal(size=(rows, 36)).astype(np.float32)
    joints = (0.05 * rng.normal(size=(rows, 22, 3))).astype(np.float32)
    low = rng.normal(size=rows).astype(np.float32)
    contact = rng.random(rows) < 0.3
    contact[offsets[3] : offsets[4]] = False  # a clip with no contact: one constant shift
    smooth, contacts = P.smooth_qpos(q, 1.0, offsets), P.human_contacts(joints, 30.0, offsets)
    shift = P.height_shift(low, contact, offsets)
    for a, b in zip(offsets[: len(lengths)], offsets[1 : len(lengths) + 1]):
        alone = segments.layout([b - a], multiple=64)[0]  # the same shapes: one compiled program each
        q1, joints1 = segments.pad_rows(q[a:b], rows), segments.pad_rows(joints[a:b], rows)
        # float32 on the device: a clip in another place of the program may round otherwise
        np.testing.assert_allclose(smooth[a:b], P.smooth_qpos(q1, 1.0, alone)[: b - a], atol=1e-6)
        np.testing.assert_array_equal(contacts[a:b], P.human_contacts(joints1, 30.0, alone)[: b - a])
        t, c = np.arange(b - a), contact[a:b]
        ref = np.interp(t, t[c], -low[a:b][c]) if c.any() else np.full(b - a, -low[a:b].min())  # PHC-style shift
        np.testing.assert_allclose(shift[a:b], np.maximum(ref, -low[a:b]), atol=1e-6)
    assert (np.asarray(shift) >= -low).all()  # never below the ground


def test_segments_pad_to_a_clip_of_their_own_and_take_numpys_median():
    from jaxschur.retarget import segments

    lengths = (1, 2, 5, 8, 0, 3)
    offsets, rows = segments.layout(lengths, multiple=16)
    assert rows == 32 and len(offsets) == segments.bucket(len(lengths) + 1) + 1
    assert (
        offsets[len(lengths)] == sum(lengths) and (offsets[len(lengths) + 1 :] == rows).all()
    )  # rows 19:32 one more clip
    clip, lo, hi = (np.asarray(a) for a in segments.bounds(offsets, rows))
    np.testing.assert_array_equal(clip, np.searchsorted(offsets, np.arange(rows), side="right") - 1)
    x = np.random.default_rng(0).normal(size=(rows, 3)).astype(np.float32)
    med = np.asarray(segments.median(x, offsets, segments.bounds(offsets, rows)[0]))
    for i, (a, b) in enumerate(zip(offsets[:-1], offsets[1:])):
        if b > a:
            assert (lo[a:b] == a).all() and (hi[a:b] == b).all()
            np.testing.assert_array_equal(med[i], np.median(x[a:b], axis=0))


def test_retargeting_clips_together_equals_each_alone():
    # the whole product path (targets, lanes, smoothing, height, one FK pass) is batch invariant
    clips = _human_clips()
    together = pipeline.retarget_clips(clips, CFG)
    for clip, r in zip(clips, together, strict=True):
        alone = pipeline.retarget_clips([clip], CFG)[0]
        assert r.clip_id == clip.clip_id and r.motion.num_frames == clip.num_frames
        np.testing.assert_allclose(r.motion.qpos, alone.motion.qpos, atol=2e-5)
        np.testing.assert_allclose(r.motion.keypoint_pos, alone.motion.keypoint_pos, atol=5e-5)
        np.testing.assert_allclose(r.kp_error, alone.kp_error, atol=2e-6)
        assert r.motion.fk_error()[0] < 1e-5  # the shifted keypoints are the FK of the shifted root


def test_default_lanes_fit_the_device():
    assert pipeline.lanes_of(pipeline.RetargetConfig()) == (64 if jax.default_backend() == "cpu" else 4096)
    assert pipeline.lanes_of(pipeline.RetargetConfig(lanes=3)) == 3


def test_store_batches_by_frames_and_matches_one_batch(tmp_path):
    from jaxschur.dataset import DatasetStore, build
    from tests.test_dataset_store import fake_source

    for name in ("one", "many"):
        build(tmp_path / name, fake_source(4))
    pipeline.retarget_store(tmp_path / "one", CFG, progress=False)
    first = DatasetStore.open(tmp_path / "one").clips()
    two = first[0].num_frames + first[1].num_frames  # two clips a batch: two commits
    phases = {}
    pipeline.retarget_store(tmp_path / "many", CFG, batch_frames=two, progress=False, timings=phases)
    assert set(phases) == {"read", "solve", "finish", "write"} and min(phases.values()) > 0
    one, many = DatasetStore.open(tmp_path / "one"), DatasetStore.open(tmp_path / "many")
    assert len(many.manifest["streams"]["robot"]["shards"]) >= 2
    for r in one.clips():
        np.testing.assert_allclose(many.load_robot(r.id).qpos, one.load_robot(r.id).qpos, atol=2e-5)
        assert many.record(r.id).extra["retarget"]["unreachable"] == r.extra["retarget"]["unreachable"]
    np.testing.assert_allclose(many.stats("robot")[0], one.stats("robot")[0], atol=1e-5)
