"""Curation throughput: the MJX rollout (policy + physics) beside bare vmapped `mjx.step` of the same
model and batch, and beside C MuJoCo running the same policy on all the machine's cores, in one run.
The batch is the rollout's envs stepping at once (`lanes` per device; each env takes the next clip
when its clip ends or fails), over more clips than envs, as `curate` runs a dataset.

Command:   python -m experiments.bench.curate --preset tiny           (CPU smoke test)
           python -m experiments.bench.curate --preset h100 [--policy assets/tracker] [--impl warp]
Runtime:   tiny: ~2.5 min on the 2-core CPU (MJX compilations of ~30-50 s); h100: ~5.5 min on one
           H100 (compiles 79 s rollout + 46 s bare; the two bare runs share one program; the C
           MuJoCo side runs on the host's 16 cores).
Measured:  one H100 (2026-12-14, tree 80ac58e, jax 0.11.2, the committed policy, 32768 clips of
           4 s, 16384 lanes): curation 411K physics steps/s (82K control steps/s, 274 h of motion
           per 10 min), bare mjx.step of 16384 copies of the standing robot 638K (so 64% of it),
           C MuJoCo with the policy on 16 threads 61K. The bare baseline flatters MJX: its
           constraint solver stops when every env of the batch has converged, which copies of one
           robot at rest do at once. On the 2-core CPU (batch 256) the same mjx.step from 256
           diverse tracking states took 74.6 ms a step against 51.3 ms for identical standing ones
           (69%), about the rollout's share on the H100. So `bare_mjx_clip_states_steps_per_s` (the
           same batch stepped from random frames of the clips, the reference DoF as control) is
           measured beside it; that row has not been run on a GPU yet.
Writes:    results/bench_curate.json: clips, frames, curate_steps_per_s, bare_mjx_steps_per_s,
           bare_mjx_clip_states_steps_per_s, cpu_steps_per_s, cpu_threads, hours_per_10_min
           (+ control-rate steps/s, success rate, compile seconds, impl, batch).

All speeds are *physics* steps per second (one control step is 5 MJX steps of 0.004 s); only
frames that a clip really tracks count (padded frames and frames after a failure do not). Without
`--policy` the policy is the preset's network with a zero output layer (zero residual on the
reference): throughput hardly depends on the weights (a clip that falls ends early and frees its
env for the next one; only the last clips of a chunk leave envs idle).
The C MuJoCo side calls its jitted policy on blocks of `curate.rollout.CPU_BLOCK` (64) clips, one
call per block per control step (from tree 8ecd806; the rows above ran it as one call per step), so
its 256 clips take four small calls where they took one.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from jaxschur import results

PRESETS = {
    # clips per rollout, envs stepping at once per device (bare mjx.step runs that batch), seconds per
    # clip (clip i of n lasts seconds * (1 + i / n)), clips for C MuJoCo, network preset; unique:
    # distinct synthetic clips, repeated to `clips` (synthesising and resampling tens of thousands
    # would take minutes of host time)
    "tiny": {"clips": 4, "lanes": 2, "seconds": 1.0, "unique": 4, "cpu_clips": 2, "bare_steps": 10, "tracker": "mu"},
    "h100": {
        "clips": 32768,
        "lanes": 16384,
        "seconds": 4.0,
        "unique": 512,
        "cpu_clips": 256,
        "bare_steps": 200,
        "tracker": "h100",
    },
}


def zero_policy(tracker_preset: str):
    """The preset's PPO networks with the policy's output layer zeroed (action 0)."""
    import jax
    import jax.numpy as jnp

    from jaxschur.envs.g1.tracking import actor_share, observation_size
    from jaxschur.tracker.policy import TrackerPolicy, init_params
    from jaxschur.tracker.train import get_config

    cfg = get_config(tracker_preset)
    obs = observation_size(cfg.env)
    norm, pol, val = init_params(jax.random.PRNGKey(0), obs, 23, cfg.network, actor_share(cfg.env))
    last = sorted(pol["params"])[-1]
    pol = {"params": {**pol["params"], last: jax.tree.map(jnp.zeros_like, pol["params"][last])}}
    return TrackerPolicy(cfg, (norm, pol, val), obs, 23)


def bare_mjx(impl: str, batch: int, steps: int, starts=(None,)) -> tuple[list[float], float]:
    """([physics steps/s per start], compile s) of `lax.scan` over vmapped `mjx.step` with the control
    held, one compiled program stepping from each start in turn (the starts share their shapes).

    starts: batched `mjx.Data` (batch,) to step from; None: `batch` copies of the G1 standing at its
    stand pose with the stand pose as control, as DESIGN.md's bare numbers were measured."""
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    from jaxschur.envs.g1.base import allow_rank_promotion, mj_model, put_model
    from jaxschur.robot import constants as RC

    sys = put_model(mj_model(), impl)
    rates, compile_s = [], 0.0
    with allow_rank_promotion():

        @jax.jit
        def run(d):
            def body(d, _):
                return jax.vmap(lambda x: mjx.step(sys, x))(d), None

            return jax.lax.scan(body, d, None, length=steps)[0]

        for start in starts:
            if start is None:
                d0 = mjx.make_data(sys).replace(qpos=jnp.asarray(RC.stand_qpos()), ctrl=jnp.asarray(RC.STAND_DOF))
                d0 = mjx.kinematics(sys, d0)
                start = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), d0)
            # every leaf committed to one device: a start mixing committed and uncommitted leaves is
            # another jit cache entry (a second full compile) for the same shapes
            start = jax.device_put(start, jax.devices()[0])
            t = time.perf_counter()
            jax.block_until_ready(run(start))  # the first start compiles (a later one of other shapes would too)
            compile_s = max(compile_s, time.perf_counter() - t)
            t = time.perf_counter()
            jax.block_until_ready(run(start))
            rates.append(batch * steps / (time.perf_counter() - t))
    return rates, compile_s


