"""Retarget many human clips at once: targets, batched IK in lanes, post-processing, robot motions.

Scheduling: the clips' first frames are solved together (`ik.solve_first`); then every clip is
placed, longest first, on the least loaded of B "lanes", each lane a stream of clips back to back
with a reset flag at each clip start, and the lanes run through `ik.solve_window` W frames at a time,
carrying the last two solutions between windows. Two compiled shapes serve a whole dataset of any
clip lengths, padding is at most one window per lane, and B can be made large enough (thousands) to
fill a GPU. With several local devices (GPUs, or CPU host devices) the lanes are split over them.

Around the solve everything runs on the device, over the batch's frames back to back (padded to
a few shapes, `segments`), never per clip: the human joints go down once, calibration and targets
(`calibrate.batch_targets`) stay there for the IK, whose solutions stay there for smoothing, one
FK pass that gives both the keypoints and the lowest foot point, contacts and height correction
(`postprocess` with offsets; the height shift moves only the root's z, so the keypoints move with
it); the motions come back in one transfer. The host reads the human stream, plans the lanes and
writes the robot stream; on an accelerator, where the solve is fast, host work sets the pace.
"""

from __future__ import annotations

import contextlib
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

from jaxschur.core.xla_env import use_patient_cpu_collectives
from jaxschur.dataset.store import DEFAULT_SHARD_FRAMES, DatasetStore
from jaxschur.human.skeleton import HumanClip
from jaxschur.retarget import calibrate, ik, postprocess, segments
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


def solve_targets(
    targets: Sequence[dict], cfg: RetargetConfig, timings: dict | None = None
) -> list[tuple[np.ndarray, np.ndarray]]:
    """IK for a list of per-clip targets (leaves (T_i, ...)). Returns [(qpos (T_i, 36), err (T_i,))].

    The clips' frames are concatenated into one table per target leaf (`solve_tables`), and the
    solutions come back in one transfer. `timings`, when given, receives the wall seconds of each
    phase: "first" (first frames), "pack" (tables, lane plan, to the device), "windows" (the lanes),
    "unpack" (the solutions back).
    """
    if not targets:
        return []
    t0 = time.perf_counter()
    lengths = [len(t["kpos"]) for t in targets]
    offsets = np.concatenate([[0], np.cumsum(lengths)])
    rows = segments.bucket(int(offsets[-1]))
    tables = {k: segments.concat_rows([t[k] for t in targets], rows) for k in targets[0]}
    if timings is not None:
        timings["pack"] = timings.get("pack", 0.0) + time.perf_counter() - t0
    q, e = solve_tables(tables, offsets, cfg, timings)
    t0 = time.perf_counter()
    q, e = np.asarray(q), np.asarray(e)
    out = [(q[a:b], e[a:b]) for a, b in zip(offsets[:-1], offsets[1:])]
    if timings is not None:
        timings["unpack"] = timings.get("unpack", 0.0) + time.perf_counter() - t0
    return out


