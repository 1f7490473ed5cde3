"""The dataset store: build + info, hash splits and nested fractions, append without rewriting,
rejected inputs, SIGKILL-and-resume equal to a clean build, streams added later, export, the CLI."""

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from jaxschur import cli
from jaxschur.dataset import DatasetStore, Source, build, in_fraction, split_of, split_value
from jaxschur.dataset.store import SPLITS, StoreError, StreamSpec
from jaxschur.human import skeleton as S

ROOT = Path(__file__).resolve().parents[1]

# Rest offsets child - parent (metres, x forward, y left, z up): a 1.70 m standing body, arms down.
_OFFSETS = {
    "l_hip": (0, 0.09, -0.08),
    "r_hip": (0, -0.09, -0.08),
    "spine1": (0, 0, 0.12),
    "l_knee": (0, 0, -0.40),
    "r_knee": (0, 0, -0.40),
    "spine2": (0, 0, 0.13),
    "l_ankle": (0, 0, -0.40),
    "r_ankle": (0, 0, -0.40),
    "spine3": (0, 0, 0.05),
    "l_foot": (0.12, 0, -0.05),
    "r_foot": (0.12, 0, -0.05),
    "neck": (0, 0, 0.22),
    "l_collar": (0, 0.07, 0.15),
    "r_collar": (0, -0.07, 0.15),
    "head": (0, 0, 0.10),
    "l_shoulder": (0, 0.12, 0),
    "r_shoulder": (0, -0.12, 0),
    "l_elbow": (0, 0, -0.27),
    "r_elbow": (0, 0, -0.27),
    "l_wrist": (0, 0, -0.25),
    "r_wrist": (0, 0, -0.25),
}


def standing_joints(T: int, seed: int = 0) -> np.ndarray:
    """(T, 22, 3): the rest body walking forward while slowly turning (rigid: bones keep their length)."""
    rest = np.zeros((S.NUM_JOINTS, 3))
    rest[0] = (0, 0, 0.95)
    for j in range(1, S.NUM_JOINTS):
        rest[j] = rest[S.PARENTS[j]] + _OFFSETS[S.JOINT_NAMES[j]]
    rng = np.random.default_rng(seed)
    speed, turn = rng.uniform(0.3, 1.2), rng.uniform(-0.5, 0.5)
    t = np.arange(T) / S.FPS
    yaw = turn * t
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.stack(
        [np.stack([c, -s, 0 * c], -1), np.stack([s, c, 0 * c], -1), np.stack([0 * c, 0 * c, 1 + 0 * c], -1)], -2
    )  # (T, 3, 3)
    body = np.einsum("tab,jb->tja", rot, rest - rest[0])
    root = np.stack([speed * t, 0.1 * np.sin(t), 0.95 + 0.02 * np.sin(4 * t)], -1)  # (T, 3)
    return (body + root[:, None]).astype(np.float32)


def fake_clip(i: int, prefix: str = "fake") -> S.HumanClip:
    T = 30 + (i * 7) % 45  # 1.0 - 2.5 s
    tags = ("walk",) if i % 2 == 0 else ("walk", "turn")
    return S.HumanClip(
        standing_joints(T, i),
        captions=(f"a person walks, clip {i}",),
        source=prefix,
        tags=tags,
        clip_id=f"{prefix}-{i:05d}",
    )


def fake_source(n: int, prefix: str = "fake", delay: float = 0.0, positional: bool = True, extra=()) -> Source:
    """A deterministic source of `n` valid clips (then `extra` items); `delay` seconds per clip."""

    def iterate(start):
        for i in range(start, n):
            if delay:
                time.sleep(delay)
            yield fake_clip(i, prefix)
        yield from extra

    return Source("fake", f"fake:{prefix}:{n}", iterate, {"n": n}, positional=positional, total=n + len(extra))


def _tree_hashes(d: Path) -> dict[str, str]:
    return {
        str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(d.rglob("*"))
        if p.is_file() and p.name != ".lock"
    }


