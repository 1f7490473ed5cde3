"""The paper's scaling study: stage 1 (tokenizer, FSQ vs VQ over codebook sizes, Fig. 3) and stage 2
(generator sizes x two codebook sizes, Fig. 4), on our data.

Command:   python -m experiments.scale_sweep --data DIR [--preset tiny|small|paper] [--only stage1|stage2]
           [--out runs/scale_sweep] [--evaluator assets/evaluator] [--time-budget 540]
           python -m experiments.scale_sweep --plot-only       (table and plots from the committed JSON)
Runtime:   tiny: a few minutes on the 2-core CPU (2 cells: one "mu" tokenizer, one "mu" generator);
           small: stage 1 is 10 tokenizer cells of ~80 s each on one H100 (6000 steps, scoring included: two
           10-minute calls on a 50 h store); stage 2 is 4 sizes x 2 codebooks of generator cells, smallest first
           (3000 steps of batch 128 with token noise 0.2, ended early once 2 evaluations have not lowered
           the val loss, scored at the checkpoint of lowest val loss);
           paper: the full grid (codebooks 2^8..2^16, generators mu..1B), for users with the hardware.
Expected:  stage 1 as the tokenizer sweep (FSQ keeps codebook usage, VQ collapses); stage 2: FID falls
           and R-precision rises with parameters, more so with the large codebook (the paper's finding).
Writes:    results/scale_sweep/results.json (cells: stage, quantizer, codebook, size, params, metrics),
           results/scale_sweep/table.md, stage1.png, stage2.png. A run of one stage (--only) is recorded
           as its own row (preset "small-stage2"); the table and plots take each stage from the newest
           row that has it.

Cells are keyed by a hash of their full config (and the store), so a changed setting is a new cell
and a finished one is never redone; a cell's run directory resumes from its last checkpoint, and
`--time-budget` stops starting cells after that many seconds: the sweep runs as a sequence of GPU
jobs of at most ten minutes, each going on where the last stopped. Stage 2 uses the FSQ tokenizer of
stage 1 at each of its codebook sizes (trained there if stage 1 did not include it). Generation is
scored with the trained evaluator (#9) when one is given or committed for the store's version;
otherwise (or when the evaluator refuses the store's version) stage 2 reports the generator's test
loss and token accuracy only, with the reason in the cell's metrics; delete a cell's metrics.json to
score it again.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import hashlib
import json
import logging
import sys
import time
from pathlib import Path

from jaxschur import results
from jaxschur.core.config import get_preset, to_dict

PRESETS = {
    "tiny": {
        "stage1": {
            "name": "sweep",
            "preset": "mu",
            "steps": 30,
            "batch": 8,
            "window": 32,
            "lr": 1e-3,
            "quantizers": ["fsq"],
            "codebooks": [256],
        },
        "stage2": {
            "sizes": ["mu"],
            "codebooks": [256],
            "steps": 30,
            "batch": 8,
            "lr": 1e-3,
            "seconds": 4.0,
            "repeats": 2,
        },
    },
    "small": {
        "stage1": {
            "name": "sweep",
            "preset": "small",
            "steps": 6000,
            "batch": 256,
            "window": 64,
            "lr": 2e-4,
            "quantizers": ["fsq", "vq"],
            "codebooks": [256, 1024, 4096, 16384, 65536],
        },
        "stage2": {
            "sizes": ["mu", "44M", "111M", "343M"],
            "codebooks": [256, 65536],
            "steps": 3000,
            "batch": 128,
            "lr": 2e-4,
            # T2M-GPT's input corruption: without it the 8M generator's val loss turns up after 1000 steps on
            # the 50 h store (0.2 gave the lowest val loss of 0 / 0.2 / 0.5: results/generator_runs.json)
            "token_noise": 0.2,
            # early stop: a cell ends once 2 evaluations (every 500 steps) have not lowered its val loss;
            # the 44M and 111M cells reach their lowest at 1000-1500 steps and rise after
            "patience": 2,
            "seconds": 10.0,
            "repeats": 20,
            "max_captions": 1000,
            "gen_batch": 1000,  # one batch per generated set of the 1000 captions
        },
    },
    "paper": {
        "stage1": {
            "name": "sweep",
            "preset": "t2m",
            "steps": 20000,
            "batch": 256,
            "window": 64,
            "lr": 2e-4,
            "quantizers": ["fsq", "vq"],
            "codebooks": [256, 1024, 4096, 16384, 65536],
        },
        "stage2": {
            "sizes": ["44M", "111M", "343M", "775M", "1B"],
            "codebooks": [256, 65536],
            "steps": 100000,
            "batch": 256,
            "lr": 2e-4,
            "seconds": 10.0,
            "repeats": 20,
        },
    },
}

RESULTS_SUBDIR = "scale_sweep"


def cell_key(config: dict) -> str:
    return hashlib.sha1(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()[:10]


# ------------------------------------------------------------------------------------------ stage 1


def stage1_cells(spec: dict, store: str):
    from experiments.tokenizer_sweep import cells

    out = []
    for cell in cells(spec):
        key = cell_key({"stage": 1, "train": to_dict(cell.train), "store": str(Path(store).resolve())})
        out.append((f"s1-{cell.name}-{key}", cell))
    return out


def claim_run_dir(run: Path, store: str) -> None:
    """A cell's run directory is tied to its store's dataset version (`dataset.txt`): a directory
    made from another version (the store rebuilt at the same path from other data) is refused, since
    its checkpoints, metrics and tokens would be reused as they are."""
    from jaxschur.core.io import atomic_write_text

    mark, have = Path(run) / "dataset.txt", dataset_fingerprint(store)
    if mark.exists() and mark.read_text().strip() != have:
        raise ValueError(
            f"{run} was made from another version of {store} (dataset {mark.read_text().strip()[:8]}, now "
            f"{have[:8]}): delete it or give another --out"
        )
    if not mark.exists():
        Path(run).mkdir(parents=True, exist_ok=True)
        atomic_write_text(mark, have + "\n")


def run_stage1(name: str, cell, store: str, out_root: Path) -> dict:
    from experiments.tokenizer_sweep import SWEEP_KEYS, run_cell
    from jaxschur.tokenizer.conv import num_codes

    claim_run_dir(out_root / name, store)
    m = run_cell(dataclasses.replace(cell, name=name), store, out_root)
    return {
        "stage": 1,
        "name": name,
        "quantizer": cell.train.model.quantizer,
        "codebook": num_codes(cell.train.model),
        "size": cell.train.model.width,
        "params": None,
        "run": str(out_root / name),
        "metrics": {k: m[k] for k in SWEEP_KEYS if k in m},
    }


def fsq_tokenizer_for(codebook: int, s1: dict, store: str, out_root: Path) -> str:
    """Run directory of stage 1's FSQ tokenizer at `codebook` (trained now if absent)."""
    spec = dict(s1, quantizers=["fsq"], codebooks=[codebook])
    ((name, cell),) = stage1_cells(spec, store)
    run_stage1(name, cell, store, out_root)
    return str(out_root / name)


