"""Tests of the motion synthesiser: catalogue, determinism, kinematic invariants, defects, captions."""

import re

import numpy as np
import pytest

from jaxschur.human import captions, skeleton, synth
from jaxschur.human.skeleton import ANKLE_TO_SOLE, J

CLEAN = synth.SynthConfig(seed=3, infeasible_share=0.0, style=1.0)  # the invariants hold for every carriage
ISSUE_ACTIONS = (
    "walk",
    "jog",
    "run",
    "walk_backwards",
    "sidestep",
    "turn_in_place",
    "walk_circle",
    "march",
    "crouch_walk",
    "hop",
    "skip",
    "squat",
    "lunge",
    "jump_in_place",
    "jump_forward",
    "jumping_jacks",
    "bow",
    "kneel",
    "kick",
    "spin",
    "balance",
    "stretch",
    "twist",
    "wave",
    "raise_arm",
    "raise_arms",
    "clap",
    "punch",
    "point",
    "reach",
    "arm_circles",
    "shrug",
    "conduct",
    "throw",
    "cross_arms",
)
TAG_WORDS = ("infeasible", *synth.INFEASIBLE_KINDS, "floating", "jitter", "dropped", "intersect", "invisible")


def _clean_clips():
    """One clip per action (forced) plus a few random sequences, all untagged."""
    out = [synth._build(CLEAN, i, actions=[name])[:2] for i, name in enumerate(synth.ACTION_NAMES)]
    out += [synth.make_clip_with_labels(CLEAN, 1000 + i) for i in range(20)]
    return out


@pytest.fixture(scope="module")
def clean_clips():
    return _clean_clips()


def test_catalogue_covers_the_issue():
    assert len(synth.ACTIONS) >= 40
    assert set(ISSUE_ACTIONS) <= set(synth.ACTIONS)
    for name, spec in synth.ACTIONS.items():
        assert spec.name == name and spec.category in synth.CATEGORIES
        assert spec.speed[0] < spec.speed[1] and spec.amplitude[0] < spec.amplitude[1]
        assert spec.directions and spec.sides and 1 <= spec.reps[0] <= spec.reps[1]
    assert set(synth.ACTIONS["kick"].sides) == {"left", "right"}
    cats = {spec.category for spec in synth.ACTIONS.values()}
    assert cats == set(synth.CATEGORIES)


def test_deterministic_and_independent_of_order():
    cfg = synth.SynthConfig(seed=11)
    a = synth.make_clip(cfg, 5)
    b = synth.make_clip(cfg, 5)
    assert np.array_equal(a.joints, b.joints) and a.captions == b.captions and a.tags == b.tags
    assert a.clip_id == "synth-11-00000005" and a.source == "synth"
    forward = list(synth.iter_clips(cfg, 3, 7))
    backward = synth.make_batch(cfg, [6, 5, 4, 3])[::-1]
    for x, y in zip(forward, backward):
        assert x.clip_id == y.clip_id and np.array_equal(x.joints, y.joints) and x.captions == y.captions
    other = synth.make_clip(synth.SynthConfig(seed=12), 5)
    assert other.joints.shape != a.joints.shape or not np.array_equal(other.joints, a.joints)


def test_clean_clips_pass_check_clip_with_rigid_bones_and_true_height(clean_clips):
    lo, hi = CLEAN.height_range
    for clip, labels in clean_clips:
        assert clip.tags == () and labels.defect == ""
        assert clip.joints.dtype == np.float32 and clip.joints.shape[1:] == (22, 3)
        assert skeleton.check_clip(clip.joints, clip.fps) == [], labels.segments
        L = skeleton.bone_lengths(clip.joints.astype(np.float64))
        assert (L.max(0) - L.min(0)).max() < 1e-4
        h = skeleton.estimate_height(clip.joints)
        assert lo - 1e-3 <= h <= hi + 1e-3 and abs(h - labels.height) < 1e-3


def test_stance_feet_do_not_slide(clean_clips):
    for clip, labels in clean_clips:
        P = clip.joints.astype(np.float64)
        for f, (ankle, toe) in enumerate(((J["l_ankle"], J["l_foot"]), (J["r_ankle"], J["r_foot"]))):
            flat = labels.flat_contact[1:, f] & labels.flat_contact[:-1, f]
            planted = labels.toe_contact[1:, f] & labels.toe_contact[:-1, f]
            v_ankle = np.linalg.norm(np.diff(P[:, ankle, :2], axis=0), axis=-1) * clip.fps
            v_toe = np.linalg.norm(np.diff(P[:, toe, :2], axis=0), axis=-1) * clip.fps
            assert (v_ankle[flat] < 0.05).all(), [s.name for s in labels.segments]
            assert (v_toe[planted] < 0.05).all(), [s.name for s in labels.segments]
        assert labels.toe_contact.any(axis=1).mean() > 0.5  # mostly on the ground


