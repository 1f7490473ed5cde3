"""A split's packed frames on disk, in fixed-size memory-mapped shards, built once per dataset version.

Training sets bigger than memory (issue #11): `FrameSet.from_store(..., stream=True)` (chosen by itself
above `memory_budget()`) keeps its frames here instead of concatenating every clip in RAM, and a batch
gathers only its windows' rows, so the OS pages in what is sampled. One folder per version under
`<store>/frame_cache/` (the text cache's convention, `jaxschur.text.cache`):

    <split>[-f<fraction>]-<layout>-<key[:16]>/
      frames-NNNNN.npy   (R, E) float32 canonicalised, packed, *un-normalised* frames (`motion_frames`)
                         of the split's clips concatenated in store order (layout "raw": the robot
                         stream's rows as stored, which `evaluate.data.RobotClips` windows for the
                         evaluator and MDM); shard k holds the global rows [k R, (k + 1) R) (the
                         last one fewer), so a clip may span two shards
      index.json         format, key, layout, rows per shard, shard names and byte sizes, clip ids
                         and (C + 1) frame offsets: written after every shard, it is the commit
      normalizer.npz     mean/std fit on these frames (`fit_normalizer`, train split), made once
      .lock              flock held while building: the processes of one job build it once

The dataset key is sha256 over this FORMAT, the layout, split and fraction, the split's clip pointers
(id, robot shard, start, stop) and the robot stream's committed state (spec, shard list and train-split
running sums, which move whenever robot frames change): the store has no version number
(`jaxschur.text.cache` says the same). Frames are kept before normalisation, so one build serves any
normaliser (test/val use train's); normalising a gathered window runs the same elementwise float32
ops as normalising the whole array, so streamed batches are bit-identical to in-memory ones.

Build protocol: each shard is written atomically (temp file + rename, `core.io`) and index.json only
after the last one. A folder without a matching index is (re)built under the lock: temp files of a
killed writer are deleted, complete shards are kept (their .npy header shape and file size are
checked, so a torn file is rewritten, never read) and only the missing ones are computed, so a killed
build resumes. Folders of older versions are left alone (a running job may still read them);
`frame_cache/` can be deleted at any time.
"""

from __future__ import annotations

import dataclasses
import fcntl
import hashlib
import json
import logging
import os
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from jaxschur.core.io import MemmapCache, atomic_write, atomic_write_text
from jaxschur.robot.representation import FULL, Normalizer
from jaxschur.tokenizer.layouts import as_layout

log = logging.getLogger(__name__)

FORMAT = "jaxschur-frame-shards-2"  # bump when motion_frames or this layout changes
CACHE_DIR = "frame_cache"  # default folder inside the store
INDEX = "index.json"
NORMALIZER = "normalizer.npz"
LOCK = ".lock"
SHARD_ROWS = 1 << 18  # 262144 frames = 2.4 h at 30 fps, 143 MB of 137-d frames
STREAM_ENV = "JAXSCHUR_STREAM_BYTES"  # overrides memory_budget()
_MAX_OPEN_SHARDS = 256  # each memory map holds a file descriptor (the store's limit too)
_FIT_ROWS = 1 << 16  # rows per chunk of the normaliser fit (float64: 72 MB at E = 137)


@dataclasses.dataclass(frozen=True)
class RawLayout:
    """The layout key of the robot stream's own rows (`DatasetStore.load_frames(id, "robot")`, D columns),
    cached as they are: the evaluator and MDM canonicalise and pack each training window themselves."""

    dim: int
    name: str = "raw"


def raw_layout(store) -> RawLayout:
    """The `RawLayout` of an open store's robot stream."""
    return RawLayout(store.streams["robot"].dim)


# ----------------------------------------------------------------------------- when to stream


def memory_budget() -> int:
    """Bytes a split's training arrays may take in RAM before streaming is chosen: $JAXSCHUR_STREAM_BYTES,
    else a quarter of physical memory (one process per GPU holds its own copy)."""
    if os.environ.get(STREAM_ENV, "").strip():
        return int(float(os.environ[STREAM_ENV]))
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE") // 4
    except (ValueError, OSError, AttributeError):  # platforms without sysconf
        return 8 << 30


