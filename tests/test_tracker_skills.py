"""experiments.tracker_skills: the per-action, per-category and per-speed totals and the probe clips; the
speed measures of jaxschur.tracker.evaluate they use, which `tracker evaluate --per-clip` rows carry too."""

import pytest

from experiments import tracker_skills as TS
from jaxschur.tracker import evaluate as E


def _row(action, category, success, frac, failure_s=1.0, failure=None):
    return {
        "action": action,
        "category": category,
        "success": success,
        "tracked_fraction": frac,
        "failure_s": failure_s,
        "failure": failure,
    }


def test_totals_per_action_and_category():
    rows = [
        _row("walk", "locomotion", True, 1.0, 4.0),
        _row("walk", "locomotion", False, 0.5, 2.0, "fell"),
        _row("run", "locomotion", False, 0.25, 1.0, "drifted"),
        _row("wave", "arms", True, 1.0),
    ]
    actions, cats = TS.skills(rows)
    by = {a["action"]: a for a in actions}
    assert list(by) == ["walk", "run", "wave"]
    assert by["walk"]["clips"] == 2 and by["walk"]["success_rate"] == 0.5
    assert by["walk"]["tracked_fraction"] == pytest.approx(0.75) and by["walk"]["failure_s_median"] == 2.0
    assert (by["walk"]["fell"], by["walk"]["drifted"]) == (1, 0) and (by["run"]["fell"], by["run"]["drifted"]) == (0, 1)
    assert by["wave"]["failure_s_median"] is None and by["wave"]["category"] == "arms"
    loco = {c["category"]: c for c in cats}["locomotion"]
    assert loco["clips"] == 3 and loco["success_rate"] == pytest.approx(1 / 3)
    assert loco["tracked_fraction"] == pytest.approx((1.0 + 0.5 + 0.25) / 3) and loco["failure_s_median"] == 1.5


def test_probe_clips_are_single_actions_on_disjoint_indices():
    made = TS.make_clips(["walk", "clap"], 2, seed=7)
    assert [a for a, _ in made] == ["walk", "walk", "clap", "clap"]
    ids = [c.clip_id for _, c in made]
    assert len(set(ids)) == 4 and all(int(i.rsplit("-", 1)[1]) >= TS.FIRST_INDEX for i in ids)
    assert made[0][1].tags == () and "walk" in made[0][1].captions[0].lower()


def test_ground_speed_counts_moving_frames_only():
    import numpy as np

    fps = 30.0
    t = np.arange(90) / fps
    x = np.where(t < 1.0, 0.0, 0.9 * (t - 1.0))  # stands 1 s, then walks at 0.9 m/s
    root = np.stack([x, np.zeros_like(x), np.full_like(x, 0.8)], axis=1)
    assert E.ground_speed(root, fps) == pytest.approx(0.9, abs=0.02)
    assert E.ground_speed(root[:, [1, 0, 2]], fps) == pytest.approx(0.9, abs=0.02)  # along y too
    root[:, 2] += np.sin(6 * t)  # vertical motion is not ground speed
    assert E.ground_speed(root, fps) == pytest.approx(0.9, abs=0.02)
    sway = np.stack([0.1 * np.sin(2 * np.pi * t), 0.05 * np.cos(2 * np.pi * t), np.full_like(t, 0.8)], axis=1)
    assert E.ground_speed(sway, fps) == 0.0  # swaying in place (0.6 m/s at its fastest) travels nowhere
    assert E.top_speed(sway, fps) < 0.05 and E.top_speed(np.zeros((1, 3)), fps) == 0.0
    tb = np.arange(135) / fps  # 0.3 m/s for 3 s, then 1.2 m/s for 1.5 s
    burst = np.stack(
        [np.where(tb < 3.0, 0.3 * tb, 0.9 + 1.2 * (tb - 3.0)), np.zeros_like(tb), np.zeros_like(tb)], axis=1
    )
    assert E.ground_speed(burst, fps) == pytest.approx(0.3, abs=0.02)
    assert E.top_speed(burst, fps) == pytest.approx(1.2, abs=0.02)
    assert E.ground_speed(np.zeros((40, 3)), fps) == 0.0 and E.ground_speed(np.zeros((1, 3)), fps) == 0.0


def test_totals_per_speed_band():
    rows = [
        {**_row("walk_backwards", "locomotion", True, 1.0), "ground_speed": 0.3},
        {**_row("walk", "locomotion", True, 1.0), "ground_speed": 0.7},
        {**_row("walk", "locomotion", False, 0.4, 2.0, "fell"), "ground_speed": 0.8},  # a band's lower edge is in it
        {**_row("jog", "locomotion", False, 0.2, 1.0, "drifted"), "ground_speed": 1.4},
        {**_row("wave", "arms", True, 1.0), "ground_speed": 0.0},  # does not move: in no band
    ]
    bands = TS.by_speed(rows)
    assert [b["band"] for b in bands] == ["0.1-0.5", "0.5-0.8", "0.8-1.1", ">=1.1"]
    assert [b["clips"] for b in bands] == [1, 1, 1, 1]
    assert [b["success_rate"] for b in bands] == [1.0, 1.0, 0.0, 0.0]
    assert bands[3]["max_mps"] is None and bands[3]["actions"] == ["jog"] and bands[3]["drifted"] == 1
    assert [b["band"] for b in TS.by_speed(rows[:2])] == ["0.1-0.5", "0.5-0.8"]  # empty bands are left out


def test_heldout_rows_say_how_fast_the_reference_travels():
    """`tracker evaluate --per-clip` rows (`clip_rows`) carry the reference's ground and top speed."""
    import types

    import numpy as np

    from jaxschur.curate.rollout import ClipResult
    from jaxschur.robot.constants import stand_qpos
    from jaxschur.robot.motion import Motion

    fps = 30.0
    q = np.repeat(stand_qpos()[None].astype(np.float32), 120, axis=0)
    t = np.arange(120) / fps
    q[:, 0] = np.where(t < 2.0, 0.0, 0.8 * (t - 2.0))  # stands 2 s, then walks at 0.8 m/s
    m = Motion.from_qpos(q, fps=fps)
    store = types.SimpleNamespace(record=lambda cid: types.SimpleNamespace(captions=("walks",), tags=()))
    res = [
        ClipResult(
            "a", False, 0.1, 0.2, 120, 60, None, {"mode": "fell", "upright": 0.2, "drop_m": 0.3, "root_xy_m": 0.1}
        )
    ]
    (row,) = E.clip_rows(store, res, [("a", m)])
    assert row["ground_speed"] == pytest.approx(0.8, abs=0.02) and row["top_speed"] == pytest.approx(0.8, abs=0.02)
    assert row["failure"] == "fell" and row["tracked_seconds"] == pytest.approx(2.0)
