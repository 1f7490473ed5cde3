"""The generation table (paper Table II's columns): markdown and results/generation_eval.json.

A run of results/generation_eval.json (shared RESULTS.md) holds `rows`: {setting, fid, r1, r2, r3,
matching, diversity, multimodality, ci95: {...}} for the settings "real" (ground-truth test motion,
the reference row), "ours", "human_route", "data_20", "mdm". Rows are scored one command at a time, so
a new row replaces the row of the same setting in this device + preset's run and keeps the others
(`jaxschur.results.record_run` then replaces that run, leaving other devices' runs alone).
"""

from __future__ import annotations

import json
from pathlib import Path

from jaxschur import results
from jaxschur.core.io import atomic_write_text
from jaxschur.evaluate.metrics import KEYS

RESULTS_NAME = "generation_eval.json"
SETTINGS = ("real", "ours", "human_route", "data_20", "mdm")
COLUMNS = (
    ("r1", "R@1 ↑"),
    ("r2", "R@2 ↑"),
    ("r3", "R@3 ↑"),
    ("fid", "FID ↓"),
    ("matching", "MM-Dist ↓"),
    ("diversity", "Diversity →"),
    ("multimodality", "MModality ↑"),
)


def make_row(setting: str, metrics: dict) -> dict:
    """A results row from `evaluate_embeddings`' output."""
    row = {"setting": setting, **{k: metrics.get(k) for k in KEYS}, "ci95": dict(metrics.get("ci95", {}))}
    row.update({k: metrics[k] for k in ("n", "repeats", "r_batch") if k in metrics})
    return row


def _cell(row: dict, key: str) -> str:
    v = row.get(key)
    if v is None:
        return "-"
    ci = (row.get("ci95") or {}).get(key)
    return f"{v:.3f}" if ci is None else f"{v:.3f} ± {ci:.3f}"


def markdown_table(rows: list[dict]) -> str:
    """| Setting | R@1 | ... | as text; values `mean ± 95% half-width`."""
    head = "| Setting | " + " | ".join(name for _, name in COLUMNS) + " |"
    sep = "|---|" + "---|" * len(COLUMNS)
    body = ["| " + r["setting"] + " | " + " | ".join(_cell(r, k) for k, _ in COLUMNS) + " |" for r in rows]
    return "\n".join([head, sep, *body])


def merge_rows(old: list[dict], new: list[dict]) -> list[dict]:
    """Rows of `new` replace those of the same setting in `old`; ordered as SETTINGS, then the rest."""
    by = {r["setting"]: r for r in old}
    by.update({r["setting"]: r for r in new})
    rank = {s: i for i, s in enumerate(SETTINGS)}
    return sorted(by.values(), key=lambda r: (rank.get(r["setting"], len(rank)), r["setting"]))


def record(
    rows: list[dict], *, preset: str, evaluator=None, results_dir=None, out_md=None, command: str | None = None
) -> tuple[Path, Path, list[dict]]:
    """Merge `rows` into this device + preset's run of generation_eval.json and write the markdown
    (default beside the JSON: generation_eval.md). Returns (json path, markdown path, all rows)."""
    rdir = Path(results_dir or results.RESULTS_DIR)
    header = results.run_header(preset, command)
    path = rdir / RESULTS_NAME
    old = []
    if path.is_file():
        for run in json.loads(path.read_text()).get("runs", []):
            if (run.get("device"), run.get("preset")) == (header["device"], header["preset"]):
                old = run.get("rows", [])
    merged = merge_rows(old, rows)
    run = {**header, "rows": merged}
    if evaluator is not None:
        run["evaluator"] = {
            "path": evaluator.path,
            "step": evaluator.step,
            "dataset_version": evaluator.dataset_version,
            "config": evaluator.meta.get("train", {}).get("model"),
        }
    results.record_run(RESULTS_NAME, run, rdir)
    md = Path(out_md) if out_md else rdir / "generation_eval.md"
    atomic_write_text(md, markdown_file(json.loads(path.read_text())["runs"]))
    return path, md, merged


def markdown_file(runs: list[dict]) -> str:
    """generation_eval.md: one table per run (device + preset) of generation_eval.json."""
    parts = [
        "# Generation metrics",
        "",
        "Guo et al. protocol: R-precision over batches of 32, Euclidean distance in the evaluator's latent; "
        "mean ± 95% interval over the repetitions named.",
        "",
    ]
    for run in runs:
        reps = max((r.get("repeats") or 0) for r in run["rows"]) if run["rows"] else 0
        parts += [
            f"## {run['preset']}",
            "",
            f"{run['device']}, {run['date']}, commit {run['git_commit']}, {reps} repetitions.",
            "",
            markdown_table(run["rows"]),
            "",
        ]
    return "\n".join(parts)
