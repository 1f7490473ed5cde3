"""`python -m jaxschur tracker train|export|evaluate` and `python -m jaxschur curate DATASET`."""

from __future__ import annotations

import contextlib
import json
import sys
from pathlib import Path

from jaxschur.tracker import ASSET_DIR


def add_parsers(sub) -> None:
    t = sub.add_parser("tracker", help="train / evaluate the MJX whole-body tracker (Brax PPO)")
    tsub = t.add_subparsers(dest="trk_cmd", required=True)
    tr = tsub.add_parser("train", help="PPO on the store's clean train clips; resumable chunks of <= 9 min")
    tr.add_argument(
        "--data",
        required=True,
        nargs="+",
        metavar="STORE[:SPLIT]",
        help="dataset store(s) (retargeted) whose clips make the training pool, each's train split or the "
        "SPLIT named (train|val|test|all), e.g. runs/synth5h runs/real_dev:all",
    )
    tr.add_argument("--out", default="runs/tracker")
    tr.add_argument("--preset", default="mu", help="mu (CPU smoke) | h100 (thousands of envs on a GPU)")
    tr.add_argument("--chunks", type=int, default=1, help="chunks to run now (0: until the run is done)")
    tr.add_argument("--export", default=None, help="also write the policy here (e.g. assets/tracker)")
    tr.add_argument(
        "--chunk-seconds",
        type=float,
        default=None,
        help="wall-clock budget of this call, compile included (default: the preset's, 540 s for h100)",
    )
    tr.add_argument("--total-steps", type=int, default=None, help="env steps of the whole run (default: the preset's)")
    tr.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="any TrackerConfig field, e.g. env.reward.keypoint_sigma=0.09 (pass the same on every chunk "
        "of a run: a chunk trains with the config of its own command)",
    )
    tr.add_argument(
        "--init",
        default=None,
        help="where --out holds no checkpoint yet: continue from this exported "
        "policy, checkpoint or run dir (its latest checkpoint), e.g. "
        "assets/tracker, instead of from scratch; one trained without "
        "inputs this env adds (env.observe_root_lin_vel, "
        "env.privileged_critic) is widened, the new inputs at zero weight",
    )
    ex = tsub.add_parser(
        "export",
        help="a training run's latest policy -> a policy folder with its training curve (PNG), "
        "or (--format deploy) plain weights + layout a stack loads without JAX",
    )
    src = ex.add_mutually_exclusive_group(required=True)
    src.add_argument("--run", help="training run (tracker train --out)")
    src.add_argument("--policy", help="an exported policy folder (e.g. assets/tracker)")
    ex.add_argument(
        "--out",
        default=None,
        help="destination folder (default: this checkout's assets/tracker; required with --format deploy)",
    )
    ex.add_argument(
        "--format",
        default="jaxschur",
        choices=("jaxschur", "deploy"),
        help="jaxschur: our checkpoint (config.json + params.safetensors, curve.png); "
        "deploy: policy.npz + policy.json (numpy-only, jaxschur/tracker/deploy.py)",
    )
    ev = tsub.add_parser("evaluate", help="held-out success / MPJPE / MPKPE in MJX, and sim-to-sim in C MuJoCo")
    ev.add_argument(
        "--policy",
        default=str(ASSET_DIR),
        help="policy folder (export) or training run (default: the shipped assets/tracker)",
    )
    ev.add_argument("--data", required=True)
    ev.add_argument("--split", default="test", help="train|test|val, or all (a store that is one evaluation set)")
    ev.add_argument("--max-clips", type=int, default=None)
    ev.add_argument(
        "--sim2sim-clips",
        type=int,
        default=32,
        help="held-out clips (spread over the list) also run in C MuJoCo; 0: none",
    )
    ev.add_argument("--no-record", action="store_true", help="print only; do not write results/tracker.json")
    ev.add_argument(
        "--per-clip",
        default=None,
        metavar="FILE.jsonl",
        help="also write one line per held-out clip (id, caption, tags, success, MPJPE, MPKPE, "
        "seconds, tracked_seconds; for a failure how it ended: fell or drifted)",
    )
    t.set_defaults(func=run_tracker)

    c = sub.add_parser("curate", help="replay every clip with the tracker in one MJX rollout, drop failures")
    c.add_argument("data", help="dataset store (retargeted)")
    c.add_argument("--policy", default=str(ASSET_DIR), help="default: the shipped assets/tracker")
    c.add_argument("--chunk-clips", type=int, default=8192, help="clips per rollout call (memory)")
    c.add_argument(
        "--lanes",
        type=int,
        default=None,
        help="envs stepping at once per device; a freed env takes the next clip (default: half of a "
        "device's share of the chunk; 0: one env per clip)",
    )
    c.add_argument("--no-record", action="store_true", help="do not write results/curation.json")
    c.set_defaults(func=run_curate)

    k = sub.add_parser(
        "track",
        help="will the robot do this? the tracker replays motion files in MJX: tracked or where it fell, MPJPE/MPKPE",
    )
    k.add_argument("motions", nargs="+", help="robot motion .npz files (generated, imported, retargeted)")
    k.add_argument("--policy", default=str(ASSET_DIR), help="default: the shipped assets/tracker")
    k.add_argument("--out", default=None, help="the simulated motion .npz (several files: OUT_0.npz, OUT_1.npz, ...)")
    k.add_argument("--video", default=None, help="also render the simulated motion (same numbering)")
    k.add_argument("--json", action="store_true", help="print a JSON list, one object per file, instead of lines")
    k.add_argument(
        "--engine",
        choices=("mjx", "mujoco"),
        default="mjx",
        help="mjx: every file in one batched MJX rollout (GPU or CPU); mujoco: C MuJoCo on the CPU threads, the"
        " sim-to-sim check (same policy, observations and termination)",
    )
    k.set_defaults(func=run_track)


