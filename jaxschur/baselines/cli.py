"""`python -m jaxschur mdm train|generate`: the MDM baseline (jaxschur.baselines.mdm) on the command line.

  train     a store's captioned robot clips -> an MDM run directory (resumes from its latest checkpoint)
  generate  prompts -> DDIM samples with classifier-free guidance -> G1 motion .npz files (and mp4)

Register it with `baselines_cli.add_parser(sub)` in jaxschur/cli.py; heavy imports stay in the handlers.
"""

from __future__ import annotations

import argparse
import json
import sys


def add_parser(sub) -> None:
    p = sub.add_parser("mdm", help="the MDM baseline (Tevet et al. 2022): train a motion diffusion model, generate")
    msub = p.add_subparsers(dest="mdm_cmd", required=True)

    t = msub.add_parser(
        "train", help="train on a store's captioned robot clips (resumes from --out's latest checkpoint)"
    )
    t.add_argument("--data", required=True, help="dataset store (retargeted: `data retarget`)")
    t.add_argument("--out", required=True, help="run directory")
    t.add_argument("--preset", default="mu", help="mu | small | paper (MDM's 8 layers, 512 wide; default mu)")
    t.add_argument("--steps", type=int, default=None, help="training steps (the lr schedule follows)")
    t.add_argument("--batch", type=int, default=None)
    t.add_argument("--lr", type=float, default=None)
    t.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="any MDMTrainConfig field, e.g. max_frames=120 model.n_layers=4",
    )
    t.add_argument(
        "--stream-data",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="read frames from memory-mapped shards on disk (default: when a split exceeds a quarter of RAM)",
    )
    t.set_defaults(func=run_train)

    g = msub.add_parser("generate", help="text -> MDM sample (DDIM, classifier-free guidance) -> G1 motion file")
    g.add_argument("--run", required=True, help="MDM run directory (or one of its step_XXXXXXXX checkpoints)")
    g.add_argument("--text", required=True, action="append", help="prompt (repeatable: OUT_0.npz, OUT_1.npz, ...)")
    g.add_argument("--seconds", type=float, default=6.0, help="motion length")
    g.add_argument("--out", required=True, help="motion .npz")
    g.add_argument("--video", default=None, help="also render mp4 (same numbering)")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--guidance", type=float, default=None, help="classifier-free guidance scale (default 2.5, MDM's)")
    g.add_argument("--steps", type=int, default=None, help="DDIM steps over the 1000 (default 50)")
    g.add_argument(
        "--no-ik", action="store_true", help="keep the sampled root + DoF instead of re-solving them from the keypoints"
    )
    g.set_defaults(func=run_generate)


def run_train(args) -> int:
    import logging

    from jaxschur.baselines import mdm
    from jaxschur.core.config import ConfigError

    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        cfg = mdm.train_config(args.preset, steps=args.steps, batch=args.batch, lr=args.lr, overrides=args.set)
        m = cfg.model
        print(
            f"mdm: {args.preset}, {m.n_layers} layers x {m.d_model} wide, {m.n_heads} heads; {cfg.steps} steps of "
            f"batch {cfg.batch}, windows of {cfg.max_frames} frames"
        )
        summary = mdm.train_from_store(args.data, cfg, args.out, stream=args.stream_data)
    except (ValueError, FileNotFoundError, ConfigError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(json.dumps(summary))
    print(f"wrote {args.out}")
    return 0


def run_generate(args) -> int:
    from jaxschur.baselines import mdm
    from jaxschur.generate.cli import numbered_path
    from jaxschur.robot.motion import save_motion

    try:
        model = mdm.MDM.load(args.run)
        opts = {k: v for k, v in {"cfg_scale": args.guidance, "steps": args.steps}.items() if v is not None}
        motions = model.motion(args.text, seconds=args.seconds, seed=args.seed, consistent=not args.no_ik, **opts)
        n = len(args.text)
        for i, (prompt, motion) in enumerate(zip(args.text, motions)):
            out = numbered_path(args.out, i, n, ".npz")
            save_motion(out, motion)
            print(f"wrote {out}: {motion.num_frames} frames ({motion.duration:.1f} s) for {prompt!r}")
            video = numbered_path(args.video, i, n, ".mp4")
            if video:
                from jaxschur.render import render_motion

                print(f"wrote {video} ({render_motion(motion, video)} renderer)")
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0
