"""Tokenizer training loop: resume exactness, frames on the devices == windows from the host, sharded ==
single-device step, loss goes down."""

import dataclasses

import jax
import numpy as np
import pytest

from jaxschur.core.loop import root_keys
from jaxschur.core.optim import OptimConfig
from jaxschur.core.parallel import make_mesh, replicate, shard_batch
from jaxschur.tokenizer.conv import PRESETS
from jaxschur.tokenizer.data import FrameSet, WindowSampler
from jaxschur.tokenizer.run import load_tokenizer
from jaxschur.tokenizer.train import (
    TrainConfig,
    evaluate,
    gather_windows,
    init_state,
    latest_checkpoint,
    make_train_step,
    train,
)

E = 137


def _frameset(seed=0, n_clips=3, length=80):
    rng = np.random.default_rng(seed)
    clips = []
    for _ in range(n_clips):
        noise = rng.normal(size=(length + 8, E)).astype(np.float32)
        kernel = np.ones(9, np.float32) / 9.0
        smooth = np.stack([np.convolve(noise[:, j], kernel, mode="valid") for j in range(E)], axis=1)
        clips.append(smooth[:length])
    return FrameSet.from_frames(clips)


def _cfg(steps, **kw):
    model = dataclasses.replace(PRESETS["mu"], in_dim=E)
    optim = OptimConfig(lr=3e-3, warmup_steps=2, total_steps=40)
    return TrainConfig(
        steps=steps, batch=4, window=16, seed=0, log_every=1, eval_every=0, ckpt_every=0, optim=optim, model=model, **kw
    )


@pytest.fixture(scope="module")
def fs():
    return _frameset()


def _flat(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(jax.device_get(tree))]


def _with_quantizer(cfg, quantizer):
    return dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, quantizer=quantizer))


@pytest.mark.parametrize("quantizer", ["fsq", "vq"])
def test_resume_is_exact(fs, tmp_path, quantizer):
    # VQ: qstate is non-empty and init_vq_state aliases codebook/embed_sum (a donation hazard)
    full = train(_with_quantizer(_cfg(6), quantizer), fs, str(tmp_path / "full"), resume=False)
    part = str(tmp_path / "part")
    train(_with_quantizer(_cfg(3), quantizer), fs, part)
    assert latest_checkpoint(part).endswith("step_00000003")
    resumed = train(_with_quantizer(_cfg(6), quantizer), fs, part)
    assert latest_checkpoint(part).endswith("step_00000006")
    assert len(_flat(full)) == len(_flat(resumed))
    for a, b in zip(_flat(full), _flat(resumed)):
        np.testing.assert_allclose(a.astype(np.float64), b.astype(np.float64), atol=1e-6)
    # the checkpoint reloads for inference
    params, qstate = load_tokenizer(latest_checkpoint(part), _with_quantizer(_cfg(6), quantizer).model)
    for a, b in zip(_flat((params, qstate)), _flat((resumed["params"], resumed["qstate"]))):
        np.testing.assert_allclose(a.astype(np.float64), b.astype(np.float64), atol=1e-6)
    assert (qstate == {}) == (quantizer == "fsq")


def test_device_data_trains_the_same_parameters(fs, tmp_path):
    """Frames on the devices (windows gathered in the step) and windows gathered on the host give
    the same parameters, on the 2-device mesh, and a run may resume with the other placement."""
    cfg = _cfg(4)
    host = train(cfg, fs, str(tmp_path / "host"), resume=False, device_data=False)
    dev = train(cfg, fs, str(tmp_path / "dev"), resume=False, device_data=True)
    part = str(tmp_path / "part")
    train(_cfg(2), fs, part, device_data=False)
    resumed = train(cfg, fs, part, device_data=True)
    for a, b, c in zip(_flat(host), _flat(dev), _flat(resumed)):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)
    x = WindowSampler(fs, cfg.window, cfg.batch, cfg.seed)
    np.testing.assert_array_equal(
        np.asarray(gather_windows(jax.numpy.asarray(fs.normalized()), jax.numpy.asarray(x.firsts_at(3)), cfg.window)),
        x.batch_at(3),
    )


def test_sharded_step_matches_single_device(fs):
    assert len(jax.devices()) >= 2
    cfg = _cfg(1)
    x = WindowSampler(fs, cfg.window, cfg.batch, cfg.seed).batch_at(0)
    key = jax.random.fold_in(root_keys(cfg.seed)[1], 0)
    out = []
    for devs in (jax.devices()[:1], jax.devices()[:2]):
        mesh = make_mesh(devs)
        step = jax.jit(make_train_step(cfg), donate_argnums=0)
        state, metrics = step(replicate(init_state(cfg), mesh), shard_batch(x, mesh), key)
        out.append((_flat(state["params"]), float(metrics["loss"])))
    (p1, l1), (p2, l2) = out
    assert abs(l1 - l2) < 1e-5
    for a, b in zip(p1, p2):
        np.testing.assert_allclose(a, b, atol=1e-5)


def test_batch_not_divisible_raises(fs):
    mesh = make_mesh(jax.devices()[:2])
    with pytest.raises(AssertionError, match="divisible"):
        shard_batch(np.zeros((3, 16, E), np.float32), mesh)


def test_loss_decreases(fs, tmp_path):
    # The mu tokenizer on random smooth frames only gets ~10% below predict-the-mean in 30 steps,
    # so compare the deterministic eval loss on a fixed window set (the train set) before/after.
    losses, evals = [], []
    cfg = dataclasses.replace(_cfg(30), eval_every=15)
    before = evaluate(cfg, init_state(cfg), fs)["eval_loss"]
    state = train(
        cfg,
        fs,
        str(tmp_path / "run"),
        test_set=fs,
        resume=False,
        log_fn=lambda s, m: losses.append(m["loss"]) if "loss" in m else evals.append(m),
    )
    assert len(losses) == 30 and len(evals) == 2
    after = evaluate(cfg, state, fs)["eval_loss"]
    np.testing.assert_allclose(after, evals[-1]["eval_loss"], rtol=1e-5)
    assert after < 0.95 * before, (before, after)
    assert np.mean(losses[-5:]) < np.mean(losses[:3]), losses