def run_tracker(args) -> int:
    import logging

    from jaxschur import results
    from jaxschur.tracker import train as T

    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        if args.trk_cmd == "train":
            import dataclasses

            from jaxschur.core.config import apply_overrides

            cfg = T.get_config(args.preset)
            over = {
                k: v
                for k, v in (("chunk_seconds", args.chunk_seconds), ("total_steps", args.total_steps))
                if v is not None
            }
            cfg = apply_overrides(dataclasses.replace(cfg, **over), args.set)
            from jaxschur.core import parallel

            # under jax.distributed every process trains (docs/multihost.md); process 0 alone writes
            out = T.train_from_store(args.data, cfg, args.out, chunks=args.chunks or None, init=args.init)
            if parallel.is_main():
                print(
                    json.dumps(
                        {k: out[k] for k in ("env_steps", "train_seconds", "ppo_env_steps_per_s", "done") if k in out}
                    )
                )
                if args.export:
                    print(f"wrote {T.export_policy(args.out, args.export)}")
            parallel.barrier("tracker train: exported")  # no process ends before process 0 wrote
            return 0
        if args.trk_cmd == "export":
            return _export(args, T)
        from jaxschur.dataset.store import DatasetStore
        from jaxschur.tracker.evaluate import evaluate
        from jaxschur.tracker.policy import load_policy

        rows: list = []
        with DatasetStore.open(args.data) as store:
            m = evaluate(
                load_policy(args.policy),
                store,
                split=args.split,
                max_clips=args.max_clips,
                sim2sim_clips=args.sim2sim_clips,
                per_clip=rows,
            )
        print(json.dumps(m, indent=2, default=float))
        if args.per_clip:
            from jaxschur.core.io import atomic_write_text

            atomic_write_text(args.per_clip, "".join(json.dumps(r) + "\n" for r in rows))
            print(f"-> {args.per_clip} ({len(rows)} clips)")
        if not args.no_record:
            run = results.run_header(preset=f"{Path(args.policy).name}-{Path(args.data).name}")
            run.update(m)
            print(f"-> {results.record_run('tracker.json', run)}")
        return 0
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1


def _export(args, T) -> int:
    from jaxschur.tracker.policy import load_policy, save_policy

    if args.format == "deploy":
        if args.out is None:
            print("error: --format deploy needs --out DIR", file=sys.stderr)
            return 2
        from jaxschur.tracker.deploy import export_deploy

        policy = load_policy(args.policy) if args.policy else T.load_latest_policy(args.run)
        dest = export_deploy(policy, args.out)
        print(f"wrote {dest} (policy.npz, policy.json: obs {policy.policy_obs_size}, action {policy.action_size})")
        return 0
    out = args.out or ASSET_DIR
    if args.run:
        dest = T.export_policy(args.run, out)
    else:
        policy = load_policy(args.policy)
        dest = Path(out)
        save_policy(dest, policy)
        T.plot_curve(
            policy.meta.get("history", []), dest / "curve.png", title=f"tracker: {policy.env_steps:,} env steps"
        )
    print(f"wrote {dest} (policy, config.json, curve.png)")
    return 0


