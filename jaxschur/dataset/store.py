"""The dataset store: sharded per-clip streams, a clip index, splits and normalisation statistics.

A store is a folder (the layout of Humanoid-Union-style shard datasets, readable with numpy + json):

    manifest.json         schema version, fps, streams (fields, shards, train-split running sums and
                          mean/std), sources (what was built from where, and how far), split rule,
                          and the committed byte lengths of the two logs below
    clips.jsonl           one JSON line per clip (id, source, origin, captions, tags, num_frames, fps,
                          split, streams: {name: {shard, start, stop}}), then patch lines
                          {"id": ..., "update": {...}} appended by `update_clip` and new streams
    rejected.jsonl        one JSON line per rejected input (id, source, origin, path, reason)
    shards/<stream>-NNNNN.npy         (F, D) float32 frames of consecutive clips, memory-mapped on read
    shards/<stream>-NNNNN.index.json  clip ids and (n+1) frame offsets into that .npy

A *stream* is one per-frame array per clip: `human` is the (T, 22*3) joint positions; `robot` (the
fields of the robot Motion file, after retargeting) or 137-d frames are added later, keyed by clip
id, in their own shards, without touching the human shards.

Commit protocol (why a killed build loses nothing and duplicates nothing): shard files are written
atomically first; then the clip and reject lines are appended to the logs and fsynced; then
`manifest.json` is rewritten atomically with the shard list and the logs' new byte lengths. That
rename is the commit. Readers read only the committed prefix of each log; a writer opening the
store truncates the logs to it and deletes shard files no manifest lists.

Splits follow the paper's 80/15/5 (train/test/val), decided by sha1 of the clip id alone, so a clip's
split never changes when sources are added; a data fraction f (the 20% ablation) is the train clips
whose hash value is below 0.8 f, hence nested (the 20% subset lies inside the 50% one) and inside train.
"""

from __future__ import annotations

import dataclasses
import fcntl
import hashlib
import io
import itertools
import json
import os
from collections import Counter
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from jaxschur.core.io import MemmapCache, atomic_write
from jaxschur.human import skeleton as S

SCHEMA_VERSION = 1
MANIFEST = "manifest.json"
CLIPS = "clips.jsonl"
REJECTED = "rejected.jsonl"
SHARDS = "shards"
LOCK = ".lock"
DEFAULT_SHARD_FRAMES = 1 << 16  # 65536 frames = 36 min at 30 fps, 17 MB of human joints
SPLITS: tuple[tuple[str, float], ...] = (("train", 0.80), ("test", 0.15), ("val", 0.05))  # the paper's order
_PROTECTED = frozenset({"id", "origin", "split", "streams", "num_frames", "fps"})
_MAX_OPEN_SHARDS = 256  # each memory map holds a file descriptor


class StoreError(RuntimeError):
    """A store folder that cannot be opened or written (missing, corrupt, or locked by another writer)."""


# ----------------------------------------------------------------------------- splits


def split_value(clip_id: str) -> float:
    """Uniform in [0, 1) from sha1 of the clip id: the only input to splits and fractions."""
    return int.from_bytes(hashlib.sha1(clip_id.encode("utf-8")).digest()[:8], "big") / 2.0**64


def split_of(clip_id: str) -> str:
    u, edge = split_value(clip_id), 0.0
    for name, share in SPLITS:
        edge += share
        if u < edge:
            return name
    return SPLITS[-1][0]


def in_fraction(clip_id: str, fraction: float) -> bool:
    """Whether the clip is in the `fraction` view of train (nested in fraction, a subset of train)."""
    train = SPLITS[0][1]
    return split_value(clip_id) < train * min(max(fraction, 0.0), 1.0)


# ----------------------------------------------------------------------------- streams and records


