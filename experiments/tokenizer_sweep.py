"""Paper Table I for the tokenizer (the ablations), and the tokenizer cells of Fig. 3's sweep.

Command:   python -m experiments.tokenizer_sweep --data STORE --out RUNS [--which ablation]
           [--preset small] [--steps 6000] [--batch 256] [--time-budget 540] [--set KEY=VALUE ...]
           python -m experiments.tokenizer_sweep --plot-only      (the PNG from the committed JSON)
           Fig. 3 (FSQ vs VQ over codebook sizes) is stage 1 of `python -m experiments.scale_sweep`,
           built from this module's `cells` and `run_cell`.
Runtime:   one cell (small preset, 6000 steps of 256 x 64 frames, scored on test and its codes counted on
           train) takes ~80 s on one H100 on a 50 h store; the human_motion cell's scoring (its test windows
           retargeted twice) adds minutes. `--time-budget` stops starting new cells after that many
           seconds, so a 10-minute GPU job does what fits and the next job goes on (finished cells are
           skipped, an interrupted one resumes from its checkpoint).
Expected:  the paper's shape: the full 137-d representation beats root + DoF, 20% of the data is worse
           than all of it, and training on human motion then retargeting is worse than ours.
Writes:    results/tokenizer_ablation.json (rows: setting, steps, ABLATION_KEYS' metrics, train frames;
           pending: cells the time budget left), and results/tokenizer_ablation.png.

The experiment is declared as data (`ABLATION`, and scale_sweep's stage-1 specs of name "sweep"):
`cells(spec)` turns a spec into named cells, `run_cell` trains and evaluates one (through
jaxschur.tokenizer.run, the code `tokenizer train` uses). Every cell of one spec sees the same data,
steps, batch and model size; only the quantizer, the codebook or the ablated setting changes.

Ablation "human_motion" trains the same network on human joints (jaxschur/tokenizer/human.py) and
scores it after retargeting both the original and the decoded test windows with #5's IK; its periodic
evaluation is the human-frame L1 only (retargeting every few steps would dominate the run).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import time
from pathlib import Path

from jaxschur import results
from jaxschur.core.config import apply_overrides, get_preset
from jaxschur.tokenizer.layouts import as_layout

ABLATION = {
    "name": "ablation",
    "preset": "small",
    "steps": 6000,
    "batch": 256,
    "window": 64,
    "lr": 2e-4,
    "quantizer": "fsq",
    "codebook": 65536,
    # setting -> (frame layout, data fraction); "human" trains on human joints, scored after retargeting
    "settings": {
        "ours": ("full", None),
        "data_20": ("full", 0.2),
        "naive_repr": ("naive", None),
        "human_motion": ("human", None),
    },
    "human_eval_windows": 512,  # test windows retargeted twice (original, decoded) for human_motion
}


# metrics of a results row (those a cell's metrics.json has): the test split's, then the train split's codes
ABLATION_KEYS = ("mpjpe", "mpkpe", "mpjpe_aligned", "l1")
SWEEP_KEYS = ABLATION_KEYS + (
    "usage",
    "usage_ceiling",
    "perplexity",
    "dead_codes",
    "train_usage",
    "train_usage_ceiling",
)


@dataclasses.dataclass(frozen=True)
class Cell:
    name: str
    train: object  # TrainConfig
    layout: str = "full"
    fraction: float | None = None
    row: dict = dataclasses.field(default_factory=dict)  # the fixed fields of its results row


def _train_config(spec: dict, quantizer: str, codebook: int, layout: str, overrides=()):
    from jaxschur.core.optim import OptimConfig
    from jaxschur.tokenizer.conv import PRESETS
    from jaxschur.tokenizer.fsq import fsq_levels_for
    from jaxschur.tokenizer.run import resolve_precision
    from jaxschur.tokenizer.train import TrainConfig

    model = get_preset(PRESETS, spec["preset"])
    model = dataclasses.replace(
        model,
        quantizer=quantizer,
        codebook_size=codebook,
        in_dim=as_layout(layout).dim,
        levels=fsq_levels_for(codebook) if quantizer == "fsq" else model.levels,
        compute_dtype=resolve_precision(spec.get("precision", "auto")),
    )
    steps = int(spec["steps"])
    cfg = TrainConfig(
        steps=steps,
        batch=int(spec["batch"]),
        window=int(spec["window"]),
        seed=int(spec.get("seed", 0)),
        log_every=max(steps // 20, 1),
        eval_every=max(steps // 4, 1),
        ckpt_every=max(steps // 6, 1),
        optim=OptimConfig(lr=float(spec["lr"]), total_steps=steps, warmup_steps=min(200, steps // 10)),
        model=model,
    )
    return apply_overrides(cfg, list(overrides))


def cells(spec: dict, overrides=()) -> list[Cell]:
    """The named cells of a sweep or ablation spec."""
    from jaxschur.tokenizer.conv import num_codes

    out = []
    if spec["name"] == "sweep":
        for q in spec["quantizers"]:
            for cb in spec["codebooks"]:
                cfg = _train_config(spec, q, cb, "full", overrides)
                out.append(
                    Cell(f"{q}_{cb}", cfg, row={"quantizer": q, "codebook": num_codes(cfg.model), "steps": cfg.steps})
                )
    elif spec["name"] == "ablation":
        for setting, (layout, fraction) in spec["settings"].items():
            cfg = _train_config(spec, spec["quantizer"], spec["codebook"], layout, overrides)
            extra = {"human_eval_windows": spec.get("human_eval_windows")} if layout == "human" else {}
            out.append(
                Cell(
                    f"ablation_{setting}", cfg, layout, fraction, row={"setting": setting, "steps": cfg.steps, **extra}
                )
            )
    else:
        raise ValueError(f"unknown spec {spec['name']!r}")
    return out


_FRAMESETS: dict = {}


def framesets(store: str, layout: str, fraction: float | None):
    """(train, test) for the store, cached per (layout, fraction) within one process.

    A data fraction uses the full train split's normaliser, so its L1 (on normalised frames) is
    measured in the same units as the other cells'."""
    from jaxschur.tokenizer.data import FrameSet
    from jaxschur.tokenizer.train import framesets_from_store

    key = (str(store), layout, fraction)
    if key not in _FRAMESETS:
        if fraction is None:
            _FRAMESETS[key] = framesets_from_store(store, layout, None)
        else:
            full_train, test = framesets(store, layout, None)
            _FRAMESETS[key] = (FrameSet.from_store(store, "train", fraction, layout, full_train.normalizer), test)
    return _FRAMESETS[key]


