"""Streaming training data (issue #11): on-disk frame shards give the in-memory batches, lazily, and a
build that is interrupted, torn or out of date is rebuilt rather than read."""

import json
import shutil

import jax
import numpy as np
import pytest

from jaxschur.core import parallel
from jaxschur.core.io import atomic_write
from jaxschur.core.parallel import make_mesh, shard_batch
from jaxschur.dataset import DatasetStore, build
from jaxschur.robot.motion import Motion
from jaxschur.tokenizer import data as D
from jaxschur.tokenizer import shards as SH
from jaxschur.tokenizer.data import FrameSet, WindowSampler, eval_windows
from tests.helpers import spinning_qpos
from tests.test_dataset_store import fake_source

SHARD_ROWS = 128  # the fake clips are 30-72 frames: several shards, clips across their edges


def _add_robot(d):
    with DatasetStore.open(d, write=True) as store:
        todo = [r for r in store.clips() if "robot" not in r.streams]
        store.add_robot(
            (r.id, Motion.from_qpos(spinning_qpos(r.num_frames, 0.5 + 0.1 * i))) for i, r in enumerate(todo)
        )


@pytest.fixture(scope="module")
def store_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("stream") / "ds"
    build(d, fake_source(16), shard_frames=400)
    _add_robot(d)
    return d


@pytest.fixture(scope="module")
def memory(store_dir):
    train = FrameSet.from_store(store_dir, "train", stream=False)
    return train, FrameSet.from_store(store_dir, "test", normalizer=train.normalizer, stream=False)


@pytest.fixture
def small_shards(monkeypatch):
    monkeypatch.setattr(SH, "SHARD_ROWS", SHARD_ROWS)


def _streamed(store_dir, cache, split="train", normalizer=None):
    return FrameSet.from_store(store_dir, split, normalizer=normalizer, stream=True, cache_dir=cache)


def _same(a: FrameSet, b: FrameSet):
    assert a.clip_ids == b.clip_ids and a.split == b.split
    np.testing.assert_array_equal(a.offsets, b.offsets)
    np.testing.assert_array_equal(np.asarray(a.frames), np.asarray(b.frames))
    np.testing.assert_array_equal(a.normalizer.mean, b.normalizer.mean)
    np.testing.assert_array_equal(a.normalizer.std, b.normalizer.std)


