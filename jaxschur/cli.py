"""`python -m jaxschur ...`: the command line of the pipeline.

Verbs of stages that have not landed yet say so and name their issue; every other verb is real.
Heavy imports happen inside the handlers so `--help` stays fast.
"""

from __future__ import annotations

import argparse
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")  # must precede the first `import mujoco`

# verb -> (help, issue that builds it)
_PLANNED = {
    "data": ("build and inspect the dataset store (human sources, captions, shards)", 3),
    "video": ("video file -> captioned human clip (pose estimation)", 4),
    "retarget": ("human clips -> G1 motion by batched Gauss-Newton IK", 5),
    "tokenizer": ("train / evaluate the FSQ or VQ motion tokenizer", 6),
    "generate": ("text -> motion tokens -> G1 motion", 7),
    "tracker": ("train the MJX whole-body tracker with Brax PPO", 8),
    "curate": ("replay every clip with the tracker, drop failures", 8),
    "evaluate": ("FID, R-precision, diversity with the trained evaluator", 9),
}


def _motion_import(args) -> int:
    from jaxschur.robot.motion import import_motion, save_motion

    motion = import_motion(args.file, args.format, fps=args.fps, text=args.text or ())
    if args.target_fps:
        from jaxschur.robot.motion import resample

        motion = resample(motion, args.target_fps)
    save_motion(args.out, motion)
    viol = motion.limit_violations()
    print(f"wrote {args.out}: {motion.num_frames} frames at {motion.fps:g} fps ({motion.duration:.2f} s)"
          + (f"; warning: {viol} joint values outside the G1 limits" if viol else ""))  # fmt: skip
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


def _render(args) -> int:
    from jaxschur.render import render_motion
    from jaxschur.robot.motion import load_motion

    used = render_motion(load_motion(args.motion), args.out, width=args.width, height=args.height, backend=args.backend)
    print(f"wrote {args.out} ({used} renderer)")
    return 0


def _demo(args) -> int:
    from jaxschur.demo import run_demo

    run_demo(args.out, backend=args.backend)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m jaxschur", description="SCHUR / Humanoid-Union text-to-motion for the Unitree G1, in JAX.")
    sub = p.add_subparsers(dest="verb", metavar="COMMAND")

    motion = sub.add_parser("motion", help="robot motion files: import, inspect")
    msub = motion.add_subparsers(dest="motion_verb", metavar="ACTION", required=True)
    imp = msub.add_parser("import", help="bring existing G1 motion into our .npz (keypoints filled by FK)")
    imp.add_argument("file")
    imp.add_argument("--format", required=True, choices=("qpos", "g1csv"),
                     help="qpos: (T, 36) MuJoCo qpos (.npy/.npz/.csv/.txt); g1csv: Unitree LAFAN1 G1 CSV (root xyz, quat xyzw, 29 DoF)")  # fmt: skip
    imp.add_argument("--fps", type=float, default=None, help="frame rate of the input (default 30)")
    imp.add_argument("--target-fps", type=float, default=None, help="resample to this frame rate")
    imp.add_argument("--text", action="append", help="caption (repeatable)")
    imp.add_argument("--out", required=True)
    imp.set_defaults(func=_motion_import)
    info = msub.add_parser("info", help="summarise and check a motion file")
    info.add_argument("file")
    info.set_defaults(func=_motion_info)

    r = sub.add_parser("render", help="motion .npz -> mp4 (MuJoCo offscreen, or a stick figure without GL)")
    r.add_argument("motion")
    r.add_argument("--out", required=True)
    r.add_argument("--backend", default="auto", choices=("auto", "mujoco", "stick"))
    r.add_argument("--width", type=int, default=640)
    r.add_argument("--height", type=int, default=480)
    r.set_defaults(func=_render)

    d = sub.add_parser("demo", help="the README demo: write and render robot motions")
    d.add_argument("--out", default="demo_out")
    d.add_argument("--backend", default="auto", choices=("auto", "mujoco", "stick"))
    d.set_defaults(func=_demo)

    for verb, (text, issue) in _PLANNED.items():
        s = sub.add_parser(verb, help=f"{text} [not built yet: issue #{issue}]", add_help=False)
        s.set_defaults(func=lambda a, v=verb, i=issue: _planned(v, i))
        s.add_argument("rest", nargs=argparse.REMAINDER)
    return p


def _planned(verb: str, issue: int) -> int:
    print(f"`{verb}` is not built yet (issue #{issue}).", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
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