@dataclasses.dataclass(frozen=True)
class StreamSpec:
    """A per-frame stream: named fields, each a per-frame shape, concatenated into D float32 columns."""

    name: str
    fields: tuple[tuple[str, tuple[int, ...]], ...]
    fps: float = S.FPS

    @property
    def dim(self) -> int:
        return int(sum(np.prod(shape, dtype=int) for _, shape in self.fields))

    @property
    def slices(self) -> dict[str, slice]:
        out, k = {}, 0
        for f, shape in self.fields:
            n = int(np.prod(shape, dtype=int))
            out[f] = slice(k, k + n)
            k += n
        return out

    def to_json(self) -> dict:
        sl = self.slices
        return {
            "fps": self.fps,
            "dim": self.dim,
            "dtype": "float32",
            "fields": {f: {"shape": list(shape), "start": sl[f].start, "stop": sl[f].stop} for f, shape in self.fields},
        }

    @classmethod
    def from_json(cls, name: str, d: dict) -> StreamSpec:
        fields = sorted(d["fields"].items(), key=lambda kv: kv[1]["start"])
        return cls(name, tuple((f, tuple(v["shape"])) for f, v in fields), float(d["fps"]))

    def pack(self, arrays: dict[str, np.ndarray]) -> np.ndarray:
        """Fields {name: (T, *shape)} -> (T, D) float32."""
        T = None
        cols = []
        for f, shape in self.fields:
            a = np.asarray(arrays[f], np.float32)
            if a.ndim < 1 or tuple(a.shape[1:]) != tuple(shape):
                raise ValueError(
                    f"stream {self.name!r}: field {f!r} must be (T, {', '.join(map(str, shape))}), got {a.shape}"
                )
            if T is None:
                T = a.shape[0]
            elif a.shape[0] != T:
                raise ValueError(f"stream {self.name!r}: field {f!r} has {a.shape[0]} frames, others {T}")
            cols.append(a.reshape(T, -1))  # (T, prod(shape))
        return np.concatenate(cols, axis=1)  # (T, D)

    def unpack(self, frames: np.ndarray) -> dict[str, np.ndarray]:
        """(T, D) -> {field: (T, *shape)} (views, no copy)."""
        T = frames.shape[0]
        return {f: frames[:, sl].reshape((T,) + shape) for (f, shape), sl in zip(self.fields, self.slices.values())}


HUMAN = StreamSpec("human", (("joints", (S.NUM_JOINTS, 3)),))


def robot_spec(fps: float = S.FPS) -> StreamSpec:
    """The robot Motion file's per-frame fields (jaxschur.robot.motion), 155 float32 per frame."""
    from jaxschur.robot.constants import NUM_DOF

    n = 17  # jaxschur.robot.keypoints.NUM_KEYPOINTS (that module imports jax)
    return StreamSpec(
        "robot",
        (
            ("root_pos", (3,)),
            ("root_quat", (4,)),
            ("dof_pos", (NUM_DOF,)),
            ("keypoint_pos", (n, 3)),
            ("keypoint_quat", (n, 4)),
        ),
        fps,
    )


@dataclasses.dataclass(frozen=True)
class ClipRecord:
    """One line of clips.jsonl after patches are applied."""

    id: str
    source: str  # dataset name of the clip (HumanClip.source), e.g. "synth", "humanml3d"
    origin: str  # key of the manifest source entry that built it
    captions: tuple[str, ...]
    tags: tuple[str, ...]
    num_frames: int
    fps: float
    split: str
    streams: dict  # {stream: {"shard": name, "start": int, "stop": int}}
    curation: dict | None = None
    extra: dict = dataclasses.field(default_factory=dict)  # any other field set by update_clip

    @property
    def duration(self) -> float:
        return self.num_frames / self.fps

    def has(self, stream: str) -> bool:
        return stream in self.streams

    def to_json(self) -> dict:
        d = {
            "id": self.id,
            "source": self.source,
            "origin": self.origin,
            "captions": list(self.captions),
            "tags": list(self.tags),
            "num_frames": self.num_frames,
            "fps": self.fps,
            "split": self.split,
            "streams": self.streams,
        }
        if self.curation is not None:
            d["curation"] = self.curation
        d.update(self.extra)
        return d

    @classmethod
    def from_json(cls, d: dict) -> ClipRecord:
        known = {"id", "source", "origin", "captions", "tags", "num_frames", "fps", "split", "streams", "curation"}
        return cls(
            id=d["id"],
            source=d.get("source", ""),
            origin=d.get("origin", ""),
            captions=tuple(d.get("captions", ())),
            tags=tuple(d.get("tags", ())),
            num_frames=int(d["num_frames"]),
            fps=float(d["fps"]),
            split=d["split"],
            streams=d.get("streams", {}),
            curation=d.get("curation"),
            extra={k: v for k, v in d.items() if k not in known},
        )


