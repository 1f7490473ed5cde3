"""Retarget many human clips at once: targets, batched IK in lanes, post-processing, robot motions.

Scheduling: the clips' first frames are solved together (`ik.solve_first`); then every clip is
placed, longest first, on the least loaded of B "lanes", each lane a stream of clips back to back
with a reset flag at each clip start, and the lanes run through `ik.solve_window` W frames at a time,
carrying the last two solutions between windows. Two compiled shapes serve a whole dataset of any
clip lengths, padding is at most one window per lane, and B can be made large enough (thousands) to
fill a GPU. With several local devices (GPUs, or CPU host devices) the lanes are split over them.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxschur.human.skeleton import HumanClip
from jaxschur.retarget import calibrate, ik, postprocess
from jaxschur.robot.motion import Motion


@dataclasses.dataclass(frozen=True)
class RetargetConfig:
    ik: ik.IKConfig = dataclasses.field(default_factory=ik.IKConfig)
    lanes: int = 64  # clips solved side by side (B)
    window: int = 64  # frames per compiled call (W)
    first_chunk: int = 256  # first frames per compiled call
    smooth_sigma: float = 1.0  # frames; 0 disables
    height_correction: bool = True


@dataclasses.dataclass(frozen=True, eq=False)
class RetargetResult:
    clip_id: str
    motion: Motion
    kp_error: np.ndarray  # (T,) mean keypoint distance to the targets, metres (before post-processing)
    calibration: calibrate.Calibration
    unreachable: bool  # mean error above IKConfig.unreachable_m: targets the G1 cannot follow

    @property
    def mean_error(self) -> float:
        return float(self.kp_error.mean())


def _stack(trees: list[dict]) -> dict:
    return {k: np.stack([t[k] for t in trees]) for k in trees[0]}


def _pad_rows(x: np.ndarray, n: int) -> np.ndarray:
    return np.concatenate([x, np.repeat(x[-1:], n - len(x), axis=0)]) if len(x) < n else x


def solve_targets(targets: Sequence[dict], cfg: RetargetConfig, timings: dict | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """IK for a list of per-clip targets (leaves (T_i, ...)). Returns [(qpos (T_i, 36), err (T_i,))].

    `timings`, when given, receives the wall seconds of each phase: "first" (first frames), "pack"
    (lane plan and streams on the host), "windows" (the lanes, transfers included), "unpack".
    Windows are pipelined: window s+1's inputs go to the device and window s-1's results come back
    while window s runs, so host work and transfers overlap the solve.
    """
    n = len(targets)
    if n == 0:
        return []
    icfg = cfg.ik
    clock = time.perf_counter()

    def lap(name):
        nonlocal clock
        if timings is not None:
            now = time.perf_counter()
            timings[name] = timings.get(name, 0.0) + now - clock
            clock = now

    B, W = min(cfg.lanes, n), cfg.window
    # 1) First frames, in fixed chunks (at least one lane count, so a GPU solves them in one call).
    chunk_n = max(cfg.first_chunk, B)
    firsts = _stack([{k: v[0] for k, v in t.items()} for t in targets])
    n_chunks = -(-n // chunk_n)
    # the table the windows read is padded to chunk_n x a power of two rows: few compiled shapes
    q0 = np.zeros((chunk_n * (1 << (n_chunks - 1).bit_length()), 36), np.float32)
    for i in range(0, n, chunk_n):
        chunk = {k: _pad_rows(v[i : i + chunk_n], chunk_n) for k, v in firsts.items()}
        q, _ = solve_first(icfg, chunk, sharding=lane_sharding(chunk_n))
        m = min(chunk_n, n - i)
        q0[i : i + m] = np.asarray(q)[:m]
    lap("first")
    # 2) Pack clips onto lanes, longest first onto the least loaded lane.
    lengths = np.array([len(t["kpos"]) for t in targets])
    load = np.zeros(B, int)
    plan: list[list[int]] = [[] for _ in range(B)]
    for c in np.argsort(-lengths, kind="stable"):
        lane = int(np.argmin(load))
        plan[lane].append(int(c))
        load[lane] += lengths[c]
    total = int(np.ceil(load.max() / W) * W)
    keys = list(targets[0])
    streams = {k: np.zeros((B, total) + targets[0][k].shape[1:], np.float32) for k in keys}
    reset = np.zeros((B, total), bool)
    valid = np.zeros((B, total), bool)
    first_idx = np.zeros((B, total), np.int32)  # at a clip's first frame: the clip's row of q0
    where = {}  # clip -> (lane, start)
    for lane, clips in enumerate(plan):
        t = 0
        for c in clips:
            T = lengths[c]
            for k in keys:
                streams[k][lane, t : t + T] = targets[c][k]
            reset[lane, t] = True
            valid[lane, t : t + T] = True
            first_idx[lane, t] = c
            where[c] = (lane, t)
            t += T
        for k in keys:  # padding copies the last valid target so padded frames stay well posed
            if 0 < t < total:
                streams[k][lane, t:] = streams[k][lane, t - 1]
    lap("pack")
    # 3) Run the lanes window by window, split over the local devices where they divide evenly.
    sharding = lane_sharding(B)
    q0_dev = _put(q0, _replicated(sharding))
    carry = tuple(_put(q0[[p[0] for p in plan]], sharding) for _ in range(2))
    qpos = np.zeros((B, total, 36), np.float32)
    err = np.zeros((B, total), np.float32)

    def inputs(s):
        sl = np.s_[:, s : s + W]
        return ({k: _put(v[sl], sharding) for k, v in streams.items()},
                _put(reset[sl], sharding), _put(valid[sl], sharding), _put(first_idx[sl], sharding))  # fmt: skip

    def fetch(s, out):
        qpos[:, s : s + W], err[:, s : s + W] = np.asarray(out[0]), np.asarray(out[1])

    nxt, pending = inputs(0), None
    for s in range(0, total, W):
        carry, out = ik.solve_window(icfg, carry, *nxt, q0_dev)  # dispatched; runs while the host goes on
        if s + W < total:
            nxt = inputs(s + W)
        if pending is not None:
            fetch(*pending)
        pending = (s, out)
    fetch(*pending)
    lap("windows")
    out = []
    for c in range(n):
        lane, t = where[c]
        T = lengths[c]
        out.append((qpos[lane, t : t + T], err[lane, t : t + T]))
    lap("unpack")
    return out


def use_cpu_devices(n: int | None = None) -> None:
    """Ask for n CPU host devices (default: one per core) so `lane_sharding` can split the lanes
    over the cores. Only possible before JAX starts its backends; later (or off a CPU) a no-op."""
    import os

    n = n or len(os.sched_getaffinity(0))
    try:
        jax.config.update("jax_num_cpu_devices", n)
    except RuntimeError:  # a backend is already up: keep its devices
        pass


def lane_sharding(lanes: int):
    """Lanes split evenly over the local devices (several GPUs, or CPU host devices when JAX is
    started with `jax_num_cpu_devices` > 1), or None for one device. Lanes are independent, so each
    device runs its share with no communication; on a CPU, one single-threaded program per core
    beats one program whose small loops XLA splits over the cores."""
    devices = jax.local_devices()
    if len(devices) < 2 or lanes % len(devices):
        return None
    return NamedSharding(Mesh(np.array(devices), ("lanes",)), PartitionSpec("lanes"))


def _replicated(sharding):
    """A copy on every device of `sharding`'s mesh (None stays None: one device)."""
    return None if sharding is None else NamedSharding(sharding.mesh, PartitionSpec())


