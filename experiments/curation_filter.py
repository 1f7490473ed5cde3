"""Curation as a filter (#36 item 3): how much of a curated store's infeasible share curation drops, by the
tracker alone and with the human-stream checks (`jaxschur.curate.defects`), and how many clean clips each drops.

Command:   python -m experiments.curation_filter --data DIR [--no-record]
Input:     a synthetic store (its clips tagged "infeasible", KIND by the synthesiser) that `curate` has run
           on: each clip's `curation` record holds the tracker's verdict. Score it on a store of a seed
           the tracker never trained on (the shipped tracker trained on seed 0), and choose the checks'
           thresholds on yet another seed (defects.py: seed 2).
Runtime:   seconds (the checks read the human stream; the rollouts were `curate`'s).
Writes:    results/curation_filter.json, one row per store: for "tracker" (curation's verdict without
           the checks) and "tracker+checks" the `select.summary` keys (infeasible_recall,
           clean_false_rejection, infeasible_recall_by_kind, ...) with 95% Wilson intervals of the two
           rates, for the checks alone their recall by kind and the clean clips they flag, and the
           curated stream's DoF roughness against the retargeted one's (`roughness`).
"""

from __future__ import annotations

import argparse
import collections
from pathlib import Path

import numpy as np

from jaxschur import results
from jaxschur.curate import select
from jaxschur.curate.rollout import ClipResult
from jaxschur.dataset import DatasetStore


def tracker_results(store) -> list[ClipResult]:
    """The tracker's own verdict per curated clip, from its `curation` record (a clip dropped by the
    checks keeps what the tracker said: `tracker_failure`)."""
    out = []
    for r in store.clips():
        c = r.curation
        if c is None:
            continue
        mode = c.get("tracker_failure") if c.get("failure") == "defect" else c.get("failure")
        ok = c["success"] or (c.get("failure") == "defect" and mode is None)
        out.append(
            ClipResult(
                r.id,
                bool(ok),
                c["mpjpe"],
                c["mpkpe"],
                c["num_frames"],
                c["tracked_frames"],
                None,
                None if mode is None else {"mode": mode},
            )
        )
    return out


def wilson(k: int, n: int, z: float = 1.96) -> list[float]:
    """95% Wilson score interval of a rate of k in n (what varies: which clips the store drew)."""
    if n == 0:
        return [float("nan"), float("nan")]
    p, d = k / n, 1 + z * z / n
    mid, half = (p + z * z / (2 * n)) / d, z * ((p * (1 - p) / n + z * z / (4 * n * n)) ** 0.5) / d
    return [round(mid - half, 4), round(mid + half, 4)]


def _with_intervals(summary: dict, n_bad: int, n_clean: int) -> dict:
    k_bad = round(summary["infeasible_recall"] * n_bad)
    k_clean = round(summary["clean_false_rejection"] * n_clean)
    return {
        **summary,
        "infeasible_recall_ci95": wilson(k_bad, n_bad),
        "clean_false_rejection_ci95": wilson(k_clean, n_clean),
    }


def dof_roughness(motion) -> float:
    """Mean |second difference| of the DoF per frame (rad): the curated stream's roughness measure."""
    d = np.asarray(motion.dof_pos, np.float64)
    return float(np.abs(d[2:] - 2 * d[1:-1] + d[:-2]).mean()) if len(d) > 2 else 0.0


def roughness(store) -> dict:
    """The curated stream against the retargeted one over the clean clips curation kept: the median of
    each stream's per-clip `dof_roughness`, their ratio, and the median of the per-clip ratios."""
    pairs = [
        (dof_roughness(store.load_robot(r.id, stream="curated")), dof_roughness(store.load_robot(r.id)))
        for r in store.clips(stream="curated")
        if select.INFEASIBLE_TAG not in r.tags
    ]
    if not pairs:
        return {"clips": 0}
    cur, ref = np.array(pairs).T
    return {
        "clips": len(pairs),
        "curated_median": round(float(np.median(cur)), 6),
        "retargeted_median": round(float(np.median(ref)), 6),
        "ratio": round(float(np.median(cur) / max(np.median(ref), 1e-12)), 3),
        "median_clip_ratio": round(float(np.median(cur / np.maximum(ref, 1e-12))), 3),
    }


def score(store_dir: str) -> dict:
    with DatasetStore.open(store_dir) as store:
        rough = roughness(store)
        tags = {r.id: tuple(r.tags) for r in store.clips()}
        res = tracker_results(store)
        if not res:
            raise SystemExit(f"{store_dir}: no clip has a curation record: run `python -m jaxschur curate` first")
        flags = select.find_store_defects(store, [r.clip_id for r in res])
        tracker = select.summary(res, tags)
        select.drop_defects(res, flags)
        both = select.summary(res, tags)
    by_kind: dict[str, list[bool]] = collections.defaultdict(list)
    clean_flags: collections.Counter = collections.Counter()
    for cid, found in flags.items():
        t = tags[cid]
        if select.INFEASIBLE_TAG in t:
            i = t.index(select.INFEASIBLE_TAG)
            by_kind[t[i + 1] if i + 1 < len(t) else "unspecified"].append(bool(found))
        else:
            clean_flags.update(found)
    n_clean = sum(select.INFEASIBLE_TAG not in tags[c] for c in flags)
    n_bad = len(flags) - n_clean
    return {
        "store": str(store_dir),
        "clips": len(res),
        "tracker": _with_intervals(tracker, n_bad, n_clean),
        "tracker+checks": _with_intervals(both, n_bad, n_clean),
        "checks_alone": {
            "recall_by_kind": {k: {"clips": len(v), "recall": sum(v) / len(v)} for k, v in sorted(by_kind.items())},
            "clean_flagged": sum(bool(flags[c]) for c in flags if select.INFEASIBLE_TAG not in tags[c]),
            "clean_clips": n_clean,
            "clean_flags_by_check": dict(clean_flags),
        },
        "roughness": rough,
    }


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, help="a curated synthetic store")
    p.add_argument("--no-record", action="store_true", help="do not write results/curation_filter.json")
    args = p.parse_args(argv)
    row = score(args.data)
    for k in ("tracker", "tracker+checks"):
        s = row[k]
        print(
            f"{k:15s} infeasible recall {s['infeasible_recall']:.3f} {s['infeasible_recall_ci95']}, clean dropped "
            f"{s['clean_false_rejection']:.3f} {s['clean_false_rejection_ci95']}, kept {s['success_rate']:.3f} of "
            f"{s['clips']}"
        )
    print("checks alone:", row["checks_alone"])
    print("curated / retargeted DoF roughness (clean kept clips):", row["roughness"])
    if not args.no_record:
        run = results.run_header(preset=Path(args.data).name)
        run.update(row)
        print("->", results.record_run("curation_filter.json", run))


if __name__ == "__main__":
    main()
