"""Table II: text-to-motion on our data, against the human route, 20% data and MDM, in one command.

Command:   python -m experiments.ablations --data DIR [--preset tiny|small] [--only ours human_route ...]
           [--evaluator assets/evaluator] [--out runs/ablations] [--time-budget 540]
Runtime:   tiny: ~10-15 minutes on the 2-core CPU (two "mu" tokenizers, three "mu" generators, one "mu"
           MDM, the retargeting of the human route's motions, scoring); small: sized for one H100.
Expected:  the paper's ordering: ours best (FID, R@1-3), then the human route (its retargeting
           loses what the robot cannot do), 20% data, MDM.
Writes:    results/generation_eval.json (rows real, ours, human_route, data_20, mdm; keys in
           ../shared/RESULTS.md) and results/generation_eval.md, through jaxschur.evaluate.report.

The settings (paper Sec. V-C):
  ours         an FSQ tokenizer on the 137-d robot frames and a generator on its tokens, all train clips;
  human_route  the same tokenizer and generator trained on the same clips' canonical human joints
               (66-d); generated human motion is retargeted by #5's IK before the robot evaluator reads it;
  data_20      ours, tokenizer and generator both on the store's nested 20% train subset;
  mdm          the MDM baseline (jaxschur.baselines.mdm), a diffusion model over the 137-d frames;
  real         the test split's own motion (the reference row).
Every model is a resumable run directory under --out keyed by a hash of its config and the store, so
a finished one is never retrained and a killed command goes on where it stopped; a setting's row is
recorded as soon as it is scored (rows of other settings in the same device + preset's run stay).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import logging
import time
from pathlib import Path

from jaxschur.core.config import get_preset, to_dict

PRESETS = {
    "tiny": {
        "tokenizer": {"preset": "mu", "steps": 200, "batch": 16, "window": 32, "lr": 1e-3, "codebook": 256},
        "generator": {"size": "mu", "steps": 300, "batch": 16, "lr": 1e-3},
        "mdm": {"preset": "mu", "steps": 1500, "batch": 16, "guidance": 2.5},
        "fraction": 0.2,
        "seconds": 4.0,
        "repeats": 5,
    },
    "small": {
        "tokenizer": {"preset": "small", "steps": 3000, "batch": 256, "window": 64, "lr": 2e-4, "codebook": 15360},
        "generator": {"size": "44M", "steps": 5000, "batch": 128, "lr": 2e-4},
        "mdm": {"preset": "small", "steps": 20000, "batch": 64, "guidance": 2.5},
        "fraction": 0.2,
        "seconds": 10.0,
        "repeats": 20,
    },
}
SETTINGS = ("ours", "human_route", "data_20", "mdm")
# setting -> (tokenizer frame layout, train fraction or None, stream the generator learns from);
# "curated" is Table III's "ours" (experiments.tracker_table): ours, trained on the curated stream
VIEWS = {
    "ours": ("full", None, "robot"),
    "human_route": ("human", None, "robot"),
    "data_20": ("full", "fraction", "robot"),
    "curated": ("full", None, "curated"),
}


def _key(config: dict) -> str:
    return hashlib.sha1(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()[:10]


def _stream_state(store: str, stream: str) -> dict | None:
    """The store manifest's entry for `stream` (its shards and running sums): changes whenever the
    stream is written again."""
    from jaxschur.dataset.store import DatasetStore

    return DatasetStore.open(store).manifest["streams"].get(stream)


def _fraction(spec: dict, setting: str) -> float | None:
    return spec["fraction"] if VIEWS[setting][1] == "fraction" else None


# ------------------------------------------------------------------------------------------ models


def tokenizer_config(spec: dict, layout: str):
    from jaxschur.tokenizer.conv import PRESETS as TOK
    from jaxschur.tokenizer.fsq import fsq_levels_for
    from jaxschur.tokenizer.layouts import as_layout
    from jaxschur.tokenizer.run import resolve_precision
    from jaxschur.tokenizer.train import TrainConfig

    t = spec["tokenizer"]
    model = dataclasses.replace(
        get_preset(TOK, t["preset"]),
        quantizer="fsq",
        in_dim=as_layout(layout).dim,
        codebook_size=t["codebook"],
        levels=fsq_levels_for(t["codebook"]),
        compute_dtype=resolve_precision("auto"),
    )
    cfg = TrainConfig(
        model=model,
        steps=t["steps"],
        batch=t["batch"],
        window=t["window"],
        eval_every=max(t["steps"] // 2, 1),
        ckpt_every=max(t["steps"] // 4, 1),
    )
    return dataclasses.replace(cfg, optim=dataclasses.replace(cfg.optim, lr=t["lr"], total_steps=t["steps"]))


def _data_ident(store: str, stream: str) -> dict:
    """What a run trained on `stream` of `store` depends on: the store's path and the stream's state,
    so re-retargeting, re-curating or extending the store makes a new run rather than reusing one."""
    return {"store": str(Path(store).resolve()), "stream_state": _stream_state(store, stream)}


def tokenizer_run_dir(spec: dict, setting: str, store: str, out_root: Path) -> Path:
    layout, fraction = VIEWS[setting][0], _fraction(spec, setting)
    cfg = tokenizer_config(spec, layout)
    data = _data_ident(store, "human" if layout == "human" else "robot")
    return out_root / f"tok-{layout}-{fraction or 1}-{_key({'cfg': to_dict(cfg), **data, 'fraction': fraction})}"


def train_tokenizer(spec: dict, setting: str, store: str, out_root: Path) -> Path:
    from jaxschur.tokenizer.human import train_human_run
    from jaxschur.tokenizer.run import METRICS_FILE
    from jaxschur.tokenizer.train import framesets_from_store, train_run

    layout, fraction = VIEWS[setting][0], _fraction(spec, setting)
    cfg = tokenizer_config(spec, layout)
    run = tokenizer_run_dir(spec, setting, store, out_root)
    if (run / METRICS_FILE).exists():
        return run
    data = {"store": str(Path(store).resolve()), "fraction": fraction}
    if layout == "human":
        train_human_run(cfg, store, run, fraction, data=data, final_windows=256)
    else:
        train, test = framesets_from_store(store, layout, fraction)
        train_run(cfg, train, run, test, data=data)
    return run


def train_generator(spec: dict, setting: str, store: str, out_root: Path) -> Path:
    from jaxschur.generate import train as G
    from jaxschur.generate.pipeline import train_from_store
    from jaxschur.generate.transformer import PRESETS as GEN
    from jaxschur.tokenizer.run import Tokenizer, resolve_precision

    tok_run = train_tokenizer(spec, setting, store, out_root)
    g = spec["generator"]
    fraction = _fraction(spec, setting)
    model = dataclasses.replace(
        get_preset(GEN, g["size"]),
        codebook_size=Tokenizer.load(tok_run).num_codes,
        compute_dtype=resolve_precision("auto"),
    )
    steps = int(g["steps"])
    optim = dataclasses.replace(
        G.TrainConfig().optim, lr=float(g["lr"]), total_steps=steps, warmup_steps=min(1000, max(steps // 10, 1))
    )
    tcfg = G.TrainConfig(
        steps=steps,
        batch=int(g["batch"]),
        log_every=max(steps // 10, 1),
        eval_every=max(steps // 2, 1),
        ckpt_every=max(steps // 4, 1),
        optim=optim,
        model=model,
    )
    stream = VIEWS[setting][2]
    # the tokenizer run's name carries its data; the generator's own stream (curated: rewritten whole
    # by each `curate`) is keyed by its state
    ident = {
        "cfg": to_dict(tcfg),
        "tokenizer": str(tok_run),
        "fraction": fraction,
        "stream": stream,
        "stream_state": _stream_state(store, stream),
    }
    key = _key(ident)
    run = out_root / f"gen-{setting}-{key}"
    done = run / "metrics.json"
    if not done.exists():
        from jaxschur.core.io import atomic_write_text

        metrics = train_from_store(tcfg, store, str(tok_run), run, fraction=fraction, stream=stream)
        atomic_write_text(done, json.dumps({k: float(v) for k, v in metrics.items()}, indent=2))
    return run


def mdm_config(spec: dict):
    from jaxschur.baselines import mdm

    m = spec["mdm"]
    return mdm.train_config(m["preset"], steps=int(m["steps"]), batch=int(m["batch"]))


def mdm_run_dir(spec: dict, store: str, out_root: Path) -> Path:
    return out_root / f"mdm-{_key({'cfg': to_dict(mdm_config(spec)), **_data_ident(store, 'robot')})}"


def train_mdm(spec: dict, store: str, out_root: Path) -> Path:
    from jaxschur.baselines import mdm

    run = mdm_run_dir(spec, store, out_root)
    mdm.train_from_store(store, mdm_config(spec), run)
    return run


def load_model(spec: dict, setting: str, store: str, out_root: Path):
    """The trained model of a setting (trained now where missing): a TextToMotion or an MDM."""
    if setting == "mdm":
        from jaxschur.baselines.mdm import MDM

        return MDM.load(train_mdm(spec, store, out_root))
    from jaxschur.generate.pipeline import TextToMotion

    return TextToMotion.load(train_generator(spec, setting, store, out_root))


# ------------------------------------------------------------------------------------------ scoring


def score_setting(model, ev, store, spec: dict, setting: str, seed: int = 0) -> dict:
    """FID / R-precision / matching / diversity of a model's motions for the test captions. The token
    generators sample without guidance (scale 1, as every row so far); MDM at its published scale."""
    from jaxschur.evaluate.cli import generated_set
    from jaxschur.evaluate.metrics import evaluate_motions

    scale = float(spec["mdm"]["guidance"]) if setting == "mdm" else 1.0
    texts, motions, _, real = generated_set(  # a fresh generated set for each repetition (Guo et al.)
        model, ev, store, "test", seconds=float(spec["seconds"]), seed=seed, cfg_scale=scale, sets=int(spec["repeats"])
    )
    return evaluate_motions(ev, texts, motions, real=real, repeats=int(spec["repeats"]), seed=seed)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, help="dataset store (retargeted, with human clips)")
    p.add_argument("--preset", default="tiny", choices=sorted(PRESETS))
    p.add_argument("--only", nargs="+", choices=SETTINGS, default=list(SETTINGS))
    p.add_argument("--out", default="runs/ablations", help="run directories, one per model")
    p.add_argument("--evaluator", default=None, help="evaluator run (default: assets/evaluator)")
    p.add_argument("--results-dir", default=None, help="default: results/ in the repo")
    p.add_argument("--time-budget", type=float, default=None, help="seconds; start no new setting after this")
    p.add_argument("--force", action="store_true", help="score with an evaluator trained on another dataset version")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")

    from jaxschur.dataset.store import DatasetStore
    from jaxschur.evaluate import report
    from jaxschur.evaluate.cli import DEFAULT_EVALUATOR
    from jaxschur.evaluate.evaluator import Evaluator
    from jaxschur.evaluate.metrics import score_real

    spec, out_root, t0 = PRESETS[args.preset], Path(args.out), time.perf_counter()
    ev = Evaluator.load(args.evaluator or DEFAULT_EVALUATOR)
    preset = f"table2-{args.preset}-{Path(args.data).name}"
    with DatasetStore.open(args.data) as store:
        warning = ev.check_dataset(store, force=args.force)
        if warning:
            print(warning, flush=True)
        rows = [report.make_row("real", score_real(ev, store, "test", repeats=int(spec["repeats"])))]
        _, md, merged = report.record(rows, preset=preset, evaluator=ev, results_dir=args.results_dir)
        pending = []
        for setting in args.only:
            if args.time_budget is not None and time.perf_counter() - t0 > args.time_budget:
                pending.append(setting)
                continue
            model = load_model(spec, setting, args.data, out_root)
            row = report.make_row(setting, score_setting(model, ev, store, spec, setting))
            _, md, merged = report.record([row], preset=preset, evaluator=ev, results_dir=args.results_dir)
            print(f"{setting}: R@1 {row['r1']:.3f}  FID {row['fid']:.3f}", flush=True)
    print(report.markdown_table(merged))
    print(f"-> {md}" + (f" (pending, rerun to continue: {', '.join(pending)})" if pending else ""))


if __name__ == "__main__":
    main()