def run_cell(cell: Cell, store: str, out_root) -> dict:
    """Train + evaluate one cell (resumable); the final test metrics (from metrics.json when done)."""
    from jaxschur.tokenizer.run import METRICS_FILE
    from jaxschur.tokenizer.train import train_run

    out = Path(out_root) / cell.name
    done = out / METRICS_FILE
    if done.exists():
        return json.loads(done.read_text())
    data = {"store": str(Path(store).resolve()), "fraction": cell.fraction}
    if cell.layout == "human":
        return _run_human(cell, store, out, data)
    train, test = framesets(store, cell.layout, cell.fraction)
    if test is None:
        raise ValueError(f"{store}: no test split to evaluate on")
    return train_run(cell.train, train, out, test, data=data)


def _run_human(cell: Cell, store: str, out, data: dict) -> dict:
    from jaxschur.tokenizer.human import train_human_run

    return train_human_run(
        cell.train, store, out, cell.fraction, data=data, final_windows=cell.row.get("human_eval_windows")
    )


def row(cell: Cell, metrics: dict, keys) -> dict:
    fixed = {k: v for k, v in cell.row.items() if k != "human_eval_windows"}
    return {**fixed, **{k: metrics[k] for k in keys}, "train_frames": metrics.get("train_frames")}


# ------------------------------------------------------------------------------------------ plots