def test_ground_contact_matches_root_height(clean_clips):
    toe_floor = ANKLE_TO_SOLE - 0.055 * synth.SynthConfig().height_range[1] / 1.75
    for clip, labels in clean_clips:
        P = clip.joints.astype(np.float64)
        feet_z = P[:, [J["l_foot"], J["r_foot"]], 2]
        ankle_z = P[:, [J["l_ankle"], J["r_ankle"]], 2]
        assert feet_z.min() >= toe_floor - 0.01 and ankle_z.min() >= ANKLE_TO_SOLE - 0.01
        assert P[:, :, 2].min() >= 0.0
        # a flat planted foot stands exactly on the floor: its ankle at sole height, its toe lowest
        flat = labels.flat_contact
        assert np.abs(ankle_z[flat] - ANKLE_TO_SOLE).max() < 1e-3
        planted_toe = np.where(labels.toe_contact, feet_z, np.inf).min(axis=1)
        on = labels.toe_contact.any(axis=1)
        assert np.abs(planted_toe[on] - feet_z[on].min(axis=1)).max() < 0.02


def _pelvis_tilt_and_hip_drop(P):
    """Forward tilt of the pelvis segment (hips' midpoint -> pelvis joint) from vertical, and the left
    hip's height over the right's."""
    mid = 0.5 * (P[:, J["l_hip"]] + P[:, J["r_hip"]])
    up = P[:, J["pelvis"]] - mid
    up /= np.linalg.norm(up, axis=-1, keepdims=True)
    fwd = np.cross(P[:, J["l_hip"]] - P[:, J["r_hip"]], [0.0, 0.0, 1.0])
    fwd /= np.linalg.norm(fwd, axis=-1, keepdims=True)
    return np.arcsin(np.sum(up * fwd, -1)), P[:, J["l_hip"], 2] - P[:, J["r_hip"], 2]


def test_the_pelvis_tilts_hinges_and_sways(clean_clips):
    """People carry the pelvis tilted forward or back, tilt it about the hips when they bend, drop the
    swing side when they walk and shift their weight from leg to leg when they stand; a synthesiser
    whose pelvis only yaws gives a tracker none of that."""
    by_action = {labels.segments[0].name: clip for clip, labels in clean_clips[: len(synth.ACTION_NAMES)]}
    tilts = {a: _pelvis_tilt_and_hip_drop(c.joints.astype(np.float64)) for a, c in by_action.items()}
    rest = [np.median(t) for a, (t, _) in tilts.items() if synth.ACTIONS[a].category == "arms"]
    assert np.std(rest) > 0.03  # from person to person
    assert tilts["bow"][0].max() > 0.3  # the pelvis takes a share of the bend
    for gait in ("walk", "jog"):
        assert np.std(tilts[gait][1]) > 0.003  # the hips rise and fall in turn
    # standing, people lean on one leg: the hips sit unlevel (by how much varies from person to person)
    # and the weight shifts slowly, the hips over the loaded foot as its side rises
    standing = [a for a in by_action if synth.ACTIONS[a].category == "arms"]
    assert np.std([np.median(tilts[a][1]) for a in standing]) > 0.003
    corr = []
    for a in standing:
        P = by_action[a].joints.astype(np.float64)
        side = P[:, J["l_ankle"]] - P[:, J["r_ankle"]]
        side /= np.linalg.norm(side, axis=-1, keepdims=True)
        over = np.sum(
            (0.5 * (P[:, J["l_hip"]] + P[:, J["r_hip"]] - P[:, J["l_ankle"]] - P[:, J["r_ankle"]])) * side, -1
        )
        corr.append(np.corrcoef(tilts[a][1], over)[0, 1])
    assert np.median(corr) > 0.5, corr
    # style 0 (the default): the upright pelvis of the data the shipped models were trained on
    upright = synth.SynthConfig(seed=3, infeasible_share=0.0)
    for i, name in enumerate(("walk", "bow", "wave")):
        tilt, drop = _pelvis_tilt_and_hip_drop(synth._build(upright, i, actions=[name])[0].joints.astype(np.float64))
        assert np.abs(tilt).max() < 1e-3 and np.abs(drop).max() < 1e-4, name
    with pytest.raises(ValueError, match="style"):
        synth.SynthConfig(style=-1.0)