# ----------------------------------------------------------------------------- fake skeleton is valid


def test_fake_clip_passes_check():
    clip = fake_clip(3)
    assert S.check_clip(clip.joints, clip.fps) == []
    assert 1.6 < S.estimate_height(clip.joints) < 1.8


# ----------------------------------------------------------------------------- build, info, load


def test_build_info_and_load(tmp_path):
    rep = build(tmp_path / "ds", fake_source(40), shard_frames=400)
    assert rep.added == 40 and rep.rejected == 0 and rep.complete and rep.shards >= 3
    store = DatasetStore.open(tmp_path / "ds")
    info = store.info()
    assert info["clips"] == 40 and info["rejected"] == 0
    assert info["frames"] == sum(fake_clip(i).num_frames for i in range(40))
    assert abs(info["hours"] - info["frames"] / 30 / 3600) < 1e-4
    assert info["sources"]["fake"]["clips"] == 40
    assert info["tags"] == {"walk": 40, "turn": 20}
    assert sum(v["clips"] for v in info["splits"].values()) == 40
    assert info["streams"]["human"]["shards"] == rep.shards
    # data round trip through memory-mapped shards
    clip = store.load_human("fake-00007")
    np.testing.assert_array_equal(clip.joints, fake_clip(7).joints)
    assert clip.captions == fake_clip(7).captions and clip.tags == ("walk", "turn") and clip.fps == 30.0
    assert isinstance(store._shard(store.record("fake-00007").streams["human"]["shard"]), np.memmap)
    # records and filters
    recs = store.clips()
    assert [r.id for r in recs] == [f"fake-{i:05d}" for i in range(40)]
    assert all(r.split == split_of(r.id) for r in recs)
    assert {r.id for r in store.clips(split="train")} == {r.id for r in recs if r.split == "train"}
    assert len(list(store.iter_human(split="val"))) == len(store.clips(split="val"))
    # normalisation statistics = mean / std over the train split's frames
    train = np.concatenate([store.load_frames(r.id) for r in store.clips(split="train")])
    mean, std = store.stats("human")
    np.testing.assert_allclose(mean, train.mean(0), atol=1e-5)
    np.testing.assert_allclose(std, train.std(0), atol=1e-4)
    # shard index files describe the shards on their own
    from jaxschur.core.io import _file_mode

    assert all(p.stat().st_mode & 0o777 == _file_mode() for p in (tmp_path / "ds").rglob("*") if p.is_file())
    m = json.loads((tmp_path / "ds" / "manifest.json").read_text())
    first = m["streams"]["human"]["shards"][0]["name"]
    idx = json.loads((tmp_path / "ds" / "shards" / f"{first}.index.json").read_text())
    arr = np.load(tmp_path / "ds" / "shards" / f"{first}.npy")
    assert arr.shape == (idx["offsets"][-1], 66) and arr.dtype == np.float32
    np.testing.assert_array_equal(arr[idx["offsets"][1] : idx["offsets"][2]].reshape(-1, 22, 3), fake_clip(1).joints)


def test_rebuild_same_source_is_noop(tmp_path):
    build(tmp_path / "ds", fake_source(10), shard_frames=200)
    before = _tree_hashes(tmp_path / "ds")
    rep = build(tmp_path / "ds", fake_source(10, positional=False), shard_frames=200)  # re-read, all skipped
    assert rep.added == 0 and rep.skipped == 10
    assert _tree_hashes(tmp_path / "ds")["clips.jsonl"] == before["clips.jsonl"]
    assert len(DatasetStore.open(tmp_path / "ds")) == 10


# ----------------------------------------------------------------------------- splits and fractions


