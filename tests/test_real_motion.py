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
