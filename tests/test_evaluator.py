"""The evaluator (jaxschur.evaluate): "mu" shapes, padding invariance and jit agreement, the masked
InfoNCE, window re-canonicalisation; training on a tiny store of eight motion families with their own
captions lifts R@1 far above chance; scoring through the CLI, and the dataset-version guard."""

import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxschur.core.run import RUN_FILE
from jaxschur.evaluate import evaluator as E
from jaxschur.evaluate.cli import main
from jaxschur.evaluate.data import RobotClips
from jaxschur.robot import constants as C
from jaxschur.robot.motion import Motion, save_motion

FAMILIES = (  # (captions, what moves)
    (("a person walks forward", "someone walks straight ahead"), "walk"),
    (("a person turns around in place", "someone spins on the spot"), "turn"),
    (("a person waves both arms", "someone swings the arms up and down"), "wave"),
    (("a person jumps up and down", "someone hops repeatedly"), "jump"),
    (("a person crouches down", "someone squats low"), "crouch"),
    (("a person steps sideways to the left", "someone shuffles to the side"), "side"),
    (("a person kicks with one leg", "someone does a kick"), "kick"),
    (("a person bows forward", "someone leans the upper body forward"), "bow"),
)
N_CLIPS = 64
TRAIN = [
    "train",
    "--size",
    "mu",
    "--steps",
    "160",
    "--batch",
    "32",
    "--lr",
    "2e-3",
    "--eval-every",
    "80",
    "--ckpt-every",
    "120",
    "--repeats",
    "5",
]


def family_qpos(T: int, kind: str, seed: int) -> np.ndarray:
    """(T, 36) qpos of one motion family with random speed, phase and start pose."""
    rng = np.random.default_rng(seed)
    t = np.arange(T) / 30.0
    f, ph, a = rng.uniform(0.8, 1.2), rng.uniform(0, 2 * np.pi), rng.uniform(0.8, 1.2)
    wave = np.sin(2 * np.pi * f * t + ph)
    dof = np.zeros((T, C.NUM_DOF))
    root = np.stack([0 * t, 0 * t, 0.75 + 0 * t], -1)
    yaw = rng.uniform(-np.pi, np.pi) + 0 * t
    if kind == "walk":
        root[:, 0] = a * t
        dof[:, 0], dof[:, 6] = 0.5 * wave, -0.5 * wave
    elif kind == "turn":
        yaw = yaw + a * 2.0 * t
    elif kind == "wave":
        dof[:, 15], dof[:, 22] = -1.5 + 1.2 * wave, -1.5 - 1.2 * wave
    elif kind == "jump":
        root[:, 2] = 0.75 + 0.2 * a * np.abs(wave)
    elif kind == "crouch":
        root[:, 2] = 0.75 - 0.25 * a * (1 - np.cos(np.pi * t / t[-1])) / 2
        dof[:, 3] = dof[:, 9] = 1.5 * a * (1 - np.cos(np.pi * t / t[-1])) / 2
    elif kind == "side":
        root[:, 1] = a * 0.6 * t
        dof[:, 1], dof[:, 7] = 0.3 * np.abs(wave), -0.3 * np.abs(wave)
    elif kind == "kick":
        dof[:, 6] = -1.5 * a * np.maximum(wave, 0)
    elif kind == "bow":
        dof[:, 14] = 0.5 * a * np.maximum(wave, 0)
    c, s = np.cos(yaw), np.sin(yaw)
    xy = rng.uniform(-2, 2, 2)[None] + np.stack([c * root[:, 0] - s * root[:, 1], s * root[:, 0] + c * root[:, 1]], -1)
    quat = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], -1)
    return np.concatenate([xy, root[:, 2:], quat, dof], -1).astype(np.float32)


def _family_store(d, n=N_CLIPS, prefix="fam"):
    from jaxschur.dataset import DatasetStore, build
    from jaxschur.dataset.build import Source
    from jaxschur.human import skeleton as S
    from tests.test_dataset_store import standing_joints

    lengths = [40 + (i * 13) % 60 for i in range(n)]  # 40..99 frames: longer ones than max_len 64 get cropped

    def clips(start):
        for i in range(start, n):
            yield S.HumanClip(
                standing_joints(lengths[i], i),
                captions=FAMILIES[i % len(FAMILIES)][0],
                source=prefix,
                clip_id=f"{prefix}-{i:05d}",
            )

    build(d, Source("fake", f"fake:{prefix}:{n}", clips, {"n": n}, positional=True, total=n), shard_frames=4000)
    with DatasetStore.open(d, write=True) as store:
        store.add_robot(
            (f"{prefix}-{i:05d}", Motion.from_qpos(family_qpos(lengths[i], FAMILIES[i % len(FAMILIES)][1], i)))
            for i in range(n)
        )
    return d


