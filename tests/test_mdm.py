"""The MDM baseline (jaxschur.baselines.mdm): schedule, guidance, padding mask, exact resume, overfitting
one clip through the store -> run directory -> DDIM sampling path, and the `mdm` command line."""

import argparse
import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxschur.baselines import mdm
from jaxschur.robot.motion import Motion
from tests.test_tokenizer_data_metrics import smooth_qpos

MU = mdm.get_config("mu").model


def _store(root, clips):
    """A store of the given human clips, each with a smooth robot motion of its length."""
    from jaxschur.dataset import DatasetStore, Source, build

    clips = list(clips)
    build(
        root,
        Source(
            "fake",
            f"fake:mdm:{len(clips)}:{root.name}",
            lambda start: iter(clips[start:]),
            {"n": len(clips)},
            positional=True,
            total=len(clips),
        ),
        shard_frames=10_000,
    )
    with DatasetStore.open(root, write=True) as store:
        store.add_robot((r.id, Motion.from_qpos(smooth_qpos(r.num_frames, i))) for i, r in enumerate(store.clips()))
    return root


@pytest.fixture(scope="module")
def text_encoder():
    from jaxschur.text import TextEncoderConfig, load_text_encoder

    return load_text_encoder(TextEncoderConfig())


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """One train clip ("fake-00026", 32 frames) and two test clips (34 and 48 frames), each captioned."""
    from tests.test_dataset_store import fake_clip

    return _store(tmp_path_factory.mktemp("mdm") / "ds", [fake_clip(26), fake_clip(7), fake_clip(9)])


# one training config for the overfit run and the resumed run, so both use one compiled step
CFG = {"preset": "mu", "steps": 400, "overrides": ["log_every=100", "eval_every=200", "ckpt_every=200"]}
TRAIN_ARGS = ["--preset", "mu", "--steps", "400", "--set", "log_every=100", "eval_every=200", "ckpt_every=200"]
DDIM = 20  # sampling steps in these tests (one compiled sampler)


@pytest.fixture(scope="module")
def run(store, text_encoder):
    """The "mu" model trained for 400 steps on the store's one train clip."""
    out = store.parent / "run"
    summary = mdm.train_from_store(store, mdm.train_config(**CFG), out, text_encoder=text_encoder)
    return out, summary


def _batch(B=3, T=24, lengths=(24, 13, 5), seed=0):
    rng = np.random.default_rng(seed)
    mask = np.arange(T)[None, :] < np.asarray(lengths)[:, None]  # (B, T)
    x0 = np.where(mask[..., None], rng.normal(size=(B, T, MU.d_frame)), 0.0).astype(np.float32)
    return {
        "x0": jnp.asarray(x0),
        "mask": jnp.asarray(mask),
        "text": jnp.asarray(rng.normal(size=(B, MU.d_text)), jnp.float32),
    }


@pytest.fixture(scope="module")
def mu_params():
    return mdm.init_state(mdm.get_config("mu"))["params"]  # jitted and cached: the training tests reuse the compile


# ----------------------------------------------------------------------------- pieces


def test_cosine_schedule():
    ab = mdm.alphas_bar(MU)
    assert ab.shape == (1000,)
    assert np.all(np.diff(ab) < 0), "abar must fall at every step"
    assert 0.9999 < ab[0] < 1.0 and ab[-1] < 1e-6
    # before the last (clipped) beta, the product telescopes to f((t + 1) / T) / f(0)
    f = lambda u: np.cos((u + 0.008) / 1.008 * np.pi / 2) ** 2  # noqa: E731
    np.testing.assert_allclose(ab[:-1], f(np.arange(1, 1000) / 1000) / f(0.0), rtol=1e-6, atol=1e-12)
    assert abs(ab[499] - 0.4938) < 1e-3  # about half the signal left halfway
    ts = mdm.ddim_timesteps(1000, 50)
    assert ts[0] == 999 and ts[-1] == 0 and ts.size == 50 and np.all(np.diff(ts) < 0)


def test_guidance_scale_one_is_the_conditional_prediction(mu_params):
    params, b = mu_params, _batch()
    x_t, t = b["x0"] + 0.3, jnp.array([0, 400, 999], jnp.int32)
    no, yes = jnp.zeros(3, bool), jnp.ones(3, bool)
    fwd = jax.jit(mdm.apply, static_argnums=1)
    cond = fwd(params, MU, x_t, t, b["text"], b["mask"], no)
    uncond = fwd(params, MU, x_t, t, b["text"], b["mask"], yes)
    valid = np.asarray(b["mask"])
    assert np.abs(np.asarray(cond - uncond))[valid].mean() > 1e-3  # the text matters, so the test has teeth
    guided = jax.jit(mdm.guided_x0, static_argnums=1)
    for s, want in ((1.0, cond), (0.0, uncond), (3.0, uncond + 3.0 * (cond - uncond))):
        got = guided(params, MU, x_t, t, b["text"], b["mask"], s)
        np.testing.assert_allclose(np.asarray(got)[valid], np.asarray(want)[valid], atol=2e-5, err_msg=f"scale {s}")


