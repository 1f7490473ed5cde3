"""The real-motion evaluation set: the committed manifest is well formed, and clips are cut, captioned and
tagged from a fetched file as the manifest says (a synthetic clip stands in for the fetched file)."""

import json

import numpy as np
import pytest

from experiments import real_motion as RM
from jaxschur.human.skeleton import JOINT_NAMES


def test_committed_manifest():
    doc = RM.load_manifest()
    assert {c["split"] for c in doc["clips"]} == {"dev", "heldout"}
    assert len({c["name"] for c in doc["clips"]}) == len(doc["clips"])
    for c in doc["clips"]:
        assert c["caption"].strip() and "TODO" not in c["caption"] and isinstance(c["feasible"], bool), c
    for src in doc["sources"].values():
        assert len(src["sha256"]) == 64 and src["licence"] and src["version"], src


@pytest.fixture()
def fake_set(tmp_path):
    from jaxschur.human import synth

    clip = synth.make_clip(synth.SynthConfig(seed=0), 0)
    np.save(tmp_path / "take.npy", clip.joints)
    jmap = {"fps": clip.fps, "up": "z", "scale": 1.0, "joints": {n: i for i, n in enumerate(JOINT_NAMES)}}
    doc = {
        "sources": {
            "take": {
                "package": "x",
                "version": "1",
                "member": "a/take.npy",
                "sha256": "0" * 64,
                "format": "joints",
                "options": {"joint_map": jmap},
                "licence": "test",
            }
        },
        "clips": [
            {
                "name": "a",
                "source": "take",
                "start_s": 0.0,
                "end_s": 1.5,
                "caption": "A person stands.",
                "feasible": True,
                "split": "dev",
            },
            {
                "name": "b",
                "source": "take",
                "start_s": 1.0,
                "end_s": 2.5,
                "caption": "A person sits on nothing.",
                "feasible": False,
                "split": "heldout",
            },
        ],
    }
    path = tmp_path / "manifest.json"
    path.write_text(json.dumps(doc))
    return RM.load_manifest(path), clip, tmp_path


def test_clips_are_cut_captioned_and_tagged(fake_set):
    doc, whole, cache = fake_set
    a, b = RM.clips(doc, cache)
    np.testing.assert_allclose(a.joints, whole.joints[:45], atol=1e-5)
    np.testing.assert_allclose(b.joints, whole.joints[30:75], atol=1e-5)
    assert a.clip_id == "real-a" and a.captions == ("A person stands.",) and a.tags == ("real", "dev", "feasible")
    assert b.tags == ("real", "heldout", "infeasible")
    (only,) = RM.clips(doc, cache, split="heldout")
    assert only.clip_id == "real-b"


def test_build_store_and_errors(fake_set, tmp_path):
    from jaxschur.dataset import DatasetStore

    doc, _, cache = fake_set
    rep = RM.build_store(doc, tmp_path / "store", cache)
    assert rep.added == 2
    with DatasetStore.open(tmp_path / "store") as store:
        assert {r.id: r.tags for r in store.clips()} == {
            "real-a": ("real", "dev", "feasible"),
            "real-b": ("real", "heldout", "infeasible"),
        }
    assert RM.build_store(doc, tmp_path / "store", cache).added == 0  # again: nothing duplicated
    with pytest.raises(FileNotFoundError, match="fetch"):
        list(RM.clips(doc, tmp_path / "nowhere"))
    long = dict(doc, clips=[dict(doc["clips"][0], end_s=999.0)])
    with pytest.raises(ValueError, match="ends at 999"):
        list(RM.clips(long, cache))
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(dict(doc, clips=[dict(doc["clips"][0], split="train")])))
    with pytest.raises(ValueError, match="split must be dev or heldout"):
        RM.load_manifest(bad)


def test_track_builds_retargets_and_scores_each_clip(fake_set, tmp_path):
    """`track`: a split's clips built, retargeted and rolled out by the shipped policy, one row per clip."""
    doc, _, cache = fake_set
    run = RM.track(doc, "dev", RM.ROOT / "assets" / "tracker", tmp_path / "store", cache)
    assert run["preset"] == "tracker-real-dev" and run["heldout_clips"] == 1
    (row,) = run["clips"]
    assert row["id"] == "real-a" and isinstance(row["success"], bool) and 0 < row["mpkpe"] < 1
    assert 0 < row["tracked_seconds"] <= row["seconds"] == pytest.approx(1.5, abs=0.05)
    assert run["heldout_success_rate"] == float(row["success"])