def _put(x, sharding):
    return jnp.asarray(x) if sharding is None else jax.device_put(x, sharding)


def solve_first(icfg, chunk, sharding=None):
    return ik.solve_first(icfg, {k: _put(v, sharding) for k, v in chunk.items()})


def finish(clip: HumanClip, qpos: np.ndarray, err: np.ndarray, calib, cfg: RetargetConfig) -> RetargetResult:
    """Post-process one clip's IK solution into a robot Motion."""
    q = postprocess.smooth_qpos(qpos, cfg.smooth_sigma) if cfg.smooth_sigma > 0 else qpos
    if cfg.height_correction:
        q = postprocess.correct_height(q, postprocess.human_contacts(clip.joints, clip.fps))
    motion = Motion.from_qpos(q, fps=clip.fps, text=clip.captions)
    return RetargetResult(clip.clip_id, motion, err, calib, bool(err.mean() > cfg.ik.unreachable_m))


def retarget_clips(clips: Sequence[HumanClip], cfg: RetargetConfig | None = None,
                   progress: Callable[[int], None] | None = None) -> list[RetargetResult]:  # fmt: skip
    """Human clips (any lengths, 30 fps) -> robot motions, in one batched IK pass."""
    cfg = cfg or RetargetConfig()
    calibs = [calibrate.calibrate(c.joints) for c in clips]
    targets = [calibrate.make_targets(c.joints, k) for c, k in zip(clips, calibs)]
    solved = solve_targets(targets, cfg)
    results = []
    for clip, (q, e), k in zip(clips, solved, calibs):
        results.append(finish(clip, q, e, k, cfg))
        if progress:
            progress(1)
    return results


def retarget_clip(clip: HumanClip, cfg: RetargetConfig | None = None) -> RetargetResult:
    return retarget_clips([clip], cfg)[0]


def throughput(targets: Sequence[dict], cfg: RetargetConfig, timings: dict | None = None) -> tuple[float, float, list]:
    """(frames/s of the IK after compilation, seconds, the solutions) for a list of targets: compiles
    on the first lanes' worth of clips, then times the whole list (phase times go to `timings`, see
    `solve_targets`)."""
    solve_targets(targets[: max(1, cfg.lanes)], cfg)  # compile both shapes
    frames = sum(len(t["kpos"]) for t in targets)
    t0 = time.perf_counter()
    out = solve_targets(targets, cfg, timings)
    dt = time.perf_counter() - t0
    return frames / dt, dt, out


def retarget_store(root, cfg: RetargetConfig | None = None, batch_clips: int = 512, progress: bool = True) -> dict:
    """Retarget every clip of a dataset store that has no robot stream yet, and store the motions.

    Committed batch by batch (`DatasetStore.add_robot`), so a killed run resumes where it stopped.
    Each clip's record gets `retarget = {mean_err_m, unreachable}` for curation and filtering.
    """
    from tqdm import tqdm

    from jaxschur.dataset.store import DatasetStore

    cfg = cfg or RetargetConfig()
    store = DatasetStore.open(root, write=True)
    done = {r.id for r in store.clips(stream="robot")}
    todo = [r.id for r in store.clips() if r.id not in done]
    bar = tqdm(total=len(todo), desc="retarget", unit="clip", disable=not progress)
    n_unreachable = 0
    try:
        for i in range(0, len(todo), batch_clips):
            ids = todo[i : i + batch_clips]
            res = retarget_clips([store.load_human(c) for c in ids], cfg, progress=bar.update)
            store.add_robot([(r.clip_id, r.motion) for r in res])
            store.update_clips({r.clip_id: {"retarget": {"mean_err_m": round(r.mean_error, 5), "unreachable": r.unreachable}} for r in res})
            n_unreachable += sum(r.unreachable for r in res)
    finally:
        bar.close()
        store.close()
    return {"retargeted": len(todo), "already_done": len(done), "unreachable": n_unreachable}