def test_padded_frames_do_not_change_the_loss(mu_params):
    params, b = mu_params, _batch()
    key = jax.random.key(7)
    loss = jax.jit(lambda p, batch: mdm.mdm_loss(p, MU, batch, key, 0.5)[0])
    base = float(loss(params, b))
    junk = 100.0 * np.random.default_rng(9).normal(size=b["x0"].shape).astype(np.float32)
    padded = dict(b, x0=jnp.where(b["mask"][..., None], b["x0"], junk))  # garbage past each length
    assert float(loss(params, padded)) == pytest.approx(base, rel=1e-6, abs=0)
    # ... while a real frame does change it (row 1's last valid frame)
    real = dict(b, x0=b["x0"].at[1, 12].add(1.0))
    assert abs(float(loss(params, real)) - base) > 1e-4


# ----------------------------------------------------------------------------- training runs


def test_sampler_is_pure_in_seed_and_step():
    from jaxschur.evaluate.data import RobotClips
    from jaxschur.robot.representation import Normalizer

    clips = RobotClips.from_motions([Motion.from_qpos(smooth_qpos(n, i)) for i, n in enumerate((40, 25, 70))])
    emb = np.eye(4, MU.d_text, dtype=np.float32)
    norm = Normalizer(np.zeros(137, np.float32), np.ones(137, np.float32))
    make = lambda seed: mdm.MotionTextSampler(clips, emb, [[0], [1, 2], [3]], norm, batch=4, window=32, seed=seed)  # noqa: E731
    a, b = make(0), make(0)
    for step in (0, 5, 1000):  # a resumed run sees the batches an uninterrupted one saw
        for k, v in a.batch_at(step).items():
            np.testing.assert_array_equal(v, b.batch_at(step)[k])
    assert not np.array_equal(a.batch_at(0)["raw"], a.batch_at(1)["raw"])
    assert not np.array_equal(a.batch_at(0)["raw"], make(1).batch_at(0)["raw"])
    batch = a.batch_at(3)
    assert batch["raw"].shape == (4, 32, clips.spec.dim) and batch["text"].shape == (4, MU.d_text)
    lengths = batch["mask"].sum(1)
    assert set(lengths.tolist()) <= {25, 32}  # the 25-frame clip is padded and masked, the others cropped


def test_overfits_one_clip(run, store, text_encoder):
    from jaxschur.dataset import DatasetStore
    from jaxschur.tokenizer.data import motion_frames

    out, summary = run
    assert summary["train_clips"] == 1 and summary["step"] == 400 and summary["window"] == 32
    logged = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    losses = [r["loss"] for r in logged if "loss" in r]
    assert [r["step"] for r in logged if "loss" in r] == [100, 200, 300, 400] and losses[-1] < losses[0]
    assert [r["step"] for r in logged if "eval_loss" in r] == [200, 400] and "eval_loss" in summary  # test split

    with DatasetStore.open(store) as s:
        (rec,) = s.clips(split="train")
        truth = motion_frames(s.load_robot(rec.id))  # (32, 137): the canonical clip the model saw
        caption = rec.captions[0]
    model = mdm.MDM.load(out, text_encoder=text_encoder)
    assert model.step == 400 and model.layout.dim == 137
    x = model.sample_frames([caption, caption], truth.shape[0], seed=0, steps=DDIM)
    assert x.shape == (2, 32, 137)
    norm = model.normalizer
    z, z_true = np.asarray(norm.normalize(x)), np.asarray(norm.normalize(truth))
    var = z_true.var(axis=0).mean()  # the clip's own variance around its mean frame (~1 per moving feature)
    rel = ((z - z_true[None]) ** 2).mean() / var
    assert rel < 0.05, rel  # measured 0.009 on CPU (20 DDIM steps); the clip's mean frame alone scores 1.0
    root_err = np.abs(x[..., :3] - truth[None, :, :3]).max()
    assert root_err < 0.1, root_err  # metres
    # robot motions, each with its prompt; FK keypoints agree with the root + DoF
    (m,) = model.motion([caption], seconds=1.0, steps=DDIM, consistent=False)
    assert m.num_frames == 30 and m.text == (caption,) and m.fk_error()[0] < 1e-4


def _cli_main(argv) -> int:
    """`python -m jaxschur mdm ...` through the sub-command's own parser (jaxschur/cli.py registers it)."""
    from jaxschur.baselines import cli

    parser = argparse.ArgumentParser()
    cli.add_parser(parser.add_subparsers(dest="verb"))
    args = parser.parse_args(argv)
    return args.func(args)


