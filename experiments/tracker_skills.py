"""Which motions can the tracker do? One action of the synthesiser at a time, rolled out by the policy.

Command:   python -m experiments.tracker_skills [--policy assets/tracker] [--clips-per-action 4]
           [--actions walk jog ...] [--engine cpu|mjx] [--seed 7] [--preset NAME] [--per-clip FILE]
Runtime:   85 s on the 2-core CPU (idle) for all 45 actions x 4 clips with the C MuJoCo engine, ~40 s
           of it retargeting's compile; --engine mjx compiles the MJX rollout instead (~1 min on CPU).
Expected:  a policy that has learned whole-body tracking does every action; one short of training
           does the arm gestures and the calm whole-body actions first and the dynamic locomotion
           (runs, hops, spins) last. The held-out success of `tracker evaluate` is roughly the
           product of these per-action rates over a clip's 1-4 actions, so this table says which
           motion kinds hold it down.
Writes:    results/tracker_skills.json: the policy's env steps; per action {action, category, clips, success_rate,
           tracked_fraction (mean share of each clip's frames tracked before a failure),
           failure_s_median, fell, drifted}, per category the same totals, and per ground-speed band
           (`per_speed`: the clips that travel, by `jaxschur.tracker.evaluate.ground_speed`, the
           median speed over the ground of their moving 1 s windows, in `SPEED_BANDS` m/s) the same
           totals again. The per-clip rows (`--per-clip`) carry each clip's `ground_speed`.

Each clip is `synth.make_action_clip(cfg, index, (action,))`: a body and the action's parameters
drawn from (seed, index), no defect, starting from the standing blend as every synthetic clip
does; the clips are retargeted by #5's IK in one batch (`retarget.pipeline.retarget_clips`) and
rolled out from frame 0 with the evaluation settings (no noise, no pushes, nominal model), exactly
as `tracker evaluate` rolls out the held-out clips. Indices are disjoint per action
(action k of `synth.ACTION_NAMES` uses indices 10^6 + k * clips_per_action + i), far above the dataset stores'
(index < 10^6 for any store under ~2,700 h), so no clip is one the policy trained on.
"""

from __future__ import annotations

import argparse
import json
import logging

import numpy as np

from jaxschur import results
from jaxschur.tracker import ASSET_DIR
from jaxschur.tracker.evaluate import ground_speed

RESULTS_NAME = "tracker_skills.json"
FIRST_INDEX = 1_000_000
SPEED_BANDS = (0.1, 0.5, 0.8, 1.1)  # m/s: band edges of `per_speed` (the last band is open)


def band_names(bands=SPEED_BANDS) -> list[str]:
    """The `band` names of `by_speed`'s rows: "lo-hi" m/s, the last ">=lo"."""
    return [f"{lo:g}-{hi:g}" for lo, hi in zip(bands, bands[1:])] + [f">={bands[-1]:g}"]


def make_clips(actions, clips_per_action: int, seed: int):
    """[(action, HumanClip)] for every action, clips_per_action each."""
    from jaxschur.human import synth

    cfg = synth.SynthConfig(seed=seed)
    out = []
    for name in actions:
        k = synth.ACTION_NAMES.index(name)  # an action's clips do not depend on which others are probed
        for i in range(clips_per_action):
            clip, _ = synth.make_action_clip(cfg, FIRST_INDEX + k * clips_per_action + i, (name,))
            out.append((name, clip))
    return out


def by_speed(per_clip: list[dict], bands=SPEED_BANDS) -> list[dict]:
    """Per-clip rows (with "ground_speed") of the clips that move -> totals per speed band
    [bands[i], bands[i+1]) m/s, the last band open-ended; bands with no clip are left out."""
    out = []
    for lo, hi, name in zip(bands, (*bands[1:], None), band_names(bands)):
        rs = [r for r in per_clip if r["ground_speed"] >= lo and (hi is None or r["ground_speed"] < hi)]
        if rs:
            out.append(
                {
                    "band": name,
                    "min_mps": lo,
                    "max_mps": hi,
                    "actions": sorted({r["action"] for r in rs}),
                    **summarise(rs),
                }
            )
    return out


def summarise(rows: list[dict]) -> dict:
    """Per-clip rows {success, tracked_fraction, failure_s, failure} -> totals."""
    fails = [r for r in rows if not r["success"]]
    return {
        "clips": len(rows),
        "success_rate": float(np.mean([r["success"] for r in rows])) if rows else float("nan"),
        "tracked_fraction": float(np.mean([r["tracked_fraction"] for r in rows])) if rows else float("nan"),
        "failure_s_median": float(np.median([r["failure_s"] for r in fails])) if fails else None,
        "fell": sum(r["failure"] == "fell" for r in fails),
        "drifted": sum(r["failure"] == "drifted" for r in fails),
    }


