"""`python -m jaxschur ...`: the command line of the pipeline.

Heavy imports happen inside the handlers so `--help` stays fast.
"""

from __future__ import annotations

import argparse
import sys

from jaxschur.gl import configure_mujoco_gl  # noqa: E402

configure_mujoco_gl()  # before the first `import mujoco`


def _motion_import(args) -> int:
    from jaxschur.robot.motion import import_motion, save_motion

    motion = import_motion(args.file, args.format, fps=args.fps, text=args.text or ())
    if args.target_fps:
        from jaxschur.robot.motion import resample

        motion = resample(motion, args.target_fps)
    save_motion(args.out, motion)
    viol = motion.limit_violations()
    print(
        f"wrote {args.out}: {motion.num_frames} frames at {motion.fps:g} fps ({motion.duration:.2f} s)"
        + (f"; warning: {viol} joint values outside the G1 limits" if viol else "")
    )
    return 0


def _motion_export(args) -> int:
    from jaxschur.robot.export import export_motion
    from jaxschur.robot.motion import load_motion

    path = export_motion(load_motion(args.file), args.format, args.out)
    print(f"wrote {path} ({args.format})")
    return 0


def _motion_info(args) -> int:
    from jaxschur.robot.motion import load_motion

    m = load_motion(args.file)
    pos_err, rot_err = m.fk_error()
    print(f"{args.file}\n  frames {m.num_frames}  fps {m.fps:g}  duration {m.duration:.2f} s")
    print(f"  root start {m.root_pos[0].round(3).tolist()}  end {m.root_pos[-1].round(3).tolist()}")
    print(f"  joint-limit violations {m.limit_violations()}  keypoint-vs-FK error {pos_err:.2e} m / {rot_err:.2e} rad")
    for t in m.text:
        print(f"  text: {t}")
    return 0


def _render_human(path, fmt, joint_map):
    """The human clip of `render --human`: our clip .npz (a `data export` file too), or the first usable
    clip the --format loader reads from PATH. A ValueError says why there is none."""
    from pathlib import Path

    import numpy as np

    from jaxschur.human import skeleton as S

    path = Path(path)
    if not path.exists():
        raise ValueError(f"{path}: no such file")
    if fmt is None:
        try:
            with np.load(path, allow_pickle=False) as z:
                d = {k: z[k] for k in z.files}
            if "human_joint_names" in d:  # a `data export` file: its fps and joint_names are the robot's
                d.update(joint_names=d["human_joint_names"], fps=d.get("human_fps", d.get("fps")))
            return S.clip_from_arrays(d)
        except Exception as e:  # zip/format errors, missing joints, other skeletons
            raise ValueError(
                f"{path}: not a readable human clip .npz ({type(e).__name__}: {e}); "
                "for other files give --format humanml3d|bvh|joints"
            ) from e
    from jaxschur.human.formats import iter_source

    first = None
    for item in iter_source(fmt, path, **({"joint_map": joint_map} if joint_map else {})):
        if isinstance(item, S.HumanClip):
            return item
        first = first or item
    raise ValueError(f"{path}: no usable {fmt} clip ({first.reason})" if first else f"{path}: no {fmt} clip in it")


