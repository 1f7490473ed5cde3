"""Which clips the tracker learns from, which it is scored on, and what curation keeps.

- `training_pool`: the tracker's training clips: a store split (train) with a robot stream and no
  `infeasible` tag (the synthesiser's tag for clips a robot cannot perform), optionally capped.
- `heldout_clips`: clips it is scored on, from another split (test by default): never in the pool,
  since splits are disjoint by construction (sha1 of the clip id, `jaxschur.dataset.store`).
- `curate`: every clip of a store with a robot stream through one MJX rollout (`rollout.py`);
  failures are dropped, successes keep the tracked physical trajectory in place of the retargeted one.
  A clip whose human stream has a defect the tracker rolls through (`defects.py`: frozen frames,
  jitter, too fast, limbs through the body) is dropped too, its failure mode "defect".
  Returns the per-clip results and, with `out_dir`, writes them as `curation.jsonl` plus one motion
  `.npz` per kept clip (`motions/<n>.npz`, indexed in the jsonl), which the store update reads.
  Under jax.distributed every process gets every result and process 0 alone writes `out_dir`.
- `write_to_store`: a curation into the store (verdicts in clips.jsonl, the `curated` stream: the kept
  replays smoothed over time as retargeting smooths its output, `smoothed`).
- `summary`: the `curation.json` numbers (dropped share, recall of infeasible clips, false
  rejection of clean ones, success rate, mean MPJPE / MPKPE over kept clips).
"""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

INFEASIBLE_TAG = "infeasible"


def training_pool(
    store, split: str = "train", exclude_tags=(INFEASIBLE_TAG,), max_clips: int | None = None, seed: int = 0
) -> list[str]:
    """Clip ids of the tracker's training pool (store order; a seeded sample when capped); split "all":
    every split (a store that is one evaluation set, e.g. the real-motion set's)."""
    ids = [
        r.id
        for r in store.clips(split=None if split == "all" else split, stream="robot")
        if not set(r.tags) & set(exclude_tags)
    ]
    return capped(ids, max_clips, seed)


def capped(items: list, max_items: int | None, seed: int = 0) -> list:
    """`items`, or a seeded sample of `max_items` of them in their order where there are more."""
    if max_items is None or len(items) <= max_items:
        return list(items)
    pick = np.sort(np.random.default_rng(seed).choice(len(items), max_items, replace=False))
    return [items[i] for i in pick]


def heldout_clips(
    store, split: str = "test", exclude_tags=(INFEASIBLE_TAG,), max_clips: int | None = None, seed: int = 0
) -> list[str]:
    """Clip ids the tracker is scored on (a split it never trains on), feasible ones by default."""
    return training_pool(store, split, exclude_tags, max_clips, seed)


def load_motions(store, ids) -> list:
    return [store.load_robot(i) for i in ids]


def curate(store, policy, cfg=None, clip_ids=None, out_dir=None, stats: dict | None = None) -> list:
    """Roll the policy out on every clip with a robot stream (or on `clip_ids`); returns ClipResults,
    failures with `motion=None` (dropped), successes with their simulated Motion."""
    from jaxschur.core import parallel
    from jaxschur.curate.rollout import curate_motions

    ids = list(clip_ids) if clip_ids is not None else [r.id for r in store.clips(stream="robot")]
    _assert_same_clips(ids)
    items = [(i, store.load_robot(i)) for i in ids]
    with ThreadPoolExecutor(1) as pool:  # the human-stream checks run on the host beside the rollout
        found = pool.submit(find_store_defects, store, ids)
        results = curate_motions(policy, items, cfg, stats=stats)
        drop_defects(results, found.result())
    for r in results:
        if not r.success:
            r.motion = None
    if out_dir is not None:
        if parallel.is_main():
            save_results(results, out_dir)
        parallel.barrier("curate: results written")  # the others may read them next
    return results


def find_store_defects(store, ids) -> dict[str, list[str]]:
    """{clip_id: the checks its human stream fails (`defects.find_defects`)} for the clips `ids`."""
    from jaxschur.curate.defects import find_defects

    out = {}
    for i in ids:
        human = store.load_human(i)
        out[i] = find_defects(human.joints, human.fps)
    return out


def drop_defects(results, found: dict[str, list[str]]) -> None:
    """Mark the results whose clip has a defect in `found` (`find_store_defects`) as dropped: success
    False, failure {"mode": "defect", "defects": [...], "tracker": the tracker's own failure mode or
    None}; the tracker's MPJPE / MPKPE stay."""
    for r in results:
        if found.get(r.clip_id):
            tracker = r.failure["mode"] if r.failure is not None else None
            r.success, r.failure = False, {"mode": "defect", "defects": found[r.clip_id], "tracker": tracker}


def _assert_same_clips(ids: list[str]) -> None:
    """Under jax.distributed every process must roll out the same clips in the same order: each
    places only its own devices' rows of one bank, so a mismatch would mix clips up silently."""
    import jax

    if jax.process_count() > 1:
        import zlib

        from jax.experimental import multihost_utils

        digest = np.uint32(zlib.crc32("\n".join(ids).encode()))
        multihost_utils.assert_equal(
            digest, "curate: the processes read different clip lists (store written meanwhile?)"
        )