def test_style_0_is_the_data_the_shipped_models_were_made_on():
    """Each carriage added to `style` leaves style 0 as it was: seed 1's first clips, to 1e-5, as the
    code before the one-leg lean and weight shift (commit 97128cb) made them."""
    import hashlib

    h = hashlib.sha256()
    for i in range(4):
        h.update(np.round(np.asarray(synth.make_clip(synth.SynthConfig(seed=1), i).joints, np.float64), 5).tobytes())
    assert h.hexdigest()[:16] == "9f38749960cd4096"


def test_segments_cover_the_clip(clean_clips):
    for clip, labels in clean_clips:
        segs = labels.segments
        assert 1 <= len(segs) <= 4
        assert segs[0].start == 0 and segs[-1].end == clip.num_frames
        for a, b in zip(segs, segs[1:]):
            assert a.start < b.start < a.end <= b.end  # consecutive actions overlap by the blend
        assert all(s.name in synth.ACTIONS and s.category == synth.ACTIONS[s.name].category for s in segs)
        assert labels.flat_contact.shape == labels.toe_contact.shape == (clip.num_frames, 2)


def test_infeasible_share_is_configurable():
    tagged = [synth.make_clip(synth.SynthConfig(seed=0), i).tags for i in range(200)]
    share = np.mean([bool(t) for t in tagged])
    assert 0.04 <= share <= 0.17
    for t in tagged:
        assert t == () or (len(t) == 2 and t[0] == "infeasible" and t[1] in synth.INFEASIBLE_KINDS)
    assert not any(synth.make_clip(synth.SynthConfig(infeasible_share=0.0), i).tags for i in range(60))
    half = np.mean([bool(synth.make_clip(synth.SynthConfig(infeasible_share=0.5), i).tags) for i in range(120)])
    assert 0.35 <= half <= 0.65


@pytest.mark.parametrize("kind", synth.INFEASIBLE_KINDS)
def test_infeasible_clips_pass_check_clip_and_show_their_defect(kind):
    for i in range(3):
        clip, labels, _ = synth._build(CLEAN, 500 + i, defect=kind)
        P = clip.joints.astype(np.float64)
        assert clip.tags == ("infeasible", kind) and labels.defect == kind
        assert skeleton.check_clip(clip.joints, clip.fps) == []
        L = skeleton.bone_lengths(P)
        assert (L.max(0) - L.min(0)).max() < 1e-4
        feet = P[:, [J["l_foot"], J["r_foot"]], 2].min(axis=1)
        if kind == "floating":
            assert feet.max() > 0.25
        elif kind == "invisible_steps":
            assert feet[-1] > 0.3  # standing on top of stairs that are not there
        elif kind == "sit_on_air":
            knee = P[:, [J["l_knee"], J["r_knee"]], 2].mean(axis=1)
            assert ((P[:, J["pelvis"], 2] - knee) < 0.12).any()  # seated: the pelvis at knee height
        elif kind == "lie_on_air":
            torso = P[:, J["neck"]] - P[:, J["pelvis"]]
            flat = np.abs(torso[:, 2]) < 0.2 * np.linalg.norm(torso, axis=-1)
            assert flat.any() and (feet[flat] > 0.2).all()  # lying flat, well above the floor
        elif kind == "extreme_speed":
            assert labels.time_scale >= 2.0
        elif kind == "dropped_frames":
            assert (np.abs(np.diff(P, axis=0)).max(axis=(1, 2)) == 0).any()


def test_captions_are_true_of_the_labels(clean_clips):
    tagged = [synth.make_clip_with_labels(synth.SynthConfig(seed=5, infeasible_share=1.0), i) for i in range(40)]
    for clip, labels in clean_clips + tagged:
        assert 2 <= len(clip.captions) <= 3 and len(set(clip.captions)) == len(clip.captions)
        for caption in clip.captions:
            low = caption.lower()
            assert not any(w in low for w in TAG_WORDS), caption
            pieces = low.split("then")
            assert len(pieces) == len(labels.segments), (caption, [s.name for s in labels.segments])
            for piece, seg in zip(pieces, labels.segments):
                assert any(k in piece for k in captions.KEYWORDS[seg.name]), (piece, seg.name)
                if seg.side in ("left", "right", "both"):
                    assert re.search(rf"\b{seg.side}\b", piece), (piece, seg)
                if seg.direction in ("left", "right"):
                    words = "|".join(captions.DIRECTION_WORDS[seg.direction])
                    assert re.search(rf"\b({words})\b", piece), (piece, seg)
                if seg.reps > 1 and ("times" in piece or "twice" in piece):
                    assert captions.TIMES[seg.reps] in piece, (piece, seg.reps)


