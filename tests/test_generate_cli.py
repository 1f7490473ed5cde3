"""`generator train` + `generate` end to end on a tiny store, and the keypoint-consistent decoding."""

import json

import jax
import numpy as np
import pytest

from jaxschur.cli import main
from jaxschur.robot.motion import Motion, load_motion
from jaxschur.robot.representation import FULL, unpack
from jaxschur.tokenizer.data import motion_frames
from tests.test_tokenizer_cli import run_dir, store_dir  # noqa: F401 -- module fixtures reused
from tests.test_tokenizer_data_metrics import smooth_qpos


def test_consistent_motion_fits_the_keypoints():
    from jaxschur.generate.pipeline import consistent_motion
    from jaxschur.retarget.postprocess import lowest_foot_point

    q = smooth_qpos(48, 5)
    for sink in (0.0, 0.6):  # a motion that floats, and the same sunk into the floor
        q[:, 2] -= sink
        frames = motion_frames(Motion.from_qpos(q))
        m = consistent_motion(frames, FULL)
        want = np.asarray(unpack(frames, FULL)["kpos"])
        dz = (m.keypoint_pos[..., 2] - want[..., 2]).mean(axis=1, keepdims=True)  # the height correction's shift
        err = np.linalg.norm(m.keypoint_pos - want - np.stack([0 * dz, 0 * dz, dz], -1), axis=-1).mean()
        assert err < 0.01, err  # root + DoF re-solved from the decoded keypoints reproduce them, up to the shift
        low = np.asarray(lowest_foot_point(np.concatenate([m.root_pos, m.root_quat, m.dof_pos], axis=1)))
        assert -1e-4 < low.min() < 1e-3  # on the floor, never below it (decoded motion can sink)
        assert m.limit_violations() == 0 and m.fk_error()[0] < 1e-4


