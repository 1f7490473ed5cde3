"""Curation's human-stream checks (jaxschur/curate/defects.py): each defect, made into a clean clip, is
found by its own check and by no other; clean clips have none; the measures are in physical units, so a
clip and the same motion at twice the frame rate measure alike."""

import numpy as np
import pytest

from jaxschur.curate import defects as D
from jaxschur.curate import select
from jaxschur.human.skeleton import JOINT_NAMES
from jaxschur.human.synth import SynthConfig, _build

J = {n: i for i, n in enumerate(JOINT_NAMES)}


@pytest.fixture(scope="module")
def clean():
    """Three clean synthetic clips (30 fps), no defect drawn."""
    cfg = SynthConfig(seed=11)
    return [np.asarray(_build(cfg, i, defect="")[0].joints, np.float64) for i in range(3)]


def test_clean_clips_have_no_defect(clean):
    for joints in clean:
        assert D.find_defects(joints, 30.0) == []


def _frozen(P):
    P = P.copy()
    P[20:26] = P[19]  # six frames held: a capture that dropped them
    return P


def _jitter(P):
    P = P.copy()
    P[30:36, J["l_wrist"]] += np.random.default_rng(0).normal(0.0, 0.1, (6, 3))  # 10 cm noise for 0.2 s
    return P


def _arm_in_chest(P):
    """The right forearm eases into the chest and out again over the first half of the clip."""
    P = P.copy()
    chest = (P[:, J["spine2"]] + P[:, J["spine3"]]) / 2
    t = np.arange(len(P)) / (len(P) / 2)
    w = np.where(t < 1, np.sin(np.pi * np.clip(t, 0, 1)) ** 2, 0.0)[:, None]  # 0 -> 1 -> 0
    half = chest + (P[:, J["r_shoulder"]] - chest) * 0.5
    P[:, J["r_wrist"]] = P[:, J["r_wrist"]] * (1 - w) + chest * w
    P[:, J["r_elbow"]] = P[:, J["r_elbow"]] * (1 - w) + half * w
    return P


@pytest.mark.parametrize(
    "make, name",
    [
        (_frozen, "frozen_frames"),
        (_jitter, "jitter"),
        (_arm_in_chest, "arm_through_torso"),
    ],
)
def test_each_defect_is_found_by_its_check(clean, make, name):
    for joints in clean:
        assert D.find_defects(make(joints), 30.0) == [name]


def test_a_clip_played_four_times_too_fast(clean):
    """Every 4th frame at the same rate: the accelerations are 16 times as large."""
    for joints in clean:
        slow, fast = D.measures(joints, 30.0), D.measures(joints[::4], 30.0)
        assert fast["p90_acc"] > 8 * slow["p90_acc"]
    assert any("too_fast" in D.find_defects(j[::4], 30.0) for j in clean)


def test_measures_do_not_depend_on_the_frame_rate(clean):
    """The same motion at 60 fps (linear interpolation between the 30 fps frames, so halfway frames
    carry no acceleration of their own): accelerations in m/s^2 within a factor 2.5, distances equal."""
    for joints in clean:
        mid = (joints[1:] + joints[:-1]) / 2
        double = np.empty((2 * len(joints) - 1,) + joints.shape[1:])
        double[0::2], double[1::2] = joints, mid
        a, b = D.measures(joints, 30.0), D.measures(double, 60.0)
        assert b["frozen_steps"] == a["frozen_steps"] == 0
        assert 0.4 < b["max_acc"] / a["max_acc"] < 2.5
        assert b["arm_torso_m"] == pytest.approx(a["arm_torso_m"], abs=0.01)


def test_bad_joints_are_refused():
    with pytest.raises(ValueError, match=r"\(T, 22, 3\)"):
        D.measures(np.zeros((10, 17, 3)), 30.0)