@pytest.fixture(scope="module")
def store_dir(tmp_path_factory):
    return _family_store(tmp_path_factory.mktemp("ev") / "ds")


@pytest.fixture(scope="module")
def text_encoder():
    from jaxschur.text import TextEncoderConfig, load_text_encoder

    return load_text_encoder(TextEncoderConfig())


@pytest.fixture(scope="module")
def run_dir(store_dir):
    out = store_dir.parent / "run"
    assert main([*TRAIN, "--data", str(store_dir), "--out", str(out)]) == 0
    return out


# ----------------------------------------------------------------------------- model


def _mu_batch(cfg, b=4, s=7, t=20, seed=0):
    rng = np.random.default_rng(seed)
    text = rng.normal(size=(b, s, cfg.text_dim)).astype(np.float32)
    tmask = np.arange(s)[None] < np.array([7, 3, 5, 1])[:b, None]
    motion = rng.normal(size=(b, t, cfg.motion_dim)).astype(np.float32)
    mmask = np.arange(t)[None] < np.array([20, 9, 14, 2])[:b, None]
    return text, tmask, motion, mmask


def test_mu_shapes_padding_invariance_and_jit():
    cfg = E.VARIANTS["mu"]
    params = E.init_evaluator(jax.random.key(0), cfg)
    text, tmask, motion, mmask = _mu_batch(cfg)
    zt = E.encode_text(params, jnp.asarray(text), jnp.asarray(tmask))
    zm = E.encode_motion(params, jnp.asarray(motion), jnp.asarray(mmask))
    assert zt.shape == zm.shape == (4, cfg.latent)
    np.testing.assert_allclose(np.linalg.norm(zt, axis=-1), 1.0, rtol=1e-5)
    # whatever sits in padded slots leaves every embedding unchanged
    junk = np.random.default_rng(1).normal(size=motion.shape).astype(np.float32) * 100
    zm2 = E.encode_motion(params, jnp.asarray(np.where(mmask[..., None], motion, junk)), jnp.asarray(mmask))
    zt2 = E.encode_text(
        params, jnp.asarray(np.where(tmask[..., None], text, junk[:, :7, :1] + 0 * text)), jnp.asarray(tmask)
    )
    np.testing.assert_allclose(zm2, zm, atol=1e-5)
    np.testing.assert_allclose(zt2, zt, atol=1e-5)
    # a longer padded window (more frames masked out) gives the same embedding
    zm3 = E.encode_motion(
        params, jnp.asarray(np.pad(motion, ((0, 0), (0, 5), (0, 0)))), jnp.asarray(np.pad(mmask, ((0, 0), (0, 5))))
    )
    np.testing.assert_allclose(zm3, zm, atol=1e-5)
    np.testing.assert_allclose(jax.jit(E.encode_motion)(params, motion, mmask), zm, atol=1e-5)
    np.testing.assert_allclose(jax.jit(E.encode_text)(params, text, tmask), zt, atol=1e-5)
    # the motion tower refuses more frames than its positions
    with pytest.raises(AssertionError):
        E.encode_motion(params, jnp.zeros((1, cfg.max_len + 1, cfg.motion_dim)), jnp.ones((1, cfg.max_len + 1), bool))


def test_infonce_masking():
    cfg = E.VARIANTS["mu"]
    params = E.init_evaluator(jax.random.key(0), cfg)
    text, tmask, motion, mmask = _mu_batch(cfg)
    batch = {"text": text, "text_mask": tmask, "motion": motion, "motion_mask": mmask}
    loss, aux = E.contrastive_loss(params, {**batch, "neg_mask": np.zeros((4, 4), bool)}, 0.1)
    # by hand: symmetric cross-entropy over cos / 0.1
    t = E.encode_text(params, text, tmask)
    m = E.encode_motion(params, motion, mmask)
    logits = np.asarray(t @ m.T, np.float64) / 0.1
    ce = lambda z: np.mean(np.log(np.exp(z).sum(1)) - np.diag(z))  # noqa: E731
    assert float(loss) == pytest.approx(0.5 * (ce(logits) + ce(logits.T)), rel=1e-5)
    # with every negative masked only the positive is left: loss 0; the diagonal is never masked
    loss, _ = E.contrastive_loss(params, {**batch, "neg_mask": np.ones((4, 4), bool)}, 0.1)
    assert float(loss) == pytest.approx(0.0, abs=1e-6)