def run_curate(args) -> int:
    """Curate the store: per-clip results into clips.jsonl (`curation`), kept trajectories as the
    `curated` stream (the raw `robot` stream stays, for the "without curation" ablation).

    Under jax.distributed (docs/multihost.md) every process runs this on the same store: all of them
    roll out their share of the clips, process 0 alone opens the store for writing and writes it and
    results/curation.json, and the others wait at a barrier until it is done."""
    from jaxschur import results
    from jaxschur.core import parallel
    from jaxschur.curate.rollout import CurateConfig
    from jaxschur.curate.select import curate, summary, write_to_store
    from jaxschur.dataset.store import DatasetStore, StoreError
    from jaxschur.tracker.policy import load_policy

    main = parallel.is_main()
    try:
        policy = load_policy(args.policy)
        with DatasetStore.open(args.data, write=main) as store:  # one writer holds the store's lock
            res = curate(store, policy, CurateConfig(chunk_clips=args.chunk_clips, lanes=args.lanes))
            if main:
                write_to_store(store, res)
                s = summary(res, {r.id: r.tags for r in store.clips()})
    except (ValueError, FileNotFoundError, StoreError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1  # no barrier: a process that fails alone ends the job (JAX's coordination service)
    if main:
        print(json.dumps(s, indent=2, default=float))
        if not args.no_record:
            run = results.run_header(preset=f"{Path(args.policy).name}-{Path(args.data).name}")
            run.update(s)
            print(f"-> {results.record_run('curation.json', run)}")
    parallel.barrier("curate: store and results written")  # no process exits before process 0 wrote
    return 0


def track_rows(policy, paths, engine: str = "mjx") -> list[tuple[dict, object]]:
    """(row, simulated Motion) per motion file: the policy's replay of each, in MJX (one rollout for
    all) or C MuJoCo (engine="mujoco"). row: {"file", "tracked", "engine", then
    `tracker.evaluate.result_row`'s fields but "success"}."""
    from jaxschur.curate.rollout import curate_motions, evaluate_cpu
    from jaxschur.robot.motion import load_motion
    from jaxschur.tracker.evaluate import result_row

    if engine not in ("mjx", "mujoco"):
        raise ValueError(f"engine must be 'mjx' or 'mujoco', got {engine!r}")
    items = [(str(p), load_motion(p)) for p in paths]
    replay = curate_motions if engine == "mjx" else evaluate_cpu
    out = []
    for (path, m), r in zip(items, replay(policy, items)):
        row = result_row(r, m)
        out.append(({"file": path, "tracked": row.pop("success"), "engine": engine, **row}, r.motion))
    return out


def run_track(args) -> int:
    from jaxschur.generate.cli import numbered_path
    from jaxschur.robot.motion import MotionFileError, save_motion
    from jaxschur.tracker.policy import load_policy

    # with --json, stdout is the JSON alone: what the libraries print on the way (MJX's note that warp
    # is missing, progress) goes to stderr
    quiet = contextlib.redirect_stdout(sys.stderr) if args.json else contextlib.nullcontext()
    try:
        with quiet:
            rows = track_rows(load_policy(args.policy), args.motions, args.engine)
    except (ValueError, FileNotFoundError, MotionFileError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    with quiet:  # a video's renderer may print too
        for i, (row, sim) in enumerate(rows):
            out, video = numbered_path(args.out, i, len(rows), ".npz"), numbered_path(args.video, i, len(rows), ".mp4")
            if out:
                save_motion(out, sim)
                row["sim"] = out
            if video:
                from jaxschur.render import render_motion

                render_motion(sim, video)
                row["video"] = video
            if not args.json:
                how = (
                    "tracked to the end"
                    if row["tracked"]
                    else f"{row['failure'] or 'failed'} at {row['tracked_seconds']:.1f} s of {row['seconds']:.1f} s"
                )
                print(
                    f"{row['file']}: {how}; MPJPE {100 * row['mpjpe']:.1f} cm, MPKPE {100 * row['mpkpe']:.1f} cm"
                    + (f" -> {out}" if out else "")
                )
    if args.json:
        print(json.dumps([row for row, _ in rows], indent=2))
    return 0
