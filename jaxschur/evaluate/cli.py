"""`python -m jaxschur evaluate [score|train] ...`: generation metrics, and training the evaluator.

  evaluate [score]  --evaluator RUN --data STORE --split test [--motions DIR_OR_NPZ --setting ours]
                    [--real-only] [--force] [--out-md FILE]: the reference row (ground truth of the
                    split) and, with --motions, one row of generated motion; prints the table and
                    writes markdown + results/generation_eval.json
  evaluate train    --data STORE --out RUN [--size mu|small|base] [--steps N] ...: train an evaluator
                    (resumes from RUN's latest checkpoint), then score the test split's ground truth
                    into RUN/metrics.json

Generated motions: robot motion files (jaxschur.robot.motion.save_motion) whose `text` holds the
caption: one file, or a folder of them; the folder's `mm/` subfolder, if any, holds several samples
per caption for multimodality (Guo et al.: 30 samples for each of 100 captions).
`--generator RUN` generates one motion per split clip from its first caption, a fresh generated set for
each of the --repeats repetitions (Guo et al.; and, with --mm-texts N, --mm-samples samples for N
captions) with a generator run, then scores them as the "ours" row.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

DEFAULT_EVALUATOR = Path(__file__).resolve().parents[2] / "assets" / "evaluator"


def add_parser(sub) -> None:
    p = sub.add_parser(
        "evaluate",
        help="FID, R-precision, diversity with the trained evaluator; `evaluate train` trains one",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "action",
        nargs="?",
        choices=("score", "train"),
        default="score",
        help="score (default): the metrics table; train: train an evaluator on --data",
    )
    g = p.add_argument_group("score")
    g.add_argument(
        "--evaluator", default=None, help=f"evaluator run directory or checkpoint (default {DEFAULT_EVALUATOR})"
    )
    g.add_argument("--data", default=None, help="dataset store (score: default the one the evaluator was trained on)")
    g.add_argument("--split", default="test", choices=("train", "test", "val"))
    g.add_argument(
        "--motions", default=None, help="generated robot motion .npz (caption in `text`), or a folder of them"
    )
    g.add_argument("--setting", default="ours", help="row name of --motions: ours | human_route | data_20 | mdm")
    g.add_argument(
        "--generator",
        default=None,
        help="generator run: generate one motion per split clip from its first caption, a fresh set for each"
        " repetition (--repeats), then score",
    )
    g.add_argument(
        "--max-captions",
        type=int,
        default=None,
        help="--generator: the split's first N clips, for the generated row and the real row (default all)",
    )
    g.add_argument("--gen-batch", type=int, default=64, help="--generator: captions sampled per call")
    g.add_argument("--seconds", type=float, default=10.0, help="--generator: length cap of a generated motion")
    g.add_argument("--cfg-scale", type=float, default=1.0, help="--generator: classifier-free guidance scale")
    g.add_argument(
        "--mm-texts", type=int, default=0, help="--generator: captions for multimodality (the protocol's 100)"
    )
    g.add_argument("--mm-samples", type=int, default=30, help="--generator: samples per multimodality caption")
    g.add_argument("--real-only", action="store_true", help="score only the ground truth (the reference row)")
    g.add_argument("--force", action="store_true", help="score a store of another dataset version than the evaluator's")
    g.add_argument("--out-md", default=None, help="markdown table (default: RESULTS_DIR/generation_eval.md)")
    g.add_argument("--results-dir", default=None, help="where generation_eval.json goes (default: the repo's results/)")
    g.add_argument("--preset", default=None, help="dataset preset name for results (default: the evaluator's)")
    g.add_argument("--repeats", type=int, default=20)
    g.add_argument("--seed", type=int, default=0)
    t = p.add_argument_group("train")
    t.add_argument("--out", default=None, help="train: run directory")
    t.add_argument("--size", default="base", help="train: model size mu | small | base (default base)")
    t.add_argument("--steps", type=int, default=None)
    t.add_argument("--batch", type=int, default=None)
    t.add_argument("--lr", type=float, default=None)
    t.add_argument("--max-len", type=int, default=None, help="motion frames the evaluator sees (default 196)")
    t.add_argument("--layout", choices=("full", "naive"), default=None)
    t.add_argument("--eval-every", type=int, default=None)
    t.add_argument("--ckpt-every", type=int, default=None)
    t.add_argument(
        "--set", nargs="*", default=[], metavar="KEY=VALUE", help="any TrainConfig field, e.g. model.width=128"
    )
    t.add_argument("--no-resume", action="store_true", help="start over even if --out has checkpoints")
    t.add_argument(
        "--stream-data",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="train: read frames from memory-mapped shards on disk (default: when a split exceeds a quarter of RAM)",
    )


def run(args) -> int:
    from jaxschur.dataset.store import StoreError
    from jaxschur.robot.motion import MotionFileError

    try:
        return _train(args) if args.action == "train" else _score(args)
    except (ValueError, FileNotFoundError, StoreError, MotionFileError, NotImplementedError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1


def main(argv: list[str] | None = None) -> int:
    """Standalone entry (`python -m jaxschur.evaluate ...`) until the verb is registered in jaxschur.cli."""
    parser = argparse.ArgumentParser(prog="python -m jaxschur")
    add_parser(parser.add_subparsers(dest="verb", required=True))
    return run(parser.parse_args(["evaluate", *(sys.argv[1:] if argv is None else argv)]))


# ------------------------------------------------------------------------------------------ score


def load_generated(path) -> tuple[list[str], list, dict[str, list]]:
    """(captions, motions, {caption: [samples]}) from a motion .npz or a folder of them (+ its mm/)."""
    from jaxschur.robot.motion import load_motion

    path = Path(path)
    if path.is_file():
        files, mm_files = [path], []
    elif path.is_dir():
        files, mm_files = sorted(path.glob("*.npz")), sorted((path / "mm").glob("*.npz"))
    else:
        raise FileNotFoundError(f"{path}: no such file or folder")
    if not files:
        raise FileNotFoundError(f"{path}: no motion .npz files")

    def read(f):
        with np.load(f, allow_pickle=False) as z:
            human = "joints" in z.files  # a human clip (skeleton.save_clip): the human route
        if human:
            from jaxschur.human.skeleton import load_clip

            c = load_clip(f)
            if not c.captions:
                raise ValueError(
                    f"{f}: no caption in the clip's `captions`; the metrics pair each motion with its text"
                )
            return c.captions[0], c
        m = load_motion(f)
        if not m.text:
            raise ValueError(f"{f}: no caption in the motion's `text`; the metrics pair each motion with its text")
        return m.text[0], m

    texts, motions = zip(*(read(f) for f in files))
    mm: dict[str, list] = {}
    for f in mm_files:
        cap, m = read(f)
        mm.setdefault(cap, []).append(m)
    return list(texts), list(motions), mm


def generated_set(
    t2m,
    ev,
    store,
    split: str = "test",
    *,
    seconds: float = 10.0,
    cfg_scale: float = 1.0,
    seed: int = 0,
    mm_texts: int = 0,
    mm_samples: int = 30,
    sets: int = 1,
    max_captions: int | None = None,
    batch: int = 64,
):
    """Motions of a generator (`generate.pipeline.TextToMotion`, or a frame-space model such as
    `baselines.mdm.MDM`) for the split's captions: (texts, motion_sets, {caption: samples}, real frames).

    motion_sets: `sets` generated sets (Guo et al. draw a fresh one for each of the 20 repetitions),
    each one motion per entry of `texts` (a clip's first caption; the first `max_captions` clips),
    decoded by the generator's tokenizer (frames straight from the decoder: the evaluator reads frames,
    so no IK pass is needed). A human-route generator gives HumanClips, which the scoring retargets
    (`evaluate.data.human_route_frames`). A caption whose sample ends at once (END first) is drawn
    again with other seeds, and left out of every set if it still gives nothing."""
    from jaxschur.evaluate.metrics import real_set

    if sets < 1:
        raise ValueError(f"sets must be >= 1, got {sets}")
    captions, real, _ = real_set(store, split, ev.layout, ev.cfg.max_len)
    prompts = [c[0] for c in captions][:max_captions]
    if hasattr(t2m, "frames"):  # a frame-space model (the MDM baseline): no tokens, no END
        return _frame_model_set(t2m, ev, prompts, real, seconds, cfg_scale, seed, mm_texts, mm_samples, sets)
    human = t2m.tokenizer.layout.name == "human"  # the human route: HumanClips, retargeted by as_frames
    if not human and t2m.tokenizer.layout.name != ev.layout.name:
        raise ValueError(
            f"the generator's tokenizer writes {t2m.tokenizer.layout.name} frames, the evaluator reads {ev.layout.name}"
        )

    def decode(toks, texts):
        if human:
            return [t2m.motion(t, (text,), retarget=False) for t, text in zip(toks, texts)]
        return t2m.tokenizer.decode_many(toks, batch=batch)

    opts = dict(seconds=seconds, cfg_scale=cfg_scale, batch=batch)

    def draw(set_seed):
        toks, redrawn = t2m.tokens(prompts, seed=set_seed, **opts), 0
        for attempt in range(1, 4):
            miss = [i for i, t in enumerate(toks) if len(t) == 0]
            if not miss:
                break
            redrawn += len(miss)
            again = t2m.tokens([prompts[i] for i in miss], seed=set_seed + 100_003 * attempt, **opts)
            for i, t in zip(miss, again):
                toks[i] = t
        return toks, redrawn

    t0, drawn = time.perf_counter(), []
    for r in range(sets):  # a CPU takes minutes a set: say how far it is
        toks, redrawn = draw(seed + 1009 * r)
        drawn.append(toks)
        print(
            f"generated set {r + 1}/{sets} ({len(prompts)} captions, {redrawn} redrawn,"
            f" {time.perf_counter() - t0:.0f} s)",
            file=sys.stderr,
            flush=True,
        )
    keep = [i for i in range(len(prompts)) if all(len(d[i]) for d in drawn)]
    if len(keep) < len(prompts):
        print(
            f"{len(prompts) - len(keep)} of {len(prompts)} captions gave no motion tokens (END first) in 4 draws;"
            " scored without them",
            file=sys.stderr,
        )
    texts = [prompts[i] for i in keep]
    motion_sets = [decode([d[i] for i in keep], texts) for d in drawn]
    mm = {}
    for i, prompt in enumerate(prompts[:mm_texts]):
        toks = [t for t in t2m.tokens([prompt] * mm_samples, seed=10_000 * (i + 1) + seed, **opts) if len(t)]
        mm[prompt] = decode(toks, [prompt] * len(toks)) if toks else []
    mm = {k: v for k, v in mm.items() if len(v) >= 2}
    return texts, motion_sets, mm, real


def _frame_model_set(model, ev, prompts, real, seconds, cfg_scale, seed, mm_texts, mm_samples, sets):
    """generated_set for a model that samples frames of a given length (MDM): each caption gets its
    clip's ground-truth length, capped at `seconds` (MDM's protocol; token models stop at END)."""
    if model.layout.name != ev.layout.name:
        raise ValueError(f"the model writes {model.layout.name} frames, the evaluator reads {ev.layout.name}")
    secs = [min(len(r) / model.fps, seconds) for r in real[: len(prompts)]]
    motion_sets = [model.frames(prompts, seconds=secs, seed=seed + 1009 * r, cfg_scale=cfg_scale) for r in range(sets)]
    mm = {}
    for i, (prompt, s) in enumerate(zip(prompts[:mm_texts], secs)):
        mm[prompt] = model.frames([prompt] * mm_samples, seconds=s, seed=10_000 * (i + 1) + seed, cfg_scale=cfg_scale)
    return prompts, motion_sets, mm, real


def _score(args) -> int:
    from jaxschur.dataset.store import DatasetStore
    from jaxschur.evaluate import report
    from jaxschur.evaluate.evaluator import Evaluator
    from jaxschur.evaluate.metrics import evaluate_motions, real_set, score_real

    if args.real_only and (args.motions or args.generator):
        raise ValueError("--real-only excludes --motions and --generator")
    if args.motions and args.generator:
        raise ValueError("give --motions or --generator, not both")
    ev = Evaluator.load(args.evaluator or DEFAULT_EVALUATOR)
    data = args.data or ev.meta["dataset"]["store"]
    kw = {"repeats": args.repeats, "seed": args.seed}
    with DatasetStore.open(data) as store:
        warning = ev.check_dataset(store, force=args.force)
        if warning:
            print(warning, file=sys.stderr)
        rows = [
            report.make_row(
                "real", score_real(ev, store, args.split, max_clips=args.max_captions if args.generator else None, **kw)
            )
        ]
        if args.motions:
            texts, motions, mm = load_generated(args.motions)
            _, real, _ = real_set(store, args.split, ev.layout, ev.cfg.max_len)
            metrics = evaluate_motions(ev, texts, motions, real=real, mm_motions=mm or None, **kw)
            rows.append(report.make_row(args.setting, metrics))
        elif args.generator:
            from jaxschur.generate.pipeline import TextToMotion

            texts, motions, mm, real = generated_set(
                TextToMotion.load(args.generator),
                ev,
                store,
                args.split,
                seconds=args.seconds,
                cfg_scale=args.cfg_scale,
                seed=args.seed,
                mm_texts=args.mm_texts,
                mm_samples=args.mm_samples,
                sets=args.repeats,
                max_captions=args.max_captions,
                batch=args.gen_batch,
            )
            metrics = evaluate_motions(ev, texts, motions, real=real, mm_motions=mm or None, **kw)
            rows.append(report.make_row(args.setting, metrics))
    preset = args.preset or ev.meta["dataset"].get("preset", "default")
    json_path, md_path, merged = report.record(
        rows, preset=preset, evaluator=ev, results_dir=args.results_dir, out_md=args.out_md
    )
    print(report.markdown_table(merged))
    print(f"wrote {json_path} and {md_path}")
    return 0


# ------------------------------------------------------------------------------------------ train


def train_config_from_args(args):
    from jaxschur.core.config import apply_overrides, get_preset
    from jaxschur.evaluate.evaluator import VARIANTS
    from jaxschur.evaluate.train import TrainConfig
    from jaxschur.robot.representation import LAYOUTS

    model = get_preset(VARIANTS, args.size)
    layout = args.layout or "full"
    model = dataclasses.replace(
        model, motion_dim=LAYOUTS[layout].dim, **({"max_len": args.max_len} if args.max_len else {})
    )
    cfg = TrainConfig(model=model, layout=layout)
    top = {
        k: v
        for k, v in dict(
            steps=args.steps, batch=args.batch, seed=args.seed, eval_every=args.eval_every, ckpt_every=args.ckpt_every
        ).items()
        if v is not None
    }
    cfg = dataclasses.replace(cfg, **top)
    if args.lr:
        cfg = dataclasses.replace(cfg, optim=dataclasses.replace(cfg.optim, lr=args.lr))
    return apply_overrides(cfg, args.set)


def _train(args) -> int:
    import logging

    from jaxschur.core.io import atomic_write_text
    from jaxschur.dataset.store import DatasetStore
    from jaxschur.evaluate import train as T
    from jaxschur.evaluate.metrics import score_real
    from jaxschur.text.encoder import load_text_encoder

    if not args.data or not args.out:
        raise ValueError("evaluate train needs --data STORE and --out DIR")
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    cfg = train_config_from_args(args)
    enc = load_text_encoder(cfg.text)
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, text_dim=enc.dim))
    print(
        f"evaluator: size {args.size}, latent {cfg.model.latent}, {cfg.steps} steps of batch {cfg.batch}, "
        f"max_len {cfg.model.max_len} frames, text encoder {enc.name}"
    )
    ev = T.train(
        cfg,
        args.data,
        args.out,
        resume=not args.no_resume,
        text_encoder=enc,
        preset=args.preset,
        stream=args.stream_data,
    )
    with DatasetStore.open(args.data) as store:
        if not any(r.captions for r in store.clips(split="test", stream="robot")):
            print(f"wrote {args.out} (no captioned robot clip in the test split to score)")
            return 0
        m = score_real(ev, store, "test", repeats=args.repeats, seed=args.seed)
    m.update(step=ev.step, dataset_version=ev.dataset_version, split="test")
    atomic_write_text(Path(args.out) / T.METRICS_FILE, json.dumps(m, indent=2))
    print(json.dumps({k: m[k] for k in ("r1", "r2", "r3", "matching", "diversity", "r_batch")}))
    print(f"wrote {args.out}")
    return 0