def solve_tables(tables: dict, offsets: np.ndarray, cfg: RetargetConfig, timings: dict | None = None):
    """IK of clips back to back: tables {leaf: (R, ...)} (numpy or on the device), clip i at rows
    offsets[i]:offsets[i + 1], R >= offsets[-1]. Returns qpos (R, 36) and err (R,) on the device
    (rows past the clips: zeros).

    The tables go to the device once (if not there already); each window sends only its (lanes, W)
    row indices and validity, gathers its targets on the device and scatters its solutions into one
    device table in clip order. Dispatch is asynchronous, so the host prepares window w + 1 while
    window w runs. `timings`: see `solve_targets`.
    """
    icfg = cfg.ik
    clock = time.perf_counter()

    def lap(name):
        nonlocal clock
        if timings is not None:
            now = time.perf_counter()
            timings[name] = timings.get(name, 0.0) + now - clock
            clock = now

    lengths = np.diff(offsets)
    n, F, R = len(lengths), int(offsets[-1]), len(tables["kpos"])
    B, W = min(lanes_of(cfg), n), cfg.window
    sharding = lane_sharding(B)
    rep = _replicated(sharding)
    tables = {k: _put(v, rep) for k, v in tables.items()}
    # 1) First frames, in fixed chunks (at least one lane count, so a GPU solves them in one call).
    chunk_n = max(cfg.first_chunk, B)
    n_chunks = -(-n // chunk_n)
    # the table the windows read is padded to chunk_n x a power of two rows: few compiled shapes
    q0 = np.zeros((chunk_n * (1 << (n_chunks - 1).bit_length()), 36), np.float32)
    for i in range(0, n, chunk_n):
        chunk = _take(tables, _put(segments.pad_rows(offsets[i : min(i + chunk_n, n)], chunk_n), rep))
        q, _ = solve_first(icfg, chunk, sharding=lane_sharding(chunk_n))
        m = min(chunk_n, n - i)
        q0[i : i + m] = np.asarray(q)[:m]
    lap("first")
    # 2) Pack clips onto lanes, longest first onto the least loaded lane (ties: the lowest lane).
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
    # src[lane, t]: the row (into the clips back to back) that lane solves at step t; past its last
    # clip a lane repeats its last frame, marked invalid (it keeps its pose, writes nothing)
    by_lane = np.lexsort((start_of, lane_of))  # clips in (lane, start) order
    src = np.empty((B, total), np.int32)
    lane_frames = np.concatenate([np.arange(offsets[c], offsets[c + 1]) for c in by_lane])  # (F,) in lane order
    pos = np.concatenate([[0], np.cumsum(load)])
    step = np.arange(total)[None, :]
    valid = step < load[:, None]  # (B, total)
    src[:] = lane_frames[np.minimum(pos[:-1, None] + step, pos[1:, None] - 1)]
    is_first = np.zeros(R, bool)
    is_first[offsets[:-1]] = True
    clip_of = np.zeros(R, np.int32)
    clip_of[:F] = np.repeat(np.arange(n, dtype=np.int32), lengths)
    frames = (tables, _put(is_first, rep), _put(clip_of, rep), _put(q0, rep))
    split = () if sharding is None else (sharding.mesh.size,)  # one output slice per device, added up at the end
    q_out = _put(np.zeros(split + (R, 36), np.float32), sharding)
    e_out = _put(np.zeros(split + (R,), np.float32), sharding)
    scatter = _scatter if sharding is None else _scatter_per_device(sharding.mesh)
    first_of_lane = np.zeros(B, int)
    heads = start_of == 0
    first_of_lane[lane_of[heads]] = np.flatnonzero(heads)
    carry = tuple(_put(q0[first_of_lane], sharding) for _ in range(2))
    lap("pack")
    # 3) Run the lanes window by window, split over the local devices where they divide evenly.
    for s in range(0, total, W):
        carry, q_out, e_out = _window(
            icfg,
            carry,
            q_out,
            e_out,
            frames,
            _put(src[:, s : s + W], sharding),
            _put(valid[:, s : s + W], sharding),
            scatter,
        )
    jax.block_until_ready(q_out)
    lap("windows")
    if split:
        q_out, e_out = _add_slices(q_out), _add_slices(e_out)
    lap("unpack")
    return q_out, e_out


@jax.jit
def _take(tables, rows):
    return {k: v[rows] for k, v in tables.items()}


def _add_slices(x):
    """(D, R, ...) lanes' outputs, one slice per device (`_scatter_per_device`) -> their sum (R, ...)
    on the first device: a frame belongs to one lane, the other slices hold zeros there."""
    first = x.sharding.mesh.devices.flat[0]
    return sum(jax.device_put(s.data, first) for s in x.addressable_shards)[0]


def _window(icfg, carry, q_out, e_out, frames, src, valid, scatter):
    """One window on the device: gather the lanes' targets from the frame tables by src (B, W),
    solve, scatter the valid frames' solutions into q_out (R, 36) / e_out (R,) at their rows (with
    the lanes split over devices: (D, R, ...), one slice per device, `_scatter_per_device`). The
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
    collective waited past XLA's rendezvous timeout and aborted the process (2 cores, 1328 clips; `core.xla_env` now makes CPU collectives wait instead)."""
    spec = PartitionSpec("lanes")

    def local(q_out, e_out, src, valid, q, e):
        q_o, e_o = _scatter_rows(q_out[0], e_out[0], src, valid, q, e)
        return q_o[None], e_o[None]

    return jax.jit(jax.shard_map(local, mesh=mesh, in_specs=(spec,) * 6, out_specs=(spec, spec)), donate_argnums=(0, 1))


def use_cpu_devices(n: int | None = None) -> None:
    """Ask for n CPU host devices (default: one per core) so `lane_sharding` can split the lanes
    over the cores. Only possible before JAX starts its backends; later (or off a CPU) a no-op."""
    import os

    n = n or len(os.sched_getaffinity(0))
    use_patient_cpu_collectives()  # host devices on busy cores: wait for a late one, never abort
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


def fk_chunk() -> int:
    """Frames per FK call of `finish` (one compiled shape; a batch's rows are a multiple of it):
    4096 on a CPU, 65536 on an accelerator."""
    return 4096 if jax.default_backend() == "cpu" else 65536


def finish(
    clips: Sequence[HumanClip],
    qpos,
    err,
    joints,
    offsets: np.ndarray,
    calibs: Sequence[calibrate.Calibration],
    cfg: RetargetConfig,
) -> list[RetargetResult]:
    """Post-process the clips' IK solutions into robot Motions, all frames at once on the device:
    qpos (R, 36), err (R,) and the human joints (R, 22, 3) hold clip i at rows offsets[i]:offsets[i + 1]
    (`segments.layout`, R a multiple of `fk_chunk()`). Smoothing and height correction work per clip
    (`postprocess` with offsets); one FK pass over every frame gives the keypoints and the lowest
    foot point, and the height shift, a root translation along z, moves the keypoints by the same
    amount (what `Motion.from_qpos` of the shifted qpos would compute). One transfer brings the
    motions back."""
    n = len(clips)
    fps = np.ones(len(offsets) - 1, np.float32)
    fps[:n] = [c.fps for c in clips]
    parts = _smoothed_chunks(qpos, offsets, cfg.smooth_sigma, len(qpos) // fk_chunk())
    fk = [postprocess.fk_batch()(p) for p in parts]
    q, kpos, kquat = jax.device_get(_height_corrected(parts, fk, joints, fps, offsets, cfg.height_correction))
    err = np.asarray(err)
    F = offsets[n]
    if not np.isfinite(q[:F]).all():
        raise ValueError(f"retargeting gave {int((~np.isfinite(q[:F])).sum())} non-finite qpos values")
    out = []
    for i, (clip, calib) in enumerate(zip(clips, calibs)):
        a, b = offsets[i], offsets[i + 1]
        motion = Motion(float(clip.fps), q[a:b, :3], q[a:b, 3:7], q[a:b, 7:], kpos[a:b], kquat[a:b]).with_text(
            clip.captions
        )
        e = err[a:b]
        out.append(RetargetResult(clip.clip_id, motion, e, calib, bool(e.mean() > cfg.ik.unreachable_m)))
    return out


@functools.partial(jax.jit, static_argnums=(2, 3))
def _smoothed_chunks(qpos, offsets, sigma: float, n_chunks: int):
    """qpos (R, 36) smoothed (sigma > 0) and its root quaternions normalised, in n_chunks equal parts."""
    if sigma > 0:
        q = postprocess.smooth_qpos(qpos, sigma, offsets)
    else:
        q = qpos.at[:, 3:7].divide(jnp.linalg.norm(qpos[:, 3:7], axis=-1, keepdims=True))
    return jnp.split(q, n_chunks)


@functools.partial(jax.jit, static_argnums=5)
def _height_corrected(parts, fk, joints, fps, offsets, height_correction: bool):
    """qpos (R, 36), keypoints (R, N, 3) and (R, N, 4) from the chunks of qpos and of their FK, with
    the height shift (`postprocess.height_shift`) added to the root's and the keypoints' z."""
    q = jnp.concatenate(parts)
    kpos, kquat, low = (jnp.concatenate(x) for x in zip(*fk))
    if height_correction:
        clip, _, _ = segments.bounds(offsets, len(q))
        shift = postprocess.height_shift(low, postprocess.human_contacts(joints, fps[clip], offsets), offsets)
        q = q.at[:, 2].add(shift)
        kpos = kpos.at[..., 2].add(shift[:, None])
    return q, kpos, kquat


def retarget_clips(
    clips: Sequence[HumanClip], cfg: RetargetConfig | None = None, progress: Callable[[int], None] | None = None
) -> list[RetargetResult]:
    """Human clips (any lengths, 30 fps) -> robot motions, in one batched IK pass."""
    cfg = cfg or RetargetConfig()
    if not clips:
        return []
    results = finish(clips, *_solve_clips(clips, cfg), cfg)
    if progress:
        progress(len(results))
    return results


def _solve_clips(clips: Sequence[HumanClip], cfg: RetargetConfig, shape: tuple[int, int] = (0, 0)):
    """Calibration, targets and IK of clips back to back on the device: (qpos (R, 36), err (R,),
    joints (R, 22, 3), offsets, calibrations), `finish`'s inputs; the layout is `segments.layout`'s
    with R a multiple of `fk_chunk()`, at least shape = (rows, clip slots)."""
    offsets, rows = segments.layout([c.num_frames for c in clips], fk_chunk(), *shape)
    n = len(clips)
    joints = jnp.asarray(segments.concat_rows([c.joints for c in clips], rows))
    tables, scales = calibrate.batch_targets(joints, offsets, cfg.foot_lateral)
    calibs = calibrate.calibrations(*scales, n)
    q, e = solve_tables(tables, offsets[: n + 1], cfg)
    return q, e, joints, offsets, calibs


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


@contextlib.contextmanager
def _timed(timings: dict | None, name: str):
    """Adds the block's wall seconds to timings[name] (nothing when timings is None)."""
    t0 = time.perf_counter()
    try:
        yield
    finally:
        if timings is not None:
            timings[name] = timings.get(name, 0.0) + time.perf_counter() - t0


def retarget_store(
    root,
    cfg: RetargetConfig | None = None,
    batch_frames: int | None = None,
    progress: bool = True,
    timings: dict | None = None,
) -> dict:
    """Retarget every clip of a dataset store that has no robot stream yet, and store the motions.

    Committed batch by batch (`DatasetStore.add_robot`), so a killed run resumes where it stopped.
    A batch is clips in store order up to `batch_frames` frames (default: 8 windows of every lane,
    at least one shard's worth), so the lanes stay full, and every batch is padded to the largest
    one's shape, so each program compiles once.
    Each clip's record gets `retarget = {mean_err_m, unreachable, foot_lateral}` for curation and
    filtering (foot_lateral: the `RetargetConfig` setting that made its robot stream).
    `timings`, when given, receives wall seconds by phase: "read" (human clips from the store) and
    "solve" (targets and the IK's dispatch) on this thread; "finish" (post-processing, waiting for the
    device) and "write" (robot streams and records into the store) on the committing thread, which
    overlaps the next batch's read and solve.
    """
    from tqdm import tqdm

    cfg = cfg or RetargetConfig()
    store = DatasetStore.open(root, write=True)
    done_recs = list(store.clips(stream="robot"))
    made = {(r.extra.get("retarget") or {}).get("foot_lateral", "bone") for r in done_recs}  # older records: "bone"
    if made - {cfg.foot_lateral}:
        store.close()
        raise ValueError(
            f"{root}: its robot stream was made with foot_lateral={sorted(made)}, not "
            f"{cfg.foot_lateral!r}: resume with the same setting, or retarget into a new store"
        )
    done = {r.id for r in done_recs}
    todo = [r.id for r in store.clips() if r.id not in done]
    bar = tqdm(total=len(todo), desc="retarget", unit="clip", disable=not progress)
    n_unreachable = 0
    limit = batch_frames or max(8 * lanes_of(cfg) * cfg.window, DEFAULT_SHARD_FRAMES)
    batches, frames = [[]], 0  # [[(clip id, frames)]]
    for c in todo:
        T = store.record(c).num_frames
        if batches[-1] and frames + T > limit:
            batches.append([])
            frames = 0
        batches[-1].append((c, T))
        frames += T
    batches = [b for b in batches if b]
    # every batch laid out as the largest: one compiled shape of each program for the whole store
    layouts = [segments.layout([t for _, t in b], fk_chunk()) for b in batches]
    shape = (max((r for _, r in layouts), default=0), max((len(o) - 1 for o, _ in layouts), default=0))
    lock = threading.Lock()  # the store is read (next batch) and written (this one) from two threads

    def finish_and_commit(clips, solved) -> int:
        with _timed(timings, "finish"):
            res = finish(clips, *solved, cfg)
        with lock, _timed(timings, "write"):
            store.add_robot([(r.clip_id, r.motion) for r in res])
            store.update_clips(
                {
                    r.clip_id: {
                        "retarget": {
                            "mean_err_m": round(r.mean_error, 5),
                            "unreachable": r.unreachable,
                            "foot_lateral": cfg.foot_lateral,
                        }
                    }
                    for r in res
                }
            )
        bar.update(len(res))
        return sum(r.unreachable for r in res)

    try:
        # One worker post-processes and commits batch k while this thread builds batch k + 1's
        # targets and runs its IK: host work overlaps the device's. Commits stay in batch order,
        # one at a time, each atomic as before.
        with ThreadPoolExecutor(1) as pool:
            pending = None
            for batch in batches:
                with lock, _timed(timings, "read"):
                    clips = [store.load_human(c) for c, _ in batch]
                with _timed(timings, "solve"):
                    solved = _solve_clips(clips, cfg, shape)
                if pending is not None:
                    n_unreachable += pending.result()
                pending = pool.submit(finish_and_commit, clips, solved)
            if pending is not None:
                n_unreachable += pending.result()
    finally:
        bar.close()
        store.close()
    return {"retargeted": len(todo), "already_done": len(done), "unreachable": n_unreachable}