def test_wave_left_then_walk_is_described_in_order():
    for i in range(6):
        clip, labels, _ = synth._build(CLEAN, i, actions=["walk", "wave"])
        if labels.segments[1].side != "left":
            continue
        for caption in clip.captions:
            walk, wave = caption.lower().split("then")
            assert "walk" in walk and "wave" in wave and "left" in wave and "left" not in walk


def test_every_template_formats_with_keyword_and_side(clean_clips):
    rng = np.random.default_rng(0)
    names = list(synth.ACTIONS) + ["sit_down", "lie_down", "climb_stairs"]
    specs = {**synth.ACTIONS, **synth._DEFECT_ACTIONS}
    for name in names:
        spec = specs[name]
        for d in spec.directions:
            options = captions.templates(name, d)
            assert len(options) >= 3, (name, d)
            for side in spec.sides:
                seg = synth.Segment(name, spec.category, 0, 1, 1.0, 1.0, d, side, 2, 1.0, 90.0)
                for tmpl in options:
                    text = tmpl.format(**captions.fields(seg, rng))
                    assert any(k in text for k in captions.KEYWORDS[name]), (name, text)
                    if side in ("left", "right", "both") and not (spec.side_only_for and d not in spec.side_only_for):
                        assert side in text, (name, text)
                    if d in ("left", "right"):
                        assert any(w in text for w in captions.DIRECTION_WORDS[d]), (name, text)


def test_at_least_three_paraphrases_per_action_appear():
    subject = re.compile(r"^(a person|someone|the person|a human|a figure) (first )?")
    for name in synth.ACTION_NAMES:
        seen = set()
        for i in range(8):
            clip, labels, _ = synth._build(CLEAN, 40 + i, actions=[name])
            seen |= {subject.sub("", c.lower()) for c in clip.captions}
        assert len(seen) >= 3, (name, seen)


def test_clips_for_hours_stops_at_the_duration():
    clips = list(synth.clips_for_hours(synth.SynthConfig(seed=2), hours=0.02))
    total = sum(c.duration for c in clips)
    assert total >= 72.0 and total - clips[-1].duration < 72.0


def test_other_frame_rates():
    cfg = synth.SynthConfig(seed=4, fps=20.0, infeasible_share=0.0)
    for i in range(6):
        clip, labels = synth.make_clip_with_labels(cfg, i)
        assert clip.fps == 20.0 and skeleton.check_clip(clip.joints, clip.fps) == []
        L = skeleton.bone_lengths(clip.joints.astype(np.float64))
        assert (L.max(0) - L.min(0)).max() < 1e-4
        a = labels.flat_contact[1:, 0] & labels.flat_contact[:-1, 0]
        v = np.linalg.norm(np.diff(clip.joints[:, J["l_ankle"], :2].astype(np.float64), axis=0), axis=-1) * 20
        assert (v[a] < 0.05).all()


def test_make_action_clip_forces_the_actions_and_no_defect():
    cfg = synth.SynthConfig(seed=3, infeasible_share=1.0)  # every drawn clip would carry a defect
    clip, labels = synth.make_action_clip(cfg, 5, ("jog", "wave"))
    assert [s.name for s in labels.segments] == ["jog", "wave"]
    assert labels.defect == "" and clip.tags == ()
    assert skeleton.check_clip(clip.joints, clip.fps) == []
    again, _ = synth.make_action_clip(cfg, 5, ("jog", "wave"))
    np.testing.assert_array_equal(clip.joints, again.joints)
    other, _ = synth.make_action_clip(cfg, 6, ("jog", "wave"))
    assert other.joints.shape != clip.joints.shape or not np.array_equal(other.joints, clip.joints)
    with pytest.raises(ValueError, match="unknown"):
        synth.make_action_clip(cfg, 5, ("moonwalk",))
    with pytest.raises(ValueError, match="non-empty"):
        synth.make_action_clip(cfg, 5, ())