def want_stream(stream: bool | None, nbytes: int) -> bool:
    """stream=None: stream when `nbytes` exceeds `memory_budget()`; True / False force it."""
    return nbytes > memory_budget() if stream is None else bool(stream)


# ----------------------------------------------------------------------------- reading


class FrameShards:
    """The (F, E) float32 frames of a built folder, array-like and lazy: shard k is memory-mapped
    (`np.load(mmap_mode="r")`) the first time a row of it is read. `take(idx)` gathers rows."""

    ndim = 2
    dtype = np.dtype(np.float32)

    def __init__(self, folder, index: dict):
        self.folder, self.index = Path(folder), index
        self.key, self.layout = index["key"], index["layout"]
        self.rows_per_shard = int(index["rows_per_shard"])
        self.shape = (int(index["frames"]), int(index["dim"]))
        self.offsets = np.asarray(index["offsets"], np.int64)  # (C + 1,)
        self.clip_ids = tuple(str(i) for i in index["clip_ids"])
        self._names = [s["name"] for s in index["shards"]]
        self._mmaps = MemmapCache(_MAX_OPEN_SHARDS)

    def __len__(self) -> int:
        return self.shape[0]

    @property
    def num_shards(self) -> int:
        return len(self._names)

    @property
    def open_shards(self) -> tuple[int, ...]:
        """Shards memory-mapped so far (at most _MAX_OPEN_SHARDS, least recently used dropped)."""
        return tuple(self._mmaps)

    def _shard(self, k: int) -> np.memmap:
        return self._mmaps.load(k, self.folder / f"{self._names[k]}.npy")

    def take(self, idx) -> np.ndarray:
        """Rows at global frame indices idx (any shape, int) -> (*idx.shape, E) float32 (a copy)."""
        idx = np.asarray(idx, np.int64)
        flat = idx.reshape(-1)
        if flat.size and (flat.min() < 0 or flat.max() >= self.shape[0]):
            raise IndexError(f"frame index outside [0, {self.shape[0]})")
        out = np.empty((flat.size, self.shape[1]), np.float32)  # (n, E)
        shard = flat // self.rows_per_shard
        for k in np.unique(shard):
            hit = shard == k
            out[hit] = self._shard(int(k))[flat[hit] - int(k) * self.rows_per_shard]
        return out.reshape(idx.shape + (self.shape[1],))

    def rows(self, start: int, stop: int) -> np.ndarray:
        """Contiguous rows [start, stop) (E columns) as one float32 array, read shard by shard."""
        start, stop = max(int(start), 0), min(int(stop), self.shape[0])
        R, parts = self.rows_per_shard, []
        for k in range(start // R, -(-stop // R) if stop > start else start // R):
            a, b = max(start, k * R), min(stop, (k + 1) * R)
            parts.append(self._shard(k)[a - k * R : b - k * R])
        return np.concatenate(parts, axis=0) if parts else np.zeros((0, self.shape[1]), np.float32)

    def __getitem__(self, key):
        rest = ()
        if isinstance(key, tuple):
            key, rest = key[0], key[1:]
        if isinstance(key, slice) and key.step in (None, 1):
            a, b, _ = key.indices(self.shape[0])
            out = self.rows(a, b)
        elif isinstance(key, slice):
            out = self.take(np.arange(self.shape[0])[key])
        else:
            out = self.take(key)
        return out[(Ellipsis,) + rest] if rest else out  # rest: column selections only

    def __array__(self, dtype=None, copy=None):
        """Every frame in RAM (what streaming avoids; for `save` and small sets)."""
        out = self.rows(0, self.shape[0])
        return out if dtype is None else out.astype(dtype)


def fit_normalizer(shards: FrameShards, min_std: float = 1e-3, chunk_rows: int = _FIT_ROWS) -> Normalizer:
    """`Normalizer.fit` over every frame, bit for bit, in chunks; saved beside the shards, reused.

    numpy's axis-0 reduction of a C-ordered array adds rows in order into a float64 accumulator; carrying
    that sum as the first row of the next chunk continues the same order, so the mean, and the std
    (numpy's two passes: the mean, then the summed squared deviations), equal the whole-array ones
    (tests check it against `Normalizer.fit`).
    """
    path = shards.folder / NORMALIZER
    if path.is_file():
        try:
            return Normalizer.load(path)
        except ValueError:
            pass  # a damaged file: fit again
    F, E = shards.shape

    def total(f) -> np.ndarray:
        acc = np.zeros((E,), np.float64)
        for a in range(0, F, chunk_rows):
            x = f(np.asarray(shards.rows(a, a + chunk_rows), np.float64))  # (n, E)
            acc = np.add.reduce(np.concatenate([acc[None], x], axis=0), axis=0)
        return acc

    mean = total(lambda x: x) / F
    std = np.sqrt(total(lambda x: (x - mean[None]) * (x - mean[None])) / F)
    norm = Normalizer(mean.astype(np.float32), np.maximum(std, min_std).astype(np.float32))
    norm.save(path)
    return norm


# ----------------------------------------------------------------------------- building


def dataset_key(store, records, layout, split: str, fraction: float | None) -> str:
    """sha256 naming one version of a split's frames (see the module docstring)."""
    robot = store.manifest["streams"].get("robot", {})
    stats = robot.get("stats") or {}
    text = json.dumps(
        {
            "format": FORMAT,
            "layout": layout.name,
            "dim": layout.dim,
            "split": split,
            "fraction": fraction,
            "robot": {
                "fields": robot.get("fields"),
                "fps": robot.get("fps"),
                "shards": robot.get("shards"),
                "sum": stats.get("sum"),
                "sumsq": stats.get("sumsq"),
                "frames": stats.get("frames"),
            },
            "clips": [
                [r.id, r.streams["robot"]["shard"], r.streams["robot"]["start"], r.streams["robot"]["stop"]]
                for r in records
            ],
        },
        separators=(",", ":"),
    )
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def _tag(split: str, fraction: float | None, layout) -> str:
    return f"{split}{'' if fraction is None else f'-f{fraction:g}'}-{layout.name}"


@contextmanager
def _locked(folder: Path):
    fd = os.open(folder / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)  # blocks while another process builds this version
        yield
    finally:
        os.close(fd)  # releases the flock


def _npy_complete(path: Path, shape: tuple[int, int]) -> bool:
    """Whether `path` is a whole float32 .npy of `shape` (header read, size checked; no data read)."""
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            read = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}[version]
            got, fortran, dtype = read(f)
            data_start = f.tell()
        size = path.stat().st_size
    except (OSError, ValueError, KeyError):  # missing, torn header, unknown .npy version
        return False
    return (tuple(got), fortran, dtype) == (shape, False, np.dtype(np.float32)) and size == data_start + 4 * shape[
        0
    ] * shape[1]


