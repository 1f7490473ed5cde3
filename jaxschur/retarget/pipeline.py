"""Retarget many human clips at once: targets, batched IK in lanes, post-processing, robot motions.

Scheduling: the clips' first frames are solved together (`ik.solve_first`); then every clip is
placed, longest first, on the least loaded of B "lanes", each lane a stream of clips back to back
with a reset flag at each clip start, and the lanes run through `ik.solve_window` W frames at a time,
carrying the last two solutions between windows. Two compiled shapes serve a whole dataset of any
clip lengths, padding is at most one window per lane, and B can be made large enough (thousands) to
fill a GPU. With several local devices (GPUs, or CPU host devices) the lanes are split over them.

Around the solve everything is vectorised over the batch's frames, back to back, never per clip:
calibration and targets (`calibrate.make_targets` with offsets), smoothing, contacts and height
correction (`postprocess` with offsets), and one FK pass that gives both the keypoints and the
lowest foot point (the height shift moves only the root's z, so the keypoints move with it). On an
accelerator the solve is fast enough that per-clip host work, not the IK, set the pace.
"""

from __future__ import annotations

import dataclasses
import functools
import heapq
import threading
import time
from concurrent.futures import ThreadPoolExecutor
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
    lanes: int = 0  # clips solved side by side (B); 0: `default_lanes()` for the default device
    window: int = 64  # frames per compiled call (W)
    first_chunk: int = 256  # first frames per compiled call
    smooth_sigma: float = 1.0  # frames; 0 disables
    height_correction: bool = True
    foot_lateral: str = "bone"  # "hip": feet placed across the hips by hip width (calibrate.make_targets)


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


def default_lanes() -> int:
    """Lanes that keep the default device busy: 64 on a CPU (split over its host devices), 4096 on
    an accelerator, where a window of 64 lanes is far too small a program to fill it."""
    return 64 if jax.default_backend() == "cpu" else 4096


def lanes_of(cfg: RetargetConfig) -> int:
    """cfg.lanes, or `default_lanes()` where it is 0."""
    return cfg.lanes or default_lanes()


def _stack(trees: list[dict]) -> dict:
    return {k: np.stack([t[k] for t in trees]) for k in trees[0]}


def _pad_rows(x: np.ndarray, n: int) -> np.ndarray:
    return np.concatenate([x, np.repeat(x[-1:], n - len(x), axis=0)]) if len(x) < n else x


def _bucket(n: int) -> int:
    """n rounded up to 3 significant bits (8, 9, ..., 15 x a power of two): the frame tables' sizes
    take few distinct values, so a stream of batches compiles a handful of shapes, padding < 12.5%."""
    if n <= 8:
        return 8
    shift = n.bit_length() - 4
    return -(-n >> shift) << shift