def _render(args) -> int:
    from jaxschur.render import contact_sheet, render_motion, side_by_side
    from jaxschur.robot.motion import load_motion, resample

    def fail(message, code: int = 1) -> int:
        print(f"error: {message}", file=sys.stderr)
        return code

    if args.out is None and args.contact_sheet is None:
        return fail("give --out VIDEO.mp4 and/or --contact-sheet SHEET.png", 2)
    if args.frames < 1:
        return fail(f"--frames must be at least 1, got {args.frames}", 2)
    if (args.motion is None) == (args.store is None) or (args.store is None) != (args.clip is None):
        return fail("give a MOTION.npz, or --store DIR with --clip ID", 2)
    if args.human is not None and (args.store is not None or args.side_by_side is False):
        return fail("--human goes with a MOTION.npz and a side-by-side video (a store clip brings its own)", 2)
    if (args.format or args.joint_map) and args.human is None:
        return fail("--format and --joint-map say how to read --human HUMAN_FILE; give one", 2)
    if args.fps is not None and not args.fps > 0:
        return fail(f"--fps must be positive, got {args.fps}", 2)
    human = None
    if args.store is not None:
        from jaxschur.dataset import DatasetStore, StoreError

        try:
            with DatasetStore.open(args.store) as store:
                rec = store.record(args.clip)
                if not rec.has("robot"):
                    return fail(
                        f"clip {args.clip!r} in {args.store} has no robot motion yet; "
                        f"run `python -m jaxschur data retarget {args.store}` first"
                    )
                motion = store.load_robot(args.clip)
                if args.side_by_side is not False and rec.has("human"):  # side by side by default
                    human = store.load_human(args.clip)
        except (StoreError, KeyError) as e:
            return fail(e.args[0] if isinstance(e, KeyError) else e)
    else:
        motion = load_motion(args.motion)
        if args.human is not None:
            try:
                human = _render_human(args.human, args.format, args.joint_map)
            except (ValueError, TypeError, FileNotFoundError) as e:
                return fail(e)
    if args.side_by_side and human is None:
        return fail("--side-by-side needs a human source: --human HUMAN_FILE, or --store DIR --clip ID", 2)
    if args.out is not None and human is not None:
        size = (args.width or 480, args.height or 480)
        try:
            used = side_by_side(human, motion, args.out, fps=args.fps, size=size, backend=args.backend)
        except ValueError as e:
            return fail(e)
        print(
            f"wrote {args.out} (human | G1 side by side, {max(human.duration, motion.duration):.2f} s, {used} renderer)"
        )
    elif args.out is not None:
        video = resample(motion, args.fps) if args.fps else motion
        used = render_motion(video, args.out, width=args.width or 640, height=args.height or 480, backend=args.backend)
        print(f"wrote {args.out} ({used} renderer)")
    if args.contact_sheet is not None:
        used = contact_sheet(
            motion,
            args.contact_sheet,
            frames=args.frames,
            size=(args.width or 320, args.height or 240),
            backend=args.backend,
        )
        print(f"wrote {args.contact_sheet} ({min(args.frames, motion.num_frames)} frames, {used} renderer)")
    return 0


def _demo(args) -> int:
    from jaxschur.demo import run_demo

    run_demo(args.out, backend=args.backend, hours=args.hours, train_steps=args.steps)
    return 0


