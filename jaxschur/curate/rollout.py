"""Curation: the tracker rolled out on every clip of a dataset at once, in MJX; and the same in C MuJoCo.

`rollout_bank` is one jitted program over a bank of clips (`jaxschur.envs.g1.reference`): each clip starts on
its frame 0 with the reference's velocities and is stepped by the deterministic policy (the mean
action) until it ends or fails (a fall or a mean keypoint error above 0.5 m: the env's own
termination). Clips are padded to one length and masked: a clip that has ended or failed records no
more frames, an env with no clip left is frozen, and the loop stops when no env is still running
(`lax.while_loop`, so a chunk of short clips costs only its own length).
The clip axis is split with `shard_map` over `jax.devices()`: every device of every process under
jax.distributed (`jaxschur.core.parallel`, docs/multihost.md), the local ones otherwise. Each device
rolls out its own clips on its own share of the bank (no collective inside the loop); every process
builds the same host bank and places only its devices' rows (`parallel.global_array`), and the
results come back to every process with `parallel.to_host` (an all-gather across processes).
Each device steps `lanes` envs at once over its clips: an env whose clip ends or fails takes the
next clip not yet started, so the batch stays full until the clips run out (a fixed batch of one env
per clip would idle every failed env until the longest clip ends). Datasets larger than
`chunk_clips` go through in chunks of that many clips, rounded up to a multiple of the global device
count (the same compiled shape every time; clips are sorted by length, longest first, by a stable
sort: every process sees the same order, and the short clips come last, where envs run out of work;
a chunk's clips are dealt round-robin over the devices, and the host builds and uploads the next
chunk's bank while the devices roll out this one).

Results per clip (`ClipResult`): success (no termination before the clip's last frame), MPJPE (mean
distance of the 30 G1 bodies, by our FK) and MPKPE (mean keypoint distance) between the simulated and
the original motion at the original's frame rate, and the simulated trajectory itself as a `Motion`
at that rate (root pos, root quat, DoF; keypoints by FK). For a failure the metrics cover the frames
before the failure, and `failure` says how it ended (`failure_mode`: the robot fell, or drifted away
upright), read off the last tracked frame, so the jitted rollout carries nothing extra.

`evaluate_cpu` is sim-to-sim: the same policy, observations and termination in C MuJoCo (any
variant: Menagerie's `scene_mjx`, or `scene` with g1.xml's 0.002 s step and kp 500 actuators), the
physics stepped by `mujoco.rollout` on a thread pool, the policy jitted on the CPU.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import math
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from jaxschur.core import parallel
from jaxschur.envs.g1 import constants as EC
from jaxschur.envs.g1.base import allow_rank_promotion
from jaxschur.envs.g1.reference import ReferenceClips
from jaxschur.envs.g1.reference import frame as ref_frame
from jaxschur.envs.g1.tracking import (
    TrackingEnv,
    eval_config,
    fallen,
    frames_ahead,
    keypoint_error,
    observe,
    reset_qvel,
    targets,
)
from jaxschur.robot import constants as RC
from jaxschur.robot import rotations as R
from jaxschur.robot.keypoints import keypoint_fk
from jaxschur.robot.kinematics import forward_kinematics, g1_tree, map_in_chunks
from jaxschur.robot.motion import Motion

CTRL_FPS_ROUND = 50  # pad lengths up to a multiple of this many control frames


@dataclasses.dataclass(frozen=True)
class CurateConfig:
    chunk_clips: int = 8192  # clips per jit call; lower it when the bank does not fit in memory
    lanes: int | None = None  # envs stepping at once per device; an env whose clip ends or fails takes the
    # chunk's next clip, so failures do not idle envs to the end of the loop. None: half of a device's
    # share of the chunk (4096 for the default chunk on one device); 0: one env per clip
    pad_frames: int | None = None  # control frames per clip in the bank; None: the longest clip, rounded up
    impl: str | None = None  # MJX impl ("jax", "warp"); None: the one the policy was trained with
    devices: int | None = None  # devices of each process; None: all (every process's, under jax.distributed)


@dataclasses.dataclass(eq=False)
class ClipResult:
    clip_id: str
    success: bool
    mpjpe: float  # m
    mpkpe: float  # m
    num_frames: int  # the original's frames
    tracked_frames: int  # frames of the original covered before a failure (num_frames on success)
    motion: object | None  # jaxschur.robot.motion.Motion: the simulated trajectory at the original's fps
    failure: dict | None = None  # how a failure ended (`failure_mode`); None on success

    def curation(self) -> dict:
        """JSON-ready fields for `DatasetStore.update_clip(clip_id, curation=...)`."""
        out = {
            "success": bool(self.success),
            "mpjpe": float(self.mpjpe),
            "mpkpe": float(self.mpkpe),
            "tracked_frames": int(self.tracked_frames),
            "num_frames": int(self.num_frames),
        }
        if self.failure is not None:
            out["failure"] = self.failure["mode"]
            if "defects" in self.failure:  # dropped for its human stream (`select.drop_defects`)
                out["defects"] = list(self.failure["defects"])
                out["tracker_failure"] = self.failure["tracker"]
        return out


# A failed clip "fell" when, at its last tracked frame, the pelvis was tipping (its z axis' world-z
# component below FELL_UPRIGHT while the reference's is above it) or sinking (FELL_DROP below the
# reference's pelvis); otherwise it "drifted": upright at the reference's height, its keypoints off
# because the robot as a whole is elsewhere (the root's horizontal offset tells how far).
FELL_UPRIGHT = 0.8
FELL_DROP = 0.15  # m


def _upright_np(quat: np.ndarray) -> np.ndarray:
    """wxyz (..., 4) -> the body z axis' world-z component (1 upright, 0 lying)."""
    q = quat / np.linalg.norm(quat, axis=-1, keepdims=True)
    return 1.0 - 2.0 * (q[..., 1] ** 2 + q[..., 2] ** 2)