def test_windows_are_packed_like_a_clip_of_their_own():
    from jaxschur.robot.representation import FULL
    from jaxschur.tokenizer.data import motion_frames

    motions = [
        Motion.from_qpos(family_qpos(T, kind, seed))
        for seed, (T, kind) in enumerate([(90, "turn"), (30, "walk"), (70, "side")])
    ]
    clips = RobotClips.from_motions(motions)
    clip, start = np.resize([0, 0, 1, 2, 0], 32), np.resize([0, 17, 0, 40, 85], 32)  # the training batch shape
    frames, mask = clips.windows(clip, start, 64, FULL)
    assert frames.shape == (32, 64, FULL.dim) and mask.sum(1)[:5].tolist() == [64, 64, 30, 30, 5]
    for b, (c, s) in enumerate(zip(clip[:5], start[:5])):
        ref = motion_frames(motions[c].slice(s, s + 64))  # the window as a motion of its own
        np.testing.assert_allclose(frames[b, : len(ref)], ref, atol=1e-5)
    assert np.abs(frames[1, 0, :2]).max() < 1e-6 and abs(frames[1, 0, 5]) < 1e-6  # at the origin, facing +x


# ----------------------------------------------------------------------------- trained on a store


def test_fingerprint_changes_with_captions(store_dir, tmp_path):
    from jaxschur.dataset import DatasetStore

    copy = tmp_path / "copy"
    shutil.copytree(store_dir, copy, ignore=shutil.ignore_patterns("text_cache"))
    with DatasetStore.open(store_dir) as a, DatasetStore.open(copy) as b:
        assert E.dataset_fingerprint(a) == E.dataset_fingerprint(b)
    with DatasetStore.open(copy, write=True) as b:
        b.update_clip("fam-00003", captions=["a person dances"])
    with DatasetStore.open(store_dir) as a, DatasetStore.open(copy) as b:
        assert E.dataset_fingerprint(a) != E.dataset_fingerprint(b)


def test_training_lifts_r_precision(run_dir, store_dir, text_encoder):
    from jaxschur.dataset import DatasetStore
    from jaxschur.evaluate.metrics import score_real

    logged = [json.loads(line) for line in (run_dir / "log.jsonl").read_text().splitlines()]
    losses = [r["loss"] for r in logged if "loss" in r]
    assert losses[-1] < 0.3 * np.log(32), losses  # an untrained evaluator sits near ln(batch)
    assert [r["step"] for r in logged if "val_r1" in r] == [80, 160]
    ev = E.Evaluator.load(run_dir, text_encoder=text_encoder)
    assert ev.step == 160 and ev.cfg == E.VARIANTS["mu"]
    with DatasetStore.open(store_dir) as store:
        assert ev.check_dataset(store) is None
        train = score_real(ev, store, "train", repeats=5)
    # 8 families, batches of 32: a family-perfect evaluator gets ~8/32 top-1 (chance 1/32), ~0.75 top-3
    assert train["r_batch"] == 32 and train["r1"] > 4 / 32 and train["r3"] > 0.5, train
    test = json.loads((run_dir / "metrics.json").read_text())  # written by `evaluate train`
    assert test["split"] == "test" and test["r1"] > 3 / test["r_batch"], test
    assert test["fid"] == pytest.approx(0.0, abs=1e-6)


def test_rebuilt_store_is_the_same_version_within_tolerance(run_dir, store_dir, tmp_path, text_encoder):
    """A store with the evaluator's clips whose robot statistics moved a little (the same clips
    retargeted on another device) is accepted; statistics moved past the tolerance, or another
    caption, are another version."""
    from jaxschur.dataset import DatasetStore
    from jaxschur.dataset.store import MANIFEST

    ev = E.Evaluator.load(run_dir, text_encoder=text_encoder)
    assert {"clips", "robot_stats"} <= set(ev.meta["dataset"])

    def copy_with(name, shift):  # every robot feature's mean moved by `shift` of its std
        out = tmp_path / name
        shutil.copytree(store_dir, out, ignore=shutil.ignore_patterns("text_cache"))
        m = json.loads((out / MANIFEST).read_text())
        st = m["streams"]["robot"]["stats"]
        st["mean"] = [a + shift * b for a, b in zip(st["mean"], st["std"])]
        (out / MANIFEST).write_text(json.dumps(m))
        return out

    near, far = copy_with("near", 0.5 * E.STATS_TOLERANCE), copy_with("far", 2 * E.STATS_TOLERANCE)
    with DatasetStore.open(near) as s:
        assert E.dataset_fingerprint(s) != ev.dataset_version  # not the exact version ...
        assert ev.check_dataset(s) is None  # ... but the same clips within rounding
        first = next(iter(r.id for r in s.clips(stream="robot")))
    with DatasetStore.open(near, write=True) as w:
        w.update_clip(first, captions=["a person dances"])
    with DatasetStore.open(near) as s, pytest.raises(E.DatasetVersionError, match="clips differ"):
        ev.check_dataset(s)
    with DatasetStore.open(far) as s, pytest.raises(E.DatasetVersionError, match="of its std"):
        ev.check_dataset(s)
    with DatasetStore.open(far) as s:
        assert ev.check_dataset(s, force=True).startswith("warning (--force)")