def _data_build(args) -> int:
    from jaxschur.dataset import DatasetStore, StoreError, build

    kind, rest = args.source[0], args.source[1:]
    if kind == "synth":
        if rest:
            print("error: --source synth takes no path", file=sys.stderr)
            return 2
        if args.hours is None:
            print("error: --source synth needs --hours", file=sys.stderr)
            return 2
        try:
            from jaxschur.human.synth import SynthConfig
        except ImportError as e:
            print(f"error: the synthesiser is not available ({e})", file=sys.stderr)
            return 1
        try:
            cfg = SynthConfig(seed=args.seed, infeasible_share=args.infeasible_share, style=args.style)
        except ValueError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        path_or_cfg, options = cfg, {}
    else:
        if len(rest) != 1:
            print(f"error: --source {kind} needs exactly one PATH", file=sys.stderr)
            return 2
        path_or_cfg, options = rest[0], ({"joint_map": args.joint_map} if args.joint_map else {})
    try:
        rep = build(
            args.dir,
            kind,
            path_or_cfg,
            hours=args.hours,
            shard_frames=args.shard_frames,
            progress=not args.quiet,
            **options,
        )
        with DatasetStore.open(args.dir) as store:
            info = store.info()
    except (StoreError, ValueError, TypeError, FileNotFoundError, ImportError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(
        f"{args.dir}: added {rep.added} clips ({rep.hours:.3f} h) in {rep.shards} shard(s), {rep.rejected} rejected,"
        f" {rep.skipped} already present, in {rep.seconds:.1f} s"
        + ("" if rep.complete else " (source stopped early: see rejected.jsonl)")
    )
    print(f"store now: {info['clips']} clips, {info['hours']:.3f} h, {info['rejected']} rejected")
    return 0


def _video(args) -> int:
    from pathlib import Path

    from jaxschur.human import video as V

    try:
        backend = V.MediaPipePose(model_complexity=args.model_complexity)
    except (ValueError, ImportError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    items = V.load_video(
        args.path, backend, V.VideoConfig(focal=args.focal, person=args.person), progress=not args.quiet
    )
    clips = [i for i in items if isinstance(i, V.VideoClip)]
    for r in items:
        if not isinstance(r, V.VideoClip):
            print(f"rejected {r.clip_id}: {r.reason}", file=sys.stderr)
    if not clips:
        print(f"error: no usable clip in {args.path}", file=sys.stderr)
        return 1
    out = Path(args.out)
    if len(clips) > 1 and out.suffix == ".npz":  # several shots: CLIP.npz, CLIP_1.npz, ...
        paths = [out] + [out.with_name(f"{out.stem}_{k}.npz") for k in range(1, len(clips))]
    else:
        paths = [out] if out.suffix == ".npz" else [out / f"{c.clip.clip_id}.npz" for c in clips]
    for path, vc in zip(paths, clips):
        V.save_video_clip(path, vc)
        cap = vc.clip.captions[0] if vc.clip.captions else "(no caption)"
        print(
            f"wrote {path}: {vc.clip.num_frames} frames ({vc.clip.duration:.2f} s), mean visibility "
            f"{vc.visibility.mean():.2f}: {cap}"
        )
    return 0


def _data_info(args) -> int:
    import json

    from jaxschur.dataset import DatasetStore, StoreError

    try:
        with DatasetStore.open(args.dir) as store:
            info = store.info()
    except StoreError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(info, indent=1))
        return 0
    shards = sum(s["shards"] for s in info["streams"].values())
    print(
        f"{info['dir']}: {info['clips']} clips, {info['hours']:.3f} h ({info['frames']} frames at {info['fps']:g} fps), {shards} shard(s)"
    )
    print("  splits   " + "  ".join(f"{k} {v['clips']} ({v['hours']:.3f} h)" for k, v in info["splits"].items()))
    print(
        "  sources  " + ("  ".join(f"{k} {v['clips']} ({v['hours']:.3f} h)" for k, v in info["sources"].items()) or "-")
    )
    tags = sorted(info["tags"].items(), key=lambda kv: -kv[1])
    print(
        "  tags     "
        + (", ".join(f"{k} {v}" for k, v in tags[:20]) + (f", ... ({len(tags)} tags)" if len(tags) > 20 else "") or "-")
    )
    print(
        "  streams  "
        + "  ".join(f"{k} {v['clips']}" for k, v in info["streams"].items())
        + f"  (curation verdicts on {info['curated']} clips)"
    )
    by = ", ".join(f"{k} {v}" for k, v in info["rejected_by_source"].items())
    print(f"  rejected {info['rejected']}" + (f" ({by})" if by else ""))
    return 0


def _data_export(args) -> int:
    from pathlib import Path

    from jaxschur.dataset import DatasetStore, StoreError

    if (args.clip is None) == (args.split is None):
        print("error: give --clip ID or --split NAME", file=sys.stderr)
        return 2
    try:
        with DatasetStore.open(args.dir) as store:
            if args.clip is not None:
                store.export_clip(args.clip, args.out)
                print(f"wrote {args.out}")
                return 0
            recs = store.clips(split=args.split, fraction=args.fraction)
            for r in recs:
                store.export_clip(r.id, Path(args.out) / f"{r.id}.npz")
            print(f"wrote {len(recs)} clips to {args.out}/")
            return 0
    except (StoreError, KeyError, ValueError) as e:
        print(f"error: {e.args[0] if isinstance(e, KeyError) else e}", file=sys.stderr)
        return 1


def _person_pick(text: str) -> tuple[float, float, float]:
    """'X,Y@T' (pixels, seconds; '@T' optional, default 0) -> (x, y, t)."""
    xy, _, t = text.partition("@")
    try:
        x, y = (float(v) for v in xy.split(","))
        return x, y, float(t or 0.0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--person {text!r}: expected X,Y@T, e.g. 640,360@2.5") from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m jaxschur", description="SCHUR / Humanoid-Union text-to-motion for the Unitree G1, in JAX."
    )
    sub = p.add_subparsers(dest="verb", metavar="COMMAND")

    motion = sub.add_parser("motion", help="robot motion files: import, inspect")
    msub = motion.add_subparsers(dest="motion_verb", metavar="ACTION", required=True)
    imp = msub.add_parser("import", help="bring existing G1 motion into our .npz (keypoints filled by FK)")
    imp.add_argument("file")
    imp.add_argument(
        "--format",
        required=True,
        choices=("qpos", "g1csv", "beyondmimic"),
        help="qpos: (T, 36) MuJoCo qpos (.npy/.npz/.csv/.txt); g1csv: Unitree LAFAN1 G1 CSV (root xyz, quat xyzw, 29 DoF)",
    )
    imp.add_argument("--fps", type=float, default=None, help="frame rate of the input (default 30)")
    imp.add_argument("--target-fps", type=float, default=None, help="resample to this frame rate")
    imp.add_argument("--text", action="append", help="caption (repeatable)")
    imp.add_argument("--out", required=True)
    imp.set_defaults(func=_motion_import)
    exp = msub.add_parser("export", help="our motion .npz -> Unitree G1 CSV (30 fps), BeyondMimic npz (50 Hz) or npz")
    exp.add_argument("file")
    exp.add_argument("--format", required=True, choices=("g1csv", "beyondmimic", "npz"))
    exp.add_argument("--out", required=True)
    exp.set_defaults(func=_motion_export)
    info = msub.add_parser("info", help="summarise and check a motion file")
    info.add_argument("file")
    info.set_defaults(func=_motion_info)

    r = sub.add_parser(
        "render",
        help="motion .npz or store clip -> mp4 (beside its human source) and/or a contact-sheet PNG"
        " (MuJoCo offscreen, or a stick figure without GL)",
    )
    r.add_argument("motion", nargs="?", default=None, help="MOTION.npz (or give --store DIR --clip ID)")
    r.add_argument("--out", default=None, help="VIDEO.mp4")
    r.add_argument(
        "--human",
        default=None,
        metavar="HUMAN_FILE",
        help="the human source of MOTION: a video of it (left) beside the G1 (right), time-aligned by each clip's fps",
    )
    r.add_argument(
        "--format",
        default=None,
        choices=("humanml3d", "bvh", "joints"),
        help="read HUMAN_FILE with this loader (default: our human clip .npz, or a `data export` file)",
    )
    r.add_argument("--joint-map", default=None, help="joints/bvh: JSON joint map or a ready-made map name")
    r.add_argument("--store", default=None, metavar="DIR", help="a dataset store: render its clip --clip ID")
    r.add_argument("--clip", default=None, metavar="ID", help="with --store: the clip id")
    r.add_argument(
        "--side-by-side",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="human | G1 in one video (default: on whenever there is a human source, so for every store clip)",
    )
    r.add_argument("--fps", type=float, default=None, help="video frame rate (default: the robot motion's)")
    r.add_argument(
        "--contact-sheet",
        default=None,
        metavar="SHEET.png",
        help="a PNG grid of --frames stills evenly spaced over the clip, labelled with their times, captioned",
    )
    r.add_argument("--frames", type=int, default=8, help="stills on the contact sheet (default 8)")
    r.add_argument("--backend", default="auto", choices=("auto", "mujoco", "stick"))
    r.add_argument(
        "--width",
        type=int,
        default=None,
        help="video width (default 640; side by side one panel's, default 480), or one still's (default 320)",
    )
    r.add_argument("--height", type=int, default=None, help="video height (default 480), or one still's (default 240)")
    r.set_defaults(func=_render)

    d = sub.add_parser(
        "demo", help="the README demo: data, retargeting, tiny tokenizer + generator, three prompts rendered"
    )
    d.add_argument("--out", default="demo_out")
    d.add_argument("--backend", default="auto", choices=("auto", "mujoco", "stick"))
    d.add_argument("--hours", type=float, default=0.2, help="synthetic data to build")
    d.add_argument(
        "--steps", type=int, default=300, help="training steps of the tiny tokenizer and generator (0: skip)"
    )
    d.set_defaults(func=_demo)

    data = sub.add_parser("data", help="build and inspect the dataset store (human sources, shards, splits)")
    dsub = data.add_subparsers(dest="data_verb", metavar="ACTION", required=True)
    b = dsub.add_parser("build", help="add a human source to a store (created if missing; a killed build resumes)")
    b.add_argument("dir")
    b.add_argument(
        "--source",
        nargs="+",
        required=True,
        metavar=("KIND", "PATH"),
        help="synth (with --hours), or humanml3d|bvh|joints|video and a file or folder",
    )
    b.add_argument(
        "--hours", type=float, default=None, help="synth: hours of motion (a larger value extends the same seed)"
    )
    b.add_argument("--seed", type=int, default=0, help="synth: seed")
    b.add_argument("--infeasible-share", type=float, default=0.1, help="synth: share of clips the robot cannot perform")
    b.add_argument(
        "--style",
        type=float,
        default=0.0,
        help="synth: spread of people's carriage (pelvic tilt, hip hinge and sway, a lean on one leg and a weight "
        "shift, toe-out, stance width); "
        "0 (default): an upright pelvis that only yaws, the data the shipped models were trained on; 1: the "
        "spread measured against the real-motion dev set",
    )
    b.add_argument(
        "--joint-map",
        default=None,
        help="joints/bvh: JSON file mapping your joints to the 22 SMPL joints, or a ready-made map name"
        " (joints: SMPL_H_52, SMPL_24; default: <file>.json or joint_map.json beside the arrays)",
    )
    b.add_argument("--shard-frames", type=int, default=1 << 16, help="frames per shard (default 65536)")
    b.add_argument("--quiet", action="store_true", help="no progress bar")
    b.set_defaults(func=_data_build)
    di = dsub.add_parser("info", help="hours, clips, per-source / tag / split counts, rejected")
    di.add_argument("dir")
    di.add_argument("--json", action="store_true", help="print the counts as JSON")
    di.set_defaults(func=_data_info)
    de = dsub.add_parser(
        "export", help="one clip (or a split) -> .npz: human joints and, once retargeted, robot motion"
    )
    de.add_argument("dir")
    de.add_argument("--clip", default=None, help="clip id")
    de.add_argument("--split", default=None, choices=("train", "test", "val"), help="export every clip of a split")
    de.add_argument("--fraction", type=float, default=None, help="with --split train: the nested data-fraction subset")
    de.add_argument("--out", required=True, help="CLIP.npz, or a folder with --split")
    de.set_defaults(func=_data_export)
    dr = dsub.add_parser("retarget", help="retarget every clip without robot motion and store it (resumable)")
    dr.add_argument("dir")
    _ik_args(dr)
    dr.set_defaults(func=_data_retarget)

    v = sub.add_parser("video", help="video file -> human clip .npz by pose estimation (MediaPipe BlazePose)")
    v.add_argument("path", help="a video file (any fps, any length)")
    v.add_argument("--out", required=True, help="CLIP.npz (more shots: CLIP_1.npz, ...), or a folder")
    v.add_argument("--focal", type=float, default=1.0, help="assumed focal length in units of the larger image side")
    v.add_argument(
        "--person",
        type=_person_pick,
        default=None,
        metavar="X,Y@T",
        help="follow the person at pixel (X, Y) at T seconds (default: the most visible person at every time)",
    )
    v.add_argument(
        "--model-complexity",
        type=int,
        default=1,
        help="BlazePose model; only 1 (full) ships offline, 0 and 2 need a download and are refused",
    )
    v.add_argument("--quiet", action="store_true", help="no progress bar")
    v.set_defaults(func=_video)

    rt = sub.add_parser("retarget", help="human clips -> G1 motion files by batched Levenberg-Marquardt IK")
    rt.add_argument("input", help="a human clip .npz (ours, e.g. from `data export`), or a file/folder of --format")
    rt.add_argument(
        "--format", default=None, choices=("humanml3d", "bvh", "joints"), help="read INPUT with this loader"
    )
    rt.add_argument("--joint-map", default=None, help="joints/bvh: JSON joint map or a ready-made map name")
    rt.add_argument("--out", required=True, help="OUT.npz for one clip, or a folder")
    _ik_args(rt)
    rt.set_defaults(func=_retarget)

    from jaxschur.tokenizer import cli as tokenizer_cli  # argparse only at import time

    tokenizer_cli.add_parser(sub)
    sub.choices["tokenizer"].set_defaults(func=tokenizer_cli.run)
    from jaxschur.tracker import cli as tracker_cli

    tracker_cli.add_parsers(sub)
    from jaxschur.generate import cli as generate_cli

    generate_cli.add_parsers(sub)
    from jaxschur.evaluate import cli as evaluate_cli

    evaluate_cli.add_parser(sub)

    from jaxschur.baselines import cli as baselines_cli

    baselines_cli.add_parser(sub)
    sub.choices["evaluate"].set_defaults(func=evaluate_cli.run)

    return p


def _ik_args(p) -> None:
    p.add_argument(
        "--lanes",
        type=int,
        default=0,
        help="clips solved side by side (default 0: by device, 64 on a CPU, 4096 on a GPU)",
    )
    p.add_argument("--window", type=int, default=64, help="frames per compiled call")
    p.add_argument("--iters", type=int, default=2, help="LM iterations per frame")
    p.add_argument(
        "--cpu-devices",
        type=int,
        default=None,
        help="on a CPU, split the lanes over this many host devices (default: one per core)",
    )
    p.add_argument(
        "--foot-lateral",
        default="bone",
        choices=("bone", "hip"),
        help="feet across the hips: bone (every bone the human's direction, default) or hip (by hip "
        "width: a pelvis over the stance foot stays over it; see retarget/calibrate.py)",
    )


def _retarget_config(args):
    from jaxschur.retarget.ik import IKConfig
    from jaxschur.retarget.pipeline import RetargetConfig, use_cpu_devices

    use_cpu_devices(args.cpu_devices)
    return RetargetConfig(
        ik=IKConfig(iters=args.iters), lanes=args.lanes, window=args.window, foot_lateral=args.foot_lateral
    )


def _read_human(args):
    """Clips from INPUT: our human .npz (a file or a folder of them) or a loader format."""
    from pathlib import Path

    from jaxschur.human import skeleton as S

    if args.format:
        from jaxschur.human.formats import iter_source

        opts = {"joint_map": args.joint_map} if args.joint_map else {}
        items = list(iter_source(args.format, args.input, **opts))
    else:
        path = Path(args.input)
        files = sorted(path.glob("*.npz")) if path.is_dir() else [path]
        items = []
        for f in files:
            try:
                items.append(S.load_clip(f))
            except Exception as e:  # a bad file is reported and skipped
                items.append(S.Rejected(f.stem, "npz", f"not a human clip: {e}", str(f)))
    clips = []
    for it in items:
        if isinstance(it, S.Rejected):
            print(f"skipped {it.clip_id}: {it.reason}", file=sys.stderr)
            continue
        reasons = S.check_clip(it.joints, it.fps)
        if reasons:
            print(f"skipped {it.clip_id}: {'; '.join(reasons)}", file=sys.stderr)
            continue
        if abs(it.fps - S.FPS) > 1e-6:
            it = S.HumanClip(S.resample(it.joints, it.fps), S.FPS, it.captions, it.source, it.tags, it.clip_id)
        clips.append(it)
    return clips


def _retarget(args) -> int:
    from pathlib import Path

    from jaxschur.retarget.pipeline import retarget_clips
    from jaxschur.robot.motion import save_motion

    clips = _read_human(args)
    if not clips:
        print("error: no usable clips in the input", file=sys.stderr)
        return 1
    out = Path(args.out)
    single = out.suffix == ".npz"
    if single and len(clips) > 1:
        print(f"error: {len(clips)} clips but --out is one file; give a folder", file=sys.stderr)
        return 1
    for r in retarget_clips(clips, _retarget_config(args)):
        path = out if single else out / f"{r.clip_id or 'clip'}.npz"
        save_motion(path, r.motion)
        flag = "  UNREACHABLE targets" if r.unreachable else ""
        print(f"{path}: {r.motion.num_frames} frames, mean keypoint error {100 * r.mean_error:.1f} cm{flag}")
    return 0


def _data_retarget(args) -> int:
    from jaxschur.retarget.pipeline import retarget_store

    try:
        print(retarget_store(args.dir, _retarget_config(args)))
    except ValueError as e:  # e.g. resuming a store with another --foot-lateral
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    from jaxschur.core.parallel import initialize

    initialize()  # jax.distributed, when the environment asks for it (docs/multihost.md); else a no-op
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    from jaxschur.robot.motion import MotionFileError

    try:
        return int(args.func(args) or 0)
    except MotionFileError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
