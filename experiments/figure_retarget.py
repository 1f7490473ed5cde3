"""The README's retargeting figure: a synthetic human clip above its retargeted G1, four instants.

Command:   python -m experiments.figure_retarget [--index 0] [--out results/retarget_before_after.png]
Runtime:   ~1 min on the 2-core CPU (IK compile dominates); seconds on a GPU.
Expected:  the G1 (bottom row, MuJoCo render or stick figure without GL) follows the human's
           (top row) pose and heading, feet on the floor.
"""

from __future__ import annotations

import argparse

from jaxschur.human import synth
from jaxschur.render import before_after
from jaxschur.retarget.pipeline import RetargetConfig, retarget_clip


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--index", type=int, default=0, help="synthetic clip index (seed 0, feasible clips)")
    p.add_argument("--out", default="results/retarget_before_after.png")
    args = p.parse_args(argv)
    clip = synth.make_clip(synth.SynthConfig(seed=0, infeasible_share=0.0), args.index)
    res = retarget_clip(clip, RetargetConfig(lanes=1, window=64, first_chunk=1))
    used = before_after(clip, res.motion, args.out)
    print(
        f"{args.out}: '{clip.captions[0]}' ({clip.duration:.1f} s), mean keypoint error "
        f"{100 * res.mean_error:.1f} cm, robot drawn by {used}"
    )


if __name__ == "__main__":
    main()