def clip_states(policy, motions, batch: int, impl: str, seed: int = 0):
    """`batch` envs placed on random frames of random clips of `motions` (the reference's pose and
    velocities, the reference DoF as control): the diverse, moving states the rollout steps, where
    MJX's constraint solver runs more of its iterations than for copies of one robot at rest (its
    loop stops when every env of the batch has converged)."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    from jaxschur.envs.g1.base import allow_rank_promotion
    from jaxschur.envs.g1.reference import ReferenceClips
    from jaxschur.envs.g1.tracking import TrackingEnv, eval_config

    env = TrackingEnv(None, dataclasses.replace(eval_config(policy.config.env), impl=impl))
    clips = ReferenceClips.from_motions(motions, ctrl_dt=env.dt)
    bank = clips.bank()
    rng = np.random.default_rng(seed)
    clip = rng.integers(0, clips.num_clips, batch)
    phase = (rng.random(batch) * np.asarray(clips.length)[clip]).astype(np.int32)
    with allow_rank_promotion():
        init = jax.jit(jax.vmap(lambda c, t, k: env.init_state(bank, c, t, k).pipeline_state))
        return init(jnp.asarray(clip, jnp.int32), jnp.asarray(phase), jax.random.split(jax.random.PRNGKey(seed), batch))


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="tiny", choices=sorted(PRESETS))
    p.add_argument("--policy", default=None, help="a saved tracker (assets/tracker); default: zero-residual policy")
    p.add_argument("--impl", default="jax", help="MJX implementation: jax or warp")
    p.add_argument("--clips", type=int, default=None)
    p.add_argument("--lanes", type=int, default=None, help="envs per device (0: one per clip)")
    p.add_argument("--unique", type=int, default=None, help="distinct synthetic clips, repeated to --clips")
    p.add_argument("--seconds", type=float, default=None)
    p.add_argument("--cpu-clips", type=int, default=None)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--no-record", action="store_true")
    args = p.parse_args(argv)
    pre = dict(PRESETS[args.preset])
    for k in ("clips", "lanes", "seconds", "unique", "cpu_clips"):
        if getattr(args, k) is not None:
            pre[k] = getattr(args, k)

    import jax

    from jaxschur.curate.rollout import CurateConfig, control_lengths, pad_frames, rollout_cpu, rollout_motions
    from jaxschur.envs.g1.reference import synthetic_motions
    from jaxschur.robot import constants as RC
    from jaxschur.tracker.policy import load_policy

    policy = load_policy(args.policy) if args.policy else zero_policy(pre["tracker"])
    n_sub = int(round(policy.config.env.ctrl_dt / 0.004))
    unique = synthetic_motions(min(pre["unique"] or pre["clips"], pre["clips"]), seconds=pre["seconds"])
    motions = [unique[i % len(unique)] for i in range(pre["clips"])]
    pad = pad_frames(control_lengths(motions, policy.config.env.ctrl_dt))
    n_dev = jax.local_device_count()
    lanes = min(pre["lanes"] or pre["clips"], -(-pre["clips"] // n_dev))  # per device (0: one env per clip)
    cfg = CurateConfig(chunk_clips=pre["clips"], lanes=lanes, impl=args.impl, pad_frames=pad)

    t = time.perf_counter()  # compile: the same shapes (clips x pad frames) on 2-frame clips, one step each
    short = synthetic_motions(len(unique), seconds=2 / RC.DEFAULT_FPS)
    rollout_motions(policy, [short[i % len(short)] for i in range(pre["clips"])], cfg)
    compile_s = time.perf_counter() - t
    stats: dict = {}
    rolled = rollout_motions(policy, motions, cfg, stats=stats)
    ctrl_steps_per_s = stats["steps"] / stats["seconds"]
    curate_steps_per_s = ctrl_steps_per_s * n_sub
    print(
        f"curate: {stats['steps']} control steps of {len(motions)} clips in {stats['seconds']:.2f} s "
        f"-> {curate_steps_per_s:,.0f} physics steps/s (compile {compile_s:.0f} s)"
    )

    batch = lanes * n_dev  # the envs stepping at once
    (bare, moving), bare_compile = bare_mjx(
        args.impl, batch, pre["bare_steps"], (None, clip_states(policy, unique, batch, args.impl))
    )
    print(f"bare mjx.step: batch {batch} -> {bare:,.0f} physics steps/s (compile {bare_compile:.0f} s)")
    print(f"bare mjx.step from the clips' frames: batch {batch} -> {moving:,.0f} physics steps/s")

    threads = args.threads or os.cpu_count() or 1
    cpu_motions = motions[: pre["cpu_clips"]]
    rollout_cpu(policy, cpu_motions, threads=threads)  # compile the CPU-side policy and observation
    cpu_stats: dict = {}
    rollout_cpu(policy, cpu_motions, threads=threads, stats=cpu_stats)
    cpu = cpu_stats["physics_steps"] / cpu_stats["seconds"]
    print(f"C MuJoCo + policy: {len(cpu_motions)} clips, {threads} threads -> {cpu:,.0f} physics steps/s")

    changed = "".join(
        f"-{k}{getattr(args, k)}"
        for k in ("clips", "lanes", "seconds", "unique", "cpu_clips")
        if getattr(args, k) is not None
    )  # a preset run with other sizes says so in its name
    run = results.run_header(preset=args.preset + changed + ("" if args.impl == "jax" else f"-{args.impl}"))
    run.update(
        clips=len(motions),
        frames=int(stats["steps"]),
        curate_steps_per_s=curate_steps_per_s,
        bare_mjx_steps_per_s=bare,
        bare_mjx_clip_states_steps_per_s=moving,
        cpu_steps_per_s=cpu,
        cpu_threads=threads,
        hours_per_10_min=ctrl_steps_per_s * policy.config.env.ctrl_dt * 600 / 3600,
        curate_ctrl_steps_per_s=ctrl_steps_per_s,
        curate_success_rate=float(np.mean([r["success"] for r in rolled])),
        curate_compile_s=compile_s,
        bare_compile_s=bare_compile,
        batch=batch,
        per_device_batch=lanes,
        chunk_clips=stats["chunk_clips"],
        unique_clips=len(unique),
        devices=n_dev,
        impl=args.impl,
        cpu_clips=len(cpu_motions),
        policy=args.policy or "zero-residual",
        seconds_per_clip=pre["seconds"],
    )
    if not args.no_record:
        print(f"wrote {results.record_run('bench_curate.json', run)}")
    print({k: (round(v, 3) if isinstance(v, float) else v) for k, v in run.items() if k not in ("versions",)})


if __name__ == "__main__":
    main()