def test_split_proportions_and_fraction_nesting():
    ids = [f"humanml3d-{i:06d}" for i in range(2000)] + [f"synth-0-{i:08d}" for i in range(2000)]
    splits = [split_of(i) for i in ids]
    for name, share in SPLITS:
        assert abs(splits.count(name) / len(ids) - share) < 0.02, name
    assert all(0.0 <= split_value(i) < 1.0 for i in ids)
    train = {i for i, s in zip(ids, splits) if s == "train"}
    f20 = {i for i in ids if in_fraction(i, 0.2)}
    f50 = {i for i in ids if in_fraction(i, 0.5)}
    assert f20 <= f50 <= train
    assert {i for i in ids if in_fraction(i, 1.0)} == train
    assert abs(len(f20) / len(train) - 0.2) < 0.03


def test_fraction_view_and_split_stability_on_append(tmp_path):
    build(tmp_path / "ds", fake_source(60, "a"), shard_frames=500)
    s1 = DatasetStore.open(tmp_path / "ds")
    split_a = {r.id: r.split for r in s1.clips()}
    build(tmp_path / "ds", fake_source(50, "b"), shard_frames=500)
    s2 = DatasetStore.open(tmp_path / "ds")
    assert {r.id: r.split for r in s2.clips(source="a")} == split_a
    f20 = {r.id for r in s2.clips(fraction=0.2)}
    f50 = {r.id for r in s2.clips(fraction=0.5)}
    assert f20 <= f50 <= {r.id for r in s2.clips(split="train")}
    assert f50 and len(f20) < len(f50)
    with pytest.raises(ValueError):
        s2.clips(split="test", fraction=0.2)


# ----------------------------------------------------------------------------- append


def test_append_second_source_keeps_shards_byte_identical(tmp_path):
    d = tmp_path / "ds"
    build(d, fake_source(30, "a"), shard_frames=300)
    before = {k: v for k, v in _tree_hashes(d).items() if k.startswith("shards/")}
    clips_before = (d / "clips.jsonl").read_bytes()
    mean_a, _ = DatasetStore.open(d).stats()
    rep = build(d, fake_source(25, "b"), shard_frames=300)
    after = _tree_hashes(d)
    assert all(after[k] == v for k, v in before.items())  # no existing shard rewritten
    assert len([k for k in after if k.startswith("shards/")]) == len(before) + 2 * rep.shards
    assert (d / "clips.jsonl").read_bytes().startswith(clips_before)  # the index only grew
    store = DatasetStore.open(d)
    info = store.info()
    assert info["clips"] == 55 and info["sources"]["a"]["clips"] == 30 and info["sources"]["b"]["clips"] == 25
    assert len(info["origins"]) == 2
    # statistics were updated from running sums and equal a full recomputation
    train = np.concatenate([store.load_frames(r.id) for r in store.clips(split="train")])
    mean, std = store.stats()
    np.testing.assert_allclose(mean, train.mean(0), atol=1e-5)
    np.testing.assert_allclose(std, train.std(0), atol=1e-4)
    assert not np.allclose(mean, mean_a)


# ----------------------------------------------------------------------------- rejected input


def test_bad_clips_are_rejected_and_build_goes_on(tmp_path):
    nan = fake_clip(100, "bad")
    nan.joints[5, 3, 1] = np.nan
    short = S.HumanClip(standing_joints(10), clip_id="bad-short", source="bad")
    wrong_shape = S.HumanClip(np.zeros((40, 17, 3), np.float32), clip_id="bad-shape", source="bad")
    centimetres = S.HumanClip(standing_joints(40) * 100, clip_id="bad-units", source="bad")
    extra = [
        nan,
        short,
        wrong_shape,
        centimetres,
        S.Rejected("bad-file", "bad", "could not parse header", path="/data/x.bvh"),
        fake_clip(0, "fake"),  # duplicate id within the source
        S.HumanClip(standing_joints(40), clip_id="", source="bad"),
        "not a clip",
        S.HumanClip(standing_joints(80)[::2], fps=15.0, clip_id="ok-15fps", source="bad"),  # resampled, kept
    ]
    rep = build(tmp_path / "ds", fake_source(12, extra=extra), shard_frames=300)
    assert rep.added == 13 and rep.rejected == 8 and rep.complete
    store = DatasetStore.open(tmp_path / "ds")
    rej = {(d["id"], d["path"]): d for d in store.rejected()}
    lines = (tmp_path / "ds" / "rejected.jsonl").read_text().splitlines()
    assert len(lines) == 8 and all({"id", "source", "path", "reason"} <= set(json.loads(x)) for x in lines)
    assert "non-finite" in rej[("bad-00100", "")]["reason"]
    assert "too short" in rej[("bad-short", "")]["reason"]
    assert "(T, 22, 3)" in rej[("bad-shape", "")]["reason"]
    assert "height" in rej[("bad-units", "")]["reason"]
    assert rej[("bad-file", "/data/x.bvh")]["reason"] == "could not parse header"
    assert "duplicate" in rej[("fake-00000", "")]["reason"]
    assert store.load_human("ok-15fps").num_frames == 79 and store.info()["rejected"] == 8


