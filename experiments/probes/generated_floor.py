"""Probe: does putting generated motion on the floor (retargeting's height correction) change tracking?

Command:   python -m experiments.probes.generated_floor N   (the shipped generator on N feasible test captions of
           runs/synth4h, the shipped tracker in one MJX rollout of both variants)
Writes:    /tmp/hc_exp.json (per clip); its summary is results/generated_floor.json (measured once, 2-core CPU,
           before `consistent_motion` applied the correction itself: run now, both variants are corrected).
"""

import json
import sys
import time

import numpy as np

from jaxschur.core.compile_cache import compile_cache
from jaxschur.curate.rollout import curate_motions
from jaxschur.curate.select import heldout_clips
from jaxschur.dataset.store import DatasetStore
from jaxschur.generate.pipeline import TextToMotion
from jaxschur.retarget.postprocess import CONTACT_HEIGHT, CONTACT_SPEED, correct_height, lowest_foot_point
from jaxschur.robot.keypoints import KEYPOINT_NAMES
from jaxschur.robot.motion import Motion
from jaxschur.tracker.evaluate import result_row
from jaxschur.tracker.policy import load_policy

N = int(sys.argv[1])
t0 = time.time()


def robot_contacts(m):
    feet = m.keypoint_pos[:, [KEYPOINT_NAMES.index("left_ankle"), KEYPOINT_NAMES.index("right_ankle")]]  # (T, 2, 3)
    h = feet[..., 2]
    low = h < h.min() + CONTACT_HEIGHT
    v = np.concatenate([np.zeros((1, 2)), np.linalg.norm(np.diff(feet[..., :2], axis=0), axis=-1) * m.fps])
    v[0] = v[1] if len(v) > 1 else 0
    return np.any(low & (v < CONTACT_SPEED), axis=1)


with compile_cache():
    policy = load_policy("assets/tracker")
    t2m = TextToMotion.load("assets/generator")
    with DatasetStore.open("runs/synth4h") as store:
        ids = heldout_clips(store, "test", max_clips=N, seed=policy.config.seed)
        prompts = [store.record(i).captions[0] for i in ids if store.record(i).captions]
    toks = t2m.tokens(prompts, seconds=10.0, seed=0)
    raw, fixed, stats = [], [], []
    for i, (p, t) in enumerate(zip(prompts, toks)):
        if not len(t):
            continue
        m = t2m.motion(t, (p,))
        q = np.concatenate([m.root_pos, m.root_quat, m.dof_pos], axis=1)
        c = robot_contacts(m)
        q2 = correct_height(q, c)
        m2 = Motion.from_qpos(q2, fps=m.fps, text=m.text)
        lo1, lo2 = np.asarray(lowest_foot_point(q)), np.asarray(lowest_foot_point(q2))
        stats.append((float(lo1.min()), float(lo2.min()), float(c.mean())))
        raw.append((f"raw-{i}", m))
        fixed.append((f"fix-{i}", m2))
    print("generated", len(raw), "in", round(time.time() - t0), "s", flush=True)
    s = np.array(stats)
    print(
        "lowest point min: raw median %.3f min %.3f; fixed median %.3f min %.3f; contact share %.2f"
        % (np.median(s[:, 0]), s[:, 0].min(), np.median(s[:, 1]), s[:, 1].min(), s[:, 2].mean()),
        flush=True,
    )
    res = curate_motions(policy, raw + fixed)
    rows = [result_row(r, m) for r, (_, m) in zip(res, raw + fixed)]
    n = len(raw)
    out = {}
    for name, rr in (("raw", rows[:n]), ("height_corrected", rows[n:])):
        out[name] = {
            "success": float(np.mean([r["success"] for r in rr])),
            "mpkpe": float(np.mean([r["mpkpe"] for r in rr])),
            "n": len(rr),
        }
    both = [(a["success"], b["success"]) for a, b in zip(rows[:n], rows[n:])]
    out["flips"] = {"raw_only": sum(a and not b for a, b in both), "fixed_only": sum(b and not a for a, b in both)}
    out["per_clip"] = [
        {"prompt": prompts_i, "raw": a["success"], "fixed": b["success"], "raw_low": st[0]}
        for prompts_i, a, b, st in zip([m.text[0] for _, m in raw], rows[:n], rows[n:], stats)
    ]
    print(json.dumps({k: v for k, v in out.items() if k != "per_clip"}), "in", round(time.time() - t0), "s", flush=True)
    json.dump(out, open("/tmp/hc_exp.json", "w"), indent=1)
