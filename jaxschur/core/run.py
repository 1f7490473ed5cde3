"""The run directory every trained model here writes (tokenizer, generator, evaluator, MDM):

  RUN/run.json          what the run is: its training config and what it was trained on (the model
                        decides the rest of the record); written once, checked on every resume
  RUN/log.jsonl         one JSON object per logged step / evaluation: {"step": s, "<metric>": v, ...}
  RUN/metrics.json      the final scores, where the model writes them
  RUN/step_XXXXXXXX/    checkpoints (core.ckpt); the highest complete one is where a resume starts

`write_run_json` makes or checks run.json, `log_writer` is the loop's `log_fn` that appends to
log.jsonl, and `open_run` turns a run directory or one of its checkpoints into both paths and the
record.
"""

from __future__ import annotations

import json
import logging
import shutil
import tempfile
from pathlib import Path
from typing import Callable

from jaxschur.core import parallel
from jaxschur.core.ckpt import META_FILE, checkpoint_steps, latest_checkpoint, save_checkpoint, step_dir
from jaxschur.core.io import atomic_write_text

log = logging.getLogger(__name__)

RUN_FILE = "run.json"
LOG_FILE = "log.jsonl"
METRICS_FILE = "metrics.json"


def write_run_json(
    out_dir,
    meta: dict,
    same: dict[str, Callable[[dict], object]],
    *,
    what: str = "a run",
    check: Callable[[dict], None] | None = None,
    first: Callable[[Path], None] | None = None,
) -> bool:
    """Write RUN/run.json = meta (atomically), or, where the run exists, refuse a resume that would
    mix two runs: every view in `same` ({name: run.json dict -> value}) must give the same value on
    the old record as on `meta`, else a ValueError names the views that differ and nothing is
    written. check(old record) runs first (e.g. the frame format the old run was trained on).
    first(run directory) writes a new run's other files (e.g. its normaliser) before run.json, so
    that a run.json on disk means a whole run directory.

    Returns True when run.json was written now, False when an existing run was confirmed. `meta` is compared as JSON reads it
    back (tuples are lists)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    meta = json.loads(json.dumps(meta))
    path = out / RUN_FILE
    if not path.exists():
        if first is not None:
            first(out)
        atomic_write_text(path, json.dumps(meta, indent=2))
        return True
    old = json.loads(path.read_text())
    if check is not None:
        check(old)
    differ = [name for name, view in same.items() if view(old) != view(meta)]
    if differ:
        raise ValueError(
            f"{out} holds {what} with a different {', '.join(differ)}; resume with the same settings or use a new --out"
        )
    return False


def log_info(step: int, metrics: dict) -> None:
    """One logging line of `key=value` pairs."""
    log.info("step %d %s", step, " ".join(f"{k}={v:.4g}" for k, v in metrics.items()))


def log_writer(out_dir, echo: Callable[[int, dict], None] | None = None) -> Callable[[int, dict], None]:
    """A `log_fn` for core.loop.fit (which calls it on process 0 only): appends {"step": s, **metrics}
    (floats) to RUN/log.jsonl, on process 0 only whoever calls it (one writer on a shared
    filesystem), and passes the step on to `echo` (default: a logging line)."""
    path = Path(out_dir) / LOG_FILE
    echo = echo or log_info

    def log_fn(step: int, metrics: dict) -> None:
        if parallel.is_main():
            with open(path, "a") as f:
                f.write(json.dumps({"step": int(step), **{k: float(v) for k, v in metrics.items()}}) + "\n")
        echo(step, metrics)

    return log_fn


def open_run(path, step: int | None = None, what: str = "a run") -> tuple[Path, Path, dict]:
    """(run directory, checkpoint directory, run.json record) of a run directory or one of its
    step_XXXXXXXX checkpoints. step picks a checkpoint (default the latest complete one)."""
    path = Path(path)
    if (path / RUN_FILE).exists():
        run_dir = path
        if step is not None:
            ckpt = Path(step_dir(str(path), step))
        else:
            latest = latest_checkpoint(str(path))
            if latest is None:
                raise FileNotFoundError(f"{path}: {what} with no complete checkpoint yet")
            ckpt = Path(latest)
    elif (path.parent / RUN_FILE).exists():
        run_dir, ckpt = path.parent, path
    else:
        raise FileNotFoundError(f"{path}: not {what} directory (no {RUN_FILE}) nor one of its checkpoints")
    if not (ckpt / META_FILE).exists():
        raise FileNotFoundError(f"{ckpt}: no complete checkpoint there")
    return run_dir, ckpt, json.loads((run_dir / RUN_FILE).read_text())


def export_run_dir(
    out, params, *, config: dict, step: int, meta: dict, copy_from=None, files=(), extra: dict | None = None
) -> Path:
    """Write the loadable copy of a trained model that gets committed or shipped: RUN/run.json = meta,
    one checkpoint at `step` holding `params` (already cast, no optimiser state) with `config` and
    `extra` state, and `files` copied from the run directory `copy_from` where they exist. Built in
    a folder beside `out` and moved into place, so `out` is either the old copy or the whole new one."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        save_checkpoint(step_dir(str(tmp), int(step)), params, config=config, step=int(step), extra_state=extra)
        for name in files:
            if copy_from is not None and (Path(copy_from) / name).exists():
                shutil.copy(Path(copy_from) / name, tmp / name)
        atomic_write_text(tmp / RUN_FILE, json.dumps(meta, indent=2))
        if out.exists():
            shutil.rmtree(out)
        tmp.rename(out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return out


def logged_metric(run_dir, metric: str) -> dict[int, float]:
    """{step: value} of `metric` in the run's log.jsonl (empty when it has none)."""
    path = Path(run_dir) / LOG_FILE
    logged = {}
    if path.exists():
        for line in path.read_text().splitlines():
            row = json.loads(line) if line.strip() else {}
            if metric in row:
                logged[int(row["step"])] = float(row[metric])
    return logged


def best_step(run_dir, metric: str) -> int:
    """The step of the run's complete checkpoint whose logged `metric` (log.jsonl, e.g. the periodic
    "eval_loss" on val) is lowest; a FileNotFoundError where no checkpoint has that metric logged."""
    run_dir = Path(run_dir)
    logged = logged_metric(run_dir, metric)
    done = [s for s in checkpoint_steps(str(run_dir)) if (Path(step_dir(str(run_dir), s)) / META_FILE).exists()]
    scored = [(logged[s], s) for s in done if s in logged]
    if not scored:
        raise FileNotFoundError(f"{run_dir}: no complete checkpoint with {metric!r} in its {LOG_FILE}")
    return min(scored)[1]