def solve_targets(targets: Sequence[dict], cfg: RetargetConfig, timings: dict | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """IK for a list of per-clip targets (leaves (T_i, ...)). Returns [(qpos (T_i, 36), err (T_i,))].

    The clips' frames go to the device once, concatenated (one table per target leaf); each window
    sends only its (lanes, W) frame indices and validity, gathers its targets on the device and
    scatters its solutions into one device table in clip order, which comes back in one transfer.
    Dispatch is asynchronous, so the host prepares window w + 1 while window w runs.

    `timings`, when given, receives the wall seconds of each phase: "first" (first frames), "pack"
    (lane plan, frame tables to the device), "windows" (the lanes), "unpack" (the solutions back).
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

    B, W = min(lanes_of(cfg), n), cfg.window
    # 1) First frames, in fixed chunks (at least one lane count, so a GPU solves them in one call).
    chunk_n = max(cfg.first_chunk, B)
    n_chunks = -(-n // chunk_n)
    # the table the windows read is padded to chunk_n x a power of two rows: few compiled shapes
    q0 = np.zeros((chunk_n * (1 << (n_chunks - 1).bit_length()), 36), np.float32)
    firsts = _stack([{k: v[0] for k, v in t.items()} for t in targets])
    for i in range(0, n, chunk_n):
        chunk = {k: _pad_rows(v[i : i + chunk_n], chunk_n) for k, v in firsts.items()}
        q, _ = solve_first(icfg, chunk, sharding=lane_sharding(chunk_n))
        m = min(chunk_n, n - i)
        q0[i : i + m] = np.asarray(q)[:m]
    lap("first")
    # 2) Pack clips onto lanes, longest first onto the least loaded lane (ties: the lowest lane).
    lengths = np.array([len(t["kpos"]) for t in targets])
    lane_of, start_of = np.zeros(n, int), np.zeros(n, int)
    heap = [(0, lane) for lane in range(B)]
    for c in np.argsort(-lengths, kind="stable"):
        done, lane = heapq.heappop(heap)
        lane_of[c], start_of[c] = lane, done
        heapq.heappush(heap, (done + int(lengths[c]), lane))
    load = np.zeros(B, int)
    for done, lane in heap:
        load[lane] = done
    total = int(np.ceil(load.max() / W) * W)
    offsets = np.concatenate([[0], np.cumsum(lengths)])
    F = int(offsets[-1])
    # src[lane, t]: the frame (index into the concatenated clips) that lane solves at step t; past
    # its last clip a lane repeats its last frame, marked invalid (it keeps its pose, writes nothing)
    by_lane = np.lexsort((start_of, lane_of))  # clips in (lane, start) order
    src = np.empty((B, total), np.int32)
    lane_frames = np.concatenate([np.arange(offsets[c], offsets[c + 1]) for c in by_lane])  # (F,) in lane order
    pos = np.concatenate([[0], np.cumsum(load)])
    step = np.arange(total)[None, :]
    valid = step < load[:, None]  # (B, total)
    src[:] = lane_frames[np.minimum(pos[:-1, None] + step, pos[1:, None] - 1)]
    Fb = _bucket(F)
    is_first = np.zeros(Fb, bool)
    is_first[offsets[:-1]] = True
    clip_of = np.zeros(Fb, np.int32)
    clip_of[:F] = np.repeat(np.arange(n, dtype=np.int32), lengths)
    sharding = lane_sharding(B)
    rep = _replicated(sharding)
    tables = {}
    for k in targets[0]:
        table = np.empty((Fb,) + targets[0][k].shape[1:], np.float32)
        np.concatenate([t[k] for t in targets], out=table[:F], casting="same_kind")
        table[F:] = table[F - 1]
        tables[k] = _put(table, rep)
    frames = (tables, _put(is_first, rep), _put(clip_of, rep), _put(q0, rep))
    split = () if sharding is None else (sharding.mesh.size,)  # one output slice per device, added up at the end
    q_out = _put(np.zeros(split + (Fb, 36), np.float32), sharding)
    e_out = _put(np.zeros(split + (Fb,), np.float32), sharding)
    scatter = _scatter if sharding is None else _scatter_per_device(sharding.mesh)
    first_of_lane = np.zeros(B, int)
    heads = start_of == 0
    first_of_lane[lane_of[heads]] = np.flatnonzero(heads)
    carry = tuple(_put(q0[first_of_lane], sharding) for _ in range(2))
    lap("pack")
    # 3) Run the lanes window by window, split over the local devices where they divide evenly.
    for s in range(0, total, W):
        carry, q_out, e_out = _window(icfg, carry, q_out, e_out, frames, _put(src[:, s : s + W], sharding),
                                      _put(valid[:, s : s + W], sharding), scatter)  # fmt: skip
    jax.block_until_ready(q_out)
    lap("windows")
    q_all, e_all = np.asarray(q_out), np.asarray(e_out)
    if split:
        q_all, e_all = q_all.sum(0), e_all.sum(0)
    q_all, e_all = q_all[:F], e_all[:F]
    out = [(q_all[offsets[c] : offsets[c + 1]], e_all[offsets[c] : offsets[c + 1]]) for c in range(n)]
    lap("unpack")
    return out


def _window(icfg, carry, q_out, e_out, frames, src, valid, scatter):
    """One window on the device: gather the lanes' targets from the frame tables by src (B, W),
    solve, scatter the valid frames' solutions into q_out (F, 36) / e_out (F,) at their frames (with
    the lanes split over devices: (D, F, ...), one slice per device, `_scatter_per_device`). The
    gather and scatter compile per table size; the solve only once per (B, W)."""
    tgt, reset, q_first = _gather(frames, src, valid)
    carry, (q, e) = ik.solve_window(icfg, carry, tgt, reset, valid, q_first)
    q_out, e_out = scatter(q_out, e_out, src, valid, q, e)
    return carry, q_out, e_out


@jax.jit
def _gather(frames, src, valid):
    tables, is_first, clip_of, q0 = frames
    return {k: v[src] for k, v in tables.items()}, is_first[src] & valid, q0[clip_of[src]]


def _scatter_rows(q_out, e_out, src, valid, q, e):
    rows = jnp.where(valid, src, q_out.shape[0])  # invalid -> out of range, dropped
    return q_out.at[rows].set(q, mode="drop"), e_out.at[rows].set(e, mode="drop")


_scatter = jax.jit(_scatter_rows, donate_argnums=(0, 1))


@functools.lru_cache(maxsize=None)
def _scatter_per_device(mesh):
    """`_scatter` for lanes split over `mesh`: each device writes its own lanes' solutions into its own
    (1, F, ...) slice of q_out / e_out (n_devices, F, ...), with no collective; a frame belongs to one
    lane, so the slices add up to the solution. A replicated q_out would need the lanes' solutions
    all-gathered in every window: on a CPU, host devices share a small thread pool, and that
    collective waited past XLA's 40 s rendezvous timeout and aborted the process (2 cores, 1328 clips)."""
    spec = PartitionSpec("lanes")

    def local(q_out, e_out, src, valid, q, e):
        q_o, e_o = _scatter_rows(q_out[0], e_out[0], src, valid, q, e)
        return q_o[None], e_o[None]

    return jax.jit(jax.shard_map(local, mesh=mesh, in_specs=(spec,) * 6, out_specs=(spec, spec)),
                   donate_argnums=(0, 1))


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