def test_robot_features_read_the_pelvis_angles():
    from jaxschur.robot.constants import JOINT_NAMES
    from jaxschur.robot.motion import Motion
    from jaxschur.robot.rotations import rpy_to_quat
    from tests.helpers import spinning_qpos

    qpos = spinning_qpos(20)
    rpy = np.stack([np.linspace(-0.2, 0.3, 20), np.linspace(0.4, -0.1, 20), np.linspace(0, 3, 20)], -1)
    qpos[:, 3:7] = np.asarray(rpy_to_quat(rpy))
    f = RM.robot_features(Motion.from_qpos(qpos))
    assert set(f) == {"pelvis_pitch", "pelvis_roll", "pelvis_height"} | {n.removesuffix("_joint") for n in JOINT_NAMES}
    np.testing.assert_allclose(f["pelvis_roll"], rpy[:, 0], atol=1e-5)  # the heading does not leak in
    np.testing.assert_allclose(f["pelvis_pitch"], rpy[:, 1], atol=1e-5)
    np.testing.assert_allclose(f["pelvis_height"], qpos[:, 2], atol=1e-6)
    np.testing.assert_allclose(f["left_knee"], qpos[:, 7 + JOINT_NAMES.index("left_knee_joint")], atol=1e-6)


def test_compare_features_measures_the_share_outside():
    rng = np.random.default_rng(0)
    synth = {"a": rng.normal(0, 1, 200_000), "b": rng.normal(0, 1, 200_000), "fixed": np.zeros(10)}
    real = {"a": rng.normal(0, 1, 100_000), "b": rng.normal(3, 1, 100_000), "fixed": rng.normal(0, 1e-5, 100)}
    f = RM.compare_features(real, synth)
    assert f["fixed"]["outside"] == 0.0  # a joint held fixed, read to within rounding
    assert f["a"]["outside"] == pytest.approx(0.02, abs=0.003)  # the same distribution: 1% each tail
    assert f["b"]["outside"] == pytest.approx(0.75, abs=0.01)  # P(x > 2.326) for N(3, 1)
    assert f["b"]["real_p5_z"] == pytest.approx(3 - 1.645, abs=0.03)
    assert f["a"]["synth_p99"] == pytest.approx(2.326, abs=0.03)


def test_coverage_against_a_synthetic_store(fake_set, tmp_path):
    from jaxschur import cli
    from jaxschur.dataset import DatasetStore
    from jaxschur.evaluate.evaluator import dataset_fingerprint
    from jaxschur.retarget.pipeline import retarget_store

    doc, _, cache = fake_set
    syn = tmp_path / "synth"
    assert cli.main(["data", "build", str(syn), "--source", "synth", "--hours", "0.02", "--quiet"]) == 0
    with pytest.raises(ValueError, match="no retargeted clean train clips"):
        RM.coverage(doc, "dev", syn, tmp_path / "real", cache)
    retarget_store(syn, progress=False)
    run = RM.coverage(doc, "dev", syn, tmp_path / "real", cache)
    with DatasetStore.open(syn) as st:
        assert run["synth_dataset"] == dataset_fingerprint(st) and run["synth_sources"][0].startswith("synth:")
        clean = [c for c in st.clips(split="train", stream="robot") if "infeasible" not in c.tags]
        assert run["synth_clips"] == len(clean) > 0
    assert run["real_clips"] == 1 and run["real_frames"] == 45  # the one feasible dev clip, 1.5 s at 30 fps
    assert len(run["features"]) == 32 and 0 <= run["mean_outside"] <= 1
    for f in run["features"].values():
        assert f["synth_p1"] <= f["synth_mean"] <= f["synth_p99"] and 0 <= f["outside"] <= 1
    with pytest.raises(ValueError, match="no retargeted clip feasible"):
        RM.coverage(doc, "heldout", syn, tmp_path / "real2", cache)


def test_hold_stands_the_policy_in_each_double_support_pose(fake_set, tmp_path):
    """`hold`: double-support frames of each feasible clip, each held still and rolled out; a frame
    with a foot off the floor is never picked."""
    from jaxschur.dataset import DatasetStore
    from jaxschur.robot.motion import Motion

    doc, _, cache = fake_set
    run = RM.hold(doc, "dev", RM.ROOT / "assets" / "tracker", tmp_path / "store", None, cache, poses=3, seconds=1.0)
    assert run["preset"] == "tracker-hold-dev" and "synth" not in run
    real = run["real"]
    assert real["clips"] == 1 and 1 <= real["poses"] <= 3 and len({r["frame"] for r in real["rows"]}) == real["poses"]
    # the synthesiser's clip is what the shipped policy trained on: it stands in every one of its poses
    assert real["held"] == real["poses"] and all(
        r["seconds_held"] == pytest.approx(1.0, abs=0.05) for r in real["rows"]
    )
    with DatasetStore.open(tmp_path / "store") as st:
        m = st.load_robot("real-a")
    q = m.qpos.copy()
    q[5:20, 2] += 0.05  # both feet off the floor in these frames
    picked = RM.held_poses(Motion.from_qpos(q, m.fps), poses=50, frames=7)
    assert picked and not {t for t, _ in picked} & set(range(5, 20))
    for t, held in picked:
        assert held.num_frames == 7 and np.allclose(held.qpos, q[t], atol=1e-6)