def test_streamed_batches_equal_in_memory(store_dir, memory, tmp_path, small_shards):
    mem, mem_test = memory
    st = _streamed(store_dir, tmp_path)
    assert st.streaming and not mem.streaming and isinstance(st.frames, SH.FrameShards)
    assert st.frames.num_shards >= 3 and np.any(st.offsets[:-1] // SHARD_ROWS != (st.offsets[1:] - 1) // SHARD_ROWS)
    _same(mem, st)  # the chunked normaliser fit equals Normalizer.fit bit for bit
    for c in (0, st.num_clips - 1):
        np.testing.assert_array_equal(st.clip(c), mem.clip(c))
    a, b = WindowSampler(mem, 32, 8, seed=3), WindowSampler(st, 32, 8, seed=3)
    for step in (0, 1, 17):
        np.testing.assert_array_equal(a.batch_at(step), b.batch_at(step))
    test = _streamed(store_dir, tmp_path, "test", st.normalizer)
    _same(mem_test, test)
    np.testing.assert_array_equal(eval_windows(mem_test, 32, 5)[0], eval_windows(test, 32, 5)[0])
    np.testing.assert_array_equal(eval_windows(mem_test, 32)[0][:5], eval_windows(test, 32, 5)[0])


def test_streamed_rows_are_read_lazily_and_per_device(store_dir, memory, tmp_path, small_shards):
    _streamed(store_dir, tmp_path)  # build
    st = _streamed(store_dir, tmp_path)  # reopen: nothing read yet
    assert st.frames.open_shards == () and "_normalized" not in st.__dict__
    sampler, ref = WindowSampler(st, 32, 8, seed=1), WindowSampler(memory[0], 32, 8, seed=1)
    clip, start = sampler.starts_at(0)
    first = st.offsets[clip] + start
    needed = set(np.unique(np.concatenate([first, first + 31]) // SHARD_ROWS).tolist())

    lazy = sampler.lazy_batch_at(0)
    fetch, asked = lazy.fetch, []
    lazy.fetch = lambda rows: (asked.append(np.array(rows)), fetch(rows))[1]
    x = shard_batch(lazy, make_mesh())  # 2 host devices: each asks for its own 4 rows
    np.testing.assert_array_equal(np.asarray(x), ref.batch_at(0))
    assert sorted(len(r) for r in asked) == [4, 4] and sorted(np.concatenate(asked).tolist()) == list(range(8))
    assert set(st.frames.open_shards) <= needed and "_normalized" not in st.__dict__
    assert all(isinstance(st.frames._shard(k), np.memmap) for k in st.frames.open_shards)


def test_interrupted_or_torn_build_is_rebuilt(store_dir, memory, tmp_path, small_shards, monkeypatch):
    real_write, calls = SH._write_npy, []

    def dies_on_second(path, data):  # the disk fills while shard 1 is half written
        calls.append(path.name)
        if len(calls) == 2:

            def half(tmp):
                with open(tmp, "wb") as f:
                    np.save(f, data)
                    f.truncate(f.tell() // 2)
                raise OSError("no space left on device")

            atomic_write(path, half)
        real_write(path, data)

    monkeypatch.setattr(SH, "_write_npy", dies_on_second)
    with pytest.raises(OSError, match="no space"):
        _streamed(store_dir, tmp_path)
    (folder,) = [p for p in tmp_path.iterdir() if p.name.startswith("train-")]
    assert sorted(p.name for p in folder.iterdir()) == [".lock", "frames-00000.npy"]  # no index, no torn shard

    monkeypatch.setattr(SH, "_write_npy", real_write)
    real_frames, computed = D.motion_frames, []
    monkeypatch.setattr(D, "motion_frames", lambda m, layout: (computed.append(1), real_frames(m, layout))[1])
    (folder / ".frames-00003.npy.abc.tmp").write_bytes(b"killed mid-write")
    st = _streamed(store_dir, tmp_path)  # resumes: shard 0's clips are not recomputed
    assert 0 < len(computed) < st.num_clips and not list(folder.glob(".*.tmp"))
    _same(memory[0], st)

    # a shard torn outside our atomic writes (no index yet): detected by its size, rewritten
    good = (folder / "frames-00001.npy").read_bytes()
    (folder / SH.INDEX).unlink()
    (folder / "frames-00001.npy").write_bytes(good[: len(good) // 2])
    _same(memory[0], _streamed(store_dir, tmp_path))
    # ... and with an index: the recorded size no longer matches, so it is rebuilt too
    (folder / "frames-00002.npy").write_bytes(b"")
    _same(memory[0], _streamed(store_dir, tmp_path))


def test_other_dataset_version_rebuilds(store_dir, tmp_path, small_shards):
    st = _streamed(store_dir, tmp_path)
    folder = st.frames.folder
    index = json.loads((folder / SH.INDEX).read_text())
    (folder / SH.INDEX).write_text(json.dumps({**index, "key": "0" * 64}))  # an index of another version
    again = _streamed(store_dir, tmp_path)
    assert again.frames.key == st.frames.key == json.loads((folder / SH.INDEX).read_text())["key"]

    d = tmp_path / "grown"
    shutil.copytree(store_dir, d)
    build(d, fake_source(8, prefix="more"), shard_frames=400)  # new clips, then their robot stream
    _add_robot(d)
    grown = _streamed(d, tmp_path)
    assert grown.frames.folder != folder and grown.frames.key != st.frames.key and folder.is_dir()
    assert grown.num_clips > st.num_clips
    _same(FrameSet.from_store(d, "train", stream=False), grown)


def test_stream_is_chosen_above_the_memory_budget(store_dir, tmp_path, monkeypatch):
    monkeypatch.setenv(SH.STREAM_ENV, "1000")
    assert FrameSet.from_store(store_dir, "train", cache_dir=tmp_path).streaming
    monkeypatch.setenv(SH.STREAM_ENV, str(1 << 40))
    assert not FrameSet.from_store(store_dir, "train", cache_dir=tmp_path).streaming
    assert SH.want_stream(True, 0) and not SH.want_stream(False, 1 << 60)


def test_token_set_streams_text_states(store_dir):
    from jaxschur.generate.pipeline import token_sets
    from jaxschur.generate.train import CachedText
    from jaxschur.text import build_text_cache
    from tests.test_text_encoder import _HashEncoder

    store = DatasetStore.open(store_dir)
    cache = build_text_cache(store, _HashEncoder(), store_dir.parent / "text.safetensors")
    rng = np.random.default_rng(0)
    recs = store.clips(stream="robot")
    tokens = {
        "ids": [r.id for r in recs],
        "splits": [r.split for r in recs],
        "clips": {r.id: rng.integers(0, 50, rng.integers(3, 12)) for r in recs},
    }
    mem = token_sets(store, tokens, cache, pad_id=51, max_len=12, stream=False)["train"]
    st = token_sets(store, tokens, cache, pad_id=51, max_len=12, stream=True)["train"]
    assert isinstance(st.text_states, CachedText) and st.streaming and not mem.streaming
    assert st.text_states.shape == mem.text_states.shape and st.text_mask.shape == mem.text_mask.shape
    for step in (0, 3):
        a, b = mem.batch_at(step, 6, 1), st.batch_at(step, 6, 1)
        for k in a:
            assert a[k].dtype == b[k].dtype, k
            np.testing.assert_array_equal(a[k], b[k])
    lazy = st.lazy_batch_at(2, 6, 1)
    placed = {k: np.asarray(shard_batch(v, make_mesh())) for k, v in lazy.items()}
    for k, v in mem.batch_at(2, 6, 1).items():
        np.testing.assert_array_equal(placed[k], v)
    assert isinstance(lazy["text_states"], parallel.HostBatch)


def test_host_batch_indexing():
    hb = parallel.HostBatch((6, 3), np.float32, lambda rows: np.stack([rows * 10.0 + j for j in range(3)], axis=1))
    full = np.asarray(hb)
    np.testing.assert_array_equal(full[:, 0], np.arange(6) * 10.0)
    np.testing.assert_array_equal(hb[2], full[2])
    np.testing.assert_array_equal(hb[1:4, 2], full[1:4, 2])
    x = parallel.global_array(hb, jax.sharding.NamedSharding(make_mesh(), jax.sharding.PartitionSpec("data")))
    np.testing.assert_array_equal(np.asarray(x), full)


@pytest.fixture(scope="module")
def text_cache(store_dir):
    from jaxschur.text import build_text_cache
    from tests.test_text_encoder import _HashEncoder

    with DatasetStore.open(store_dir) as store:
        return build_text_cache(store, _HashEncoder(), store_dir.parent / "pairs-text.safetensors")


def _robot_clips(store_dir, split, stream, cache=None):
    from jaxschur.evaluate.data import RobotClips

    with DatasetStore.open(store_dir) as store:
        return RobotClips.from_store(store, split, stream=stream, cache_dir=cache)


def test_evaluator_pairs_stream(store_dir, memory, text_cache, tmp_path, small_shards):
    from jaxschur.evaluate.data import PairSampler
    from jaxschur.robot.representation import FULL

    mem, st = _robot_clips(store_dir, "train", False), _robot_clips(store_dir, "train", True, tmp_path)
    assert st.streaming and not mem.streaming and st.frames.layout == "raw" and st.frames.num_shards >= 3
    assert st.frames.shape == mem.frames.shape and st.clip_ids == mem.clip_ids
    np.testing.assert_array_equal(st.offsets, mem.offsets)
    np.testing.assert_array_equal(np.asarray(st.frames), mem.frames)
    packed = _streamed(store_dir, tmp_path)  # the packed frames' folder is another one, beside it
    assert packed.frames.folder != st.frames.folder and packed.frames.key != st.frames.key
    make = lambda clips: PairSampler(clips, memory[0].normalizer, FULL, text_cache, batch=6, max_len=32, seed=2)
    a, b = make(mem), make(st)
    assert a.text_len == b.text_len and a.skipped == b.skipped
    for step in (0, 4):
        x, y = a.batch_at(step), b.batch_at(step)
        for k in x:
            assert x[k].dtype == y[k].dtype, k
            np.testing.assert_array_equal(x[k], y[k])


def test_mdm_batches_stream(store_dir, memory, text_cache, tmp_path, small_shards):
    from jaxschur.baselines import mdm

    cfg = mdm.train_config("mu", batch=4)
    with DatasetStore.open(store_dir) as store:
        mem = mdm._samplers(store, cfg, text_cache, memory[0].normalizer, stream=False)
        st = mdm._samplers(store, cfg, text_cache, memory[0].normalizer, stream=True)
    assert st[0].clips.streaming and st[1].clips.streaming and not mem[0].clips.streaming
    assert st[0].window == mem[0].window and st[0].fields == mem[0].fields
    for step in (0, 3):
        x, y = mem[0].batch_at(step), st[0].batch_at(step)
        for k in x:
            assert x[k].dtype == y[k].dtype, k
            np.testing.assert_array_equal(x[k], y[k])
    for x, y in zip(mem[1].fixed_batches(2), st[1].fixed_batches(2)):
        for k in x:
            np.testing.assert_array_equal(x[k], y[k])
    lazy = st[0].lazy_batch_at(1)
    assert isinstance(lazy["raw"], parallel.HostBatch)
    placed = {k: np.asarray(shard_batch(v, make_mesh())) for k, v in lazy.items()}
    for k, v in mem[0].batch_at(1).items():
        np.testing.assert_array_equal(placed[k], v)


def test_chunked_test_evaluation_equals_all_at_once(store_dir, memory, tmp_path, small_shards):
    import dataclasses

    from jaxschur.tokenizer import metrics as M
    from jaxschur.tokenizer.conv import PRESETS, num_codes
    from jaxschur.tokenizer.run import code_statistics, evaluate_split, reconstruct_windows
    from jaxschur.tokenizer.train import TrainConfig, init_state

    cfg = dataclasses.replace(PRESETS["mu"], in_dim=memory[1].layout.dim)
    state = init_state(TrainConfig(steps=1, batch=4, window=16, model=cfg))
    p, q = state["params"], state["qstate"]
    test = memory[0]  # the train split: more windows than the tiny test split
    windows, _ = eval_windows(test, 16)
    assert windows.shape[0] > 8  # several chunks of 4, the last one partial
    recon, idx = reconstruct_windows(cfg, p, q, windows, 4)
    want = M.evaluate_reconstruction(windows, recon, test.normalizer, test.layout)  # every window at once
    n = num_codes(cfg)
    want.update(
        usage=M.usage(idx, n),
        usage_ceiling=M.usage_ceiling(idx.size, n),
        perplexity=M.perplexity(idx, n),
        dead_codes=M.dead_codes(idx, n),
        codebook=n,
        windows=int(windows.shape[0]),
        frames=int(windows.shape[0] * 16),
    )
    streamed = _streamed(store_dir, tmp_path)
    for fs, chunk in ((test, 4), (test, 7), (streamed, 4), (test, 1 << 20)):
        got = evaluate_split(cfg, p, q, fs, 16, batch=4, chunk=chunk)
        assert got.keys() == want.keys()
        for k in ("usage", "usage_ceiling", "perplexity", "dead_codes", "codebook", "windows", "frames"):
            assert got[k] == want[k], k
        for k in ("mpjpe", "mpkpe", "mpjpe_aligned", "l1"):
            np.testing.assert_allclose(got[k], want[k], rtol=1e-6, err_msg=k)
        codes = code_statistics(cfg, p, q, fs, 16, batch=4, chunk=chunk)  # the same counts, no errors
        assert codes == {
            **{k: want[k] for k in ("usage", "usage_ceiling", "perplexity", "dead_codes", "codebook")},
            "tokens": int(idx.size),
        }


def test_sentence_embeddings_in_chunks(text_cache):
    from jaxschur.evaluate.data import sentence_embeddings

    states = np.asarray(text_cache.states, np.float32)  # every word state at once: the reference
    mean = np.add.reduceat(states, text_cache.offsets[:-1], axis=0) / np.maximum(text_cache.lengths, 1)[:, None]
    want = (mean / np.maximum(np.linalg.norm(mean, axis=-1, keepdims=True), 1e-12)).astype(np.float32)
    for chunk in (1, 3, 1 << 14):
        np.testing.assert_array_equal(sentence_embeddings(text_cache, chunk), want)
