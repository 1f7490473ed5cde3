"""Tokenizer data and metrics: frames round trip to the canonical clip, FrameSet offsets / save / train-only
normaliser, deterministic resumable windows that never cross clips, MPJPE / MPKPE / L1 / usage."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxschur.robot import constants as C
from jaxschur.robot import representation as REP
from jaxschur.robot import rotations as R
from jaxschur.robot.motion import Motion
from jaxschur.tokenizer import metrics as M
from jaxschur.tokenizer.data import FrameSet, WindowSampler, eval_windows, motion_frames
from tests.helpers import spinning_qpos


def smooth_qpos(T: int, seed: int) -> np.ndarray:
    """(T, 36): a random smooth walk with DoF inside the joint limits (sums of slow sines)."""
    rng = np.random.default_rng(seed)
    t = np.arange(T) / 30.0
    lo, hi = C.JOINT_LIMITS[:, 0], C.JOINT_LIMITS[:, 1]
    mid, half = (lo + hi) / 2, (hi - lo) / 2
    phase, freq = rng.uniform(0, 2 * np.pi, (2, C.NUM_DOF)), rng.uniform(0.2, 1.0, (2, C.NUM_DOF))
    wave = 0.5 * (
        np.sin(freq[0] * t[:, None] + phase[0]) + np.sin(freq[1] * t[:, None] + phase[1])
    )  # (T, 29) in [-1, 1]
    dof = mid + 0.6 * half * wave
    yaw = rng.uniform(-np.pi, np.pi) + rng.uniform(-1, 1) * t
    root = np.stack(
        [rng.uniform(-3, 3) + 0.5 * t, rng.uniform(-3, 3) + 0.2 * np.sin(t), 0.75 + 0.02 * np.sin(3 * t)], -1
    )
    quat = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], -1)
    return np.concatenate([root, quat, dof], axis=-1).astype(np.float32)


@pytest.fixture(scope="module")
def motions():
    return [Motion.from_qpos(smooth_qpos(T, i)) for i, T in enumerate((80, 30, 100, 64, 50))]


# ----------------------------------------------------------------------------- frames


def test_motion_frames_round_trip():
    m = Motion.from_qpos(spinning_qpos(90))
    for layout in (REP.FULL, REP.NAIVE):
        frames = motion_frames(m, layout)
        assert frames.shape == (90, layout.dim) and frames.dtype == np.float32
        rp, rq, kp, kq = jax.jit(REP.canonicalize)(
            *(jnp.asarray(a) for a in (m.root_pos, m.root_quat, m.keypoint_pos, m.keypoint_quat))
        )
        out = REP.unpack(frames, layout)
        np.testing.assert_allclose(out["root_pos"], rp, atol=1e-5)
        np.testing.assert_allclose(out["dof"], m.dof_pos, atol=1e-6)
        assert float(R.quat_angle(out["root_quat"], rq).max()) < 1e-3
        if layout.keypoints:
            np.testing.assert_allclose(out["kpos"], kp, atol=1e-5)
            assert float(R.quat_angle(out["kquat"], kq).max()) < 1e-3
    frames = motion_frames(m)
    np.testing.assert_allclose(frames[0, :2], 0.0, atol=1e-6)  # a clip starts still: no step, no turn
    assert abs(float(frames[0, 5])) < 1e-5
    assert np.abs(frames[:, 5]).max() < 0.5 and frames[:, 5].sum() > 2 * np.pi  # heading rate over 1.5 turns


def test_frameset_offsets_normalizer_save_load(motions, tmp_path):
    train = FrameSet.from_motions(motions[:3], ["a", "b", "c"], split="train")
    lengths = [m.num_frames for m in motions[:3]]
    np.testing.assert_array_equal(train.offsets, np.concatenate([[0], np.cumsum(lengths)]))
    np.testing.assert_array_equal(train.lengths, lengths)
    for c, m in enumerate(motions[:3]):
        np.testing.assert_array_equal(train.clip(c), motion_frames(m))
    np.testing.assert_allclose(train.normalizer.mean, train.frames.mean(0), atol=1e-4)
    z = train.normalized()
    np.testing.assert_allclose(z.mean(0), 0.0, atol=1e-3)
    # test split reuses the train statistics, not its own
    test = FrameSet.from_motions(motions[3:], ["d", "e"], normalizer=train.normalizer, split="test")
    assert test.normalizer is train.normalizer
    assert not np.allclose(test.normalizer.mean, test.frames.mean(0), atol=1e-3)
    # one .npz, atomically written, round trips
    path = train.save(tmp_path / "fs" / "train.npz")
    back = FrameSet.load(path)
    np.testing.assert_array_equal(back.frames, train.frames)
    np.testing.assert_array_equal(back.offsets, train.offsets)
    np.testing.assert_array_equal(back.normalizer.std, train.normalizer.std)
    assert back.clip_ids == ("a", "b", "c") and back.layout == REP.FULL and back.split == "train"
    naive = FrameSet.from_motions(motions[:2], layout="naive")
    assert naive.frames.shape[1] == 35 and FrameSet.load(naive.save(tmp_path / "n.npz")).layout == REP.NAIVE
    with pytest.raises(ValueError):
        FrameSet.from_motions(motions[:1], layout="wide")


def _marker_set(lengths, seed=0):
    """A FrameSet whose clip c has feature 0 == c on every frame (other features random)."""
    rng = np.random.default_rng(seed)
    clips = []
    for c, L in enumerate(lengths):
        f = rng.normal(size=(L, REP.FULL.dim)).astype(np.float32)
        f[:, 0] = c
        clips.append(f)
    return FrameSet.from_frames(clips, [f"clip{c}" for c in range(len(lengths))])


def test_window_sampler_deterministic_resumable_within_clips():
    fs = _marker_set([70, 10, 64, 200, 63, 90])
    s = WindowSampler(fs, window=64, batch=16, seed=3)
    assert s.skipped == 2 and s.num_starts == (70 - 63) + 1 + (200 - 63) + (90 - 63)
    run = [s.batch_at(k) for k in range(20)]
    assert run[0].shape == (16, 64, REP.FULL.dim) and run[0].dtype == np.float32
    resumed = WindowSampler(fs, window=64, batch=16, seed=3)
    for k in (19, 7, 12):  # a fresh sampler, asked out of order, gives the same batches
        np.testing.assert_array_equal(resumed.batch_at(k), run[k])
    assert not np.array_equal(run[0], run[1])
    assert not np.array_equal(WindowSampler(fs, 64, 16, seed=4).batch_at(0), run[0])
    seen = set()
    for k in range(200):
        marker = fs.normalizer.denormalize(s.batch_at(k))[..., 0]  # (B, window)
        assert np.allclose(marker, marker[:, :1], atol=1e-4), "a window crosses a clip boundary"
        seen |= set(np.round(marker[:, 0]).astype(int).tolist())
        clip, start = s.starts_at(k)
        assert np.all(start >= 0) and np.all(start + 64 <= fs.lengths[clip])
    assert seen == {0, 2, 3, 5}  # short clips 1 and 4 never drawn, every other one is
    with pytest.raises(ValueError):
        WindowSampler(fs, window=500)


def test_eval_windows():
    fs = _marker_set([130, 10, 64, 63])
    win, ids = eval_windows(fs, 64)
    assert win.shape == (3, 64, REP.FULL.dim)
    assert list(ids) == ["clip0", "clip0", "clip2"]
    np.testing.assert_array_equal(win[1], fs.normalized()[64:128])
    marker = fs.normalizer.denormalize(win)[..., 0]
    np.testing.assert_allclose(marker, np.array([0, 0, 2])[:, None] * np.ones((1, 64)), atol=1e-4)


def test_frameset_from_store(tmp_path):
    from jaxschur.dataset import DatasetStore, build
    from tests.test_dataset_store import fake_source

    d = tmp_path / "ds"
    build(d, fake_source(16), shard_frames=400)
    with DatasetStore.open(d, write=True) as store:
        motions = {r.id: Motion.from_qpos(spinning_qpos(r.num_frames)) for r in store.clips()}
        store.add_robot(motions.items())
    store = DatasetStore.open(d)
    tr_ids, te_ids = [r.id for r in store.clips(split="train")], [r.id for r in store.clips(split="test")]
    assert tr_ids and te_ids, "the fake store should put clips in both train and test"
    train = FrameSet.from_store(d, split="train")
    assert train.clip_ids == tuple(tr_ids)
    np.testing.assert_array_equal(train.clip(0), motion_frames(motions[tr_ids[0]]))
    with pytest.raises(ValueError, match="normalizer"):
        FrameSet.from_store(store, split="test")
    test = FrameSet.from_store(store, split="test", normalizer=train.normalizer)
    assert test.clip_ids == tuple(te_ids) and test.normalizer is train.normalizer
    with pytest.raises(ValueError, match="features"):  # a 137-d normaliser on 35-d frames
        FrameSet.from_store(store, split="test", normalizer=train.normalizer, layout="naive")
    frac = FrameSet.from_store(store, fraction=0.5)
    assert set(frac.clip_ids) <= set(tr_ids)


# ----------------------------------------------------------------------------- metrics


@pytest.fixture(scope="module")
def windows(motions):
    out = {}
    for layout in (REP.FULL, REP.NAIVE):
        fs = FrameSet.from_motions(motions, layout=layout)
        out[layout.name] = (fs, eval_windows(fs, 32)[0])
    return out


@pytest.mark.parametrize("name", ["full", "naive"])
def test_identical_reconstruction_is_zero(windows, name):
    fs, win = windows[name]
    res = M.evaluate_reconstruction(win, win.copy(), fs.normalizer, name, chunk=256)
    assert res["mpjpe"] < 1e-6 and res["mpkpe"] < 1e-6 and res["l1"] == 0.0


@pytest.mark.parametrize("name", ["full", "naive"])
def test_root_height_shift_is_ten_centimetres(windows, name):
    fs, win = windows[name]
    layout = REP.LAYOUTS[name]
    raw = fs.normalizer.denormalize(win).copy()  # (N, T, E)
    raw[..., 2] += 0.1
    if layout.keypoints:  # the 137-d frame carries its keypoints: lift them too
        raw[..., layout.slices["kpos"]] += np.tile([0.0, 0.0, 0.1], REP.N).astype(np.float32)
    recon = fs.normalizer.normalize(raw)
    res = M.evaluate_reconstruction(win, recon, fs.normalizer, layout, chunk=256)
    assert abs(res["mpjpe"] - 0.1) < 1e-3 and abs(res["mpkpe"] - 0.1) < 1e-3
    assert res["mpjpe_aligned"] < 1e-5  # every body rises with the pelvis: no pose error
    assert res["l1"] > 0


def test_root_drift_counts_in_mpjpe_not_in_aligned(windows):
    """A decoded window whose root steps 1 cm a frame too far forward drifts: MPJPE grows along the
    window from zero at its first frame, while the pelvis-aligned MPJPE stays zero."""
    fs, win = windows["full"]
    raw = fs.normalizer.denormalize(win).copy()  # (N, T, E)
    raw[:, 1:, 0] += 0.01
    res = M.evaluate_reconstruction(win, fs.normalizer.normalize(raw), fs.normalizer, "full", chunk=256)
    joint, _, aligned = M.per_frame_errors(fs.normalizer.denormalize(win), raw, "full", chunk=256)
    T = win.shape[1]
    joint, aligned = joint.reshape(-1, T), aligned.reshape(-1, T)
    assert np.all(joint[:, 0] < 1e-5) and np.all(joint[:, -1] > joint[:, T // 2])  # grows from the window start
    drift = 0.01 * (T - 1)  # the extra steps add up to this along a straight path, a little less as the root turns
    assert np.all(joint[:, -1] > 0.8 * drift) and np.all(joint[:, -1] < drift + 1e-4)
    assert res["mpjpe"] > 0.1 and res["mpjpe_aligned"] < 1e-5 and res["mpkpe"] > 0.1


def test_naive_keypoints_come_from_fk(motions):
    """Bend an elbow: the naive layout's FK keypoint error equals the full layout's stored-keypoint error."""
    m = motions[0]
    q = m.qpos.copy()
    q[:, 7 + C.JOINT_NAMES.index("left_elbow_joint")] += 0.5
    bent = Motion.from_qpos(q)
    err = {}
    for layout in (REP.FULL, REP.NAIVE):
        err[layout.name] = M.per_frame_errors(motion_frames(m, layout), motion_frames(bent, layout), layout, chunk=256)
    for f, n in zip(err["full"][:2], err["naive"][:2]):
        assert f.mean() > 1e-3
        np.testing.assert_allclose(n, f, atol=1e-4)
    # the full layout reads keypoints from the frame: bending only the DoF leaves MPKPE at zero
    frames = motion_frames(m)
    dof_only = frames.copy()
    dof_only[:, 6 + C.JOINT_NAMES.index("left_elbow_joint")] += 0.5
    joint, key, aligned = M.per_frame_errors(frames, dof_only, REP.FULL, chunk=256)
    assert joint.mean() > 1e-3 and key.max() < 1e-6
    np.testing.assert_allclose(aligned, joint, atol=1e-6)  # an elbow moves no pelvis


def test_usage_and_perplexity():
    assert M.usage(np.array([0, 1, 1, 2]), 240) == pytest.approx(3 / 240)
    assert M.usage(np.arange(240).reshape(4, 60), 240) == 1.0
    with pytest.raises(ValueError):
        M.usage(np.array([240]), 240)
    assert M.perplexity(np.arange(8), 8) == pytest.approx(8.0)
    assert M.perplexity(np.zeros(5, int), 8) == pytest.approx(1.0)


def test_usage_ceiling_is_the_expected_usage_of_uniform_codes():
    rng = np.random.default_rng(0)
    for tokens, n in ((1000, 240), (100_000, 64_000), (5, 64_000)):
        draws = [M.usage(rng.integers(0, n, tokens), n) for _ in range(20)]
        assert M.usage_ceiling(tokens, n) == pytest.approx(np.mean(draws), abs=4 * np.std(draws) + 1e-3)
    assert M.usage_ceiling(100_000, 64_000) == pytest.approx(0.79, abs=0.01)  # the docstring's example
    assert M.usage_ceiling(0, 256) == 0.0 and M.usage_ceiling(10**7, 256) == 1.0


def test_l1():
    a = np.zeros((2, 3, 4), np.float32)
    assert M.l1(a, a + 0.5) == pytest.approx(0.5)