def test_curation_drops_a_clip_with_a_defect_and_keeps_the_trackers_word(clean, tmp_path):
    """`select.find_store_defects` and `drop_defects` on results the tracker passed: the clip with frozen frames is dropped with
    mode "defect" (its curation fields name the check), the clean one stays kept."""
    from jaxschur.curate.rollout import ClipResult
    from jaxschur.dataset import DatasetStore, Source, build
    from jaxschur.human import skeleton as S

    clips = {"ok": clean[0], "frozen": _frozen(clean[1])}

    def iterate(start):
        for cid, joints in list(clips.items())[start:]:
            yield S.HumanClip(joints.astype(np.float32), captions=("c",), source="t", clip_id=cid)

    build(tmp_path / "ds", Source("t", "t:2", iterate, positional=True, total=2))
    store = DatasetStore.open(tmp_path / "ds")
    res = [ClipResult(cid, True, 0.03, 0.03, len(j), len(j), motion=object()) for cid, j in clips.items()]
    found = select.find_store_defects(store, list(clips))
    assert found == {"ok": [], "frozen": ["frozen_frames"]}
    select.drop_defects(res, found)
    ok, bad = res
    assert ok.success and ok.failure is None
    assert not bad.success and bad.failure == {"mode": "defect", "defects": ["frozen_frames"], "tracker": None}
    assert bad.curation()["failure"] == "defect" and bad.curation()["defects"] == ["frozen_frames"]
    assert bad.curation()["tracker_failure"] is None  # the tracker alone would have kept it
    summary = select.summary(res)
    assert summary["dropped_defect"] == 1 and summary["dropped_share"] == 0.5


def test_curation_filter_scores_the_tracker_and_the_checks(clean, tmp_path):
    """experiments.curation_filter on a store whose curation records say the tracker kept a clean clip
    and a clip with frozen frames and dropped a floating one: the tracker alone drops 1 of the 2
    infeasible clips, with the checks both; no clean clip is dropped either way."""
    from experiments import curation_filter as CF
    from jaxschur.dataset import DatasetStore, Source, build
    from jaxschur.human import skeleton as S

    clips = {
        "clean": (clean[0], ()),
        "frozen": (_frozen(clean[1]), ("infeasible", "dropped_frames")),
        "float": (clean[2], ("infeasible", "floating")),
    }

    def iterate(start):
        for cid, (joints, tags) in list(clips.items())[start:]:
            yield S.HumanClip(joints.astype(np.float32), captions=("c",), source="t", tags=tags, clip_id=cid)

    build(tmp_path / "ds", Source("t", "t:3", iterate, positional=True, total=3))
    with DatasetStore.open(tmp_path / "ds", write=True) as store:
        rec = {"mpjpe": 0.03, "mpkpe": 0.03, "num_frames": 60, "tracked_frames": 60}
        store.update_clips(
            {
                "clean": {"curation": {"success": True, **rec}},
                "frozen": {"curation": {"success": True, **rec}},
                "float": {"curation": {"success": False, **rec, "tracked_frames": 20, "failure": "fell"}},
            }
        )
    row = CF.score(str(tmp_path / "ds"))
    assert row["tracker"]["infeasible_recall"] == 0.5 and row["tracker+checks"]["infeasible_recall"] == 1.0
    assert row["tracker"]["clean_false_rejection"] == row["tracker+checks"]["clean_false_rejection"] == 0.0
    assert row["checks_alone"]["recall_by_kind"] == {
        "dropped_frames": {"clips": 1, "recall": 1.0},
        "floating": {"clips": 1, "recall": 0.0},
    }
    assert row["checks_alone"]["clean_flagged"] == 0 and row["tracker+checks"]["dropped_defect"] == 1
    lo, hi = row["tracker"]["infeasible_recall_ci95"]
    assert 0 < lo < 0.5 < hi < 1  # 1 of 2: a wide interval around it
    assert CF.wilson(50, 100) == pytest.approx([0.4038, 0.5962], abs=1e-4)