def failure_mode(original, sim) -> dict:
    """How a failed rollout ended, from the last frame it tracked (at the original's rate, within a
    frame of the control step that terminated):
    {"mode": "fell" | "drifted", "upright", "drop_m", "root_xy_m", "keypoint_m"} (sim against the
    original at that frame). `sim`: the simulated Motion, cut to the frames tracked."""
    t = sim.num_frames - 1
    up, ref_up = float(_upright_np(sim.root_quat[t])), float(_upright_np(original.root_quat[t]))
    drop = float(original.root_pos[t, 2] - sim.root_pos[t, 2])
    fell = (up < FELL_UPRIGHT <= ref_up) or drop > FELL_DROP
    return {
        "mode": "fell" if fell else "drifted",
        "upright": up,
        "drop_m": drop,
        "root_xy_m": float(np.linalg.norm(sim.root_pos[t, :2] - original.root_pos[t, :2])),
        "keypoint_m": float(np.linalg.norm(sim.keypoint_pos[t] - original.keypoint_pos[t], axis=-1).mean()),
    }


# ----------------------------------------------------------------------------- the MJX rollout


def make_env(policy, impl: str | None = None) -> TrackingEnv:
    """The policy's task in its evaluation form (frame-0 starts, no noise, pushes or randomised model).
    Cached per policy, so repeated calls reuse one compiled rollout."""
    return _make_env(policy, impl)


@functools.lru_cache(maxsize=8)
def _make_env(policy, impl):
    cfg = eval_config(policy.config.env)
    if impl is not None:
        cfg = dataclasses.replace(cfg, impl=impl)
    return TrackingEnv(None, cfg)


def make_mesh(devices: int | None = None) -> Mesh:
    """1-D mesh "clips" over `jax.devices()` (every process's devices; one process: its own), keeping
    the first `devices` of each process (None: all), so every process keeps a share of the clips."""
    devs, taken = [], {}
    for d in jax.devices():
        taken[d.process_index] = taken.get(d.process_index, 0) + 1
        if devices is None or taken[d.process_index] <= devices:
            devs.append(d)
    return Mesh(np.asarray(devs), ("clips",))


