"""What a person sees: the shipped models on eight fixed prompts, each beside its nearest dataset clip.

Command:   python -m experiments.prompt_sheet --data STORE [--generator assets/generator] [--out docs/FILE.png]
           [--seconds 6] [--seed 0] [--frames 6]
Runtime:   about 15 s a prompt on the 2-core CPU once the compile cache holds the programs (the first call
           traces and compiles for a minute or two).
Writes:    one image (JPEG by default, a tenth of the PNG's size): per prompt a row of stills of the generated motion (IK on, as `generate` writes it) and,
           beside it, the retargeted train clip of STORE whose caption is nearest the prompt (cosine of the
           text encoder's sentence embeddings), captioned with that clip's caption and the similarity.

The prompts cover locomotion, arm gestures, whole-body motion, an abstract prompt and "A, then B"
(#35 item 7). Nearest by caption, not by motion: the dataset clip shows what the training data says
that prompt looks like.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

PROMPTS = (
    "a person walks forward",
    "a person jogs in a circle to the left",
    "a person waves with the right hand",
    "a person raises both arms overhead",
    "a person squats down twice",
    "a person jumps forward",
    "a person is happy",
    "a person walks forward, then waves with the right hand",
)


def nearest_clips(store, encoder, prompts, split: str = "train") -> list[tuple[str, str, float]]:
    """Per prompt (clip id, caption, cosine) of the split's retargeted clip whose caption embeds nearest."""
    pairs = [(r.id, c) for r in store.clips(split=split, stream="robot") for c in r.captions]
    if not pairs:
        raise ValueError(f"{store.root}: no captioned {split} clips with robot motion")
    captions = sorted({c for _, c in pairs})
    emb = encoder.embed(captions)  # (N, D), unit norm
    first = {}
    for cid, c in pairs:
        first.setdefault(c, cid)
    sims = encoder.embed(list(prompts)) @ emb.T  # (P, N)
    out = []
    for row in sims:
        i = int(np.argmax(row))
        out.append((first[captions[i]], captions[i], float(row[i])))
    return out


def main(argv=None) -> int:
    import cv2

    from jaxschur.core.compile_cache import compile_cache
    from jaxschur.core.io import atomic_write
    from jaxschur.dataset.store import DatasetStore
    from jaxschur.generate.cli import DEFAULT_GENERATOR
    from jaxschur.generate.pipeline import TextToMotion
    from jaxschur.render import contact_sheet

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, help="retargeted dataset store for the nearest clips")
    p.add_argument("--generator", default=str(DEFAULT_GENERATOR))
    p.add_argument("--out", default="docs/shipped_generator_prompts.jpg", help="a .jpg (quality 85) or .png")
    p.add_argument("--seconds", type=float, default=6.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--frames", type=int, default=6, help="stills per motion")
    args = p.parse_args(argv)

    with compile_cache():
        t2m = TextToMotion.load(args.generator)
        with DatasetStore.open(args.data) as store:
            near = nearest_clips(store, t2m.encoder, PROMPTS)
            data = [store.load_robot(cid) for cid, _, _ in near]
        tokens = t2m.tokens(list(PROMPTS), seconds=args.seconds, seed=args.seed)
        rows = []
        with tempfile.TemporaryDirectory() as tmp:
            for i, (prompt, toks, (cid, caption, sim), clip) in enumerate(zip(PROMPTS, tokens, near, data)):
                sheets = []
                gen_title = f"generated: {prompt}" if len(toks) else f"generated: {prompt} (no tokens: END first)"
                for j, (motion, title) in enumerate(
                    [
                        (t2m.motion(toks, (prompt,)) if len(toks) else None, gen_title),
                        (clip, f"nearest dataset clip ({cid}, cosine {sim:.2f}): {caption}"),
                    ]
                ):
                    if motion is None:
                        continue
                    if motion.num_frames > int(args.seconds * motion.fps):  # the same span as the generated one
                        motion = motion.slice(0, int(args.seconds * motion.fps))
                    path = Path(tmp) / f"{i}_{j}.png"
                    contact_sheet(motion, path, frames=args.frames, size=(200, 220), columns=args.frames, title=title)
                    sheets.append(cv2.imread(str(path)))
                height = max(s.shape[0] for s in sheets)
                sheets = [np.pad(s, ((0, height - s.shape[0]), (0, 12), (0, 0)), constant_values=255) for s in sheets]
                rows.append(np.concatenate(sheets, axis=1))
                print(f"{prompt!r}: {len(toks)} tokens; nearest {cid} ({sim:.2f}) {caption!r}", flush=True)
        width = max(r.shape[1] for r in rows)
        grid = np.concatenate(
            [np.pad(r, ((0, 12), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows], axis=0
        )

    def write(tmp: str) -> None:
        if not cv2.imwrite(tmp, grid, [cv2.IMWRITE_JPEG_QUALITY, 85]):
            raise RuntimeError(f"opencv could not write {args.out}")

    atomic_write(args.out, write, suffix=Path(args.out).suffix or ".png")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