def skills(per_clip: list[dict]) -> tuple[list[dict], list[dict]]:
    """Per-clip rows (with "action", "category") -> (per-action rows, per-category rows), in the
    order the actions and categories first appear."""
    by_action: dict[str, list] = {}
    by_cat: dict[str, list] = {}
    for r in per_clip:
        by_action.setdefault(r["action"], []).append(r)
        by_cat.setdefault(r["category"], []).append(r)
    actions = [{"action": a, "category": rs[0]["category"], **summarise(rs)} for a, rs in by_action.items()]
    cats = [{"category": c, **summarise(rs)} for c, rs in by_cat.items()]
    return actions, cats


def run(policy_dir: str, actions, clips_per_action: int, seed: int, engine: str, threads: int | None) -> dict:
    from jaxschur.curate.rollout import CurateConfig, curate_motions, evaluate_cpu
    from jaxschur.human.synth import ACTIONS
    from jaxschur.retarget.pipeline import retarget_clips
    from jaxschur.tracker.policy import load_policy

    policy = load_policy(policy_dir)
    made = make_clips(actions, clips_per_action, seed)
    retargeted = retarget_clips([c for _, c in made])
    items = [(r.clip_id, r.motion) for r in retargeted]
    if engine == "cpu":
        res = evaluate_cpu(policy, items, threads=threads)
    else:
        res = curate_motions(policy, items, CurateConfig())
    per_clip = []
    for (name, clip), rr, cr in zip(made, retargeted, res):
        fps = rr.motion.fps
        per_clip.append(
            {
                "id": cr.clip_id,
                "action": name,
                "category": ACTIONS[name].category,
                "seconds": clip.duration,
                "caption": clip.captions[0] if clip.captions else "",
                "success": bool(cr.success),
                "tracked_fraction": cr.tracked_frames / max(cr.num_frames, 1),
                "failure_s": cr.tracked_frames / fps,
                "failure": None if cr.failure is None else cr.failure["mode"],
                "mpkpe": float(cr.mpkpe),
                "unreachable": bool(rr.unreachable),
                "ground_speed": ground_speed(rr.motion.root_pos, fps),
            }
        )
    by_action, by_cat = skills(per_clip)
    return {
        "per_action": by_action,
        "per_category": by_cat,
        "per_speed": by_speed(per_clip),
        "overall": summarise(per_clip),
        "per_clip": per_clip,
        "env_steps": int(policy.env_steps),
    }


def main(argv=None) -> int:
    from jaxschur.human.synth import ACTION_NAMES

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--policy", default=str(ASSET_DIR), help="tracker policy folder (default: the shipped one)")
    p.add_argument(
        "--actions",
        nargs="+",
        default=list(ACTION_NAMES),
        choices=list(ACTION_NAMES),
        metavar="ACTION",
        help="synthesiser actions to probe (default: all 45)",
    )
    p.add_argument("--clips-per-action", type=int, default=4)
    p.add_argument("--seed", type=int, default=7, help="synthesiser seed of the probe clips")
    p.add_argument(
        "--engine",
        choices=("cpu", "mjx"),
        default="cpu",
        help="cpu: C MuJoCo on the host's cores (the sim-to-sim engine); mjx: the curation rollout",
    )
    p.add_argument("--threads", type=int, default=None, help="C MuJoCo threads (default: all cores)")
    p.add_argument("--preset", default=None, help="results row name (default: the policy folder's name + engine)")
    p.add_argument(
        "--per-clip",
        default=None,
        metavar="FILE",
        help="also write a JSON line per clip (id, action, caption, seconds, success, tracked share, failure)",
    )
    p.add_argument("--results-dir", default=None)
    args = p.parse_args(argv)
    if args.clips_per_action < 1:
        p.error("--clips-per-action must be at least 1")
    logging.basicConfig(level=logging.WARNING)
    from pathlib import Path

    out = run(args.policy, args.actions, args.clips_per_action, args.seed, args.engine, args.threads)
    preset = args.preset or f"{Path(args.policy).name}-{args.engine}"
    header = results.run_header(preset)
    row = {
        **header,
        "policy": args.policy,
        "env_steps": out["env_steps"],
        "engine": args.engine,
        "seed": args.seed,
        "clips_per_action": args.clips_per_action,
        **{k: out[k] for k in ("overall", "per_category", "per_action", "per_speed")},
    }
    path = results.record_run(RESULTS_NAME, row, Path(args.results_dir) if args.results_dir else None)
    if args.per_clip:
        from jaxschur.core.io import atomic_write_text

        atomic_write_text(args.per_clip, "".join(json.dumps(r) + "\n" for r in out["per_clip"]))
    for r in sorted(out["per_action"], key=lambda r: (-r["success_rate"], -r["tracked_fraction"])):
        print(
            f"{r['action']:16s} {r['category']:11s} {r['success_rate']:.2f} tracked {r['tracked_fraction']:.2f} "
            f"fell {r['fell']} drifted {r['drifted']}"
        )
    for r in out["per_category"]:
        print(
            f"[{r['category']}] {r['clips']} clips: success {r['success_rate']:.3f}, tracked {r['tracked_fraction']:.3f}"
        )
    for r in out["per_speed"]:
        print(
            f"[{r['band']} m/s] {r['clips']} moving clips: success {r['success_rate']:.3f}, "
            f"tracked {r['tracked_fraction']:.3f} ({', '.join(r['actions'])})"
        )
    print(f"-> {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