REFILLS_PER_STEP = 16  # at most lanes / this many envs take a new clip in one step (the rest wait a step)


def _local_rollout(env: TrackingEnv, policy, lanes: int | None, params, bank):
    """One device's clips: bank leaves (C, T, ...). Returns qpos (C, T, 36), success (C,), tracked (C,).

    `lanes` envs step at once (None: one per clip). Lane i starts on clip i; a lane whose clip ends
    or fails takes the next clip not yet started (the bank's order), placed on its frame 0, so a
    failure frees its env for another clip instead of idling it to the end of the loop. At most
    ceil(lanes / REFILLS_PER_STEP) lanes are placed per step (placing costs kinematics and
    observations for every lane it covers); a lane freed beyond that waits for the next step. A
    one-frame clip is not stepped: it succeeds with its frame 0 alone."""
    C, T = bank["qpos"].shape[:2]
    L = min(lanes or C, C)
    K = -(-L // REFILLS_PER_STEP)
    length = bank["length"]
    key = jax.random.PRNGKey(0)
    place = jax.vmap(lambda c: env.init_state(bank, c, 0, key))
    step = jax.vmap(lambda s, a: env.step_with(bank, s, a))
    state = place(jnp.arange(L, dtype=jnp.int32))
    traj = jnp.zeros((C, T, RC.QPOS_SIZE), jnp.float32).at[:L, 0].set(state.pipeline_state.qpos)
    tracked = jnp.ones(C, jnp.int32)  # control frames reached, frame 0 included
    success = jnp.zeros(C, bool)
    active = jnp.ones(L, bool)  # lanes holding a clip

    def where(mask, a, b):
        return jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - 1)), a, b)

    def body(carry):
        nxt, state, active, traj, tracked, success = carry
        clip = state.info["clip"]
        new = step(state, policy.act(params, state.obs))
        instant = active & (length[clip] <= 1)  # nothing to track past frame 0
        failed = active & ~instant & (new.info["terminated"] > 0)
        ok = active & ~instant & ~failed
        phase = new.info["phase"]  # the frame this step reached
        row = jnp.where(ok, clip, C)  # C: out of range, dropped
        traj = traj.at[row, phase].set(new.pipeline_state.qpos, mode="drop")
        tracked = tracked.at[row].add(1, mode="drop")
        reached = (ok & (phase >= length[clip] - 1)) | instant
        success = success.at[jnp.where(reached, clip, C)].set(True, mode="drop")
        state = jax.tree.map(functools.partial(where, ok), new, state)  # ended lanes stay frozen
        active = active & ~(failed | reached)
        # the first K free lanes (lane order) take the next clips, rank r -> clip nxt + r
        free = ~active
        rank = jnp.cumsum(free) - 1
        take = free & (rank < K) & (nxt + rank < C)
        n = jnp.sum(take, dtype=jnp.int32)
        lane = jnp.nonzero(take, size=K, fill_value=L)[0]  # (K,), L: none (dropped)
        new_clip = nxt + jnp.arange(K, dtype=jnp.int32)
        fresh = place(jnp.where(jnp.arange(K) < n, new_clip, 0))
        state = jax.tree.map(lambda s, f: s.at[lane].set(f, mode="drop"), state, fresh)
        traj = traj.at[jnp.where(jnp.arange(K) < n, new_clip, C), 0].set(fresh.pipeline_state.qpos, mode="drop")
        active = active.at[lane].set(True, mode="drop")
        return nxt + n, state, active, traj, tracked, success

    carry = (jnp.asarray(L, jnp.int32), state, active, traj, tracked, success)
    _, _, _, traj, tracked, success = jax.lax.while_loop(lambda c: jnp.any(c[2]) | (c[0] < C), body, carry)
    return {"qpos": traj, "success": success, "tracked": tracked}


@functools.lru_cache(maxsize=8)
def _compiled_rollout(env: TrackingEnv, policy, mesh: Mesh, lanes: int | None = None):
    fn = jax.shard_map(
        functools.partial(_local_rollout, env, policy, lanes),
        mesh=mesh,
        in_specs=(P(), P("clips")),
        out_specs=P("clips"),
        check_vma=False,
    )
    return jax.jit(fn)


