"""`python -m jaxschur tokenizer train|eval|encode|decode`.

  train   STORE's robot clips -> a run directory (resumes when the directory has checkpoints)
  eval    a run's checkpoint on a split -> MPJPE / MPKPE / L1 / usage as JSON
  encode  a motion .npz, or every robot clip of a store -> token file (.npz)
  decode  a token file (one clip) or a list of indices -> robot motion .npz (and optionally mp4)

Token file (.npz, numpy reads it): ids (C,) str, offsets (C + 1,) int64, tokens (sum S_c,) int32,
splits (C,) str, codebook () int, stride () int, run () str. Clip c's tokens are
tokens[offsets[c]:offsets[c + 1]].
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np


def add_parser(sub) -> None:
    p = sub.add_parser("tokenizer", help="train / evaluate the FSQ or VQ motion tokenizer; encode and decode motion")
    tsub = p.add_subparsers(dest="tok_cmd", required=True)

    t = tsub.add_parser("train", help="train on a store's robot clips (resumes from --out's latest checkpoint)")
    t.add_argument("--data", required=True, help="dataset store directory (retargeted: `data retarget`)")
    t.add_argument("--out", required=True, help="run directory")
    t.add_argument("--preset", default="small", help="model size: mu | small | t2m (default small)")
    t.add_argument("--quantizer", choices=["fsq", "vq"], default="fsq")
    t.add_argument("--codebook", type=int, default=None, help="codebook size (FSQ picks the listed levels nearest it)")
    t.add_argument("--levels", default=None, help="FSQ levels, e.g. 8,5,5,5 (overrides --codebook for FSQ)")
    t.add_argument(
        "--bound", choices=["tanh", "sigmoid"], default=None, help="FSQ bound (tanh: reference; sigmoid: paper)"
    )
    t.add_argument(
        "--layout",
        choices=["full", "naive", "human"],
        default="full",
        help="137-d frames, root + DoF (35-d), or the 22 human joints (69-d: the human route)",
    )
    t.add_argument("--fraction", type=float, default=None, help="train on this nested share of the train split")
    t.add_argument("--steps", type=int, default=None)
    t.add_argument("--batch", type=int, default=None)
    t.add_argument("--window", type=int, default=None)
    t.add_argument("--lr", type=float, default=None)
    t.add_argument("--seed", type=int, default=None)
    t.add_argument("--eval-every", type=int, default=None)
    t.add_argument("--ckpt-every", type=int, default=None)
    t.add_argument("--precision", default="auto", help="auto (bf16 on GPU, fp32 on CPU) | fp32 | bf16")
    t.add_argument(
        "--set", nargs="*", default=[], metavar="KEY=VALUE", help="any TrainConfig field, e.g. model.width=256"
    )
    t.add_argument("--no-resume", action="store_true", help="start over even if --out has checkpoints")
    t.add_argument(
        "--stream-data",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="read frames from memory-mapped shards on disk (default: when a split exceeds a quarter of RAM)",
    )
    t.add_argument(
        "--device-data",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="keep the training frames on the devices and gather windows there (default: when they "
        "fit a quarter of device memory and are not streamed)",
    )

    x = tsub.add_parser(
        "export", help="one checkpoint of a run as a small bfloat16 run directory (e.g. assets/tokenizer)"
    )
    x.add_argument("run", help="run directory or one of its step_XXXXXXXX checkpoints")
    x.add_argument("--out", required=True)
    x.add_argument("--step", type=int, default=None)

    e = tsub.add_parser("eval", help="reconstruction metrics of a run on a split")
    e.add_argument("run", help="run directory or one of its step_XXXXXXXX checkpoints")
    e.add_argument("--data", default=None, help="store (default: the one the run was trained on)")
    e.add_argument("--split", default="test")
    e.add_argument("--step", type=int, default=None)
    e.add_argument("--out", default=None, help="write the metrics JSON here (default: print only)")

    c = tsub.add_parser("encode", help="motion .npz or a store's robot clips -> token file")
    c.add_argument("run")
    c.add_argument("input", help="robot motion .npz, or a dataset store directory")
    c.add_argument("--split", default=None, help="store only: one split (default all)")
    c.add_argument("--out", required=True, help="token file (.npz)")

    d = tsub.add_parser("decode", help="tokens -> robot motion .npz")
    d.add_argument("run")
    d.add_argument("tokens", nargs="?", default=None, help="token file from `tokenizer encode`")
    d.add_argument("--clip", default=None, help="clip id in the token file (default: its first clip)")
    d.add_argument("--indices", default=None, help="comma-separated token indices instead of a file")
    d.add_argument("--fps", type=float, default=30.0)
    d.add_argument("--out", required=True, help="motion .npz")
    d.add_argument("--video", default=None, help="also render an mp4 here")


def _export(args) -> int:
    from jaxschur.tokenizer.run import export_run

    out = export_run(args.run, args.out, args.step)
    size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    print(f"exported {args.run} -> {out} ({size / 1e6:.1f} MB, bfloat16)")
    return 0


def run(args) -> int:
    try:
        return {"train": _train, "eval": _eval, "encode": _encode, "decode": _decode, "export": _export}[args.tok_cmd](
            args
        )
    except (ValueError, FileNotFoundError) as e:  # bad input: one clear line, no traceback
        print(f"error: {e}", file=sys.stderr)
        return 1


# --------------------------------------------------------------------------------------- train


def train_config_from_args(args):
    from jaxschur.core.config import apply_overrides, get_preset
    from jaxschur.tokenizer.conv import PRESETS
    from jaxschur.tokenizer.fsq import fsq_levels_for
    from jaxschur.tokenizer.layouts import as_layout
    from jaxschur.tokenizer.run import resolve_precision
    from jaxschur.tokenizer.train import TrainConfig

    model = get_preset(PRESETS, args.preset)
    changes = {
        "quantizer": args.quantizer,
        "in_dim": as_layout(args.layout).dim,
        "compute_dtype": resolve_precision(args.precision),
    }
    if args.codebook is not None:
        changes["codebook_size"] = args.codebook
        changes["levels"] = fsq_levels_for(args.codebook) if args.quantizer == "fsq" else model.levels
    if args.levels:
        changes["levels"] = tuple(int(v) for v in args.levels.split(","))
    if args.bound:
        changes["fsq_bound"] = args.bound
    model = dataclasses.replace(model, **changes)
    base = TrainConfig(model=model)
    top = {
        k: v
        for k, v in dict(
            steps=args.steps,
            batch=args.batch,
            window=args.window,
            seed=args.seed,
            eval_every=args.eval_every,
            ckpt_every=args.ckpt_every,
        ).items()
        if v is not None
    }
    cfg = dataclasses.replace(base, **top)
    optim = dataclasses.replace(cfg.optim, total_steps=cfg.steps, **({"lr": args.lr} if args.lr else {}))
    cfg = dataclasses.replace(cfg, optim=optim)
    return apply_overrides(cfg, args.set)


def _train(args) -> int:
    import logging

    from jaxschur.tokenizer.conv import num_codes
    from jaxschur.tokenizer.train import framesets_from_store, train_run

    logging.basicConfig(level=logging.INFO, format="%(message)s")
    cfg = train_config_from_args(args)
    data = {"store": str(Path(args.data).resolve()), "fraction": args.fraction}
    if args.layout == "human":
        from jaxschur.tokenizer.human import train_human_run

        print(
            f"tokenizer: {cfg.model.quantizer} with {num_codes(cfg.model)} codes on human joints; "
            f"{cfg.steps} steps of batch {cfg.batch} x {cfg.window} frames, {cfg.model.compute_dtype}"
        )
        metrics = train_human_run(cfg, args.data, args.out, args.fraction, data=data, resume=not args.no_resume)
        print(json.dumps({k: metrics[k] for k in ("mpjpe", "mpkpe", "l1") if k in metrics}))
        print(f"wrote {args.out}")
        return 0
    train, test = framesets_from_store(args.data, args.layout, args.fraction, stream=args.stream_data)
    print(
        f"tokenizer: {cfg.model.quantizer} with {num_codes(cfg.model)} codes, {train.num_clips} train clips "
        f"({train.num_frames} frames), {0 if test is None else test.num_clips} test clips; "
        f"{cfg.steps} steps of batch {cfg.batch} x {cfg.window} frames, {cfg.model.compute_dtype}"
    )
    data["train_clips"] = train.num_clips
    metrics = train_run(cfg, train, args.out, test, data=data, resume=not args.no_resume, device_data=args.device_data)
    if metrics:
        print(json.dumps({k: metrics[k] for k in ("mpjpe", "mpkpe", "l1", "usage")}, indent=None))
    print(f"wrote {args.out}")
    return 0


# --------------------------------------------------------------------------------------- eval


def _eval(args) -> int:
    from jaxschur.core.io import atomic_write_text
    from jaxschur.core.run import open_run
    from jaxschur.tokenizer.data import FrameSet
    from jaxschur.tokenizer.run import Tokenizer, evaluate_split

    tok = Tokenizer.load(args.run, args.step)
    _, _, meta = open_run(args.run, args.step, "a tokenizer run")
    store = args.data or meta.get("data", {}).get("store")
    if not store:
        print("error: the run names no store; pass --data", file=sys.stderr)
        return 2
    fs = FrameSet.from_store(store, args.split, layout=tok.layout, normalizer=tok.normalizer)
    window = int(meta["train"].get("window", 64))
    m = evaluate_split(tok.cfg, tok.params, tok.qstate, fs, window)
    m.update(step=tok.step, split=args.split, checkpoint=tok.path)
    text = json.dumps(m, indent=2)
    print(text)
    if args.out:
        atomic_write_text(args.out, text)
    return 0


# --------------------------------------------------------------------------------------- encode / decode


def save_tokens(path, ids, token_lists, splits, codebook: int, stride: int, run: str, stream: str = "robot") -> None:
    from jaxschur.core.io import atomic_write

    lengths = [len(t) for t in token_lists]
    arrays = dict(
        ids=np.array(ids, dtype=str),
        offsets=np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
        tokens=(np.concatenate(token_lists) if token_lists else np.zeros(0)).astype(np.int32),
        splits=np.array(splits, dtype=str),
        codebook=np.int64(codebook),
        stride=np.int64(stride),
        run=np.array(str(run)),
        stream=np.array(str(stream)),
    )

    def write(tmp):
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)

    atomic_write(path, write)


def load_tokens(path) -> dict:
    """Token file -> {"ids", "splits", "codebook", "stride", "run", "clips": {id: (S,) int32}}."""
    from jaxschur.core.io import read_npz

    d = read_npz(path, "token file", "write it again with `tokenizer encode`")
    missing = {"ids", "offsets", "tokens", "splits", "codebook", "stride", "run"} - set(d)
    if missing:
        raise ValueError(f"{path}: not a token file (missing {sorted(missing)})")
    off, n = d["offsets"].reshape(-1), d["ids"].size
    if (
        not np.issubdtype(off.dtype, np.integer)
        or off.shape != (n + 1,)
        or np.any(np.diff(off) < 0)
        or off[-1] > d["tokens"].size
    ):
        raise ValueError(
            f"{path}: offsets {off.shape} do not index {n} clips into {d['tokens'].size} tokens; "
            "write it again with `tokenizer encode`"
        )
    ids = [str(i) for i in d["ids"].reshape(-1)]
    try:
        return {
            "ids": ids,
            "splits": [str(s) for s in d["splits"].reshape(-1)],
            "codebook": int(d["codebook"]),
            "stride": int(d["stride"]),
            "run": str(d["run"]),
            "stream": str(d["stream"]) if "stream" in d else "robot",
            "clips": {i: d["tokens"][off[c] : off[c + 1]] for c, i in enumerate(ids)},
        }
    except (TypeError, ValueError) as e:  # codebook / stride not one integer
        raise ValueError(
            f"{path}: codebook and stride must be single integers ({e}); write it again with `tokenizer encode`"
        ) from e


def _encode(args) -> int:
    from jaxschur.robot.motion import load_motion
    from jaxschur.tokenizer.run import Tokenizer

    tok = Tokenizer.load(args.run)
    src = Path(args.input)
    ids, toks, splits = [], [], []
    if src.is_dir():
        from jaxschur.dataset.store import DatasetStore

        with DatasetStore.open(src) as store:
            records = store.clips(split=args.split, stream="robot")
            if not records:
                print(
                    f"error: {src} has no retargeted clips{' in split ' + args.split if args.split else ''}",
                    file=sys.stderr,
                )
                return 2
            failed = 0
            for r in records:
                try:
                    toks.append(tok.encode_motion(store.load_robot(r.id)))
                except Exception as e:  # noqa: BLE001 -- report, skip, go on
                    failed += 1
                    print(f"skipped {r.id}: {e}", file=sys.stderr)
                    continue
                ids.append(r.id)
                splits.append(r.split)
        if failed:
            print(f"{failed} clips could not be encoded", file=sys.stderr)
    else:
        toks.append(tok.encode_motion(load_motion(src)))
        ids.append(src.stem)
        splits.append("")
    save_tokens(args.out, ids, toks, splits, tok.num_codes, tok.stride, str(Path(args.run).resolve()))
    n = sum(len(t) for t in toks)
    print(f"wrote {args.out}: {len(ids)} clips, {n} tokens (codebook {tok.num_codes}, {tok.stride} frames a token)")
    return 0


def _decode(args) -> int:
    from jaxschur.robot.motion import save_motion
    from jaxschur.tokenizer.run import Tokenizer

    tok = Tokenizer.load(args.run)
    if args.indices:
        idx = np.array([int(v) for v in args.indices.split(",") if v.strip()], np.int32)
    elif args.tokens:
        tf = load_tokens(args.tokens)
        clip = args.clip or (tf["ids"][0] if tf["ids"] else None)
        if clip not in tf["clips"]:
            print(f"error: clip {clip!r} is not in {args.tokens}", file=sys.stderr)
            return 2
        if tf["codebook"] != tok.num_codes:
            print(
                f"error: {args.tokens} holds tokens of a {tf['codebook']}-code tokenizer, this one has {tok.num_codes}",
                file=sys.stderr,
            )
            return 2
        idx = tf["clips"][clip]
    else:
        print("error: give a token file or --indices", file=sys.stderr)
        return 2
    motion = tok.decode_motion(idx, fps=args.fps)
    save_motion(args.out, motion)
    print(f"wrote {args.out}: {len(idx)} tokens -> {motion.num_frames} frames at {motion.fps:g} fps")
    if args.video:
        from jaxschur.render import render_motion

        used = render_motion(motion, args.video)
        print(f"wrote {args.video} ({used} renderer)")
    return 0


def main(argv=None) -> int:  # for `python -m jaxschur.tokenizer.cli`
    parser = argparse.ArgumentParser(prog="jaxschur")
    add_parser(parser.add_subparsers(dest="cmd", required=True))
    return run(parser.parse_args(argv))
