"""Throughput of the motion synthesiser: hours of captioned human motion per wall-clock second.

Command:   python -m experiments.bench.data [--hours 300] [--workers 2] [--seed 0]
Runtime:   ~3 min for 300 h on the 2-core CPU with 2 worker processes (~100K frames/s per core, under
           the issue's bar of 300 h in 15 min even on one core). Pure numpy: no accelerator needed.
Expected:  seed 0, 300 h: `clips` = 80,768 (1-4 actions each, ~13 s on average), `hours` = 300.0,
           `seconds` ~150-200 (158 s measured while another process shared the CPU). Clips are
           generated in full (joints, captions, tags, labels) and discarded; only frame counts come
           back from the workers, taken in index order, so the stop point does not depend on workers.
Writes:    results/bench_data.json (keys: hours, seconds, clips; plus frames, frames_per_s, workers).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import time

import numpy as np

from jaxschur.human import synth

CHUNK = 256  # clips per task


def _frames(args) -> np.ndarray:
    """Frame counts of clips [start, stop) of the stream (each clip built in full, then dropped)."""
    cfg, start, stop = args
    return np.array([synth.make_clip_with_labels(cfg, i)[0].num_frames for i in range(start, stop)], np.int64)


def generate(cfg: synth.SynthConfig, hours: float, workers: int) -> tuple[int, int, float]:
    """(clips, frames, wall seconds) to generate clips 0, 1, ... until their duration reaches `hours`."""
    target = hours * 3600.0 * cfg.fps
    clips = frames = 0
    t0 = time.perf_counter()
    max_clips = int(target / cfg.fps) + CHUNK  # every clip lasts at least a second
    chunks = ((cfg, s, s + CHUNK) for s in range(0, max_clips, CHUNK))
    if workers <= 1:
        results = map(_frames, chunks)
        pool = None
    else:
        pool = mp.get_context("fork").Pool(workers)
        results = pool.imap(_frames, chunks)
    try:
        for counts in results:  # in index order, so the stop point is the same for any worker count
            cum = frames + np.cumsum(counts)
            k = int(np.searchsorted(cum, target)) + 1
            if k <= len(counts):
                clips, frames = clips + k, int(cum[k - 1])
                break
            clips, frames = clips + len(counts), int(cum[-1])
    finally:
        if pool is not None:
            pool.terminate()
    return clips, frames, time.perf_counter() - t0


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--hours", type=float, default=300.0)
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    cfg = synth.SynthConfig(seed=args.seed)
    clips, frames, seconds = generate(cfg, args.hours, args.workers)

    from jaxschur import results  # imports jax: only after the worker processes are gone

    run = results.run_header(preset=f"{args.hours:g}h-{args.workers}workers")
    run.update(
        hours=round(frames / cfg.fps / 3600.0, 3),
        seconds=round(seconds, 1),
        clips=clips,
        frames=frames,
        frames_per_s=round(frames / seconds),
        workers=args.workers,
        seed=args.seed,
        infeasible_share=cfg.infeasible_share,
        note="clips built in full (joints, captions, tags, labels), then dropped",
    )
    path = results.record_run("bench_data.json", run)
    print(
        f"{run['hours']:.1f} h = {clips} clips, {frames:,} frames in {seconds:.1f} s "
        f"({frames / seconds:,.0f} frames/s, {args.workers} workers) -> {path}"
    )


if __name__ == "__main__":
    main()
