"""Human-motion ablation: heading-frame human frames (round trip, placement-free), and the retarget-then-compare scoring (identical
decoding scores zero; a perturbed decoding scores more)."""

import jax
import numpy as np
import pytest

from jaxschur.tokenizer import conv, human, run
from tests.test_retarget import CFG  # the retarget shapes the retarget tests already compile


def _walker(T=40, yaw=0.7, offset=(2.0, -1.0)):
    from jaxschur.human import synth

    clip = next(iter(synth.iter_clips(synth.SynthConfig(seed=3, infeasible_share=0.0), 0, 1)))
    j = clip.joints[:T].astype(np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    return (j @ rot.T + np.array([*offset, 0.0])).astype(np.float32), clip.joints[:T]


def test_canonical_joints_origin_and_heading():
    moved, _ = _walker()
    can = human.canonical_joints(moved)
    np.testing.assert_allclose(can[0, 0, :2], 0.0, atol=1e-5)
    across = can[0, 1, :2] - can[0, 2, :2]  # left - right hip points to +y when facing +x
    assert abs(across[0]) < 1e-4 and across[1] > 0
    np.testing.assert_allclose(can[..., 2], moved[..., 2], atol=1e-6)  # heights untouched
    # the same clip placed anywhere canonicalises to the same frames
    other, _ = _walker(yaw=-2.0, offset=(-5.0, 3.0))
    np.testing.assert_allclose(human.canonical_joints(other), can, atol=1e-4)


def test_human_frames_round_trip_and_ignore_placement():
    """pack_joints is the same wherever the clip is; unpack_joints of a clip or of any window of its
    frames gives that stretch canonicalised."""
    moved, _ = _walker()
    other, _ = _walker(yaw=-2.0, offset=(-5.0, 3.0))
    frames = human.pack_joints(moved)
    assert frames.shape == (moved.shape[0], human.HUMAN.dim) == (40, 69)
    np.testing.assert_allclose(human.pack_joints(other), frames, atol=1e-4)
    np.testing.assert_allclose(human.unpack_joints(frames), human.canonical_joints(moved), atol=1e-4)
    np.testing.assert_allclose(human.unpack_joints(frames[11:33]), human.canonical_joints(moved[11:33]), atol=1e-4)
    assert np.all(frames[0, :3] == 0.0)  # a clip starts with no step and no turn


@pytest.fixture(scope="module")
def setup():
    from jaxschur.robot.representation import Normalizer
    from jaxschur.tokenizer.data import FrameSet

    _, joints = _walker(T=64)
    frames = human.pack_joints(joints)
    fs = FrameSet.from_frames([frames], ["a"], human.HUMAN, split="test")
    cfg = conv.PRESETS["mu"]
    cfg = conv.TokenizerConfig(**{**cfg.__dict__, "in_dim": human.HUMAN.dim})
    params, qstate = conv.init_tokenizer(jax.random.key(0), cfg)
    robot_norm = Normalizer(np.zeros(137, np.float32), np.ones(137, np.float32))
    return cfg, params, qstate, fs, robot_norm


def test_identical_decoding_scores_zero(setup, monkeypatch):
    cfg, params, qstate, fs, robot_norm = setup
    monkeypatch.setattr(
        run,
        "reconstruct_windows",
        lambda c, p, q, w, batch=64: (w.copy(), np.zeros((w.shape[0], w.shape[1] // 4), np.int32)),
    )
    m = human.evaluate_human_route(cfg, params, qstate, fs, robot_norm, window=32, retarget_cfg=CFG)
    assert m["windows"] == 2
    assert m["mpjpe"] < 1e-6 and m["mpkpe"] < 1e-6 and m["l1"] < 1e-6
    # a decoding that drifts every joint forward, 0 to 10 cm over the window, shows up on the robot side
    # (a constant shift would not: each window is scored from its own first frame)
    shift = np.zeros(human.HUMAN.dim, np.float32)
    shift[3::3] = 0.1 / fs.normalizer.std[3::3]  # every joint's forward coordinate
    monkeypatch.setattr(
        run,
        "reconstruct_windows",
        lambda c, p, q, w, batch=64: (
            w + shift * np.linspace(0, 1, w.shape[1], dtype=np.float32)[:, None],
            np.zeros((w.shape[0], w.shape[1] // 4), np.int32),
        ),
    )
    m2 = human.evaluate_human_route(cfg, params, qstate, fs, robot_norm, window=32, retarget_cfg=CFG)
    assert 0.01 < m2["mpjpe"] < 0.2, m2