def rollout_bank(env: TrackingEnv, policy, params, bank: dict, mesh: Mesh, lanes: int | None = None) -> dict:
    """The jitted, sharded rollout of every clip of `bank` (clip count divisible by the mesh size),
    `lanes` envs per device at once (None: all of its clips; fewer: each freed env takes the next clip).

    bank: leaves (C, T, ...), host or jax arrays with the same value on every process; params likewise
    (replicated). Returns numpy qpos (C, T, 36), success (C,), tracked (C,) on every process (a
    collective under jax.distributed: every process calls it with the same bank)."""
    rows, rep = NamedSharding(mesh, P("clips")), NamedSharding(mesh, P())
    assert bank["length"].shape[0] % mesh.devices.size == 0, (bank["length"].shape, mesh.devices.size)
    placed = lambda x: isinstance(x, jax.Array) and x.sharding == rows  # noqa: E731  (rollout_motions placed it)
    bank = jax.tree.map(lambda x: x if placed(x) else parallel.global_array(x, rows), bank)  # this process's rows only
    params = jax.tree.map(lambda x: parallel.global_array(x, rep), params)  # a no-op once placed
    with allow_rank_promotion():
        out = _compiled_rollout(env, policy, mesh, lanes)(params, bank)
    return parallel.to_host(out)


def control_lengths(motions: list, ctrl_dt: float) -> np.ndarray:
    """Each motion's length in control frames (>= 2), frame 0 included."""
    fps = 1.0 / ctrl_dt
    return np.array([max(2, int(round((m.num_frames - 1) * fps / m.fps)) + 1) for m in motions])


def pad_frames(lengths: np.ndarray) -> int:
    """The bank's frames per clip for these control lengths: the longest, rounded up to CTRL_FPS_ROUND."""
    return int(math.ceil(int(np.max(lengths)) / CTRL_FPS_ROUND) * CTRL_FPS_ROUND)


def _chunks(lengths: np.ndarray, chunk: int) -> list[np.ndarray]:
    order = np.argsort(-lengths, kind="stable")
    return [order[i : i + chunk] for i in range(0, len(order), chunk)]


