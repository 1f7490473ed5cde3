"""Score the kinematic captioner against the synthesiser's ground truth, per action.

Command:   python -m experiments.eval_captioner [--clips 300] [--seed 1] [--jitter 0.01]
           python -m experiments.eval_captioner --real     (the real-motion set's dev and heldout clips
                                                             against their hand labels; needs
                                                             `python -m experiments.real_motion fetch`)
Runtime:   ~6 s on the 2-core CPU for 300 clips with the jitter run (2.2 s for the clean pass: ~5 ms
           to caption a clip, ~2,500x real time, plus ~2 ms to synthesise it). Pure numpy: no
           accelerator is used, so the same on an H100 machine.
Expected:  seed 1, 300 feasible clips (765 action segments, 67 min of motion): `accuracy` (mean over
           the 45 actions of the share of true segments found with the right label and side) 0.971,
           lowest reach 0.54 (reaching up looks like raising an arm) and point 0.65 (pointing
           forward looks like raising an arm forward), then sidestep 0.88 and step 0.90 (a slow
           short sidestep and a two-step are alike); precision of the detected segments 0.948; all
           segments of a clip found in 94% of clips. With 1 cm per-joint jitter (recorded under
           `jitter`) 0.962, precision 0.85 (spurious head turns and arm poses). The thresholds were
           set on seeds 5, 7 and 9 (seed 1 was looked at too); the untouched seed 42 with
           --clips 1000 gives 0.979 (point 0.66, reach 0.72, throw 0.87, skip 0.92).
Scoring:   a true segment counts as found when a detected segment of the same synth action name
           overlaps it by >= 0.2 s (or half the true segment), with the same side where the action has
           one (kick, wave, hop, ...) and the same left/right direction for sidesteps, turns, circles,
           spins, leans and head turns. Actions outside the captioner's vocabulary would count as
           missed and are listed under `unsupported` (none are: every synth action has a label).
Real:      `captioner.score_labelled` on assets/real_motion.json: main_accuracy (the body label covering the
           most frames is one of the clip's `actions`; clips whose main action no label names, the dances,
           are left out of it), claim_precision (the detected segments whose label is in the clip's
           `allowed`; "move_around", the captioner saying less, claims nothing), per clip the caption.
           Tuned on dev; heldout is reported.
Writes:    results/captioner.json (keys: accuracy, per_action; plus per_action_label_only, precision,
           segment_accuracy, clip_all_found, clip_sequence_exact, unsupported, jitter, ...).
"""

from __future__ import annotations

import argparse
import time

from jaxschur.human import captioner


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--clips", type=int, default=300)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--jitter", type=float, default=0.01, help="metres of joint noise for the robustness run (0: skip)")
    p.add_argument("--real", action="store_true", help="score the real-motion set against its hand labels instead")
    args = p.parse_args(argv)
    if args.real:
        return real()
    t0 = time.perf_counter()
    score = captioner.evaluate(args.clips, args.seed)
    seconds = time.perf_counter() - t0
    noisy = captioner.evaluate(args.clips, args.seed, jitter_m=args.jitter) if args.jitter > 0 else None

    from jaxschur import results  # imports jax (device name): after the numpy work

    run = results.run_header(preset=f"synth-seed{args.seed}-{args.clips}clips")
    run.update(score, eval_seconds=round(seconds, 2))
    if noisy is not None:
        run["jitter"] = {k: noisy[k] for k in ("jitter_m", "accuracy", "per_action", "precision", "segment_accuracy")}
    path = results.record_run("captioner.json", run)
    worst = sorted(score["per_action"].items(), key=lambda kv: kv[1])[:6]
    print(
        f"accuracy {score['accuracy']:.3f} over {len(score['per_action'])} actions "
        f"({score['true_segments']} segments in {args.clips} clips, {seconds:.1f} s); "
        f"precision {score['precision']:.3f}; lowest: " + ", ".join(f"{n} {a:.2f}" for n, a in worst)
    )
    if noisy is not None:
        print(
            f"with {args.jitter * 100:g} cm joint jitter: accuracy {noisy['accuracy']:.3f}, "
            f"precision {noisy['precision']:.3f}"
        )
    print(f"-> {path}")


def real() -> None:
    from experiments import real_motion
    from jaxschur import results

    doc = real_motion.load_manifest()
    by_id = {f"real-{c['name']}": c for c in doc["clips"]}
    for split in ("dev", "heldout"):
        items = [
            (clip, by_id[clip.clip_id]["actions"], set(by_id[clip.clip_id]["allowed"]))
            for clip in real_motion.clips(doc, split=split)
        ]
        score = captioner.score_labelled(items)
        run = results.run_header(preset=f"real-{split}")
        run.update(score)
        path = results.record_run("captioner.json", run)
        less = sum(r["said_less"] for r in score["per_clip"])
        print(
            f"{split}: main action {score['main_accuracy']} of {score['main_scored']} clips, claim precision "
            f"{score['claim_precision']} over {score['claims']} claims, said less on {less} of {score['clips']} -> {path}"
        )


if __name__ == "__main__":
    main()