def test_generator_train_and_generate(store_dir, run_dir, tmp_path, capsys, monkeypatch):  # noqa: F811
    gen = tmp_path / "gen"
    args = [
        "generator",
        "train",
        "--data",
        str(store_dir),
        "--tokenizer",
        str(run_dir),
        "--out",
        str(gen),
        "--steps",
        "4",
        "--batch",
        "4",
        "--set",
        "log_every=2",
        "eval_every=4",
        "ckpt_every=2",
    ]
    assert main(args) == 0
    assert (gen / "tokens.npz").exists() and (gen / "step_00000004" / "config.json").exists()
    assert (store_dir / "text_cache").is_dir()  # text states cached once for the store
    out = tmp_path / "m.npz"
    assert (
        main(
            [
                "generate",
                "--generator",
                str(gen),
                "--text",
                "a person walks",
                "--text",
                "wave, then jump",
                "--seconds",
                "2",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    for i in range(2):
        m = load_motion(tmp_path / f"m_{i}.npz")
        assert m.num_frames % 4 == 0 and 4 <= m.num_frames <= 60 + 8
        assert m.limit_violations() == 0 and m.fk_error()[0] < 1e-4
    assert load_motion(tmp_path / "m_1.npz").text == ("wave, then jump",)
    # batched sampling: order kept across part-count groups, a short chunk's padding rows change nothing
    from jaxschur.generate.pipeline import TextToMotion

    t2m = TextToMotion.load(gen)
    prompts = ["a person walks", "wave, then jump", "a person runs", "kick, then turn", "a person sits"]
    got = t2m.tokens(prompts, seconds=2, seed=3, batch=2)
    again = t2m.tokens(prompts + [prompts[-1]], seconds=2, seed=3, batch=2)  # the pad row made real
    assert len(got) == 5 and all(np.array_equal(a, b) for a, b in zip(got, again))
    assert all(t.dtype == np.int32 and len(t) <= 15 and (t < t2m.tokenizer.num_codes).all() for t in got)
    assert all(np.array_equal(a, b) for a, b in zip(got, t2m.tokens(prompts, seconds=2, seed=3, batch=2)))
    # a call of 3 prompts runs the sampler of 4 (rows padded to a power of two): an evaluation's redraws of
    # a varying few prompts compile no new sampler, and the samples are those of the 4-prompt call
    import jaxschur.generate.pipeline as P

    rows, sample = [], P.generate_tokens
    monkeypatch.setattr(
        P, "generate_tokens", lambda p, c, st, *a, **k: rows.append(len(st)) or sample(p, c, st, *a, **k)
    )
    single = ["a person walks", "a person runs", "a person sits", "a person jumps"]
    four = t2m.tokens(single, seconds=2, seed=5, batch=8)
    three = t2m.tokens(single[:3], seconds=2, seed=5, batch=8)
    assert rows == [4, 4] and all(np.array_equal(a, b) for a, b in zip(three, four[:3]))
    # export: the best-val checkpoint (both are logged), no optimiser state, the tokenizer named relative
    # to the copy; a float32 copy samples exactly like the run, a bf16 one loads as float32
    import shutil

    from jaxschur.core.run import best_step

    assert best_step(gen, "eval_loss") == 4  # step 2's checkpoint has no val loss logged
    with pytest.raises(FileNotFoundError, match="no complete checkpoint with 'nope'"):
        best_step(gen, "nope")
    shutil.copytree(run_dir, tmp_path / "assets" / "tokenizer")
    for dtype in ("float32", "bfloat16"):
        ship = tmp_path / "assets" / f"generator_{dtype}"
        ex = ["generator", "export", str(gen), "--step", "best", "--out", str(ship), "--tokenizer", "../tokenizer"]
        assert main([*ex, "--dtype", dtype]) == 0
        meta = json.loads((ship / "run.json").read_text())
        assert meta["tokenizer"] == "../tokenizer" and meta["params_dtype"] == dtype
        assert not list(ship.glob("step_*/opt*")) and not (ship / "tokens.npz").exists()
        shipped = TextToMotion.load(ship)
        assert shipped.tokenizer.path.startswith(str(tmp_path / "assets" / "tokenizer"))
        assert all(v.dtype == np.float32 for v in jax.tree.leaves(shipped.params))
        if dtype == "float32":
            best = TextToMotion.load(gen, step=best_step(gen, "eval_loss"))
            want = best.tokens(prompts, seconds=2, seed=3, batch=2)
            assert all(np.array_equal(a, b) for a, b in zip(want, shipped.tokens(prompts, seconds=2, seed=3, batch=2)))
    assert main([*ex[:-1], "../nowhere"]) == 1
    assert "tokenizer '../nowhere' not found" in capsys.readouterr().err
    # a generator run trained with a different config into the same directory is refused
    assert main(args[:-4] + ["--lr", "0.5"]) == 1
    assert "different config" in capsys.readouterr().err
    assert main(["generate", "--generator", str(tmp_path), "--text", "x", "--out", str(out)]) == 1


def test_evaluate_scores_a_generator_run(store_dir, run_dir, tmp_path):  # noqa: F811

    gen, ev, res = tmp_path / "gen", tmp_path / "ev", tmp_path / "res"
    assert (
        main(
            [
                "generator",
                "train",
                "--data",
                str(store_dir),
                "--tokenizer",
                str(run_dir),
                "--out",
                str(gen),
                "--steps",
                "2",
                "--batch",
                "4",
            ]
        )
        == 0
    )
    assert (
        main(
            [
                "evaluate",
                "train",
                "--data",
                str(store_dir),
                "--out",
                str(ev),
                "--size",
                "mu",
                "--steps",
                "2",
                "--batch",
                "4",
            ]
        )
        == 0
    )
    assert (
        main(
            [
                "evaluate",
                "--evaluator",
                str(ev),
                "--data",
                str(store_dir),
                "--generator",
                str(gen),
                "--seconds",
                "2",
                "--repeats",
                "2",
                "--mm-texts",
                "2",
                "--mm-samples",
                "2",
                "--results-dir",
                str(res),
            ]
        )
        == 0
    )
    rows = {r["setting"]: r for r in json.loads((res / "generation_eval.json").read_text())["runs"][0]["rows"]}
    assert set(rows) == {"real", "ours"}
    assert rows["ours"]["fid"] > 0 and 0 <= rows["ours"]["r1"] <= 1 and rows["ours"]["multimodality"] is not None
    # each repetition drew its own generated set, so FID (which no batching changes) varies across them
    assert rows["ours"]["ci95"]["fid"] > 0 and rows["real"]["ci95"]["fid"] == 0


def test_human_route_generator_and_data_views(store_dir, tmp_path, capsys):  # noqa: F811
    """The human route end to end: a tokenizer on human joints, a generator on its tokens (on half
    the train clips), motions decoded as HumanClips and retargeted to the G1; and the data views."""

    from jaxschur.dataset import DatasetStore
    from jaxschur.generate.pipeline import TextToMotion, token_sets
    from jaxschur.human.skeleton import HumanClip
    from jaxschur.text import build_text_cache
    from jaxschur.tokenizer.cli import load_tokens
    from tests.test_tokenizer_cli import TRAIN

    tok, gen = tmp_path / "htok", tmp_path / "hgen"
    assert main(["tokenizer", "train", "--data", str(store_dir), "--out", str(tok), "--layout", "human", *TRAIN]) == 0
    assert json.loads((tok / "run.json").read_text())["layout"] == "human"
    metrics = json.loads((tok / "metrics.json").read_text())
    assert metrics["mpjpe"] > 0 and metrics["mpkpe"] > 0  # scored on the robot, after retargeting both sides
    args = [
        "generator",
        "train",
        "--data",
        str(store_dir),
        "--tokenizer",
        str(tok),
        "--out",
        str(gen),
        "--steps",
        "2",
        "--batch",
        "4",
        "--fraction",
        "0.5",
    ]
    assert main(args) == 0
    tokens = load_tokens(gen / "tokens.npz")
    assert tokens["stream"] == "robot"
    assert all(len(t) > 0 for t in tokens["clips"].values())
    t2m = TextToMotion.load(gen)
    assert t2m.human
    toks = t2m.tokens(["a person walks"], seconds=2)[0]
    clip = t2m.motion(toks, ("a person walks",), retarget=False)
    assert isinstance(clip, HumanClip) and clip.joints.shape == (len(toks) * t2m.tokenizer.stride, 22, 3)
    m = t2m.motion(toks, ("a person walks",))  # retargeted
    assert m.num_frames == clip.num_frames and m.limit_violations() == 0
    # the 20%-style view keeps the nested train subset, test untouched; another view is another run
    with DatasetStore.open(store_dir) as store:
        cache = build_text_cache(store, t2m.encoder)
        full = token_sets(store, tokens, cache, t2m.cfg.pad_id, 64)
        half = token_sets(store, tokens, cache, t2m.cfg.pad_id, 64, fraction=0.5)
        n_half = len(store.clips(fraction=0.5))
    assert 0 < len(half["train"]) < len(full["train"]) and len(half["test"]) == len(full["test"])
    assert len(half["train"]) >= n_half  # one example per caption of each kept clip
    assert main(args[:-2] + ["--fraction", "0.2"]) == 1
    assert "generator run with a different data" in capsys.readouterr().err  # names what differs
    assert main(args[:-2] + ["--stream", "curated", "--out", str(tmp_path / "g2")]) == 1
    assert "run `python -m jaxschur curate` first" in capsys.readouterr().err


def test_a_run_begun_before_a_config_field_existed_resumes(tmp_path):
    """A run.json written before a config field was added (it lacks the key) is the same config as
    the field's default; a changed value is still refused."""
    import dataclasses
    import json

    from jaxschur.generate.pipeline import write_run
    from jaxschur.generate.train import TrainConfig
    from jaxschur.text import TextEncoderConfig

    tcfg, data = TrainConfig(steps=3), {"store": "s", "fraction": None, "stream": "robot"}
    write_run(tmp_path, tcfg, "tok", TextEncoderConfig(), data)
    meta = json.loads((tmp_path / "run.json").read_text())
    del meta["train"]["model"]["logit_chunk_bytes"]
    (tmp_path / "run.json").write_text(json.dumps(meta))
    write_run(tmp_path, tcfg, "tok", TextEncoderConfig(), data)  # resumes
    other = dataclasses.replace(tcfg, model=dataclasses.replace(tcfg.model, logit_chunk_bytes=1 << 20))
    with pytest.raises(ValueError, match="config"):
        write_run(tmp_path, other, "tok", TextEncoderConfig(), data)


def test_numbered_paths_name_the_files_written():
    from jaxschur.generate.cli import numbered_path

    assert numbered_path(None, 0, 2, ".npz") is None
    assert numbered_path("out/walk.npz", 0, 1, ".npz") == "out/walk.npz"
    assert numbered_path("out/walk", 0, 1, ".npz") == "out/walk.npz"
    assert [numbered_path("out/sim", i, 2, ".npz") for i in range(2)] == ["out/sim_0.npz", "out/sim_1.npz"]
    assert numbered_path("clip.mp4", 1, 3, ".mp4") == "clip_1.mp4"
