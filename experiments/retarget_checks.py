"""Retargeting checks on stored motion (#36 item 4): feet into the floor, arms through the torso.

Command:   python -m experiments.retarget_checks --data STORE [--stream robot] [--max-clips 0] [--every 2]
           [--preset NAME] [--tags real]
Runtime:   about a minute per 100k checked frames on one CPU core (C MuJoCo, no GPU).
Writes:    results/retarget_checks.json, one run per (device, preset): clips and frames checked, the feet's
           deepest point below the floor (max, p99, frames deeper than 1 cm) and the arms' deepest overlap with
           the torso and pelvis (max, p99, share of frames and of clips past 1 cm, also among the clips not
           tagged infeasible and among those the synthesiser made self-intersecting), the worst clips by name.

Feet: the lowest of the G1's sole contact spheres (`retarget.postprocess.lowest_foot_point`, the
point the height correction puts on the ground). Arms: the signed distance (`mujoco.mj_geomDistance`,
convex hulls of the collision meshes) between each arm's elbow and wrist links and the torso and
pelvis links; negative is overlap. Both are read from the motion as stored (after smoothing and the
height correction), so they check what training and the tracker see.
"""

from __future__ import annotations

import argparse
import logging

import numpy as np

from jaxschur import results

RESULTS_NAME = "retarget_checks.json"
ARM_BODIES = tuple(
    f"{side}_{link}_link" for side in ("left", "right") for link in ("elbow", "wrist_roll", "wrist_pitch", "wrist_yaw")
)
TORSO_BODIES = ("torso_link", "pelvis")
DEPTH = 0.01  # m: the tolerance


def collision_pairs(model) -> list[tuple[int, int]]:
    """(arm geom, torso geom) pairs of the model's collision geoms (those that collide: contype or conaffinity)."""
    import mujoco

    def geoms(bodies):
        ids = {mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, b) for b in bodies}
        return [
            g
            for g in range(model.ngeom)
            if model.geom_bodyid[g] in ids and (model.geom_contype[g] or model.geom_conaffinity[g])
        ]

    arms, torso = geoms(ARM_BODIES), geoms(TORSO_BODIES)
    if not arms or not torso:
        raise ValueError("the G1 model has no collision geoms on the arm or torso links")
    return [(a, t) for a in arms for t in torso]


def arm_torso_overlap(qpos: np.ndarray, model=None, distmax: float = 0.05) -> np.ndarray:
    """qpos (T, 36) -> (T,) deepest overlap (m, >= 0) of any arm-torso geom pair per frame."""
    import mujoco

    from jaxschur.robot import g1

    model = model or g1.load_model()
    data = mujoco.MjData(model)
    pairs = collision_pairs(model)
    out = np.zeros(len(qpos), np.float64)
    for i, q in enumerate(np.asarray(qpos, np.float64)):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        d = min(mujoco.mj_geomDistance(model, data, a, t, distmax, None) for a, t in pairs)
        out[i] = max(0.0, -d)
    return out


def clip_checks(qpos: np.ndarray, model=None) -> tuple[np.ndarray, np.ndarray]:
    """qpos (T, 36) -> per frame (the feet's depth below the floor, the arms' overlap with the torso), m, >= 0."""
    from jaxschur.retarget.postprocess import lowest_foot_point

    feet = np.maximum(0.0, -np.asarray(lowest_foot_point(np.asarray(qpos, np.float32)), np.float64))
    return feet, arm_torso_overlap(qpos, model)


def check_store(store, stream: str = "robot", max_clips: int = 0, every: int = 2, tags=()) -> dict:
    from jaxschur.robot import g1

    model = g1.load_model()
    recs = [r for r in store.clips(stream=stream) if all(t in r.tags for t in tags)]
    recs = recs[:max_clips] if max_clips else recs
    if not recs:
        raise ValueError(f"{store.root}: no clips with a {stream!r} stream" + (f" tagged {list(tags)}" if tags else ""))
    feet, arms, per_clip = [], [], []
    for r in recs:
        m = store.load_robot(r.id, stream)
        q = np.concatenate([m.root_pos, m.root_quat, m.dof_pos], axis=1)[::every]
        f, a = clip_checks(q, model)
        feet.append(f), arms.append(a)
        per_clip.append((float(a.max()), float(f.max()), r.id, tuple(r.tags)))
    f, a = np.concatenate(feet), np.concatenate(arms)
    worst = sorted(per_clip, reverse=True)[:5]
    feasible = [c for c in per_clip if "infeasible" not in c[3]]
    tagged = [c for c in per_clip if "self_intersection" in c[3]]  # the synthesiser's deliberate ones
    return {
        "stream": stream,
        "clips": len(recs),
        "frames_checked": int(len(f)),
        "every": every,
        "feet": {
            "max_below_floor_m": round(float(f.max()), 4),
            "p99_m": round(float(np.percentile(f, 99)), 4),
            "frames_past_1cm": int((f > DEPTH).sum()),
        },
        "arms_in_torso": {
            "max_overlap_m": round(float(a.max()), 4),
            "p99_m": round(float(np.percentile(a, 99)), 4),
            "frames_past_1cm_share": round(float((a > DEPTH).mean()), 4),
            "clips_past_1cm": int(sum(c[0] > DEPTH for c in per_clip)),
            "clips_not_tagged_infeasible": len(feasible),
            "of_them_past_1cm": int(sum(c[0] > DEPTH for c in feasible)),
            "clips_tagged_self_intersection": len(tagged),
            "of_them_past_1cm_tagged": int(sum(c[0] > DEPTH for c in tagged)),
            "worst": [
                {"clip": cid, "overlap_m": round(o, 4), "feet_m": round(fd, 4), "tags": list(t)}
                for o, fd, cid, t in worst
            ],
        },
    }


def main(argv=None) -> int:
    from jaxschur.dataset.store import DatasetStore

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, help="a retargeted dataset store")
    p.add_argument("--stream", default="robot", help="robot (retargeted) or curated")
    p.add_argument("--max-clips", type=int, default=0, help="the first N clips (0: all)")
    p.add_argument("--every", type=int, default=2, help="check every k-th frame")
    p.add_argument("--tags", nargs="*", default=[], help="only clips with all these tags (e.g. real feasible)")
    p.add_argument("--preset", default=None, help="results name (default: the store folder's name)")
    p.add_argument("--results-dir", default=None)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if args.every < 1:
        p.error("--every must be >= 1")
    with DatasetStore.open(args.data) as store:
        row = check_store(store, args.stream, args.max_clips, args.every, tuple(args.tags))
    from pathlib import Path

    preset = args.preset or Path(args.data).name
    path = results.record_run(RESULTS_NAME, {**results.run_header(preset), **row}, args.results_dir)
    print(
        f"{preset}: {row['clips']} clips, {row['frames_checked']} frames; feet below the floor max "
        f"{100 * row['feet']['max_below_floor_m']:.1f} cm; arms in the torso max "
        f"{100 * row['arms_in_torso']['max_overlap_m']:.1f} cm, past 1 cm in "
        f"{100 * row['arms_in_torso']['frames_past_1cm_share']:.1f}% of frames, "
        f"{row['arms_in_torso']['clips_past_1cm']} clips ({row['arms_in_torso']['of_them_past_1cm']} of the "
        f"{row['arms_in_torso']['clips_not_tagged_infeasible']} not tagged infeasible) -> {path}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
