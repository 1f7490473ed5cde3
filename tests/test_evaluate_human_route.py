"""The human route of the evaluation: human clips are retargeted before the robot evaluator reads them."""

import numpy as np

from jaxschur.evaluate import data as D
from jaxschur.evaluate.cli import load_generated
from jaxschur.human import synth
from jaxschur.human.skeleton import HumanClip, save_clip
from jaxschur.retarget.pipeline import retarget_clip
from jaxschur.robot.representation import FULL
from tests.test_retarget import CFG  # shapes the retarget tests already compile


def test_human_clips_are_retargeted_then_packed(tmp_path, monkeypatch):
    monkeypatch.setattr(D, "HUMAN_ROUTE_RETARGET", CFG)
    clip = next(iter(synth.iter_clips(synth.SynthConfig(seed=5, infeasible_share=0.0), 0, 1)))
    clip = HumanClip(joints=clip.joints[:50], captions=("a person walks",))
    frames = D.as_frames(clip, FULL, max_len=40)
    assert frames.shape == (40, FULL.dim) and np.isfinite(frames).all()
    want = D.as_frames(retarget_clip(HumanClip(joints=clip.joints[:40]), CFG).motion, FULL, 40)
    np.testing.assert_allclose(frames, want, atol=1e-5)
    save_clip(tmp_path / "h.npz", clip)  # a folder of generated human clips is read as the human route
    texts, motions, mm = load_generated(tmp_path)
    assert texts == ["a person walks"] and isinstance(motions[0], HumanClip) and mm == {}