def test_source_that_raises_does_not_crash(tmp_path):
    def iterate(start):
        yield fake_clip(0)
        yield fake_clip(1)
        raise OSError("disk went away")

    rep = build(tmp_path / "ds", Source("fake", "fake:raise", iterate), shard_frames=10_000)
    assert rep.added == 2 and rep.rejected == 1 and not rep.complete
    assert "disk went away" in DatasetStore.open(tmp_path / "ds").rejected()[0]["reason"]


# ----------------------------------------------------------------------------- kill and resume

_CHILD = """
import sys
sys.path.insert(0, {root!r})
from tests.test_dataset_store import fake_source
from jaxschur.dataset import build
build({d!r}, fake_source(60, delay=0.03, positional={positional}), shard_frames=150)
print("finished")
"""


def _committed_shards(d: Path) -> int:
    try:
        return len(json.loads((d / "manifest.json").read_text())["streams"]["human"]["shards"])
    except (OSError, ValueError):
        return 0


@pytest.mark.parametrize("positional", [True, False])
def test_sigkill_then_resume_equals_clean_build(tmp_path, positional):
    clean, killed = tmp_path / "clean", tmp_path / "killed"
    build(clean, fake_source(60, positional=positional), shard_frames=150)
    child = subprocess.Popen(
        [sys.executable, "-c", _CHILD.format(root=str(ROOT), d=str(killed), positional=positional)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env={**os.environ, "JAX_PLATFORMS": "cpu"},
    )
    deadline = time.time() + 30
    while _committed_shards(killed) < 3 and time.time() < deadline and child.poll() is None:
        time.sleep(0.01)
    assert child.poll() is None, child.communicate()
    os.kill(child.pid, signal.SIGKILL)
    child.wait()
    assert child.returncode == -signal.SIGKILL
    partial = DatasetStore.open(killed)
    assert 0 < len(partial) < 60  # killed mid-way, with committed shards
    # clips.jsonl holds only clips of committed shards
    committed = {s["name"] for s in partial.manifest["streams"]["human"]["shards"]}
    assert all(r.streams["human"]["shard"] in committed for r in partial.clips())
    rep = build(killed, fake_source(60, positional=positional), shard_frames=150)
    assert rep.added == 60 - len(partial)
    store = DatasetStore.open(killed)
    ids = [r.id for r in store.clips()]
    assert sorted(ids) == [f"fake-{i:05d}" for i in range(60)] and len(set(ids)) == 60  # each exactly once
    for i in (0, 31, 59):
        np.testing.assert_array_equal(store.load_human(f"fake-{i:05d}").joints, fake_clip(i).joints)
    assert _tree_hashes(killed) == _tree_hashes(clean)  # byte-for-byte the clean build


def test_uncommitted_leftovers_are_discarded(tmp_path):
    d = tmp_path / "ds"
    build(d, fake_source(10), shard_frames=200)
    good = _tree_hashes(d)
    # what a writer killed between writing a shard and committing it leaves behind
    np.save(d / "shards" / "human-00099.npy", np.zeros((3, 66), np.float32))
    (d / "shards" / ".human-00100.npy.abc.tmp").write_bytes(b"torn")
    with open(d / "clips.jsonl", "ab") as f:
        f.write(b'{"id": "ghost", "num_')
    assert len(DatasetStore.open(d)) == 10  # readers see only committed bytes
    DatasetStore.open(d, write=True).close()
    assert _tree_hashes(d) == good


def test_one_writer_at_a_time(tmp_path):
    with DatasetStore.open(tmp_path / "ds", write=True, create=True):
        with pytest.raises(StoreError, match="another process"):
            DatasetStore.open(tmp_path / "ds", write=True)
    DatasetStore.open(tmp_path / "ds", write=True).close()  # released
    with pytest.raises(StoreError, match="not a dataset store"):
        DatasetStore.open(tmp_path / "nothing")


# ----------------------------------------------------------------------------- later streams, updates, export


def _fake_motion_fields(T: int) -> dict:
    q = np.zeros((T, 4), np.float32)
    q[:, 0] = 1
    kq = np.zeros((T, 17, 4), np.float32)
    kq[..., 0] = 1
    return {
        "root_pos": np.zeros((T, 3)) + [0, 0, 0.79],
        "root_quat": q,
        "dof_pos": np.full((T, 29), 0.1),
        "keypoint_pos": np.ones((T, 17, 3)),
        "keypoint_quat": kq,
    }


def test_drop_stream_replaces_a_derived_stream(tmp_path):
    # re-curating with another policy must not keep the old policy's clips in the curated stream
    from jaxschur.dataset import robot_spec

    d = tmp_path / "ds"
    build(d, fake_source(6), shard_frames=200)
    spec = StreamSpec("curated", robot_spec().fields, robot_spec().fps)
    with DatasetStore.open(d, write=True) as store:
        ids = [r.id for r in store.clips()]
        store.add_stream(
            spec, ((i, _fake_motion_fields(store.record(i).num_frames)) for i in ids[:4]), shard_frames=100
        )
        old_files = sorted(p.name for p in (d / "shards").glob("curated-*"))
        assert old_files
        with pytest.raises(ValueError):
            store.drop_stream("robot")
        assert store.drop_stream("curated") == 4
        assert store.drop_stream("curated") == 0  # already gone
        assert not any(store.record(i).has("curated") for i in ids) and "curated" not in store.streams
        assert not list((d / "shards").glob("curated-*"))
        moved = _fake_motion_fields(store.record(ids[5]).num_frames)
        moved["root_pos"] = moved["root_pos"] + [1.0, 0, 0]
        assert store.add_stream(spec, [(ids[5], moved)]) == 1  # the new policy keeps another clip
    store = DatasetStore.open(d)  # the drop is committed: a reopened store agrees
    assert [i for i in ids if store.record(i).has("curated")] == [ids[5]]
    np.testing.assert_allclose(store.load_stream(ids[5], "curated")["root_pos"], moved["root_pos"])
    assert store.info()["streams"]["curated"]["clips"] == 1


def test_robot_stream_update_and_export(tmp_path):
    d = tmp_path / "ds"
    build(d, fake_source(6), shard_frames=200)
    human_shards = {k: v for k, v in _tree_hashes(d).items() if k.startswith("shards/")}
    from jaxschur.dataset import robot_spec

    with DatasetStore.open(d, write=True) as store:
        ids = [r.id for r in store.clips()][:4]
        n = store.add_stream(
            robot_spec(), ((i, _fake_motion_fields(store.record(i).num_frames)) for i in ids), shard_frames=100
        )
        assert n == 4
        assert store.add_stream(robot_spec(), ((i, _fake_motion_fields(3)) for i in ids)) == 0  # resumable: skipped
        store.update_clip(ids[0], curation={"tracked": True, "mpjpe": 0.03})
        store.update_clip(ids[0], curation={"reason": "ok", "score": np.float32(0.5)})  # dicts merge
        with pytest.raises(ValueError):
            store.update_clip(ids[0], split="train")
        with pytest.raises(ValueError):
            store.add_stream(StreamSpec("robot", (("root_pos", (3,)),)), [])
    after = _tree_hashes(d)
    assert all(after[k] == v for k, v in human_shards.items())
    store = DatasetStore.open(d)
    assert store.info()["streams"]["robot"]["clips"] == 4 and store.info()["curated"] == 1
    assert store.record(ids[0]).curation == {"tracked": True, "mpjpe": 0.03, "reason": "ok", "score": 0.5}
    assert len(store.clips(stream="robot")) == 4
    np.testing.assert_allclose(store.load_stream(ids[1], "robot")["dof_pos"], 0.1)

    # export: human only, then with the robot motion fields
    out = tmp_path / "h.npz"
    assert cli.main(["data", "export", str(d), "--clip", "fake-00005", "--out", str(out)]) == 0
    with np.load(out) as z:
        assert z["joints"].shape[1:] == (22, 3) and "root_pos" not in z.files
        assert set(z.files) >= {"joints", "fps", "captions", "tags", "human_joint_names", "clip_id"}
    human = S.load_clip(out)  # readable as a human clip
    np.testing.assert_array_equal(human.joints, fake_clip(5).joints)
    out = tmp_path / "r.npz"
    assert cli.main(["data", "export", str(d), "--clip", ids[0], "--out", str(out)]) == 0
    with np.load(out) as z:
        from jaxschur.robot.motion import REQUIRED_KEYS

        assert set(z.files) >= set(REQUIRED_KEYS) | {"joints", "captions", "tags"}
        assert z["keypoint_pos"].shape == (z["joints"].shape[0], 17, 3) and z["joint_names"].shape == (29,)
        assert json.loads(str(z["curation"]))["tracked"] is True
    assert cli.main(["data", "export", str(d), "--split", "train", "--out", str(tmp_path / "train")]) == 0
    assert len(list((tmp_path / "train").glob("*.npz"))) == len(store.clips(split="train"))
    assert cli.main(["data", "export", str(d), "--clip", "nope", "--out", str(out)]) == 1


# ----------------------------------------------------------------------------- CLI


def test_cli_info_json_and_text(tmp_path, capsys):
    d = tmp_path / "ds"
    build(d, fake_source(8, extra=[S.Rejected("x", "fake", "bad")]), shard_frames=200)
    assert cli.main(["data", "info", str(d), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["clips"] == 8 and info["rejected"] == 1 and set(info["splits"]) == {"train", "test", "val"}
    assert cli.main(["data", "info", str(d)]) == 0
    out = capsys.readouterr().out
    assert "8 clips" in out and "rejected 1" in out
    assert cli.main(["data", "info", str(tmp_path / "none")]) == 1
    assert cli.main(["data", "build", str(d), "--source", "joints"]) == 2  # needs a PATH
    assert cli.main(["data", "build", str(d), "--source", "synth", "x", "--hours", "1"]) == 2  # takes none


def test_cli_build_joints_files_end_to_end(tmp_path, capsys):
    pytest.importorskip("jaxschur.human.formats")
    src = tmp_path / "arrays"
    src.mkdir()
    for i in range(6):
        np.save(src / f"take{i}.npy", fake_clip(i).joints)
    bad = fake_clip(9).joints.copy()
    bad[3] = np.nan
    np.save(src / "take_nan.npy", bad)
    (src / "take_junk.npy").write_bytes(b"not numpy")
    jmap = tmp_path / "map.json"
    jmap.write_text(
        json.dumps({"fps": 30, "up": "z", "scale": 1.0, "joints": {n: i for i, n in enumerate(S.JOINT_NAMES)}})
    )
    d = tmp_path / "ds"
    args = ["data", "build", str(d), "--source", "joints", str(src), "--joint-map", str(jmap), "--quiet"]
    assert cli.main(args) == 0
    store = DatasetStore.open(d)
    assert len(store) == 6 and len(store.rejected()) == 2
    assert {r["id"] for r in store.rejected()} == {"take_nan", "take_junk"}
    np.testing.assert_allclose(store.load_human(store.clips()[2].id).joints, fake_clip(2).joints, atol=1e-6)
    # joint arrays carry no text: the kinematic captioner describes each clip's stored motion
    from jaxschur.human.captioner import describe

    for r in store.clips():
        assert "auto_caption" in r.tags and len(r.captions) == 1 and r.captions[0]
        assert r.captions[0] == describe(store.load_human(r.id)).caption
    before = _tree_hashes(d)
    assert cli.main(args) == 0  # re-reading the same folder adds nothing
    assert _tree_hashes(d)["clips.jsonl"] == before["clips.jsonl"] and len(DatasetStore.open(d).rejected()) == 2


def test_cli_build_synth_end_to_end(tmp_path, capsys):
    synth = pytest.importorskip("jaxschur.human.synth")
    d = tmp_path / "ds"
    assert cli.main(["data", "build", str(d), "--source", "synth", "--hours", "0.01", "--quiet"]) == 0
    store = DatasetStore.open(d)
    from jaxschur.dataset.build import synth_clip_count

    n = synth_clip_count(synth.SynthConfig(), 0.01)
    assert len(store) + len(store.rejected()) == n and len(store) > 0
    r = store.clips()[0]
    ref = synth.make_clip(synth.SynthConfig(), int(r.id.rsplit("-", 1)[1]))
    np.testing.assert_allclose(store.load_human(r.id).joints, ref.joints, atol=1e-6)
    # extending the same seed adds clips, another seed is a second source
    assert cli.main(["data", "build", str(d), "--source", "synth", "--hours", "0.02", "--quiet"]) == 0
    assert cli.main(["data", "build", str(d), "--source", "synth", "--hours", "0.01", "--seed", "1", "--quiet"]) == 0
    info = DatasetStore.open(d).info()
    assert len(info["origins"]) == 2 and info["clips"] > len(store)
    # --style: people's carriage, a config of its own (another store here); out of range is refused
    e = tmp_path / "styled"
    assert cli.main(["data", "build", str(e), "--source", "synth", "--hours", "0.01", "--style", "1", "--quiet"]) == 0
    styled = DatasetStore.open(e).load_human(r.id).joints
    np.testing.assert_allclose(
        styled, synth.make_clip(synth.SynthConfig(style=1.0), int(r.id.rsplit("-", 1)[1])).joints, atol=1e-6
    )
    assert styled.shape != ref.joints.shape or np.abs(styled - ref.joints).max() > 1e-3
    assert (
        cli.main(["data", "build", str(tmp_path / "bad"), "--source", "synth", "--hours", "0.01", "--style", "-1"]) == 2
    )
    assert "style must be in [0, 2]" in capsys.readouterr().err and not (tmp_path / "bad").exists()
    # a field added later stays out of the source key at the value that makes the older stores' clips,
    # so a store built before it resumes and extends as the same source
    from jaxschur.dataset.build import synth_source

    assert "style" not in synth_source(synth.SynthConfig(), clips=1).key
    assert "style=1.0" in synth_source(synth.SynthConfig(style=1.0), clips=1).key


def test_add_robot_motion_then_export_reads_as_motion(tmp_path):
    from jaxschur.robot.motion import Motion, load_motion
    from tests.helpers import spinning_qpos

    d = tmp_path / "ds"
    build(d, fake_source(3), shard_frames=200)
    with DatasetStore.open(d, write=True) as store:
        motions = {r.id: Motion.from_qpos(spinning_qpos(r.num_frames)) for r in store.clips()}
        assert store.add_robot(motions.items()) == 3
    store = DatasetStore.open(d)
    m = store.load_robot("fake-00001")
    np.testing.assert_array_equal(m.dof_pos, motions["fake-00001"].dof_pos)
    assert m.text == fake_clip(1).captions
    store.export_clip("fake-00001", tmp_path / "c.npz")
    back = load_motion(tmp_path / "c.npz")  # the robot Motion file format, keypoints consistent with FK
    assert back.fk_error()[0] < 1e-5 and back.text == fake_clip(1).captions
