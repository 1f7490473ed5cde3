"""The README's demo: robot motions written in our file format and rendered to mp4.

Grows with the pipeline (issue #11). Today: (1) the standing pose and a short scripted motion
(squat, arm wave, a half turn; feet kept on the floor with FK), written in our motion format with
keypoints checked against FK, and rendered; (2) a small synthetic human dataset built into a store;
(3) its clips retargeted to the G1 in one batched IK call, stored as the robot stream, one rendered
beside its human source (mp4 and stills), then curated by the committed tracker (`assets/tracker`,
MJX on the CPU) into the store's `curated` stream; (4) a "mu" FSQ tokenizer and (5) a "mu" generator trained on it
for a few hundred CPU steps; (6) three prompts generated, written as motion files and rendered, by
the tiny models (`generated_*`: they only show the path end to end, their motion is not good) and by
the shipped generator and tokenizer (`shipped_*`, assets/).

Steps (3)-(5) call the library functions behind the CLI verbs a user runs and print each one's
command line (`$ python -m jaxschur ...`): `jaxschur.cli` imports this module for `demo`, so the
demo does not go back through it.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from pathlib import Path

import numpy as np

from jaxschur.robot import constants as C
from jaxschur.robot.keypoints import KEYPOINT_NAMES
from jaxschur.robot.motion import Motion, keypoints_for, save_motion


def _joint(q: np.ndarray, name: str) -> np.ndarray:
    return q[:, 7 + C.JOINT_NAMES.index(name)]


def scripted_qpos(seconds: float = 4.0, fps: float = C.DEFAULT_FPS) -> np.ndarray:
    """(T, 36): squat twice while waving the right arm and turning half a revolution, feet on the floor."""
    T = int(round(seconds * fps))
    s = np.linspace(0.0, 1.0, T)
    q = np.tile(C.stand_qpos().astype(np.float64), (T, 1))
    squat = 0.5 * (1 - np.cos(4 * np.pi * s))  # 0 -> 1 -> 0, twice
    for side in ("left", "right"):
        q[:, 7 + C.JOINT_NAMES.index(f"{side}_hip_pitch_joint")] = -0.6 * squat
        q[:, 7 + C.JOINT_NAMES.index(f"{side}_knee_joint")] = 1.2 * squat
        q[:, 7 + C.JOINT_NAMES.index(f"{side}_ankle_pitch_joint")] = -0.6 * squat
    q[:, 7 + C.JOINT_NAMES.index("right_shoulder_roll_joint")] = -1.4 - 0.4 * np.sin(8 * np.pi * s)
    q[:, 7 + C.JOINT_NAMES.index("right_elbow_joint")] = 0.4 + 0.3 * np.sin(8 * np.pi * s)
    q[:, 7 + C.JOINT_NAMES.index("left_shoulder_pitch_joint")] = 0.2 - 0.5 * squat  # arm forward for balance
    yaw = np.pi * s
    q[:, 3], q[:, 6] = np.cos(yaw / 2), np.sin(yaw / 2)
    # Keep the lower ankle at its standing height.
    kpos, _ = keypoints_for(q)
    ankles = [KEYPOINT_NAMES.index("left_ankle"), KEYPOINT_NAMES.index("right_ankle")]
    stand_ankle = keypoints_for(C.stand_qpos()[None])[0][0, ankles, 2].min()
    q[:, 2] -= kpos[:, ankles, 2].min(axis=1) - stand_ankle
    return q.astype(np.float32)


PROMPTS = ("a person walks forward", "a person waves with the right hand", "a person squats, then jumps")


def run_demo(
    out_dir: str | Path = "demo_out", backend: str = "auto", hours: float = 0.2, train_steps: int = 300
) -> dict[str, Path]:
    from jaxschur.render import render_motion

    out_dir = Path(out_dir)
    t0 = time.time()
    motions = {
        "stand": Motion.from_qpos(np.tile(C.stand_qpos(), (60, 1)), text="the robot stands still"),
        "scripted": Motion.from_qpos(scripted_qpos(), text="squats twice while waving and turning around"),
    }
    written = {}
    for name, motion in motions.items():
        path = save_motion(out_dir / f"{name}.npz", motion)
        pos_err, rot_err = motion.fk_error()
        video = out_dir / f"{name}.mp4"
        used = render_motion(motion, video, backend=backend)
        print(
            f"  {name:9s} {motion.num_frames:4d} frames  fk err {pos_err:.1e} m / {rot_err:.1e} rad"
            f"  -> {path}  {video} ({used})"
        )
        written[name] = video
    written.update(_dataset_demo(out_dir, backend, hours))
    if train_steps > 0:
        written.update(_text_to_motion_demo(out_dir, backend, train_steps))
    print(f"demo done in {time.time() - t0:.1f} s; outputs in {out_dir.resolve()}")
    return written


def _dataset_demo(out_dir: Path, backend: str, hours: float) -> dict[str, Path]:
    from jaxschur.dataset.build import build
    from jaxschur.dataset.store import DatasetStore
    from jaxschur.render import before_after, side_by_side
    from jaxschur.retarget.pipeline import RetargetConfig, retarget_store

    data = out_dir / "data"
    t = time.time()
    report = build(data, "synth", None, hours=hours, progress=True)
    print(f"  dataset   {report.added} new synthetic clips ({report.hours:.2f} h) -> {data}  [{time.time() - t:.1f} s]")
    t = time.time()
    summary = retarget_store(data, RetargetConfig(lanes=16, window=64, first_chunk=16))
    print(f"  retarget  {summary}  [{time.time() - t:.1f} s]")
    store = DatasetStore.open(data)
    rec = store.clips(stream="robot")[0]
    human, motion = store.load_human(rec.id), store.load_robot(rec.id)
    video, figure = out_dir / "retargeted.mp4", out_dir / "retargeted.png"
    side_by_side(human, motion, video, backend=backend)
    before_after(human, motion, figure, backend=backend)
    print(f"  {rec.id}: '{rec.captions[0] if rec.captions else ''}' -> {video} (human | G1), {figure}")
    t = time.time()
    _curate(data)
    print(
        f"  curated   clips the tracker replays to the end -> the store's 'curated' stream  [{time.time() - t:.1f} s]"
    )
    return {"retargeted": video, "figure": figure}


def _command(argv: list[str]) -> None:
    """Print the command line that does the step about to run."""
    print("  $ python -m jaxschur " + " ".join(argv), flush=True)


def _curate(data: Path) -> None:
    """`curate DATA --no-record` (tracker/cli.py's `run_curate`) with the shipped policy
    (jaxschur.tracker.ASSET_DIR), in one process: the store updated, the summary printed."""
    from jaxschur.curate.rollout import CurateConfig
    from jaxschur.curate.select import curate, summary, write_to_store
    from jaxschur.dataset.store import DatasetStore
    from jaxschur.tracker import ASSET_DIR
    from jaxschur.tracker.policy import load_policy

    _command(["curate", str(data), "--no-record"])
    policy = load_policy(ASSET_DIR)
    with DatasetStore.open(data, write=True) as store:
        res = curate(store, policy, CurateConfig())
        write_to_store(store, res)
        s = summary(res, {r.id: r.tags for r in store.clips()})
    print(json.dumps(s, indent=2, default=float))


def _periodic(steps: int) -> dict:
    """Log three times, evaluate and checkpoint once, at the end (the `--set` of both training steps)."""
    return {"log_every": max(steps // 3, 1), "eval_every": steps, "ckpt_every": steps}


def _train_tokenizer(data: Path, out: Path, steps: int) -> None:
    """`tokenizer train --preset mu --batch 16` (tokenizer/cli.py's `_train`): FSQ on the 137-d frames."""
    from jaxschur.core.config import get_preset
    from jaxschur.robot.representation import FULL
    from jaxschur.tokenizer.conv import PRESETS, num_codes
    from jaxschur.tokenizer.run import resolve_precision
    from jaxschur.tokenizer.train import TrainConfig, framesets_from_store, train_run

    every = _periodic(steps)
    _command(
        [
            "tokenizer",
            "train",
            "--data",
            str(data),
            "--out",
            str(out),
            "--preset",
            "mu",
            "--steps",
            str(steps),
            "--batch",
            "16",
            "--set",
            *(f"{k}={v}" for k, v in every.items()),
        ]
    )
    model = dataclasses.replace(
        get_preset(PRESETS, "mu"), quantizer="fsq", in_dim=FULL.dim, compute_dtype=resolve_precision("auto")
    )
    cfg = TrainConfig(model=model, steps=steps, batch=16, **every)
    cfg = dataclasses.replace(cfg, optim=dataclasses.replace(cfg.optim, total_steps=cfg.steps))
    train, test = framesets_from_store(data, "full")
    print(
        f"tokenizer: {cfg.model.quantizer} with {num_codes(cfg.model)} codes, {train.num_clips} train clips "
        f"({train.num_frames} frames), {0 if test is None else test.num_clips} test clips; "
        f"{cfg.steps} steps of batch {cfg.batch} x {cfg.window} frames, {cfg.model.compute_dtype}"
    )
    run_data = {"store": str(Path(data).resolve()), "fraction": None, "train_clips": train.num_clips}
    metrics = train_run(cfg, train, out, test, data=run_data)
    if metrics:
        print(json.dumps({k: metrics[k] for k in ("mpjpe", "mpkpe", "l1", "usage")}, indent=None))
    print(f"wrote {out}")


def _train_generator(data: Path, tokenizer: Path, out: Path, steps: int) -> None:
    """`generator train --preset mu --batch 16` (generate/cli.py's `run_generator`) on that tokenizer."""
    from jaxschur.core.config import get_preset
    from jaxschur.generate.pipeline import train_from_store
    from jaxschur.generate.train import TrainConfig
    from jaxschur.generate.transformer import PRESETS
    from jaxschur.tokenizer.run import Tokenizer, resolve_precision

    every = _periodic(steps)
    _command(
        [
            "generator",
            "train",
            "--data",
            str(data),
            "--tokenizer",
            str(tokenizer),
            "--out",
            str(out),
            "--preset",
            "mu",
            "--steps",
            str(steps),
            "--batch",
            "16",
            "--set",
            *(f"{k}={v}" for k, v in every.items()),
        ]
    )
    model = dataclasses.replace(
        get_preset(PRESETS, "mu"),
        codebook_size=Tokenizer.load(str(tokenizer)).num_codes,
        compute_dtype=resolve_precision("auto"),
    )
    cfg = TrainConfig(model=model, steps=steps, batch=16, **every)
    warmup = min(cfg.optim.warmup_steps, max(cfg.steps // 10, 1))
    cfg = dataclasses.replace(cfg, optim=dataclasses.replace(cfg.optim, total_steps=cfg.steps, warmup_steps=warmup))
    print(
        f"generator: mu, {cfg.model.codebook_size} codes + END/PAD, {cfg.steps} steps of batch {cfg.batch}, "
        f"{cfg.model.compute_dtype}"
    )
    metrics = train_from_store(cfg, str(data), str(tokenizer), str(out))
    if metrics:
        print(json.dumps({k: float(v) for k, v in metrics.items()}))
    print(f"wrote {out}")


def _text_to_motion_demo(out_dir: Path, backend: str, steps: int) -> dict[str, Path]:
    from jaxschur.generate.cli import DEFAULT_GENERATOR
    from jaxschur.generate.pipeline import TextToMotion

    logging.basicConfig(level=logging.INFO, format="%(message)s")  # the training logs, as the CLI shows them
    data, tok, gen = out_dir / "data", out_dir / "tokenizer", out_dir / "generator"
    t = time.time()
    _train_tokenizer(data, tok, steps)
    print(f"  tokenizer trained  [{time.time() - t:.1f} s]")
    t = time.time()
    _train_generator(data, tok, gen, steps)
    print(f"  generator trained  [{time.time() - t:.1f} s]")
    t = time.time()
    written = _prompts_to_videos(TextToMotion.load(gen), out_dir, "generated", backend)
    print(f"  generated by the tiny models  [{time.time() - t:.1f} s]")
    t = time.time()
    print(f"$ python -m jaxschur generate --text {PROMPTS[0]!r} ...  (the shipped generator and tokenizer, assets/)")
    written.update(_prompts_to_videos(TextToMotion.load(DEFAULT_GENERATOR), out_dir, "shipped", backend))
    print(f"  generated by the shipped models  [{time.time() - t:.1f} s]")
    return written


def _prompts_to_videos(t2m, out_dir: Path, prefix: str, backend: str) -> dict[str, Path]:
    """PROMPTS -> OUT/{prefix}_{i}.npz and .mp4 (a prompt whose generation ends at once is skipped)."""
    from jaxschur.render import render_motion

    written = {}
    for i, (prompt, toks) in enumerate(zip(PROMPTS, t2m.tokens(list(PROMPTS), seconds=4.0, seed=0))):
        if len(toks) == 0:
            print(f"  '{prompt}': the generator ended at once; skipped")
            continue
        motion = t2m.motion(toks, text=(prompt,))
        path = save_motion(out_dir / f"{prefix}_{i}.npz", motion)
        video = out_dir / f"{prefix}_{i}.mp4"
        used = render_motion(motion, video, backend=backend)
        print(f"  '{prompt}': {motion.num_frames} frames -> {path}, {video} ({used})")
        written[f"{prefix}_{i}"] = video
    return written