def test_resume_is_exact(run_dir, store_dir, tmp_path, text_encoder):
    import dataclasses

    from jaxschur.core.config import from_dict
    from jaxschur.evaluate import train as T

    assert sorted(p.name for p in run_dir.glob("step_*")) == ["step_00000120", "step_00000160"]
    # the run as if killed after step 120, resumed by the same call: bit-identical to the uninterrupted one
    killed = tmp_path / "killed"
    shutil.copytree(run_dir / "step_00000120", killed / "step_00000120")
    for name in (RUN_FILE, T.NORMALIZER_FILE):
        shutil.copy(run_dir / name, killed / name)
    cfg = from_dict(T.TrainConfig, json.loads((run_dir / RUN_FILE).read_text())["train"])
    resumed = T.train(cfg, store_dir, killed, text_encoder=text_encoder)
    whole = E.Evaluator.load(run_dir, text_encoder=text_encoder)
    assert resumed.step == whole.step == 160
    for x, y in zip(jax.tree.leaves(whole.params), jax.tree.leaves(resumed.params)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    with pytest.raises(ValueError, match="different config"):  # another config into the same run is refused
        T.train(dataclasses.replace(cfg, temperature=0.07), store_dir, killed, text_encoder=text_encoder)


def test_export_keeps_what_scoring_needs(run_dir, tmp_path, text_encoder):
    from jaxschur.evaluate import train as T

    dst = T.export_run(run_dir, tmp_path / "exported")
    assert [p.name for p in dst.glob("step_*")] == ["step_00000160"] and not list(dst.rglob("opt_state*"))
    a, b = E.Evaluator.load(run_dir, text_encoder=text_encoder), E.Evaluator.load(dst, text_encoder=text_encoder)
    assert b.dataset_version == a.dataset_version and (dst / T.METRICS_FILE).exists()
    caps = ["a person walks forward", "someone hops repeatedly"]
    np.testing.assert_array_equal(a.embed_texts(caps), b.embed_texts(caps))
    frames = [np.random.default_rng(0).normal(size=(70, 137)).astype(np.float32)]
    np.testing.assert_array_equal(a.embed_frames(frames), b.embed_frames(frames))


def test_score_cli_real_generated_and_version_guard(run_dir, store_dir, tmp_path, capsys):
    from jaxschur.dataset import DatasetStore

    res = tmp_path / "results"
    common = ["--evaluator", str(run_dir), "--results-dir", str(res), "--repeats", "3"]
    assert main([*common, "--data", str(store_dir), "--real-only"]) == 0
    out = capsys.readouterr().out
    assert "| real |" in out and "R@1" in out
    # "generated" motion = ground truth saved as motion files: the same scores as the real row, FID ~0
    gen = tmp_path / "gen"
    with DatasetStore.open(store_dir) as store:
        recs = store.clips(split="test", stream="robot")
        for r in recs:
            save_motion(gen / f"{r.id}.npz", store.load_robot(r.id).with_text(r.captions[0]))
        for k, r in enumerate(recs[:3]):  # multimodality: 3 captions x 2 samples
            for j in range(2):
                save_motion(gen / "mm" / f"{k}_{j}.npz", store.load_robot(recs[k + j].id).with_text(r.captions[0]))
    assert main([*common, "--data", str(store_dir), "--motions", str(gen), "--setting", "ours"]) == 0
    doc = json.loads((res / "generation_eval.json").read_text())
    rows = {r["setting"]: r for r in doc["runs"][0]["rows"]}
    assert set(rows) == {"real", "ours"} and rows["ours"]["fid"] == pytest.approx(0.0, abs=1e-6)
    assert rows["ours"]["diversity"] == pytest.approx(rows["real"]["diversity"], rel=1e-5)
    assert rows["ours"]["multimodality"] > 0 and rows["real"]["multimodality"] is None
    assert (res / "generation_eval.md").read_text().count("\n|---|") == 1  # one table, rows merged
    # a generator path that is no generator run: one clear line, no traceback
    assert main([*common, "--data", str(store_dir), "--generator", str(tmp_path)]) == 1
    assert "not a generator run" in capsys.readouterr().err
    assert main([*common, "--generator", str(tmp_path), "--motions", str(gen)]) == 1
    assert "not both" in capsys.readouterr().err

    other = tmp_path / "other"
    shutil.copytree(store_dir, other)
    with DatasetStore.open(other, write=True) as s:
        s.update_clip("fam-00001", captions=["a person dances"])
    assert main([*common, "--data", str(other), "--real-only"]) == 1
    err = capsys.readouterr().err
    assert "dataset version" in err and "--force" in err
    assert main([*common, "--data", str(other), "--real-only", "--force"]) == 0
    assert "warning (--force)" in capsys.readouterr().err
