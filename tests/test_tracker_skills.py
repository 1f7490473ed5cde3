"""experiments.tracker_skills: the per-action and per-category totals, and the probe clips."""
import pytest

from experiments import tracker_skills as TS


def _row(action, category, success, frac, failure_s=1.0, failure=None):
    return {"action": action, "category": category, "success": success, "tracked_fraction": frac,
            "failure_s": failure_s, "failure": failure}  # fmt: skip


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
