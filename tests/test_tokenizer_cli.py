"""`tokenizer train|eval|encode|decode` end to end on a tiny store: run directory, resume, metrics,
token files, decoding back to a valid robot motion; bf16 compute stays close to fp32."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxschur.cli import main
from jaxschur.core.ckpt import checkpoint_steps
from jaxschur.robot.motion import Motion, load_motion, save_motion
from jaxschur.tokenizer import conv
from jaxschur.tokenizer.cli import load_tokens
from jaxschur.tokenizer.run import Tokenizer
from tests.test_tokenizer_data_metrics import smooth_qpos

TRAIN = ["--preset", "mu", "--steps", "4", "--batch", "4", "--window", "16", "--ckpt-every", "2", "--eval-every", "2"]


@pytest.fixture(scope="module")
def store_dir(tmp_path_factory):
    from jaxschur.dataset import DatasetStore, build
    from tests.test_dataset_store import fake_source

    d = tmp_path_factory.mktemp("tok") / "ds"
    build(d, fake_source(16), shard_frames=400)
    with DatasetStore.open(d, write=True) as store:
        store.add_robot((r.id, Motion.from_qpos(smooth_qpos(r.num_frames, i))) for i, r in enumerate(store.clips()))
    return d


@pytest.fixture(scope="module")
def run_dir(store_dir):
    out = store_dir.parent / "run"
    assert main(["tokenizer", "train", "--data", str(store_dir), "--out", str(out), *TRAIN]) == 0
    return out


def test_train_writes_run_and_resumes(run_dir, store_dir, capsys):
    assert checkpoint_steps(run_dir) == [2, 4]
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert {"mpjpe", "mpkpe", "l1", "usage"} <= set(metrics) and 0 < metrics["usage"] <= 1
    assert metrics["codebook"] == 1000 and metrics["mpjpe"] > 0
    logged = [json.loads(line) for line in (run_dir / "log.jsonl").read_text().splitlines()]
    evals = [r["step"] for r in logged if "eval_mpjpe" in r]
    assert evals == [2, 4], evals  # periodic test-split evaluation with the paper's metrics
    # same command again: resumes at the last checkpoint, nothing left to do, no new checkpoint
    before = (run_dir / "step_00000004" / "params.safetensors").stat().st_mtime_ns
    assert main(["tokenizer", "train", "--data", str(store_dir), "--out", str(run_dir), *TRAIN]) == 0
    assert (run_dir / "step_00000004" / "params.safetensors").stat().st_mtime_ns == before
    # a different config into the same directory is refused, the run is untouched
    assert main(["tokenizer", "train", "--data", str(store_dir), "--out", str(run_dir), *TRAIN, "--lr", "1e-2"]) == 1
    assert "different config" in capsys.readouterr().err
    assert checkpoint_steps(run_dir) == [2, 4]


def test_eval_cli(run_dir, tmp_path):
    out = tmp_path / "m.json"
    assert main(["tokenizer", "eval", str(run_dir), "--out", str(out)]) == 0
    m = json.loads(out.read_text())
    assert m["step"] == 4 and m["split"] == "test"
    final = json.loads((run_dir / "metrics.json").read_text())
    assert m["mpjpe"] == pytest.approx(final["mpjpe"], rel=1e-5)  # the same checkpoint, the same number
    assert main(["tokenizer", "eval", str(run_dir), "--step", "2", "--out", str(out)]) == 0
    assert json.loads(out.read_text())["step"] == 2


def test_encode_decode(run_dir, store_dir, tmp_path):
    from jaxschur.dataset import DatasetStore

    toks = tmp_path / "tokens.npz"
    assert main(["tokenizer", "encode", str(run_dir), str(store_dir), "--out", str(toks)]) == 0
    tf = load_tokens(toks)
    with DatasetStore.open(store_dir) as store:
        records = store.clips(stream="robot")
        assert tf["ids"] == [r.id for r in records]
        assert tf["splits"] == [r.split for r in records]
        first = store.load_robot(records[0].id)
    assert tf["codebook"] == 1000 and tf["stride"] == 4
    for r in records:
        t = tf["clips"][r.id]
        assert t.shape == (-(-r.num_frames // 4),) and t.dtype == np.int32
        assert t.min() >= 0 and t.max() < 1000
    # one motion file gives the same tokens as the store's copy of it
    mfile = tmp_path / "one.npz"
    save_motion(mfile, first)
    one = tmp_path / "one_tokens.npz"
    assert main(["tokenizer", "encode", str(run_dir), str(mfile), "--out", str(one)]) == 0
    np.testing.assert_array_equal(load_tokens(one)["clips"]["one"], tf["clips"][records[0].id])

    out = tmp_path / "dec.npz"
    assert main(["tokenizer", "decode", str(run_dir), str(toks), "--clip", records[0].id, "--out", str(out)]) == 0
    m = load_motion(out)
    assert m.num_frames == 4 * tf["clips"][records[0].id].size and m.limit_violations() == 0
    pos_err, _ = m.fk_error()
    assert pos_err < 1e-4  # keypoints consistent with root + DoF
    assert main(["tokenizer", "decode", str(run_dir), "--indices", "0,5,999", "--out", str(out)]) == 0
    assert load_motion(out).num_frames == 12
    assert main(["tokenizer", "decode", str(run_dir), "--indices", "0,1000", "--out", str(out)]) == 1
    assert main(["tokenizer", "decode", str(run_dir), str(toks), "--clip", "nope", "--out", str(out)]) == 2


def test_tokenizer_round_trip_api(run_dir, store_dir):
    tok = Tokenizer.load(run_dir)
    assert tok.step == 4 and tok.num_codes == 1000
    frames = np.random.default_rng(0).normal(size=(37, tok.layout.dim)).astype(np.float32)
    idx = tok.encode_frames(frames)
    assert idx.shape == (10,)
    assert tok.decode_frames(idx).shape == (40, tok.layout.dim)
    # many clips at once (buckets, batches, padded short chunks) give each clip's own tokens
    rng = np.random.default_rng(1)
    clips = [rng.normal(size=(n, tok.layout.dim)).astype(np.float32) for n in (37, 5, 40, 70, 38, 1, 64)]
    many = tok.encode_many(clips, batch=2)
    assert [len(t) for t in many] == [-(-len(c) // tok.stride) for c in clips]
    assert all(np.array_equal(a, tok.encode_frames(c)) for a, c in zip(many, clips))
    # and back: decoding many at once gives each array's own frames
    decoded = tok.decode_many(many, batch=2)
    assert [len(f) for f in decoded] == [len(t) * tok.stride for t in many]
    assert all(np.allclose(f, tok.decode_frames(t), atol=1e-5) for f, t in zip(decoded, many))
    with pytest.raises(ValueError, match="no tokens"):
        tok.decode_many([many[0], np.zeros(0, np.int32)])
    with pytest.raises(FileNotFoundError, match="not a tokenizer run"):
        Tokenizer.load(store_dir)


def test_bf16_compute_close_to_fp32():
    cfg = conv.PRESETS["mu"]
    params, qstate = conv.init_tokenizer(jax.random.key(0), cfg)
    x = jax.random.normal(jax.random.key(1), (2, 32, cfg.in_dim))
    r32, _, _, _ = conv.apply(params, qstate, cfg, x)
    r16, _, _, _ = conv.apply(params, qstate, dataclasses.replace(cfg, compute_dtype="bfloat16"), x)
    assert r16.dtype == jnp.float32 and bool(jnp.isfinite(r16).all())
    rel = float(jnp.linalg.norm(r16 - r32) / jnp.linalg.norm(r32))
    assert rel < 0.2, rel  # bf16 activations, fp32 bottleneck: close, not equal
    assert rel > 0  # it did run in lower precision
    with pytest.raises(ValueError, match="compute_dtype"):
        conv.apply(params, qstate, dataclasses.replace(cfg, compute_dtype="float16"), x)


def test_export_is_a_small_bf16_run_that_decodes_like_the_original(run_dir, store_dir, tmp_path, capsys):
    from safetensors.numpy import load_file

    out = tmp_path / "exported"
    assert main(["tokenizer", "export", str(run_dir), "--out", str(out)]) == 0
    meta = json.loads((out / "run.json").read_text())
    assert meta["params_dtype"] == "bfloat16" and meta["source"]["step"] == 4 and meta["frame_format"] == 2
    assert checkpoint_steps(out) == [4] and not (out / "step_00000004" / "opt_state.safetensors").exists()
    stored = load_file(str(out / "step_00000004" / "params.safetensors"))
    assert {a.dtype.itemsize for a in stored.values()} == {2}  # every float array stored in 16 bits
    orig, small = Tokenizer.load(run_dir), Tokenizer.load(out)
    frames = np.asarray(small.normalizer.denormalize(np.zeros((32, orig.layout.dim), np.float32)))
    frames += np.sin(np.arange(32))[:, None].astype(np.float32) * small.normalizer.std
    a, b = orig.decode_frames(orig.encode_frames(frames)), small.decode_frames(orig.encode_frames(frames))
    scale = np.abs(a).max()
    assert np.abs(a - b).max() < 0.05 * scale  # bf16 weights: close to the float32 decoder, not equal
    # a run of another frame format is refused with a clear error, not misread
    meta["frame_format"] = 1
    (out / "run.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="frames of format 1"):
        Tokenizer.load(out)
    assert main(["tokenizer", "eval", str(out), "--data", str(store_dir)]) == 1
    assert "format 1" in capsys.readouterr().err
