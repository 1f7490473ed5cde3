"""`python -m jaxschur generator train ...` and `python -m jaxschur generate --text ...`."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

DEFAULT_TOKENIZER = Path(__file__).resolve().parents[2] / "assets" / "tokenizer"  # the shipped FSQ tokenizer
DEFAULT_GENERATOR = DEFAULT_TOKENIZER.parent / "generator"  # the shipped generator (trained on that tokenizer)


def add_parsers(sub) -> None:
    g = sub.add_parser("generator", help="train the text-prefix motion-token generator")
    gsub = g.add_subparsers(dest="gen_cmd", required=True)
    t = gsub.add_parser(
        "train", help="train on a store's captioned robot clips, tokenised by a tokenizer run (resumes)"
    )
    t.add_argument("--data", required=True, help="dataset store (retargeted)")
    t.add_argument(
        "--tokenizer",
        default=str(DEFAULT_TOKENIZER),
        help="tokenizer run directory (`tokenizer train --out`; default: the shipped assets/tokenizer)",
    )
    t.add_argument("--out", required=True, help="generator run directory")
    t.add_argument("--preset", default="mu", help="model size: mu | 44M | 111M | 343M | 775M | 1B (default mu)")
    t.add_argument("--steps", type=int, default=None)
    t.add_argument("--batch", type=int, default=None)
    t.add_argument("--lr", type=float, default=None)
    t.add_argument("--precision", default="auto", help="auto (bf16 on GPU) | fp32 | bf16")
    t.add_argument("--fsdp", action="store_true", help="shard parameters and optimiser state over the devices")
    t.add_argument(
        "--fraction", type=float, default=None, help="train on the nested train subset of this share (e.g. 0.2)"
    )
    t.add_argument(
        "--stream",
        default="robot",
        choices=["robot", "curated"],
        help="robot: the retargeted clips; curated: the tracker's replays of the clips `curate` kept",
    )
    t.add_argument(
        "--set", nargs="*", default=[], metavar="KEY=VALUE", help="any TrainConfig field, e.g. model.n_layers=4"
    )
    t.add_argument(
        "--stream-data",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="read text states from the memory-mapped cache per batch (default: when they exceed a quarter of RAM)",
    )
    e = gsub.add_parser(
        "export", help="a run's checkpoint -> a small loadable copy (bf16, no optimiser state) to commit or ship"
    )
    e.add_argument("run", help="generator run directory (or one of its step_XXXXXXXX checkpoints)")
    e.add_argument("--out", required=True)
    e.add_argument(
        "--step", default=None, help="checkpoint step, or 'best': the lowest val loss logged (default: the latest)"
    )
    e.add_argument("--dtype", default="bfloat16", choices=("bfloat16", "float32"))
    e.add_argument(
        "--tokenizer",
        default=None,
        help="tokenizer run the copy names, absolute or relative to --out (e.g. ../tokenizer; default: the run's)",
    )
    g.set_defaults(func=run_generator)

    p = sub.add_parser("generate", help="text -> motion tokens -> G1 motion file (and mp4)")
    p.add_argument(
        "--text",
        required=True,
        action="append",
        help='prompt (repeatable); "A, then B" generates the parts in sequence as one motion',
    )
    p.add_argument(
        "--generator", default=str(DEFAULT_GENERATOR), help="generator run directory (default: the shipped one)"
    )
    p.add_argument("--tokenizer", default=None, help="tokenizer run (default: the one the generator was trained with)")
    p.add_argument("--out", required=True, help="motion .npz (several prompts: OUT_0.npz, OUT_1.npz, ...)")
    p.add_argument("--video", default=None, help="also render mp4 (same numbering)")
    p.add_argument("--seconds", type=float, default=10.0, help="length cap (generation stops at END before it)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--temperature", type=float, default=1.0)
    p.add_argument("--top-k", type=int, default=0)
    p.add_argument("--top-p", type=float, default=1.0)
    p.add_argument("--cfg-scale", type=float, default=1.0, help="classifier-free guidance scale (1 = off)")
    p.add_argument(
        "--no-ik", action="store_true", help="keep decoded root + DoF instead of re-solving them from the keypoints"
    )
    p.set_defaults(func=run_generate)


def train_config_from_args(args):
    from jaxschur.core.config import apply_overrides, get_preset
    from jaxschur.generate.train import TrainConfig
    from jaxschur.generate.transformer import PRESETS
    from jaxschur.tokenizer.run import Tokenizer, resolve_precision

    tok = Tokenizer.load(args.tokenizer)
    model = dataclasses.replace(
        get_preset(PRESETS, args.preset), codebook_size=tok.num_codes, compute_dtype=resolve_precision(args.precision)
    )
    cfg = TrainConfig(model=model, fsdp=args.fsdp)
    top = {k: v for k, v in dict(steps=args.steps, batch=args.batch).items() if v is not None}
    cfg = dataclasses.replace(cfg, **top)
    optim = dataclasses.replace(
        cfg.optim,
        total_steps=cfg.steps,
        warmup_steps=min(cfg.optim.warmup_steps, max(cfg.steps // 10, 1)),
        **({"lr": args.lr} if args.lr else {}),
    )
    return apply_overrides(dataclasses.replace(cfg, optim=optim), args.set)


def run_generator(args) -> int:
    import logging

    from jaxschur.core.run import best_step
    from jaxschur.generate.pipeline import export_run, train_from_store

    if args.gen_cmd == "export":
        try:
            step = args.step if args.step in (None, "best") else int(args.step)
            if step == "best":
                step = best_step(args.run, "eval_loss")
                print(f"lowest val loss at step {step}")
            out = export_run(args.run, args.out, step=step, dtype=args.dtype, tokenizer=args.tokenizer)
        except (ValueError, FileNotFoundError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 1
        size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
        print(f"wrote {out} ({size / 1e6:.1f} MB, {args.dtype})")
        return 0

    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        cfg = train_config_from_args(args)
        print(
            f"generator: {args.preset}, {cfg.model.codebook_size} codes + END/PAD, {cfg.steps} steps of batch "
            f"{cfg.batch}, {cfg.model.compute_dtype}"
        )
        metrics = train_from_store(
            cfg,
            args.data,
            args.tokenizer,
            args.out,
            fraction=args.fraction,
            stream=args.stream,
            stream_data=args.stream_data,
        )
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    if metrics:
        print(json.dumps({k: float(v) for k, v in metrics.items()}))
    print(f"wrote {args.out}")
    return 0


def numbered_path(path: str | None, i: int, n: int, suffix: str) -> str | None:
    """The i-th of n output files named after `path` (PATH_i.EXT when n > 1); `suffix` (".npz", ".mp4")
    where `path` has none, so the file written is the one printed."""
    if path is None:
        return None
    p = Path(path)
    p = p if p.suffix else p.with_name(p.name + suffix)
    return str(p if n == 1 else p.with_name(f"{p.stem}_{i}{p.suffix}"))


def run_generate(args) -> int:
    from jaxschur.core.compile_cache import compile_cache

    with compile_cache():  # a second call loads the sampler and the IK programs the first compiled
        return _generate(args)


def _generate(args) -> int:
    from jaxschur.generate.pipeline import TextToMotion
    from jaxschur.robot.motion import save_motion

    try:
        t2m = TextToMotion.load(args.generator, tokenizer_run=args.tokenizer)
        tokens = t2m.tokens(
            args.text,
            seconds=args.seconds,
            seed=args.seed,
            temperature=args.temperature,
            top_k=args.top_k,
            top_p=args.top_p,
            cfg_scale=args.cfg_scale,
        )
        n = len(args.text)
        for i, (prompt, toks) in enumerate(zip(args.text, tokens)):
            motion = t2m.motion(toks, text=(prompt,), consistent=not args.no_ik)
            out = numbered_path(args.out, i, n, ".npz")
            save_motion(out, motion)
            print(
                f"wrote {out}: {len(toks)} tokens -> {motion.num_frames} frames ({motion.duration:.1f} s) for {prompt!r}"
            )
            video = numbered_path(args.video, i, n, ".mp4")
            if video:
                from jaxschur.render import render_motion

                print(f"wrote {video} ({render_motion(motion, video)} renderer)")
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0