def plot_sweep(doc: dict, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run = doc["runs"][-1]
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.6))
    for ax, (key, label) in zip(
        axes, [("mpjpe", "MPJPE (m)"), ("mpkpe", "MPKPE (m)"), ("l1", "L1 (normalised)"), ("usage", "codebook usage")]
    ):
        for q, style in (("fsq", "o-"), ("vq", "s--")):
            rows = sorted((r for r in run["rows"] if r["quantizer"] == q), key=lambda r: r["codebook"])
            if rows:
                ax.plot([r["codebook"] for r in rows], [r[key] for r in rows], style, label=f"{q.upper()} test")
            if key == "usage" and rows and "train_usage" in rows[0]:
                ax.plot(
                    [r["codebook"] for r in rows],
                    [r["train_usage"] for r in rows],
                    style,
                    alpha=0.45,
                    label=f"{q.upper()} train",
                )
        if key == "usage" and any("usage_ceiling" in r for r in run["rows"]):
            pts = sorted({(r["codebook"], r["usage_ceiling"]) for r in run["rows"] if "usage_ceiling" in r})
            ax.plot(*zip(*pts), "k:", label="uniform-use ceiling (test)")
            ax.legend(fontsize=7)
        ax.set_xscale("log", base=2)
        ax.set_xlabel("codebook size (codes)")
        ax.set_title(label)
        ax.grid(alpha=0.3)
    axes[0].legend()
    fig.suptitle(
        f"tokenizer sweep, {run['device']}, {run['rows'][0]['steps'] if run['rows'] else '?'} steps ({run['preset']})"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_ablation(doc: dict, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run = doc["runs"][-1]
    rows = run["rows"]
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4))
    for ax, key in zip(axes, ("mpjpe", "mpkpe", "l1")):
        ax.bar([r["setting"] for r in rows], [r[key] for r in rows], color=["C0", "C1", "C2", "C3"][: len(rows)])
        ax.set_title(key.upper())
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle(f"tokenizer ablations at the largest codebook, {run['device']} ({run['preset']})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_all(results_dir: Path = results.RESULTS_DIR) -> None:
    f = results_dir / "tokenizer_ablation.json"
    if f.exists():
        plot_ablation(json.loads(f.read_text()), results_dir / "tokenizer_ablation.png")


# ------------------------------------------------------------------------------------------ main


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", help="dataset store with robot clips")
    p.add_argument("--out", default="runs/tokenizer", help="run directories, one per cell")
    p.add_argument("--which", choices=["ablation"], default="ablation", help="Fig. 3's sweep: experiments.scale_sweep")
    p.add_argument("--preset", default=None, help="model preset for every cell (default: the spec's)")
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--batch", type=int, default=None)
    p.add_argument("--time-budget", type=float, default=None, help="seconds; start no new cell after this")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="TrainConfig overrides for every cell")
    p.add_argument("--plot-only", action="store_true")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if args.plot_only:
        plot_all()
        return
    if not args.data:
        p.error("--data is required unless --plot-only")
    t0 = time.perf_counter()
    for spec in [ABLATION]:
        spec = dict(spec)
        for k in ("preset", "steps", "batch"):
            if getattr(args, k) is not None:
                spec[k] = getattr(args, k)
        rows, pending = [], []
        for cell in cells(spec, args.set):
            if args.time_budget is not None and time.perf_counter() - t0 > args.time_budget:
                pending.append(cell.name)
                continue
            m = run_cell(cell, args.data, args.out)
            keys = tuple(k for k in ABLATION_KEYS if k in m)
            rows.append(row(cell, m, keys))
            print(f"{cell.name}: " + " ".join(f"{k}={m[k]:.4g}" for k in keys), flush=True)
        run = results.run_header(preset=f"{spec['preset']}-{spec['steps']}steps")
        run.update(rows=rows, pending=pending, batch=spec["batch"], window=spec["window"], store=str(args.data))
        if rows:
            path = results.record_run("tokenizer_ablation.json", run)
            print(f"-> {path}" + (f" ({len(pending)} cells pending: rerun to continue)" if pending else ""))
    plot_all()


if __name__ == "__main__":
    main()