def finish(clips: Sequence[HumanClip], qpos: np.ndarray, err: np.ndarray, offsets: np.ndarray,
           calibs: Sequence[calibrate.Calibration], cfg: RetargetConfig) -> list[RetargetResult]:  # fmt: skip
    """Post-process the clips' IK solutions into robot Motions, all frames at once: qpos (F, 36)
    and err (F,) hold clip i at frames offsets[i]:offsets[i + 1]. Smoothing and height correction
    work per clip (`postprocess` with offsets); one FK pass over every frame gives the keypoints
    and the lowest foot point, and the height shift, a root translation along z, moves the
    keypoints by the same amount (what `Motion.from_qpos` of the shifted qpos would compute)."""
    q = postprocess.smooth_qpos(qpos, cfg.smooth_sigma, offsets) if cfg.smooth_sigma > 0 else np.asarray(qpos, np.float32)
    if not np.isfinite(q).all():
        raise ValueError(f"retargeting gave {int((~np.isfinite(q)).sum())} non-finite qpos values")
    q = np.concatenate([q[:, :3], q[:, 3:7] / np.linalg.norm(q[:, 3:7], axis=-1, keepdims=True), q[:, 7:]], axis=-1)
    # FK chunk by device, not by cfg.lanes: one compiled shape, and a few clips pad a CPU chunk little
    kpos, kquat, low = postprocess.keypoints_and_lowest(q, min(default_lanes(), 1024) * cfg.window)
    if cfg.height_correction:
        fps = np.repeat([c.fps for c in clips], np.diff(offsets))
        joints = np.concatenate([np.asarray(c.joints, np.float32) for c in clips])
        shift = postprocess.height_shift(low, postprocess.human_contacts(joints, fps, offsets), offsets)
        q[:, 2] += shift
        kpos[..., 2] += shift[:, None]
    out = []
    for i, (clip, calib) in enumerate(zip(clips, calibs)):
        a, b = offsets[i], offsets[i + 1]
        motion = Motion(float(clip.fps), q[a:b, :3], q[a:b, 3:7], q[a:b, 7:], kpos[a:b], kquat[a:b]).with_text(clip.captions)
        e = err[a:b]
        out.append(RetargetResult(clip.clip_id, motion, e, calib, bool(e.mean() > cfg.ik.unreachable_m)))
    return out


def retarget_clips(clips: Sequence[HumanClip], cfg: RetargetConfig | None = None,
                   progress: Callable[[int], None] | None = None) -> list[RetargetResult]:  # fmt: skip
    """Human clips (any lengths, 30 fps) -> robot motions, in one batched IK pass."""
    cfg = cfg or RetargetConfig()
    if not clips:
        return []
    results = finish(clips, *_solve_clips(clips, cfg), cfg)
    if progress:
        progress(len(results))
    return results


