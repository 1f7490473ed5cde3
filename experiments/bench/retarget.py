"""Our batched LM retargeting against mink (the IK library behind GMR) on the same targets.

Command:   python -m experiments.bench.retarget [--clips 64] [--mink-frames 600] [--lanes 64]
           (mink comes from `pip install mink`; without it only our side runs)
Runtime:   ~2 min on the 2-core CPU (compile ~40 s); ~3 min on one H100 with --clips 4096 --lanes 4096.
Expected:  similar keypoint error (ours a few mm, limits never violated), ours >= 30x mink's
           frames/s on the CPU and over 1e6 frames/s on one H100 at thousands of lanes. Measured on the
           2-core CPU (2026-12-13, arrow-structured solve, lanes split over 2 CPU devices): 106K frames/s
           against mink's 902 (117x), 2.30 mm against 2.55 mm; before the arrow solve 13K (17.5x).
With --store-hours H the run also builds an H-hour synthetic store and times `data retarget` on it
(store_frames_per_s, and bench_vs_store: how many times faster the bench's solve is).
Writes:    results/bench_retarget.json (frames, ours/mink frames/s, mean error, limit violations,
           plus foot penetration and jerk; phase_s: wall seconds of the timed run's phases, first
           frames / host packing / windows (transfers included) / unpacking; device_window_s: one
           window's solve on inputs already on the device, and device_only_frames_per_s = lanes x
           window / that, the solve's ceiling without host work).

Targets: synthetic human clips (`human/synth.py`, feasible only) through `retarget/calibrate.py`,
so both solvers see identical keypoint targets. mink: one FrameTask per keypoint (a site at the
keypoint offset; position cost 1, orientation cost 0.2 on pelvis and thorax as ours), a posture
task towards the standing pose (cost 0.02), configuration limits, daqp, 3 iterations per frame
warm-started from the previous frame (DESIGN.md's baseline: ~1,400 frames/s here). Errors are
measured on the raw IK output (before smoothing / height correction), by the same FK.
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import numpy as np

from jaxschur import results
from jaxschur.retarget import calibrate, ik, pipeline
from jaxschur.robot import constants as C
from jaxschur.robot.keypoints import KEYPOINT_NAMES, load_keypoints
from jaxschur.robot.motion import keypoints_for


def human_targets(n_clips: int, seed: int = 0, unique: int | None = None) -> list[dict]:
    """n_clips synthetic clips' targets; with `unique` only that many are synthesised and repeated
    (the synthesiser, not the IK, is the slow part at tens of thousands of clips)."""
    from jaxschur.human import synth

    cfg = synth.SynthConfig(seed=seed, infeasible_share=0.0)
    made = [calibrate.make_targets(c.joints) for c in synth.iter_clips(cfg, 0, min(n_clips, unique or n_clips))]
    return [made[i % len(made)] for i in range(n_clips)]


def metrics(qpos_list: list[np.ndarray], targets: list[dict], fps: float = 30.0) -> dict:
    errs, viol, pen, jerk = [], 0, [], []
    from jaxschur.retarget.postprocess import lowest_foot_point

    for q, t in zip(qpos_list, targets):
        kpos, _ = keypoints_for(q)
        errs.append(np.linalg.norm(kpos - t["kpos"], axis=-1).mean())
        dof = q[:, 7:]
        viol += int(((dof < C.JOINT_LIMITS[:, 0] - 1e-4) | (dof > C.JOINT_LIMITS[:, 1] + 1e-4)).sum())
        pen.append(max(0.0, -float(lowest_foot_point(q).min())))
        if len(q) > 3:
            jerk.append(float(np.abs(np.diff(dof, n=3, axis=0)).mean() * fps**3))
    return {
        "mean_err_m": float(np.mean(errs)),
        "limit_violations": viol,
        "max_penetration_m": float(np.max(pen)),
        "mean_dof_jerk": float(np.mean(jerk)),
    }


def run_mink(targets: list[dict], max_frames: int, iters: int = 3) -> tuple[list[np.ndarray], float, list[dict]]:
    import mink
    import mujoco

    from jaxschur.robot import g1

    spec = mujoco.MjSpec.from_file(str(g1.model_path("g1")))
    kps = load_keypoints()
    for name, body, pos, quat in zip(kps.names, kps.bodies, kps.pos, kps.quat):
        spec.body(body).add_site(name=f"kp_{name}", pos=pos.astype(float), quat=quat.astype(float))
    model = spec.compile()
    config = mink.Configuration(model)
    rot = {"pelvis": 0, "thorax": 1}
    tasks = [
        mink.FrameTask(f"kp_{n}", "site", position_cost=1.0, orientation_cost=0.2 if n in rot else 0.0)
        for n in KEYPOINT_NAMES
    ]
    posture = mink.PostureTask(model, cost=0.02)
    limits = [mink.ConfigurationLimit(model)]
    used, frames, out = [], 0, []
    t0 = time.perf_counter()
    for tgt in targets:
        if frames >= max_frames:
            break
        T = len(tgt["kpos"])
        q0 = np.concatenate([*[np.asarray(a) for a in ik.initial_guess({k: v[0] for k, v in tgt.items()})]])
        config.update(q0.astype(np.float64))
        posture.set_target(C.stand_qpos().astype(np.float64))
        qs = np.zeros((T, 36), np.float32)
        for t in range(T):
            for i, n in enumerate(KEYPOINT_NAMES):
                R = np.eye(3)
                if n in rot:
                    x, z = tgt["kaxes"][t, rot[n]]
                    R = np.stack([x, np.cross(z, x), z], axis=1)
                tasks[i].set_target(
                    mink.SE3.from_rotation_and_translation(mink.SO3.from_matrix(R), tgt["kpos"][t, i].astype(float))
                )
            for _ in range(iters if t else 10 * iters):
                vel = mink.solve_ik(config, [*tasks, posture], 0.02, solver="daqp", damping=1e-3, limits=limits)
                config.integrate_inplace(vel, 0.02)
            qs[t] = config.q
        out.append(qs)
        used.append(tgt)
        frames += T
    return out, frames / (time.perf_counter() - t0), used


def device_window_seconds(targets: list[dict], cfg: pipeline.RetargetConfig, repeats: int = 3) -> float:
    """Median seconds of one `ik.solve_window` call on inputs already on the device (lane i runs
    clip i's first W frames): the solve alone, without host packing or transfers."""
    B, W = min(cfg.lanes, len(targets)), cfg.window
    win = {k: np.stack([t[k][np.minimum(np.arange(W), len(t[k]) - 1)] for t in targets[:B]]) for k in targets[0]}
    sh = pipeline.lane_sharding(B)
    q0, _ = pipeline.solve_first(cfg.ik, {k: v[:, 0] for k, v in win.items()}, sharding=sh)
    put = lambda x: pipeline._put(x, sh)  # noqa: E731
    args = (
        {k: put(v) for k, v in win.items()},
        put(np.arange(W)[None].repeat(B, 0) == 0),
        put(np.ones((B, W), bool)),
        put(np.repeat(np.asarray(q0)[:, None], W, axis=1)),
    )
    times = []
    for _ in range(repeats + 1):  # the first call compiles (or hits the cache)
        carry = (q0 + 0, q0 + 0)
        jax.block_until_ready(carry)
        t0 = time.perf_counter()
        jax.block_until_ready(ik.solve_window(cfg.ik, carry, *args))
        times.append(time.perf_counter() - t0)
    return float(np.median(times[1:]))


def store_retarget(hours: float, bench_fps: float) -> dict:
    """Build a synthetic store of `hours` in a temporary folder and time `retarget_store` on it with the
    product defaults (lanes by device): the end-to-end rate beside the bench's, from the same process."""
    import tempfile

    from jaxschur.dataset import DatasetStore, build
    from jaxschur.human.synth import SynthConfig

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        build(tmp, "synth", SynthConfig(seed=0), hours=hours)
        build_s = time.perf_counter() - t0
        with DatasetStore.open(tmp) as store:
            frames = sum(r.num_frames for r in store.clips())
        t0, phases = time.perf_counter(), {}
        pipeline.retarget_store(tmp, progress=False, timings=phases)
        secs = time.perf_counter() - t0
    return {
        "store_hours": hours,
        "store_build_s": round(build_s, 1),
        "store_retarget_s": round(secs, 1),
        "store_frames": frames,
        "store_frames_per_s": round(frames / secs),
        "bench_vs_store": round(bench_fps / (frames / secs), 2),
        "store_lanes": pipeline.lanes_of(pipeline.RetargetConfig()),
        "store_phase_s": {k: round(v, 2) for k, v in phases.items()},  # retarget_store's timings
    }


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--clips", type=int, default=64)
    p.add_argument("--lanes", type=int, default=64)
    p.add_argument("--window", type=int, default=64)
    p.add_argument("--mink-frames", type=int, default=600)
    p.add_argument("--iters", type=int, default=ik.IKConfig.iters)
    p.add_argument("--w-smooth", type=float, default=ik.IKConfig.w_smooth)
    p.add_argument("--preset", default=None)
    p.add_argument(
        "--unique-clips", type=int, default=None, help="synthesise only N clips and repeat them up to --clips"
    )
    p.add_argument(
        "--metric-clips", type=int, default=None, help="measure errors on the first N clips only (default all)"
    )
    p.add_argument(
        "--store-hours",
        type=float,
        default=0.0,
        help="also time the product path: `data retarget` (retarget_store, default config) of a fresh "
        "synthetic store of this many hours, in the same run",
    )
    p.add_argument(
        "--cpu-devices",
        type=int,
        default=len(os.sched_getaffinity(0)),
        help="CPU host devices the lanes are split over (default: one per core; 1 = one device, XLA's own threads)",
    )
    args = p.parse_args(argv)
    pipeline.use_cpu_devices(args.cpu_devices)  # before any computation; no effect on a GPU
    targets = human_targets(args.clips, unique=args.unique_clips)
    cfg = pipeline.RetargetConfig(
        ik=ik.IKConfig(iters=args.iters, w_smooth=args.w_smooth), lanes=args.lanes, window=args.window
    )
    phases: dict = {}
    ours_fps, _, solved = pipeline.throughput(targets, cfg, phases)
    ours_q = [q for q, _ in solved]
    win_s = device_window_seconds(targets, cfg)
    frames = sum(len(t["kpos"]) for t in targets)
    run = results.run_header(preset=args.preset or f"clips{args.clips}-lanes{args.lanes}")
    run.update(
        frames=frames,
        ours_frames_per_s=round(ours_fps),
        lanes=args.lanes,
        window=args.window,
        iters=args.iters,
        w_smooth=args.w_smooth,
        unique_clips=args.unique_clips or args.clips,
        lane_devices=len(jax.local_devices()) if pipeline.lane_sharding(min(args.lanes, len(targets))) else 1,
        phase_s={k: round(v, 3) for k, v in phases.items()},
        device_window_s=round(win_s, 4),
        device_only_frames_per_s=round(min(args.lanes, len(targets)) * args.window / win_s),
    )
    k = len(targets) if args.metric_clips is None else args.metric_clips
    ours_m = metrics(ours_q[:k], targets[:k])
    try:
        if args.mink_frames <= 0:
            raise ImportError("mink not asked for (--mink-frames 0)")
        mink_q, mink_fps, used = run_mink(targets, args.mink_frames)
        n = len(used)
        ours_same = metrics(ours_q[:n], used)
        mink_m = metrics(mink_q, used)
        run.update(
            mink_frames=sum(len(t["kpos"]) for t in used),
            mink_frames_per_s=round(mink_fps),
            ratio=round(ours_fps / mink_fps, 1),
            ours_mean_err_m=round(ours_same["mean_err_m"], 5),
            mink_mean_err_m=round(mink_m["mean_err_m"], 5),
            ours_limit_violations=ours_same["limit_violations"],
            mink_limit_violations=mink_m["limit_violations"],
            ours_max_penetration_m=round(ours_same["max_penetration_m"], 4),
            mink_max_penetration_m=round(mink_m["max_penetration_m"], 4),
            ours_mean_dof_jerk=round(ours_same["mean_dof_jerk"], 1),
            mink_mean_dof_jerk=round(mink_m["mean_dof_jerk"], 1),
            note="errors on the clips both solved; mink single thread, daqp, 3 iterations/frame",
        )
    except ImportError as e:
        run.update(
            ours_mean_err_m=round(ours_m["mean_err_m"], 5),
            ours_limit_violations=ours_m["limit_violations"],
            note=f"ours only: {e}",
        )
    run.update(ours_all_clips=ours_m)
    if args.store_hours > 0:
        run.update(store_retarget(args.store_hours, ours_fps))
    path = results.record_run("bench_retarget.json", run)
    print({k: v for k, v in run.items() if k not in ("versions",)}, "->", path)


if __name__ == "__main__":
    main()