def _merge(base: dict, patch: dict) -> dict:
    """Recursive dict merge: a patch's dict values update nested dicts, None removes the key, other
    values replace."""
    out = dict(base)
    for k, v in patch.items():
        if v is None:
            out.pop(k, None)
        else:
            out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _plain(x):
    """JSON for numpy scalars and arrays in update_clip fields."""
    if hasattr(x, "tolist"):
        return x.tolist()
    raise TypeError(f"{type(x).__name__} is not JSON-serialisable")


def _line(d: dict) -> bytes:
    return (json.dumps(d, ensure_ascii=False, separators=(",", ":")) + "\n").encode("utf-8")


def _read_log(path: Path, nbytes: int) -> list[dict]:
    if nbytes == 0:
        return []
    if not path.is_file() or path.stat().st_size < nbytes:
        raise StoreError(f"{path}: shorter than the {nbytes} committed bytes the manifest records (store damaged)")
    with open(path, "rb") as f:
        data = f.read(nbytes)
    try:
        lines = [json.loads(line) for line in data.decode("utf-8").splitlines() if line.strip()]
    except ValueError as e:  # JSONDecodeError, UnicodeDecodeError
        raise StoreError(
            f"{path}: a committed line is not valid JSON ({type(e).__name__}: {e}); the store is damaged, "
            "restore the file or rebuild the store with `python -m jaxschur data build`"
        ) from e
    if not all(isinstance(d, dict) for d in lines):
        raise StoreError(
            f"{path}: a committed line is not a JSON object; the store is damaged, "
            "restore the file or rebuild the store with `python -m jaxschur data build`"
        )
    return lines


_MANIFEST_KEYS = ("schema_version", "fps", "streams", "sources", "clips_bytes", "rejected_bytes")


def _read_manifest(path: Path) -> dict:
    """The parsed manifest, or a StoreError naming what is wrong with it (damaged JSON, missing keys)."""
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except ValueError as e:  # JSONDecodeError, UnicodeDecodeError
        raise StoreError(
            f"{path}: not valid JSON ({type(e).__name__}: {e}); the store is damaged, "
            "restore its manifest or rebuild it with `python -m jaxschur data build`"
        ) from e
    missing = [k for k in _MANIFEST_KEYS if k not in manifest] if isinstance(manifest, dict) else list(_MANIFEST_KEYS)
    if missing:
        raise StoreError(
            f"{path}: not a store manifest (missing {missing}); the store is damaged, "
            "restore its manifest or rebuild it with `python -m jaxschur data build`"
        )
    return manifest


def _stats_json(frames: int, s: np.ndarray, ss: np.ndarray) -> dict:
    mean = s / max(frames, 1)
    std = np.sqrt(np.maximum(ss / max(frames, 1) - mean**2, 0.0))
    return {
        "split": "train",
        "frames": int(frames),
        "sum": s.tolist(),
        "sumsq": ss.tolist(),
        "mean": mean.tolist(),
        "std": std.tolist(),
    }


def _save(path: Path, write) -> Path:
    """Atomic write (temp file + rename); write(file object)."""

    def go(tmp):
        with open(tmp, "wb") as f:
            write(f)

    return atomic_write(path, go)


def _save_text(path: Path, text: str) -> Path:
    return _save(path, lambda f: f.write(text.encode("utf-8")))


# ----------------------------------------------------------------------------- the store