def test_resume_is_exact(run, store, tmp_path, capsys, monkeypatch):
    out, _ = run
    assert sorted(p.name for p in out.glob("step_*")) == ["step_00000200", "step_00000400"]
    # the run as if killed after step 200, resumed by `mdm train` with the same settings: bit-identical
    killed = tmp_path / "killed"
    shutil.copytree(out / "step_00000200", killed / "step_00000200")
    for name in (mdm.RUN_FILE, mdm.NORMALIZER_FILE):
        shutil.copy(out / name, killed / name)
    assert _cli_main(["mdm", "train", "--data", str(store), "--out", str(killed), *TRAIN_ARGS]) == 0
    logged = [json.loads(line) for line in (killed / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in logged if "loss" in r] == [300, 400]  # it continued from 200
    for name in ("params.safetensors", "opt_state.safetensors"):
        from safetensors.numpy import load_file

        a, b = load_file(out / "step_00000400" / name), load_file(killed / "step_00000400" / name)
        assert a.keys() == b.keys()
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=f"{name}:{k}")
    # another config into the same run directory is refused, the run untouched
    assert _cli_main(["mdm", "train", "--data", str(store), "--out", str(killed), *TRAIN_ARGS, "--lr", "0.5"]) == 1
    assert "different config" in capsys.readouterr().err
    assert sorted(p.name for p in killed.glob("step_*")) == ["step_00000200", "step_00000400"]
    # a run of another version of the dataset is refused before any caption is encoded
    meta = json.loads((killed / mdm.RUN_FILE).read_text())
    (killed / mdm.RUN_FILE).write_text(json.dumps({**meta, "data": {**meta["data"], "dataset_key": "0" * 64}}))
    monkeypatch.setattr(mdm, "build_text_cache", lambda *a, **k: pytest.fail("encoded the captions"))
    assert _cli_main(["mdm", "train", "--data", str(store), "--out", str(killed), *TRAIN_ARGS]) == 1
    assert "another version of the dataset" in capsys.readouterr().err


def test_cli_generate(run, tmp_path):
    from jaxschur.robot.motion import load_motion

    out, m = run[0], tmp_path / "m.npz"
    assert (
        _cli_main(
            [
                "mdm",
                "generate",
                "--run",
                str(out),
                "--text",
                "a person walks",
                "--text",
                "wave",
                "--seconds",
                "1",
                "--steps",
                str(DDIM),
                "--no-ik",
                "--out",
                str(m),
            ]
        )
        == 0
    )
    for i, text in enumerate(("a person walks", "wave")):
        motion = load_motion(tmp_path / f"m_{i}.npz")
        assert motion.num_frames == 30 and motion.text == (text,) and motion.fk_error()[0] < 1e-4
    assert _cli_main(["mdm", "generate", "--run", str(tmp_path), "--text", "x", "--out", str(m)]) == 1  # no run


def test_sampling_is_per_sample_and_seeded(run, text_encoder):
    model = mdm.MDM.load(run[0], text_encoder=text_encoder)
    a = model.sample_frames(["a person walks", "someone turns"], [30, 6], seed=3, steps=DDIM)
    assert a.shape == (2, 30, 137) and np.isfinite(a).all()
    assert np.all(a[1, 6:] == a[1, 5])  # past its length a row repeats its last frame
    b = model.sample_frames(["a person walks", "a person jumps"], [30, 6], seed=3, steps=DDIM)
    np.testing.assert_allclose(a[0], b[0], atol=1e-5)  # a sample does not depend on the other rows
    c = model.sample_frames(["a person walks", "someone turns"], [30, 6], seed=4, steps=DDIM)
    assert np.abs(a[0] - c[0]).max() > 1e-3  # another seed, another sample


def test_generated_set_scores_mdm_at_the_ground_truth_lengths(run, store):
    """The evaluation path for a frame-space model: one motion per test caption, each as long as its
    clip (capped at `seconds`), in the evaluator's layout."""
    from types import SimpleNamespace

    from jaxschur.dataset import DatasetStore
    from jaxschur.evaluate.cli import generated_set
    from jaxschur.robot.representation import FULL

    model = mdm.MDM.load(run[0])
    ev = SimpleNamespace(layout=FULL, cfg=SimpleNamespace(max_len=40))
    with DatasetStore.open(store) as s:
        texts, sets, mm, real = generated_set(
            model, ev, s, "test", seconds=10.0, cfg_scale=2.5, mm_texts=1, mm_samples=2, sets=2
        )
    assert len(sets) == 2  # a fresh set for each repetition
    motions = sets[0]
    assert len(texts) == len(motions) == len(real) == 2  # the two test clips
    assert [m.shape for m in motions] == [r.shape for r in real]  # 34 and 48 frames, capped at 40
    assert np.abs(sets[0][0] - sets[1][0]).max() > 1e-3  # another set, another sample
    assert [len(r) for r in real] == [34, 40]
    assert len(mm) == 1 and all(f.shape == real[0].shape for f in next(iter(mm.values())))