def _open_built(folder: Path, key: str) -> FrameShards | None:
    """The folder's shards if its index is this version's and every shard file has its recorded size."""
    try:
        index = json.loads((folder / INDEX).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(index, dict) or index.get("format") != FORMAT or index.get("key") != key:
        return None
    try:
        if any((folder / f"{s['name']}.npy").stat().st_size != s["bytes"] for s in index["shards"]):
            return None
    except (OSError, KeyError, TypeError):
        return None
    return FrameShards(folder, index)


def _write_npy(path: Path, data: np.ndarray) -> None:
    def go(tmp):
        with open(tmp, "wb") as f:  # a file object: np.save would append ".npy" to a path
            np.save(f, data)

    atomic_write(path, go)


def _build(store, records, layout, key: str, folder: Path, shard_rows: int, motion_frames) -> None:
    E, R = layout.dim, int(shard_rows)
    lengths = np.asarray([r.streams["robot"]["stop"] - r.streams["robot"]["start"] for r in records], np.int64)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)  # (C + 1,)
    F = int(offsets[-1])
    stale = (folder / INDEX).exists()  # an index of another version in this folder (a key-prefix clash)
    for p in folder.iterdir():
        if p.name.startswith(".") and p.name.endswith(".tmp"):
            p.unlink()  # an atomic write that a killed builder never renamed
        elif p.name == INDEX or (stale and p.name.startswith("frames-")) or (stale and p.name == NORMALIZER):
            p.unlink()
    memo: dict[int, np.ndarray] = {}  # the last clip, which may continue into the next shard

    def frames_of(c: int) -> np.ndarray:
        if c not in memo:
            memo.clear()
            if isinstance(layout, RawLayout):
                f = np.asarray(store.load_frames(records[c].id, "robot"), np.float32)  # (T_c, D)
            else:
                f = motion_frames(store.load_robot(records[c].id), layout)  # (T_c, E)
            assert f.shape == (lengths[c], E), (records[c].id, f.shape, lengths[c])
            memo[c] = f
        return memo[c]

    shards, n = [], -(-F // R)
    for k in range(n):
        lo, hi = k * R, min(F, (k + 1) * R)
        name = f"frames-{k:05d}"
        path = folder / f"{name}.npy"
        if not _npy_complete(path, (hi - lo, E)):
            buf = np.empty((hi - lo, E), np.float32)  # (R, E)
            c = int(np.searchsorted(offsets, lo, side="right")) - 1
            while c < len(records) and offsets[c] < hi:
                a, b = max(lo, int(offsets[c])), min(hi, int(offsets[c + 1]))
                if b > a:
                    buf[a - lo : b - lo] = frames_of(c)[a - offsets[c] : b - offsets[c]]
                c += 1
            _write_npy(path, buf)
            log.info("frame cache %s: shard %d/%d written", folder.name, k + 1, n)
        shards.append({"name": name, "rows": hi - lo, "bytes": path.stat().st_size})
    index = {
        "format": FORMAT,
        "key": key,
        "store": str(store.root),
        "layout": layout.name,
        "dim": E,
        "rows_per_shard": R,
        "frames": F,
        "shards": shards,
        "clip_ids": [r.id for r in records],
        "offsets": offsets.tolist(),
    }
    atomic_write_text(folder / INDEX, json.dumps(index))


def build_frame_shards(
    store,
    split: str = "train",
    fraction: float | None = None,
    layout=FULL,
    *,
    frames_of=None,
    cache_dir=None,
    shard_rows: int | None = None,
) -> FrameShards:
    """The split's robot clips as `FrameShards`, built (or resumed) unless this version is on disk.

    store: an open `DatasetStore`; layout: a frame layout, or `raw_layout(store)` for the robot
    stream's rows; frames_of(motion, layout) -> (T, E): how a clip becomes frames, needed for a frame
    layout (the frame sets pass `data.motion_frames`, so this cache never imports them); cache_dir
    defaults to `<store>/frame_cache`; shard_rows to SHARD_ROWS (a new size only applies to a new
    build). Every process of a job may call this: one builds under the folder's lock, the others wait
    and open the result.
    """
    layout = layout if isinstance(layout, RawLayout) else as_layout(layout)
    if frames_of is None and not isinstance(layout, RawLayout):
        raise ValueError(f"frame layout {layout.name!r}: pass frames_of (e.g. jaxschur.tokenizer.data.motion_frames)")
    records = store.clips(split=split, fraction=fraction, stream="robot")
    if not records:
        raise ValueError(f"{store.root}: no clips with a robot stream in split {split!r} (fraction {fraction})")
    key = dataset_key(store, records, layout, split, fraction)
    folder = (
        Path(cache_dir) if cache_dir is not None else Path(store.root) / CACHE_DIR
    ) / f"{_tag(split, fraction, layout)}-{key[:16]}"
    shards = _open_built(folder, key)
    if shards is not None:
        return shards
    folder.mkdir(parents=True, exist_ok=True)
    with _locked(folder):
        shards = _open_built(folder, key)  # another process may have built it while we waited
        if shards is None:
            _build(store, records, layout, key, folder, SHARD_ROWS if shard_rows is None else shard_rows, frames_of)
            shards = _open_built(folder, key)
    assert shards is not None, f"{folder}: the index just written does not match"
    return shards