def save_results(results, out_dir) -> Path:
    """curation.jsonl (one line per clip: id, curation fields, motion file or null) + motions/NNNNNN.npz."""
    from jaxschur.core.io import atomic_write_bytes
    from jaxschur.robot.motion import save_motion

    out = Path(out_dir)
    (out / "motions").mkdir(parents=True, exist_ok=True)
    lines = []
    for n, r in enumerate(results):
        rel = None
        if r.motion is not None:
            rel = f"motions/{n:06d}.npz"
            save_motion(out / rel, r.motion)
        lines.append(json.dumps({"id": r.clip_id, "curation": r.curation(), "motion": rel}))
    atomic_write_bytes(out / "curation.jsonl", ("\n".join(lines) + "\n").encode())
    return out / "curation.jsonl"


def load_results(out_dir) -> list[tuple[str, dict, object]]:
    """(clip_id, curation fields, Motion or None) per line of a saved curation.jsonl."""
    from jaxschur.robot.motion import load_motion

    out = Path(out_dir)
    rows = []
    for line in (out / "curation.jsonl").read_text().splitlines():
        if line.strip():
            d = json.loads(line)
            rows.append((d["id"], d["curation"], load_motion(out / d["motion"]) if d["motion"] else None))
    return rows


def smoothed(motions: list, sigma: float | None = None) -> list:
    """Motions with root and DoF filtered over time (`retarget.postprocess.smooth_qpos`, each clip on
    its own, edges held), keypoints recomputed; all clips in one call. sigma (frames): by default the
    retargeter's own (`RetargetConfig.smooth_sigma`), so a kept replay is smoothed as retargeting
    smooths its output (the simulated DoF carry the policy's balance corrections, which the retargeted
    stream lacks: docs/tracker.md); 0: as they are."""
    from jaxschur.retarget.pipeline import RetargetConfig
    from jaxschur.retarget.postprocess import smooth_qpos
    from jaxschur.robot.motion import Motion

    sigma = RetargetConfig().smooth_sigma if sigma is None else sigma
    if sigma <= 0 or not motions:
        return list(motions)
    lengths = np.array([m.num_frames for m in motions])
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int32)
    q = np.asarray(smooth_qpos(np.concatenate([m.qpos for m in motions]), float(sigma), offsets))
    return [Motion.from_qpos(q[a:b], fps=m.fps, text=m.text) for m, a, b in zip(motions, offsets[:-1], offsets[1:])]


def store_updates(results, sigma: float | None = None) -> tuple[dict[str, dict], list[tuple[str, object]]]:
    """({clip_id: {"curation": {...}}} for `update_clips`, [(clip_id, tracked Motion)] of the kept clips,
    smoothed (`smoothed`; sigma 0: as simulated)."""
    updates = {r.clip_id: {"curation": r.curation()} for r in results}
    kept = [r for r in results if r.success and r.motion is not None]
    return updates, list(zip([r.clip_id for r in kept], smoothed([r.motion for r in kept], sigma)))


def write_to_store(store, results) -> None:
    """Write a curation into an open, writable `DatasetStore`: every clip's verdict into clips.jsonl
    (`curation`), the kept clips' tracked trajectories as the `curated` stream, which replaces a stream
    from an earlier policy (or a killed run) whole. The raw `robot` stream stays (the "without
    curation" ablation)."""
    from jaxschur.dataset.store import robot_spec

    updates, kept = store_updates(results)
    store.update_clips(updates)
    store.drop_stream("curated")
    spec = robot_spec(store.streams["robot"].fps)
    spec = type(spec)("curated", spec.fields, spec.fps)
    fields = [f for f, _ in spec.fields]
    store.add_stream(spec, ((cid, {f: getattr(m, f) for f in fields}) for cid, m in kept))


def failure_counts(results, modes=("fell", "drifted")) -> dict:
    """{"fell": n, "drifted": n} over the failed ClipResults (`rollout.failure_mode`); curation's summary
    also counts "defect" (`drop_defects`)."""
    found = [r.failure["mode"] for r in results if not r.success and r.failure is not None]
    return {m: found.count(m) for m in modes}


def summary(results, tags: dict[str, tuple[str, ...]] | None = None) -> dict:
    """curation.json keys. tags: {clip_id: tags} to score the drops against the infeasible tags."""
    n = len(results)
    ok = [r for r in results if r.success]
    out = {
        "clips": n,
        "dropped_share": (n - len(ok)) / max(n, 1),
        "success_rate": len(ok) / max(n, 1),
        "mpjpe": float(np.mean([r.mpjpe for r in ok])) if ok else float("nan"),
        "mpkpe": float(np.mean([r.mpkpe for r in ok])) if ok else float("nan"),
        # how the dropped clips failed (ClipResult.failure): the robot fell, or drifted away upright, or
        # the human stream has a defect (`drop_defects`)
        **{f"dropped_{mode}": k for mode, k in failure_counts(results, ("fell", "drifted", "defect")).items()},
    }
    if tags is not None:
        bad = [r for r in results if INFEASIBLE_TAG in tags.get(r.clip_id, ())]
        clean = [r for r in results if INFEASIBLE_TAG not in tags.get(r.clip_id, ())]
        out["infeasible_recall"] = float(np.mean([not r.success for r in bad])) if bad else float("nan")
        out["clean_false_rejection"] = float(np.mean([not r.success for r in clean])) if clean else float("nan")
        # which defects the tracker rejects: a clip's kind is the tag after "infeasible" (synth.INFEASIBLE_KINDS)
        by_kind: dict[str, list[bool]] = {}
        for r in bad:
            t = tags[r.clip_id]
            i = t.index(INFEASIBLE_TAG)
            by_kind.setdefault(t[i + 1] if i + 1 < len(t) else "unspecified", []).append(not r.success)
        if by_kind:
            out["infeasible_recall_by_kind"] = {
                k: {"clips": len(v), "recall": float(np.mean(v))} for k, v in sorted(by_kind.items())
            }
    return out
