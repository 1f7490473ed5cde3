"""`generator train` + `generate` end to end on a tiny store, and the keypoint-consistent decoding."""
import numpy as np

from jaxschur.cli import main
from jaxschur.robot.motion import Motion, load_motion
from jaxschur.robot.representation import FULL, unpack
from jaxschur.tokenizer.data import motion_frames
from tests.test_tokenizer_cli import run_dir, store_dir  # noqa: F401 -- module fixtures reused
from tests.test_tokenizer_data_metrics import smooth_qpos


def test_consistent_motion_fits_the_keypoints():
    from jaxschur.generate.pipeline import consistent_motion

    frames = motion_frames(Motion.from_qpos(smooth_qpos(48, 5)))
    m = consistent_motion(frames, FULL)
    want = np.asarray(unpack(frames, FULL)["kpos"])
    err = np.linalg.norm(m.keypoint_pos - want, axis=-1).mean()
    assert err < 0.01, err  # root + DoF re-solved from the decoded keypoints reproduce them
    assert m.limit_violations() == 0 and m.fk_error()[0] < 1e-4


def test_generator_train_and_generate(store_dir, run_dir, tmp_path, capsys):  # noqa: F811
    gen = tmp_path / "gen"
    args = ["generator", "train", "--data", str(store_dir), "--tokenizer", str(run_dir), "--out", str(gen),
            "--steps", "4", "--batch", "4", "--set", "log_every=2", "eval_every=4", "ckpt_every=2"]
    assert main(args) == 0
    assert (gen / "tokens.npz").exists() and (gen / "step_00000004" / "config.json").exists()
    assert (store_dir / "text_cache").is_dir()  # text states cached once for the store
    out = tmp_path / "m.npz"
    assert main(["generate", "--generator", str(gen), "--text", "a person walks", "--text", "wave, then jump",
                 "--seconds", "2", "--out", str(out)]) == 0
    for i in range(2):
        m = load_motion(tmp_path / f"m_{i}.npz")
        assert m.num_frames % 4 == 0 and 4 <= m.num_frames <= 60 + 8
        assert m.limit_violations() == 0 and m.fk_error()[0] < 1e-4
    assert load_motion(tmp_path / "m_1.npz").text == ("wave, then jump",)
    # a generator run trained with a different config into the same directory is refused
    assert main(args[:-4] + ["--lr", "0.5"]) == 1
    assert "different config" in capsys.readouterr().err
    assert main(["generate", "--generator", str(tmp_path), "--text", "x", "--out", str(out)]) == 1


def test_evaluate_scores_a_generator_run(store_dir, run_dir, tmp_path):  # noqa: F811
    import json

    gen, ev, res = tmp_path / "gen", tmp_path / "ev", tmp_path / "res"
    assert main(["generator", "train", "--data", str(store_dir), "--tokenizer", str(run_dir), "--out", str(gen),
                 "--steps", "2", "--batch", "4"]) == 0
    assert main(["evaluate", "train", "--data", str(store_dir), "--out", str(ev), "--size", "mu", "--steps", "2",
                 "--batch", "4"]) == 0
    assert main(["evaluate", "--evaluator", str(ev), "--data", str(store_dir), "--generator", str(gen), "--seconds", "2",
                 "--repeats", "2", "--mm-texts", "2", "--mm-samples", "2", "--results-dir", str(res)]) == 0
    rows = {r["setting"]: r for r in json.loads((res / "generation_eval.json").read_text())["runs"][0]["rows"]}
    assert set(rows) == {"real", "ours"}
    assert rows["ours"]["fid"] > 0 and 0 <= rows["ours"]["r1"] <= 1 and rows["ours"]["multimodality"] is not None