# ------------------------------------------------------------------------------------------ stage 2


def stage2_cells(spec: dict, s1: dict, store: str, out_root: Path):
    from jaxschur.tokenizer.fsq import codebook_size, fsq_levels_for

    out = []  # smallest model first at every codebook, so a sweep cut short has both lines of Fig. 4
    for size in spec["sizes"]:
        for cb in spec["codebooks"]:
            config = {
                "stage": 2,
                "size": size,
                "codebook": cb,
                "steps": spec["steps"],
                "batch": spec["batch"],
                "lr": spec["lr"],
                **({"token_noise": spec["token_noise"]} if spec.get("token_noise") else {}),
                # not "patience": the early stop ends a run, it changes none of the steps run before (its
                # checkpoints are a full run's first ones), so a cell made without it keeps its key
                "tokenizer": to_dict(stage1_cells(dict(s1, quantizers=["fsq"], codebooks=[cb]), store)[0][1].train),
                "store": str(Path(store).resolve()),
            }
            out.append((f"s2-{size}-{codebook_size(fsq_levels_for(cb))}-{cell_key(config)}", size, cb))
    return out


def run_stage2(
    name: str,
    size: str,
    cb: int,
    spec: dict,
    s1: dict,
    store: str,
    out_root: Path,
    evaluator: str | None,
    force: bool = False,
) -> dict:
    from jaxschur.core.ckpt import checkpoint_steps
    from jaxschur.core.io import atomic_write_text
    from jaxschur.core.nn import count_params
    from jaxschur.core.run import best_step, logged_metric
    from jaxschur.generate import train as G
    from jaxschur.generate.pipeline import TextToMotion, train_from_store
    from jaxschur.generate.transformer import PRESETS as GEN
    from jaxschur.tokenizer.run import Tokenizer, resolve_precision

    run = out_root / name
    claim_run_dir(run, store)
    done = run / "metrics.json"
    tok_run = fsq_tokenizer_for(cb, s1, store, out_root)
    if done.exists():
        metrics = json.loads(done.read_text())
    else:
        tok = Tokenizer.load(tok_run)
        model = dataclasses.replace(
            get_preset(GEN, size), codebook_size=tok.num_codes, compute_dtype=resolve_precision("auto")
        )
        steps = int(spec["steps"])
        optim = dataclasses.replace(
            G.TrainConfig().optim, lr=float(spec["lr"]), total_steps=steps, warmup_steps=min(1000, max(steps // 10, 1))
        )
        tcfg = G.TrainConfig(
            steps=steps,
            batch=int(spec["batch"]),
            log_every=max(steps // 10, 1),
            eval_every=max(steps // 6, 1),  # every checkpoint scored on val: the best one is the cell's model
            ckpt_every=max(steps // 6, 1),
            token_noise=float(spec.get("token_noise", 0.0)),
            patience=int(spec.get("patience", 0)),
            optim=optim,
            model=model,
        )
        # the tokenizer cell is made for this store (its key holds the store's path): its tokens, once
        metrics = dict(train_from_store(tcfg, store, tok_run, run, tokens_file=Path(tok_run) / "tokens.npz"))
        metrics["last_step"] = max(checkpoint_steps(str(run)))  # < steps where the early stop ended it
        metrics["best_step"] = best_step(run, "eval_loss")
        metrics["best_eval_loss"] = logged_metric(run, "eval_loss")[metrics["best_step"]]
        if evaluator:
            try:
                t0 = time.perf_counter()
                metrics.update(_score_generation(run, metrics["best_step"], evaluator, store, spec, force))
                print(f"{name}: scored in {time.perf_counter() - t0:.0f} s", flush=True)
            except ValueError as e:  # e.g. an evaluator of another dataset version: keep the loss, say why
                metrics["not_scored"] = str(e)
                print(f"{name}: generation not scored: {e}", flush=True)
        atomic_write_text(done, json.dumps(metrics, indent=2))
    t2m = TextToMotion.load(run, step=metrics.get("best_step"))
    return {
        "stage": 2,
        "name": name,
        "quantizer": "fsq",
        "codebook": t2m.tokenizer.num_codes,
        "size": size,
        "params": count_params(t2m.params),
        "run": str(run),
        "metrics": metrics,
    }


def _score_generation(run, step: int, evaluator: str, store: str, spec: dict, force: bool = False) -> dict:
    from jaxschur.dataset.store import DatasetStore
    from jaxschur.evaluate.cli import generated_set
    from jaxschur.evaluate.evaluator import Evaluator
    from jaxschur.evaluate.metrics import evaluate_motions
    from jaxschur.generate.pipeline import TextToMotion

    ev = Evaluator.load(evaluator)
    with DatasetStore.open(store) as s:
        warning = ev.check_dataset(s, force=force)
        if warning:
            print(warning, file=sys.stderr)
        texts, motions, _, real = generated_set(
            TextToMotion.load(run, step=step),
            ev,
            s,
            "test",
            seconds=float(spec["seconds"]),
            sets=int(spec["repeats"]),
            max_captions=spec.get("max_captions"),
            batch=int(spec.get("gen_batch", 64)),
        )
    m = evaluate_motions(ev, texts, motions, real=real, repeats=int(spec["repeats"]))
    keys = [k for k in ("fid", "r1", "r2", "r3", "matching", "diversity") if k in m]
    # ci95: the 95% interval's half-width over the generated sets (what sampling varies)
    return {k: m[k] for k in keys} | {"ci95": {k: m["ci95"][k] for k in keys if k in m.get("ci95", {})}}


# ------------------------------------------------------------------------------------------ outputs


def write_outputs(doc: dict, out_dir: Path) -> None:
    from jaxschur.core.io import atomic_write_text

    run = doc["runs"][-1]
    base = run["preset"].split("-stage")[0]
    cells, sources = [], []  # each stage from the newest run of this preset that has it
    for stage in (1, 2):
        for r in reversed(doc["runs"]):
            got = [c for c in r["cells"] if c["stage"] == stage]
            if r["preset"].split("-stage")[0] == base and got:
                cells += [dict(c, made=c.get("recorded") or _made_on(r)) for c in got]
                sources.append(f"stage {stage}: {_made_on(r)}")
                break
    run = dict(run, preset=base)
    lines = [
        f"# Scale sweep ({base}; {'; '.join(sources)})",
        "",
        "| stage | quantizer | codebook | size | params | metrics | made on |",
        "|---|---|---|---|---|---|---|",
    ]
    for c in sorted(cells, key=lambda c: (c["stage"], c["quantizer"], c["codebook"], str(c["size"]))):
        ci = c["metrics"].get("ci95", {})
        m = ", ".join(
            f"{k} {v:.4g}" + (f" ± {ci[k]:.2g}" if k in ci else "")
            for k, v in c["metrics"].items()
            if isinstance(v, (int, float))
        )
        lines.append(
            f"| {c['stage']} | {c['quantizer']} | {c['codebook']} | {c['size']} | {c['params'] or '-'} | {m} | {c['made']} |"
        )
    if run.get("pending"):
        lines += ["", f"Pending (rerun to continue): {', '.join(run['pending'])}"]
    atomic_write_text(out_dir / "table.md", "\n".join(lines) + "\n")
    _plot_stage1(cells, run, out_dir / "stage1.png")
    _plot_stage2(cells, run, out_dir / "stage2.png")


def _plot_stage1(cells, run, path) -> None:
    from experiments.tokenizer_sweep import plot_sweep

    steps = PRESETS.get(run["preset"], {}).get("stage1", {}).get("steps")
    rows = [
        {"quantizer": c["quantizer"], "codebook": c["codebook"], "steps": steps, **c["metrics"]}
        for c in cells
        if c["stage"] == 1 and {"mpjpe", "mpkpe", "l1", "usage"} <= set(c["metrics"])
    ]
    if rows:
        plot_sweep({"runs": [{"device": run["device"], "preset": run["preset"], "rows": rows}]}, path)


def _plot_stage2(cells, run, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s2 = [c for c in cells if c["stage"] == 2]
    if not s2:
        return
    keys = [k for k in ("fid", "r1", "r2", "r3") if any(k in c["metrics"] for c in s2)] or [
        "eval_loss",
        "eval_accuracy",
    ]
    fig, axes = plt.subplots(1, len(keys), figsize=(4 * len(keys), 3.4), squeeze=False)
    for ax, key in zip(axes[0], keys):
        for cb in sorted({c["codebook"] for c in s2}):
            pts = sorted(
                (c["params"], c["metrics"][key], c["metrics"].get("ci95", {}).get(key, 0.0))
                for c in s2
                if c["codebook"] == cb and key in c["metrics"]
            )
            if pts:
                x, y, err = zip(*pts)
                ax.errorbar(x, y, yerr=err, fmt="o-", capsize=3, label=f"{cb} codes")
        ax.set_xscale("log")
        ax.set_xlabel("generator parameters")
        ax.set_title(key)
        ax.grid(alpha=0.3)
    axes[0][0].legend()
    fig.suptitle(f"stage 2, {run['device']} ({run['preset']})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------------------------------ main


def _made_on(run: dict) -> str:
    """The machine and day of a results run, as cells and tables name them."""
    return f"{run['device']}, {run['date'][:10]}"


def dataset_fingerprint(store_dir) -> str:
    """The store's exact dataset version (`evaluate.evaluator.dataset_record`: its clips and robot
    statistics; the same on every GPU that builds the same store, three H100 and H200 leases so far),
    read once per process."""
    return _fingerprint(str(Path(store_dir).resolve()))


@functools.lru_cache(maxsize=4)
def _fingerprint(store_dir: str) -> str:
    from jaxschur.dataset.store import DatasetStore
    from jaxschur.evaluate.evaluator import dataset_record

    with DatasetStore.open(store_dir) as store:
        return dataset_record(store)["fingerprint"]


def recorded_cells(path: Path, preset: str, dataset: str) -> dict[str, dict]:
    """The cells that earlier runs of `preset` on the same dataset version in results file `path`
    finished, by name (the newest of each), each with `recorded`: the device and date that made it. A
    sweep spread over machines (a GPU lease that ended, the next one) reads them back instead of
    training them again: a cell's name holds the hash of its whole configuration and the store's path,
    and the run its store's fingerprint, so a store rebuilt at the same path from other data (a
    changed synthesiser) trains its cells anew."""
    if not path.exists():
        return {}
    out = {}
    for r in json.loads(path.read_text())["runs"]:
        if r["preset"] == preset and r.get("dataset") == dataset:
            for c in r["cells"]:
                out[c["name"]] = dict(c, recorded=c.get("recorded") or _made_on(r))
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", help="dataset store with robot clips")
    p.add_argument("--preset", default="tiny", choices=sorted(PRESETS))
    p.add_argument("--only", choices=["stage1", "stage2"], default=None)
    p.add_argument("--out", default="runs/scale_sweep", help="run directories, one per cell")
    p.add_argument(
        "--evaluator",
        default=None,
        help="evaluator run for FID / R-precision (default: assets/evaluator if present; '' for none)",
    )
    p.add_argument("--force", action="store_true", help="score with an evaluator trained on another dataset version")
    p.add_argument("--results-dir", default=None, help="default: results/scale_sweep in the repo")
    p.add_argument("--time-budget", type=float, default=None, help="seconds; start no new cell after this")
    p.add_argument("--plot-only", action="store_true")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    out_dir = Path(args.results_dir) if args.results_dir else results.RESULTS_DIR / RESULTS_SUBDIR
    out_dir.mkdir(parents=True, exist_ok=True)
    if args.plot_only:
        write_outputs(json.loads((out_dir / "results.json").read_text()), out_dir)
        return
    if not args.data:
        p.error("--data is required unless --plot-only")
    evaluator = args.evaluator or None  # "" turns scoring off
    if args.evaluator is None:
        from jaxschur.evaluate.cli import DEFAULT_EVALUATOR

        evaluator = str(DEFAULT_EVALUATOR) if (DEFAULT_EVALUATOR / "run.json").exists() else None
    preset = PRESETS[args.preset]
    out_root = Path(args.out)
    t0 = time.perf_counter()
    cells, pending = [], []

    def over(name: str) -> bool:  # a finished cell is always read back; the budget only stops new work
        done = (out_root / name / "metrics.json").exists()
        return not done and args.time_budget is not None and time.perf_counter() - t0 > args.time_budget

    run = results.run_header(preset=args.preset if args.only is None else f"{args.preset}-{args.only}")
    run.update(store=str(args.data), evaluator=evaluator, dataset=dataset_fingerprint(args.data))
    recorded = recorded_cells(out_dir / "results.json", run["preset"], run["dataset"])

    def record(pending: list) -> Path:  # after every cell, so a machine lost mid-sweep leaves what it finished
        names = {c["name"] for c in cells}

        def carried(old: dict) -> bool:  # an earlier lease's row whose every cell this run has read back
            return (
                old.get("preset") == run["preset"]
                and old.get("dataset") == run["dataset"]
                and {c["name"] for c in old.get("cells", [])} <= names
            )

        path = results.record_run(
            "results.json", dict(run, cells=cells, pending=pending), out_dir, supersedes=carried, replace_same=False
        )
        write_outputs(json.loads(path.read_text()), out_dir)
        return path

    todo = []  # (name, thunk): stage 1's cells, then stage 2's
    if args.only in (None, "stage1"):
        for name, cell in stage1_cells(preset["stage1"], args.data):
            todo.append((name, lambda name=name, cell=cell: run_stage1(name, cell, args.data, out_root)))
    if args.only in (None, "stage2"):
        for name, size, cb in stage2_cells(preset["stage2"], preset["stage1"], args.data, out_root):
            todo.append(
                (
                    name,
                    lambda name=name, size=size, cb=cb: run_stage2(
                        name, size, cb, preset["stage2"], preset["stage1"], args.data, out_root, evaluator, args.force
                    ),
                )
            )
    for i, (name, thunk) in enumerate(todo):
        if name in recorded and not (out_root / name / "metrics.json").exists():
            cells.append(recorded[name])  # finished on an earlier machine (its run dir is gone with it)
            continue
        if over(name):
            pending.append(name)
            continue
        cells.append(thunk())
        print(f"{name}: {cells[-1]['metrics']}", flush=True)
        if i + 1 < len(todo):
            record(pending + [n for n, _ in todo[i + 1 :]])
    path = record(pending)
    print(f"-> {path}" + (f" ({len(pending)} cells pending: rerun to continue)" if pending else ""))


if __name__ == "__main__":
    main()
