"""Train the text-motion evaluator of the generation metrics (issue #9) and score the reference row.

Command:   python -m experiments.train_evaluator --data STORE [--out runs/evaluator] [--size base]
           [--steps 20000] [--batch 256] [--export assets/evaluator] [--set KEY=VALUE ...]
Runtime:   not measured yet. Estimated from FLOPs: the "base" size (TMR's 6 + 6 layers, width 256,
           196 frames, batch 256) is ~1.6 TFLOP per step (forward + backward), so roughly 5-15 min
           for the default 20k steps on one H100, and far too slow for 2 CPU cores (tens of seconds
           per step); `--size mu --steps 160` takes ~15 s on CPU (tests/test_evaluator.py's toy store).
Expected:  the ground-truth test row's R@1 well above chance (1/32). HumanML3D's published evaluator
           reaches R@1 0.51 / R@3 0.80 on real motion; ours depends on how varied the captions are
           (the synthesiser's are templated, so near-duplicate captions are masked as negatives).
Writes:    the run directory (jaxschur/evaluate/train.py documents it), with --export a copy of the
           final checkpoint without optimiser state (the folder to commit, with its dataset version),
           and the "real" row of results/generation_eval.json (+ results/generation_eval.md).

Everything is library code: `jaxschur.evaluate.train.train`, `metrics.score_real`, `report.record`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    from jaxschur.core.config import apply_overrides, get_preset
    from jaxschur.core.io import atomic_write_text
    from jaxschur.dataset.store import DatasetStore
    from jaxschur.evaluate import report
    from jaxschur.evaluate import train as T
    from jaxschur.evaluate.evaluator import VARIANTS, Evaluator
    from jaxschur.evaluate.metrics import score_real
    from jaxschur.text.encoder import load_text_encoder

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="dataset store with a robot stream (`data retarget`)")
    p.add_argument("--out", default="runs/evaluator")
    p.add_argument("--size", default="base", choices=sorted(VARIANTS))
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--batch", type=int, default=None)
    p.add_argument("--preset", default=None, help="dataset preset name for results (default: the store folder's name)")
    p.add_argument("--export", default=None, help="also copy the final checkpoint here (e.g. assets/evaluator)")
    p.add_argument("--results-dir", default=None, help="where generation_eval.json goes (default: the repo's results/)")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")

    cfg = T.TrainConfig(model=get_preset(VARIANTS, args.size))
    cfg = dataclasses.replace(
        cfg, **{k: v for k, v in dict(steps=args.steps, batch=args.batch).items() if v is not None}
    )
    cfg = apply_overrides(cfg, args.set)
    enc = load_text_encoder(cfg.text)
    ev = T.train(cfg, args.data, args.out, text_encoder=enc, preset=args.preset)
    with DatasetStore.open(args.data) as store:
        real = score_real(ev, store, "test")
    atomic_write_text(Path(args.out) / T.METRICS_FILE, json.dumps({**real, "step": ev.step, "split": "test"}, indent=2))
    if args.export:
        T.export_run(args.out, args.export)
        ev = Evaluator.load(args.export, text_encoder=enc)
    path, md, rows = report.record(
        [report.make_row("real", real)], preset=ev.meta["dataset"]["preset"], evaluator=ev, results_dir=args.results_dir
    )
    print(report.markdown_table(rows))
    print(f"wrote {args.out}, {path}, {md}" + (f", {args.export}" if args.export else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