class DatasetStore:
    """Read (and, opened with `write=True`, append to) a store folder.

    Readers see the state of the last commit and never block; one writer at a time holds `.lock`
    (an flock, released by the OS if the writer dies).
    """

    def __init__(self, root: Path, manifest: dict, write: bool, lock_fd: int | None):
        self.root = root
        self.manifest = manifest
        self.writable = write
        self._lock_fd = lock_fd
        self._mmaps = MemmapCache(_MAX_OPEN_SHARDS)
        self._records: dict[str, ClipRecord] = {}
        for d in _read_log(root / CLIPS, manifest["clips_bytes"]):
            try:
                if "update" in d:
                    self._records[d["id"]] = ClipRecord.from_json(_merge(self._records[d["id"]].to_json(), d["update"]))
                else:
                    self._records[d["id"]] = ClipRecord.from_json(d)
            except (KeyError, TypeError, ValueError, AttributeError) as e:  # a damaged line
                raise StoreError(
                    f"{root / CLIPS}: bad record for clip {d.get('id')!r} ({type(e).__name__}: {e}); "
                    "the store is damaged, rebuild it with `python -m jaxschur data build`"
                ) from e
        self._rejected = _read_log(root / REJECTED, manifest["rejected_bytes"])

    # ------------------------------------------------------------------ opening

    @classmethod
    def open(cls, directory, *, write: bool = False, create: bool = False, fps: float = S.FPS) -> DatasetStore:
        """Open a store. `write` takes the writer lock and discards what a killed writer left
        uncommitted; `create` (with `write`) makes an empty store if the folder has none."""
        root = Path(directory)
        if create and not write:
            raise ValueError("create=True needs write=True")
        if not create and not (root / MANIFEST).is_file():
            raise StoreError(
                f"{root}: not a dataset store (no {MANIFEST}); build one with `python -m jaxschur data build`"
            )
        lock_fd = None
        if write:
            root.mkdir(parents=True, exist_ok=True)
            lock_fd = os.open(root / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(lock_fd)
                raise StoreError(f"{root}: another process is writing this store") from None
        try:
            path = root / MANIFEST
            if not path.is_file():
                if not create:
                    raise StoreError(
                        f"{root}: not a dataset store (no {MANIFEST}); build one with `python -m jaxschur data build`"
                    )
                _save_text(path, json.dumps(_empty_manifest(fps), indent=1))
            manifest = _read_manifest(path)
            if manifest.get("schema_version") != SCHEMA_VERSION:
                raise StoreError(
                    f"{path}: schema version {manifest.get('schema_version')}, this code reads {SCHEMA_VERSION}"
                )
            if write:
                _discard_uncommitted(root, manifest)
            return cls(root, manifest, write, lock_fd)
        except BaseException:
            if lock_fd is not None:
                os.close(lock_fd)
            raise

    def close(self) -> None:
        self._mmaps.clear()
        if self._lock_fd is not None:
            os.close(self._lock_fd)  # releases the flock
            self._lock_fd = None

    def __enter__(self) -> DatasetStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ reading

    @property
    def fps(self) -> float:
        return float(self.manifest["fps"])

    @property
    def streams(self) -> dict[str, StreamSpec]:
        return {n: StreamSpec.from_json(n, d) for n, d in self.manifest["streams"].items()}

    def __len__(self) -> int:
        return len(self._records)

    def __contains__(self, clip_id: str) -> bool:
        return clip_id in self._records

    def record(self, clip_id: str) -> ClipRecord:
        try:
            return self._records[clip_id]
        except KeyError:
            raise KeyError(f"no clip {clip_id!r} in {self.root}") from None

    def clips(
        self,
        split: str | None = None,
        fraction: float | None = None,
        source: str | None = None,
        stream: str | None = None,
    ) -> list[ClipRecord]:
        """Clip records in store order. `fraction` selects the nested train subset (split must be
        None or "train"); `source` matches the clip's source name or its origin key; `stream`
        keeps clips that have that stream."""
        if fraction is not None:
            if split not in (None, SPLITS[0][0]):
                raise ValueError(f"fraction views are subsets of train, not of {split!r}")
            split = SPLITS[0][0]
        if split is not None and split not in dict(SPLITS):
            raise ValueError(f"unknown split {split!r}; choose from {[s for s, _ in SPLITS]}")
        out = []
        for r in self._records.values():
            if split is not None and r.split != split:
                continue
            if fraction is not None and not in_fraction(r.id, fraction):
                continue
            if source is not None and source not in (r.source, r.origin):
                continue
            if stream is not None and stream not in r.streams:
                continue
            out.append(r)
        return out

    def _shard(self, name: str) -> np.ndarray:
        return self._mmaps.load(name, self.root / SHARDS / f"{name}.npy")

    def load_frames(self, clip_id: str, stream: str = "human") -> np.ndarray:
        """(T, D) read-only float32 view into the memory-mapped shard."""
        ptr = self.record(clip_id).streams.get(stream)
        if ptr is None:
            raise KeyError(f"clip {clip_id!r} has no {stream!r} stream")
        return np.asarray(self._shard(ptr["shard"])[ptr["start"] : ptr["stop"]])

    def load_stream(self, clip_id: str, stream: str = "human") -> dict[str, np.ndarray]:
        """{field: (T, *shape)} read-only views of one clip's stream."""
        return self.streams[stream].unpack(self.load_frames(clip_id, stream))

    def load_human(self, clip_id: str) -> S.HumanClip:
        r = self.record(clip_id)
        joints = self.load_frames(clip_id, "human").reshape(-1, S.NUM_JOINTS, 3)  # (T, 22, 3)
        return S.HumanClip(joints=joints, fps=r.fps, captions=r.captions, source=r.source, tags=r.tags, clip_id=r.id)

    def iter_human(
        self, split: str | None = None, fraction: float | None = None, source: str | None = None
    ) -> Iterator[S.HumanClip]:
        for r in self.clips(split=split, fraction=fraction, source=source):
            yield self.load_human(r.id)

    def load_robot(self, clip_id: str, stream: str = "robot"):
        """The clip's robot stream as a `jaxschur.robot.motion.Motion` (captions as its text);
        stream="curated" reads the tracker's physical replay of it instead (`curate`)."""
        from jaxschur.robot.motion import Motion

        f = self.load_stream(clip_id, stream)
        return Motion(
            fps=self.streams[stream].fps, text=self.record(clip_id).captions, **{k: np.array(v) for k, v in f.items()}
        )

    def stats(self, stream: str = "human") -> tuple[np.ndarray, np.ndarray]:
        """Per-feature mean and std (D,) over the train split, from the manifest's running sums."""
        st = self.manifest["streams"][stream]["stats"]
        return np.asarray(st["mean"], np.float32), np.asarray(st["std"], np.float32)

    def rejected(self) -> list[dict]:
        return list(self._rejected)

    def info(self) -> dict:
        """Counts for `data info`: hours, clips, per split / source / tag / stream, rejected."""
        recs = list(self._records.values())
        frames = sum(r.num_frames for r in recs)

        def group(key) -> dict:
            acc: dict = {}
            for r in recs:
                for k in key(r):
                    c = acc.setdefault(k, {"clips": 0, "hours": 0.0})
                    c["clips"] += 1
                    c["hours"] += r.duration / 3600
            return {k: {"clips": v["clips"], "hours": round(v["hours"], 4)} for k, v in sorted(acc.items())}

        splits = group(lambda r: (r.split,))
        return {
            "dir": str(self.root),
            "schema_version": self.manifest["schema_version"],
            "fps": self.fps,
            "clips": len(recs),
            "frames": frames,
            "hours": round(sum(r.duration for r in recs) / 3600, 4),
            "splits": {s: splits.get(s, {"clips": 0, "hours": 0.0}) for s, _ in SPLITS},
            "sources": group(lambda r: (r.source,)),
            "tags": dict(sorted(Counter(t for r in recs for t in r.tags).items())),
            "streams": {
                n: {
                    "clips": sum(n in r.streams for r in recs),
                    "shards": len(d["shards"]),
                    "frames": sum(s["frames"] for s in d["shards"]),
                }
                for n, d in self.manifest["streams"].items()
            },
            "curated": sum(r.curation is not None for r in recs),
            "rejected": len(self._rejected),
            "rejected_by_source": dict(sorted(Counter(d.get("source", "") for d in self._rejected).items())),
            "origins": [
                {k: s[k] for k in ("key", "kind", "clips", "frames", "rejected", "complete")}
                for s in self.manifest["sources"]
            ],
        }

    # ------------------------------------------------------------------ export

    def export_clip(self, clip_id: str, out) -> Path:
        """One clip -> `.npz`: human joints and, once the clip has a robot stream, the robot Motion
        file's fields (then `load_motion` reads it too; `joint_names` are the G1's, the human
        names are `human_joint_names`)."""
        r = self.record(clip_id)
        arrays = {
            "joints": np.array(self.load_frames(clip_id, "human")).reshape(-1, S.NUM_JOINTS, 3),  # (T, 22, 3)
            "fps": np.float32(r.fps),
            "human_fps": np.float32(r.fps),
            "human_joint_names": np.array(S.JOINT_NAMES),
            "captions": np.array(r.captions, dtype=str),
            "tags": np.array(r.tags, dtype=str),
            "clip_id": np.array(r.id),
            "source": np.array(r.source),
            "split": np.array(r.split),
        }
        if r.curation is not None:
            arrays["curation"] = np.array(json.dumps(r.curation))
        if "robot" in r.streams:
            from jaxschur.robot.constants import JOINT_NAMES as G1_JOINTS
            from jaxschur.robot.keypoints import KEYPOINT_NAMES

            arrays.update({k: np.array(v) for k, v in self.load_stream(clip_id, "robot").items()})
            arrays.update(
                fps=np.float32(self.streams["robot"].fps),
                joint_names=np.array(G1_JOINTS),
                keypoint_names=np.array(KEYPOINT_NAMES),
            )
            if r.captions:
                arrays["text"] = np.array(r.captions)
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        return _save(Path(out), lambda f: f.write(buf.getvalue()))

    # ------------------------------------------------------------------ writing

    def _need_write(self) -> None:
        if not self.writable or self._lock_fd is None:
            raise StoreError(f"{self.root}: opened read-only; use DatasetStore.open(dir, write=True)")

    def _write_shard(self, stream: str, ids: list[str], frames: list[np.ndarray]) -> tuple[str, list[dict]]:
        """Write one shard (frames + index) atomically; nothing refers to it until `_commit`."""
        name = f"{stream}-{len(self.manifest['streams'][stream]['shards']):05d}"
        offsets = np.cumsum([0] + [f.shape[0] for f in frames]).tolist()
        data = np.concatenate(frames, axis=0).astype(np.float32)  # (F, D)

        _save(self.root / SHARDS / f"{name}.npy", lambda f: np.save(f, data))
        _save_text(
            self.root / SHARDS / f"{name}.index.json",
            json.dumps({"stream": stream, "clip_ids": ids, "offsets": offsets}),
        )
        ptrs = [{"shard": name, "start": a, "stop": b} for a, b in zip(offsets[:-1], offsets[1:])]
        return name, ptrs

    def _add_shard_entry(
        self,
        manifest: dict,
        stream: str,
        name: str,
        ids: list[str],
        frames: list[np.ndarray],
        origin: str,
        train: list[bool],
    ) -> None:
        d = manifest["streams"][stream]
        d["shards"].append(
            {"name": name, "clips": len(ids), "frames": int(sum(f.shape[0] for f in frames)), "origin": origin}
        )
        st = d["stats"]
        s, ss, n = np.asarray(st["sum"], np.float64), np.asarray(st["sumsq"], np.float64), st["frames"]
        kept = [f for f, is_train in zip(frames, train) if is_train]
        if kept:  # one pass over the train frames, not one per clip
            f64 = np.concatenate(kept, axis=0, dtype=np.float64)
            s, ss, n = s + f64.sum(0), ss + np.einsum("fd,fd->d", f64, f64), n + f64.shape[0]
        d["stats"] = _stats_json(n, s, ss)

    def _commit(self, manifest: dict, clip_lines: list[dict], reject_lines: list[dict]) -> None:
        """Append log lines, fsync, then replace the manifest (the commit point)."""
        for fname, lines, key in ((CLIPS, clip_lines, "clips_bytes"), (REJECTED, reject_lines, "rejected_bytes")):
            if lines:
                with open(self.root / fname, "ab") as f:
                    if f.tell() != manifest[key]:  # the tail of a commit of ours that failed (we hold the lock)
                        f.truncate(manifest[key])
                        f.seek(manifest[key])
                    f.write(b"".join(_line(d) for d in lines))
                    f.flush()
                    os.fsync(f.fileno())
                    manifest[key] = f.tell()
        _save_text(self.root / MANIFEST, json.dumps(manifest, indent=1))
        self.manifest = manifest
        for d in clip_lines:
            if "update" in d:
                self._records[d["id"]] = ClipRecord.from_json(_merge(self._records[d["id"]].to_json(), d["update"]))
            else:
                self._records[d["id"]] = ClipRecord.from_json(d)
        self._rejected.extend(reject_lines)

    def _manifest_copy(self) -> dict:
        return json.loads(json.dumps(self.manifest))

    def commit_human_shard(
        self, origin: str, clips: list[S.HumanClip], rejects: list[dict], source_entry: dict
    ) -> None:
        """Builder step: write `clips` (already checked, at the store's fps) as one human shard, and
        commit them together with `rejects` and the updated manifest entry of their source."""
        self._need_write()
        m = self._manifest_copy()
        lines = []
        if clips:
            ids = [c.clip_id for c in clips]
            frames = [np.asarray(c.joints, np.float32).reshape(c.num_frames, -1) for c in clips]  # (T, 66)
            name, ptrs = self._write_shard("human", ids, frames)
            splits = [split_of(i) for i in ids]
            self._add_shard_entry(m, "human", name, ids, frames, origin, [s == SPLITS[0][0] for s in splits])
            for c, sp, ptr in zip(clips, splits, ptrs):
                lines.append(
                    ClipRecord(
                        id=c.clip_id,
                        source=c.source,
                        origin=origin,
                        captions=tuple(c.captions),
                        tags=tuple(c.tags),
                        num_frames=c.num_frames,
                        fps=float(c.fps),
                        split=sp,
                        streams={"human": ptr},
                    ).to_json()
                )
        keys = [s["key"] for s in m["sources"]]
        if origin in keys:
            m["sources"][keys.index(origin)] = source_entry
        else:
            m["sources"].append(source_entry)
        self._commit(m, lines, rejects)

    def update_clip(self, clip_id: str, **fields) -> None:
        """Set fields of one clip (e.g. `curation={...}`, new `captions`); dict values merge into dicts."""
        self.update_clips({clip_id: fields})

    def update_clips(self, updates: dict[str, dict]) -> None:
        """Many `update_clip`s in one commit: one patch line per clip appended to clips.jsonl."""
        self._need_write()
        lines = []
        for cid, fields in updates.items():
            self.record(cid)
            bad = _PROTECTED & set(fields)
            if bad:
                raise ValueError(f"update_clip cannot change {sorted(bad)} (set by the builder)")
            for k in ("captions", "tags"):
                if k in fields:
                    fields = {**fields, k: [str(x) for x in fields[k]]}
            lines.append({"id": cid, "update": json.loads(json.dumps(fields, default=_plain))})
        if lines:
            self._commit(self._manifest_copy(), lines, [])

    def add_stream(
        self,
        spec: StreamSpec,
        items: Iterable[tuple[str, dict[str, np.ndarray]]],
        shard_frames: int = DEFAULT_SHARD_FRAMES,
    ) -> int:
        """Add a stream (e.g. `robot`) to existing clips: items are (clip_id, {field: (T, *shape)}).
        Written in its own shards, committed per shard; clips that already have the stream are
        skipped, so a killed run resumes by calling this again. Returns the number of clips added."""
        self._need_write()
        known = self.manifest["streams"].get(spec.name)
        if known is not None and StreamSpec.from_json(spec.name, known) != spec:
            raise ValueError(f"stream {spec.name!r} exists with another layout: {known['fields']}")
        if known is None:
            m = self._manifest_copy()
            m["streams"][spec.name] = _empty_stream(spec)
            self._commit(m, [], [])
        ids: list[str] = []
        frames: list[np.ndarray] = []
        added = 0

        def flush():
            nonlocal ids, frames, added
            if not ids:
                return
            m = self._manifest_copy()
            name, ptrs = self._write_shard(spec.name, ids, frames)
            self._add_shard_entry(
                m, spec.name, name, ids, frames, "", [self._records[i].split == SPLITS[0][0] for i in ids]
            )
            self._commit(m, [{"id": i, "update": {"streams": {spec.name: p}}} for i, p in zip(ids, ptrs)], [])
            added += len(ids)
            ids, frames = [], []

        for cid, arrays in items:
            if spec.name in self.record(cid).streams or cid in ids:
                continue
            f = spec.pack(arrays)
            if f.shape[0] < 1 or not np.isfinite(f).all():
                raise ValueError(f"clip {cid!r}: stream {spec.name!r} is empty or not finite")
            ids.append(cid)
            frames.append(f)
            if sum(x.shape[0] for x in frames) >= shard_frames:
                flush()
        flush()
        return added

    def drop_stream(self, name: str) -> int:
        """Remove a derived stream (e.g. `curated`, before curating again with another policy): the
        stream and every clip's pointer to it go in one commit, then its shard files are deleted.
        The human and robot streams are the dataset itself and cannot be dropped. Returns the number
        of clips that had the stream."""
        self._need_write()
        if name in ("human", "robot"):
            raise ValueError(f"stream {name!r} cannot be dropped (only derived streams such as 'curated')")
        if name not in self.manifest["streams"]:
            return 0
        m = self._manifest_copy()
        shards = [sh["name"] for sh in m["streams"].pop(name)["shards"]]
        ids = [r.id for r in self._records.values() if r.has(name)]
        self._commit(m, [{"id": i, "update": {"streams": {name: None}}} for i in ids], [])
        for sh in shards:  # nothing refers to them any more
            self._mmaps.pop(sh, None)
            for suffix in (".npy", ".index.json"):
                (self.root / SHARDS / f"{sh}{suffix}").unlink(missing_ok=True)
        return len(ids)

    def add_robot(self, items: Iterable[tuple[str, object]], shard_frames: int = DEFAULT_SHARD_FRAMES) -> int:
        """`add_stream` for retargeted robot motions: items are (clip_id, robot Motion); every motion
        must have the stream's fps (that of the first motion when the stream is new)."""
        items = iter(items)
        first = next(items, None)
        if first is None:
            return 0
        known = self.manifest["streams"].get("robot")
        spec = robot_spec(float(known["fps"]) if known else float(first[1].fps))
        fields = [f for f, _ in spec.fields]

        def arrays():
            for cid, motion in itertools.chain([first], items):
                if abs(float(motion.fps) - spec.fps) > 1e-6:
                    raise ValueError(f"clip {cid!r}: robot fps {motion.fps} differs from the stream's {spec.fps}")
                yield cid, {f: getattr(motion, f) for f in fields}

        return self.add_stream(spec, arrays(), shard_frames)


def _empty_stream(spec: StreamSpec) -> dict:
    d = spec.to_json()
    d["shards"] = []
    d["stats"] = _stats_json(0, np.zeros(spec.dim), np.zeros(spec.dim))
    return d


def _empty_manifest(fps: float) -> dict:
    human = _empty_stream(dataclasses.replace(HUMAN, fps=fps))
    human["joint_names"] = list(S.JOINT_NAMES)
    human["layout"] = "joint-major: column 3*j + axis is joint j (SMPL order) coordinate x/y/z, metres, z up"
    return {
        "schema_version": SCHEMA_VERSION,
        "fps": fps,
        "splits": {
            "rule": "u = first 8 bytes of sha1(clip_id) / 2^64; train u < 0.80, test u < 0.95, else val",
            "shares": dict(SPLITS),
            "fraction_rule": "fraction f = train clips with u < 0.80 * f",
        },
        "streams": {"human": human},
        "sources": [],
        "clips_bytes": 0,
        "rejected_bytes": 0,
    }


def _discard_uncommitted(root: Path, manifest: dict) -> None:
    """Undo what a killed writer left after its last commit: log tails, shard files, temp files."""
    for fname, key in ((CLIPS, "clips_bytes"), (REJECTED, "rejected_bytes")):
        p = root / fname
        n = manifest[key]
        size = p.stat().st_size if p.exists() else 0
        if size < n:
            raise StoreError(f"{p}: shorter than the {n} committed bytes the manifest records (store damaged)")
        if size > n or not p.exists():
            with open(p, "ab") as f:
                f.truncate(n)
                os.fsync(f.fileno())
    committed = {s["name"] for d in manifest["streams"].values() for s in d["shards"]}
    for folder in (root, root / SHARDS):
        if not folder.is_dir():
            continue
        for p in folder.iterdir():
            if p.name.startswith(".") and p.name.endswith(".tmp"):
                p.unlink()  # an atomic write that never got renamed
            elif folder.name == SHARDS and p.is_file():
                stem = p.name.removesuffix(".npy").removesuffix(".index.json")
                if stem not in committed:
                    p.unlink()