def rollout_motions(
    policy, motions: list, cfg: CurateConfig | None = None, *, env=None, mesh=None, stats: dict | None = None
) -> list[dict]:
    """Roll the policy out on every motion. Returns per motion {"qpos" (L, 36) at the control rate,
    frame 0 included, cut to the frames tracked; "success"; "tracked" (control frames)}. Under
    jax.distributed every process passes the same motions in the same order and gets every result.
    stats (optional dict) receives "seconds", "steps" (env steps of valid frames), "compile_seconds"."""
    cfg = cfg or CurateConfig()
    env = env or make_env(policy, cfg.impl)
    mesh = mesh or make_mesh(cfg.devices)
    n_dev = mesh.devices.size
    ctrl_dt = env.dt
    lengths = control_lengths(motions, ctrl_dt)
    T = cfg.pad_frames or pad_frames(lengths)
    C = min(cfg.chunk_clips, len(motions))
    C = int(math.ceil(C / n_dev) * n_dev)
    lanes = max(1, C // n_dev // 2) if cfg.lanes is None else (cfg.lanes or None)  # per device; None: one per clip
    params = jax.tree.map(lambda x: parallel.global_array(x, NamedSharding(mesh, P())), policy.params)
    out: list[dict | None] = [None] * len(motions)
    t_total, steps, first = 0.0, 0, None
    rows_sharding = NamedSharding(mesh, P("clips"))

    def build(idx):
        """A chunk's bank, on the devices: its clips dealt round-robin over them (the mesh gives device d
        the d-th block of rows), so each device gets long and short clips alike and keeps them longest
        first; the rows that fill the chunk up are copies cut to one frame (not stepped, results unused)."""
        deal = np.arange(C).reshape(-1, n_dev).T.reshape(-1)  # row -> position in the chunk's order
        rows = np.concatenate([idx, np.repeat(idx[-1:], C - len(idx))])[deal]
        real = deal < len(idx)
        clips = ReferenceClips.from_motions([motions[i] for i in rows], ctrl_dt, pad_to=T)
        clips.length[~real] = 1
        host = {"qpos": clips.qpos, "kpos": clips.kpos, "length": clips.length}
        return rows, real, clips.length, {k: parallel.global_array(v, rows_sharding) for k, v in host.items()}

    chunks = _chunks(lengths, C)
    with concurrent.futures.ThreadPoolExecutor(max_workers=1) as pool:  # the next bank is built meanwhile
        pending = pool.submit(build, chunks[0])
        for k in range(len(chunks)):
            rows, real, length, bank = pending.result()
            if k + 1 < len(chunks):
                pending = pool.submit(build, chunks[k + 1])
            t0 = time.perf_counter()
            res = rollout_bank(env, policy, params, bank, mesh, lanes)
            dt = time.perf_counter() - t0
            if first is None:
                first = dt
            t_total += dt
            for j in np.flatnonzero(real):
                n = int(res["tracked"][j])
                out[rows[j]] = {
                    "qpos": res["qpos"][j, :n],
                    "success": bool(res["success"][j]),
                    "tracked": n,
                    "length": int(length[j]),
                }
                steps += n - 1
    if stats is not None:
        stats.update(
            seconds=t_total,
            steps=steps,
            first_call_seconds=first,
            chunk_clips=C,
            pad_frames=T,
            lanes=lanes or C // n_dev,
        )
    return out


# ----------------------------------------------------------------------------- back to the clip's rate


def _resample_to(qpos50: np.ndarray, ctrl_fps: float, fps: float, n_frames: int) -> np.ndarray:
    """Control-rate qpos (L, 36) -> the original's frames k / fps that it covers (linear, nlerp quats)."""

    L = qpos50.shape[0]
    span = (L - 1) / ctrl_fps
    n = min(n_frames, int(math.floor(span * fps + 1e-6)) + 1)
    t = np.clip(np.arange(n) * ctrl_fps / fps, 0, L - 1)
    i0 = np.floor(t).astype(int)
    i1 = np.minimum(i0 + 1, L - 1)
    w = (t - i0)[:, None]
    q = qpos50.astype(np.float64).copy()
    q[:, 3:7] = R.quat_continuous(q[:, 3:7])
    out = (1 - w) * q[i0] + w * q[i1]
    out[:, 3:7] /= np.linalg.norm(out[:, 3:7], axis=-1, keepdims=True)
    return out.astype(np.float32)


@functools.cache
def _bodies_fn():
    return jax.jit(jax.vmap(lambda q: forward_kinematics(g1_tree(), q)[0][1:]))


def body_positions(qpos: np.ndarray) -> np.ndarray:
    """(T, 36) -> (T, 30, 3) world positions of the G1 bodies (the world body left out)."""

    return map_in_chunks(_bodies_fn(), np.asarray(qpos, np.float32), 256)


def clip_result(clip_id: str, original, qpos50: np.ndarray, success: bool, ctrl_fps: float) -> ClipResult:
    """Metrics and the simulated Motion of one clip from its control-rate trajectory."""

    q = _resample_to(qpos50, ctrl_fps, original.fps, original.num_frames)
    sim = Motion.from_qpos(q, fps=original.fps, text=original.text)
    n = sim.num_frames
    if success and n < original.num_frames:  # the control-rate span can fall short by a fraction of a frame
        q = np.concatenate([q, np.repeat(q[-1:], original.num_frames - n, axis=0)])
        sim = Motion.from_qpos(q, fps=original.fps, text=original.text)
        n = sim.num_frames
    mpjpe = float(np.linalg.norm(body_positions(q) - body_positions(original.qpos[:n]), axis=-1).mean())
    mpkpe = float(np.linalg.norm(sim.keypoint_pos - original.keypoint_pos[:n], axis=-1).mean())
    return ClipResult(
        clip_id,
        bool(success),
        mpjpe,
        mpkpe,
        original.num_frames,
        n if not success else original.num_frames,
        sim,
        None if success else failure_mode(original, sim),
    )


def curate_motions(
    policy, items: list[tuple[str, object]], cfg: CurateConfig | None = None, stats: dict | None = None
) -> list[ClipResult]:
    """(clip_id, Motion) pairs -> one ClipResult each (in input order), rolled out in MJX."""
    if not items:
        return []
    ids, motions = zip(*items)
    rolled = rollout_motions(policy, list(motions), cfg, stats=stats)
    ctrl_fps = 1.0 / policy.config.env.ctrl_dt
    return [clip_result(i, m, r["qpos"], r["success"], ctrl_fps) for i, m, r in zip(ids, motions, rolled)]


# ----------------------------------------------------------------------------- sim-to-sim (C MuJoCo)


CPU_BLOCK = 64  # clips per call of the C MuJoCo loop's jitted pieces (see `_cpu_fns`)


@functools.cache
def _cpu_fns(policy, cfg):
    """Jitted (CPU) pieces of the C MuJoCo loop, each called on CPU_BLOCK clips at a time (`clips`:
    their rows in the bank). A fixed block keeps a clip's outcome independent of how many clips run
    beside it: a batched matmul rounds differently per batch size (the policy's actions differ by
    ~3e-6 between batches of 12 and 120), and a rollout at the edge of what the policy can do
    amplifies that into success or failure."""

    offsets = cfg.future_frames

    def init(bank, clips):
        def one(c):
            ref = ref_frame(bank, c, 0, cfg.ctrl_dt)
            return ref["qpos"], reset_qvel(ref)

        return jax.vmap(one)(clips)

    def act(params, bank, phase, clips, qpos, qvel, last_action):
        def obs_one(c, q, v, a):
            kpos, _ = keypoint_fk(q)
            return observe(q, v, kpos, a, frames_ahead(bank, c, phase, offsets, cfg.ctrl_dt), cfg.observe_root_lin_vel)

        obs = jax.vmap(obs_one)(clips, qpos, qvel, last_action)
        action = policy.act(params, obs)
        ref = jax.vmap(lambda c: ref_frame(bank, c, phase + 1, cfg.ctrl_dt)["qpos"])(clips)
        ctrl = jax.vmap(lambda a, r: targets(cfg, a, r[EC.QPOS_DOF :]))(action, ref)
        return ctrl, action

    def check(bank, phase, clips, qpos, qvel):
        def one(c, q, v):
            ref = ref_frame(bank, c, phase, cfg.ctrl_dt)
            kpos, _ = keypoint_fk(q)
            finite = jnp.all(jnp.isfinite(q)) & jnp.all(jnp.isfinite(v))
            return ~finite | (keypoint_error(kpos, ref["kpos"]) > cfg.max_keypoint_error) | fallen(cfg, q, ref["qpos"])

        return jax.vmap(one)(clips, qpos, qvel)

    return jax.jit(init), jax.jit(act), jax.jit(check)


def _in_blocks(fn, n: int, *args, rows=()):
    """fn(*args, block, *(a[block] for a in rows)) for each block of CPU_BLOCK of the n clips (block:
    their indices; the last one filled up with clip 0, whose extra results are cut off): host arrays
    over the n clips, one per output of fn."""
    idx = np.arange(-(-n // CPU_BLOCK) * CPU_BLOCK)
    idx[n:] = 0
    outs = []
    for i in range(0, len(idx), CPU_BLOCK):
        b = idx[i : i + CPU_BLOCK]
        out = fn(*args, jnp.asarray(b, jnp.int32), *(jnp.asarray(np.asarray(a)[b]) for a in rows))
        outs.append(out if isinstance(out, tuple) else (out,))
    res = tuple(np.concatenate([np.asarray(o[k]) for o in outs])[:n] for k in range(len(outs[0])))
    return res if len(res) > 1 else res[0]


def rollout_cpu(
    policy, motions: list, *, variant: str = EC.SCENE_VARIANT, threads: int | None = None, stats: dict | None = None
) -> list[dict]:
    """The MJX rollout's twin in C MuJoCo: same outputs as `rollout_motions`."""
    import mujoco
    from mujoco import rollout as mj_rollout

    from jaxschur.envs.g1.base import mj_model, n_substeps

    cfg = eval_config(policy.config.env)
    model = mj_model(variant)
    nsub = n_substeps(model, cfg.ctrl_dt)
    threads = threads or os.cpu_count() or 1
    cpu = jax.devices("cpu")[0]
    clips = ReferenceClips.from_motions(motions, cfg.ctrl_dt)
    B, T = clips.num_clips, clips.max_frames
    length = clips.length
    with jax.default_device(cpu), allow_rank_promotion():
        init, act, check = _cpu_fns(policy, cfg)
        bank = jax.device_put(clips.bank(), cpu)
        params = jax.device_put(policy.params, cpu)
        qpos, qvel = (np.asarray(x, np.float64) for x in _in_blocks(init, B, bank))
        datas = [mujoco.MjData(model) for _ in range(threads)]
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        state = np.zeros((B, mujoco.mj_stateSize(model, spec)))
        for i in range(B):
            d = datas[0]
            d.qpos[:], d.qvel[:] = qpos[i], qvel[i]
            mujoco.mj_forward(model, d)
            mujoco.mj_getState(model, d, state[i], spec)
        nq, nv = model.nq, model.nv
        traj = np.zeros((B, T, RC.QPOS_SIZE), np.float32)
        traj[:, 0] = qpos
        alive = np.ones(B, bool)
        tracked = np.ones(B, np.int32)
        last_action = np.zeros((B, EC.NUM_DRIVEN), np.float32)
        t0, steps = time.perf_counter(), 0
        with mj_rollout.Rollout(nthread=threads) as pool:
            for t in range(T - 1):
                running = alive & (t + 1 <= length - 1)
                if not running.any():
                    break
                ctrl, action = _in_blocks(
                    act,
                    B,
                    params,
                    bank,
                    jnp.int32(t),
                    rows=(qpos.astype(np.float32), qvel.astype(np.float32), last_action),
                )
                ctrl = ctrl.astype(np.float64)
                ctrl = np.clip(ctrl, model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1])
                out, _ = pool.rollout(model, datas, state, np.repeat(ctrl[:, None], nsub, axis=1), nstep=nsub)
                new = out[:, -1]
                nqpos, nqvel = new[:, 1 : 1 + nq], new[:, 1 + nq : 1 + nq + nv]
                term = _in_blocks(
                    check, B, bank, jnp.int32(t + 1), rows=(nqpos.astype(np.float32), nqvel.astype(np.float32))
                )
                failed = running & term
                ok = running & ~failed
                steps += int(running.sum()) * nsub
                state[ok], qpos[ok], qvel[ok] = new[ok], nqpos[ok], nqvel[ok]
                last_action[ok] = action[ok]
                traj[ok, t + 1] = qpos[ok]
                tracked += ok
                alive &= ~failed
        seconds = time.perf_counter() - t0
    if stats is not None:
        stats.update(seconds=seconds, physics_steps=steps, threads=threads)
    return [
        {"qpos": traj[i, : tracked[i]], "success": bool(alive[i]), "tracked": int(tracked[i]), "length": int(length[i])}
        for i in range(B)
    ]


def evaluate_cpu(
    policy,
    items: list[tuple[str, object]],
    *,
    variant: str = EC.SCENE_VARIANT,
    threads: int | None = None,
    stats: dict | None = None,
) -> list[ClipResult]:
    """Sim-to-sim: ClipResults of the policy run in C MuJoCo on (clip_id, Motion) pairs."""
    if not items:
        return []
    ids, motions = zip(*items)
    rolled = rollout_cpu(policy, list(motions), variant=variant, threads=threads, stats=stats)
    ctrl_fps = 1.0 / policy.config.env.ctrl_dt
    return [clip_result(i, m, r["qpos"], r["success"], ctrl_fps) for i, m, r in zip(ids, motions, rolled)]