def _solve_clips(clips: Sequence[HumanClip], cfg: RetargetConfig):
    """Calibration, targets and IK of clips back to back: (qpos (F, 36), err (F,), offsets (n + 1,),
    calibrations), `finish`'s inputs."""
    offsets = np.concatenate([[0], np.cumsum([c.num_frames for c in clips])])
    joints = np.concatenate([np.asarray(c.joints, np.float32) for c in clips])  # (F, 22, 3)
    calibs = calibrate.calibrate_clips(calibrate.human_keypoints(joints), offsets)
    tall = calibrate.make_targets(joints, calibs, cfg.foot_lateral, offsets)
    solved = solve_targets([{k: v[a:b] for k, v in tall.items()} for a, b in zip(offsets[:-1], offsets[1:])], cfg)
    return np.concatenate([q for q, _ in solved]), np.concatenate([e for _, e in solved]), offsets, calibs


def retarget_clip(clip: HumanClip, cfg: RetargetConfig | None = None) -> RetargetResult:
    return retarget_clips([clip], cfg)[0]


def throughput(targets: Sequence[dict], cfg: RetargetConfig, timings: dict | None = None) -> tuple[float, float, list]:
    """(frames/s of the IK after compilation, seconds, the solutions) for a list of targets: solves
    the whole list twice and times the second run (phase times go to `timings`, see
    `solve_targets`); the first compiles every shape the second uses (the frame tables' sizes
    depend on the total frame count)."""
    solve_targets(targets, cfg)
    frames = sum(len(t["kpos"]) for t in targets)
    t0 = time.perf_counter()
    out = solve_targets(targets, cfg, timings)
    dt = time.perf_counter() - t0
    return frames / dt, dt, out


def retarget_store(root, cfg: RetargetConfig | None = None, batch_frames: int | None = None, progress: bool = True) -> dict:
    """Retarget every clip of a dataset store that has no robot stream yet, and store the motions.

    Committed batch by batch (`DatasetStore.add_robot`), so a killed run resumes where it stopped.
    A batch is clips in store order up to `batch_frames` frames (default: 8 windows of every lane,
    at least one shard's worth), so the lanes stay full and few batch shapes compile.
    Each clip's record gets `retarget = {mean_err_m, unreachable, foot_lateral}` for curation and
    filtering (foot_lateral: the `RetargetConfig` setting that made its robot stream).
    """
    from tqdm import tqdm

    from jaxschur.dataset.store import DEFAULT_SHARD_FRAMES, DatasetStore

    cfg = cfg or RetargetConfig()
    store = DatasetStore.open(root, write=True)
    done_recs = list(store.clips(stream="robot"))
    made = {(r.extra.get("retarget") or {}).get("foot_lateral", "bone") for r in done_recs}  # older records: "bone"
    if made - {cfg.foot_lateral}:
        store.close()
        raise ValueError(f"{root}: its robot stream was made with foot_lateral={sorted(made)}, not "
                         f"{cfg.foot_lateral!r}: resume with the same setting, or retarget into a new store")  # fmt: skip
    done = {r.id for r in done_recs}
    todo = [r.id for r in store.clips() if r.id not in done]
    bar = tqdm(total=len(todo), desc="retarget", unit="clip", disable=not progress)
    n_unreachable = 0
    limit = batch_frames or max(8 * lanes_of(cfg) * cfg.window, DEFAULT_SHARD_FRAMES)
    batches, frames = [[]], 0
    for c in todo:
        if batches[-1] and frames + store.record(c).num_frames > limit:
            batches.append([])
            frames = 0
        batches[-1].append(c)
        frames += store.record(c).num_frames
    lock = threading.Lock()  # the store is read (next batch) and written (this one) from two threads

    def finish_and_commit(clips, solved) -> int:
        res = finish(clips, *solved, cfg)
        with lock:
            store.add_robot([(r.clip_id, r.motion) for r in res])
            store.update_clips({r.clip_id: {"retarget": {"mean_err_m": round(r.mean_error, 5), "unreachable": r.unreachable,
                                                          "foot_lateral": cfg.foot_lateral}} for r in res})
        bar.update(len(res))
        return sum(r.unreachable for r in res)

    try:
        # One worker post-processes and commits batch k while this thread builds batch k + 1's
        # targets and runs its IK: host work overlaps the device's. Commits stay in batch order,
        # one at a time, each atomic as before.
        with ThreadPoolExecutor(1) as pool:
            pending = None
            for ids in (b for b in batches if b):
                with lock:
                    clips = [store.load_human(c) for c in ids]
                solved = _solve_clips(clips, cfg)
                if pending is not None:
                    n_unreachable += pending.result()
                pending = pool.submit(finish_and_commit, clips, solved)
            if pending is not None:
                n_unreachable += pending.result()
    finally:
        bar.close()
        store.close()
    return {"retargeted": len(todo), "already_done": len(done), "unreachable": n_unreachable}
