"""`tracker evaluate`: the policy on held-out clips in MJX, and a sample of them in C MuJoCo.

The numbers of `results/tracker.json`: success rate, MPJPE and MPKPE on the held-out split (clips
the training pool never holds: `jaxschur.curate.select.heldout_clips`), and the sim-to-sim success
rate of the same policy in C MuJoCo on `sim2sim_clips` of them spread over the list, beside the MJX
success on those same clips (the held-out rate covers all of them, so only these two compare).
"""

from __future__ import annotations

import numpy as np

from jaxschur.curate.select import failure_counts

MOVING = 0.1  # m/s: a 1 s window whose root travels faster than this over the ground is moving


def evaluate(
    policy,
    store,
    *,
    split: str = "test",
    max_clips: int | None = None,
    sim2sim_clips: int = 32,
    sim2sim_variant: str = "scene_mjx",
    cfg=None,
    per_clip: list | None = None,
) -> dict:
    """The held-out metrics (a dict for results/tracker.json). per_clip: a list that gets one row per
    held-out clip (`clip_rows`), to see which motions fail and where."""
    from jaxschur.curate.rollout import curate_motions, evaluate_cpu
    from jaxschur.curate.select import heldout_clips, load_motions
    from jaxschur.tracker.train import steady_env_steps_per_s

    ids = heldout_clips(store, split=split, max_clips=max_clips, seed=policy.config.seed)
    if not ids:
        raise ValueError(f"no held-out clips in split {split!r} with a robot stream")
    items = list(zip(ids, load_motions(store, ids)))
    stats: dict = {}
    res = curate_motions(policy, items, cfg, stats=stats)
    if per_clip is not None:
        per_clip.extend(clip_rows(store, res, items))
    out = {
        "heldout_clips": len(res),
        "heldout_success_rate": float(np.mean([r.success for r in res])),
        "heldout_mpjpe": float(np.mean([r.mpjpe for r in res])),
        "heldout_mpkpe": float(np.mean([r.mpkpe for r in res])),
        # how far the policy gets: the mean share of each clip's frames tracked, and when failures
        # happen (seconds into the clip; null when none fails)
        "heldout_tracked_fraction": float(np.mean([r.tracked_frames / max(r.num_frames, 1) for r in res])),
        "heldout_failure_s_median": _median_failure_s(res, items),
        # how the failures ended (`jaxschur.curate.rollout.failure_mode`): fell, or drifted away upright
        "heldout_failures": failure_counts(res),
        "env_steps": policy.env_steps,
        "train_seconds": policy.meta.get("train_seconds"),  # None (JSON null) where the checkpoint has none
        "ppo_env_steps_per_s": steady_env_steps_per_s(policy.meta.get("history", [])),
    }
    if sim2sim_clips > 0:
        pick = sim2sim_sample(len(items), sim2sim_clips)
        cpu = evaluate_cpu(policy, [items[i] for i in pick], variant=sim2sim_variant)
        out["sim2sim_clips"] = len(cpu)
        out["sim2sim_success_rate"] = float(np.mean([r.success for r in cpu]))
        # the MJX rollout's success on the same clips: the sim-to-sim gap is the difference
        out["sim2sim_mjx_success_rate"] = float(np.mean([res[i].success for i in pick]))
        out["sim2sim_mpkpe"] = float(np.mean([r.mpkpe for r in cpu]))
        out["sim2sim_failures"] = failure_counts(cpu)
    return out


def sim2sim_sample(n: int, k: int) -> list[int]:
    """k of n held-out clips spread evenly over the list (all of them when k >= n): the list is in
    store order, so its first clips alone need not be typical."""
    if k >= n:
        return list(range(n))
    return sorted({int(round(i)) for i in np.linspace(0, n - 1, k)})


def travel_speeds(root_pos, fps: float, window_s: float = 1.0) -> np.ndarray:
    """The root's horizontal displacement across each 1 s window of a clip, over the window (m/s):
    sway, bobbing and stepping in place average out, travel does not (a clip under 1 s is one
    window; a single frame none)."""
    xy = np.asarray(root_pos, np.float64)[:, :2]
    if len(xy) < 2:
        return np.zeros(0)
    w = int(min(max(1, round(window_s * fps)), len(xy) - 1))
    return np.linalg.norm(xy[w:] - xy[:-w], axis=1) * fps / w


def ground_speed(root_pos, fps: float) -> float:
    """How fast a clip travels (m/s): the median of its moving `travel_speeds` (> MOVING); 0 where
    no window moves."""
    v = travel_speeds(root_pos, fps)
    moving = v[v > MOVING]
    return float(np.median(moving)) if moving.size else 0.0


def top_speed(root_pos, fps: float) -> float:
    """The fastest 1 s of a clip's travel (m/s; 0 for a single frame): where a clip of several
    actions speeds up, which `ground_speed`'s median can miss."""
    v = travel_speeds(root_pos, fps)
    return float(v.max()) if v.size else 0.0


def result_row(r, m) -> dict:
    """The JSON-ready outcome of one rolled-out motion `m` (a `ClipResult` r): success, MPJPE / MPKPE
    (m), the motion's seconds and the seconds tracked before a failure (all of them on success), how
    fast the reference travels (`ground_speed`, `top_speed`, m/s), and for a failure how it ended
    ("failure": fell | drifted, with the pelvis' uprightness, its drop below the reference's and the
    root's horizontal offset at the last tracked frame; null on success)."""
    f = r.failure or {}
    return {
        "success": bool(r.success),
        "mpjpe": float(r.mpjpe),
        "mpkpe": float(r.mpkpe),
        "seconds": r.num_frames / m.fps,
        "tracked_seconds": r.tracked_frames / m.fps,
        "ground_speed": ground_speed(m.root_pos, m.fps),
        "top_speed": top_speed(m.root_pos, m.fps),
        "failure": f.get("mode"),
        "failure_upright": f.get("upright"),
        "failure_drop_m": f.get("drop_m"),
        "failure_root_xy_m": f.get("root_xy_m"),
    }


def clip_rows(store, res, items) -> list[dict]:
    """One JSON-ready row per rolled-out store clip: its id, caption and tags, then `result_row`."""
    rows = []
    for r, (clip_id, m) in zip(res, items, strict=True):
        rec = store.record(clip_id)
        caption = rec.captions[0] if rec.captions else ""
        rows.append({"id": clip_id, "caption": caption, "tags": list(rec.tags), **result_row(r, m)})
    return rows


def _median_failure_s(res, items) -> float | None:
    times = [r.tracked_frames / m.fps for r, (_, m) in zip(res, items, strict=True) if not r.success]
    return float(np.median(times)) if times else None
