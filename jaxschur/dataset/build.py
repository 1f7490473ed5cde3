"""Build a dataset store from one human source at a time: resumable, appendable, never crashed by bad input.

A `Source` yields `HumanClip`s and `Rejected`s (the synthesiser by index, the file loaders of
`jaxschur.human.formats` by walking a folder). `build` checks every clip with
`skeleton.check_clip` (after resampling to the store's fps), captions clips that have no text with
the kinematic captioner (tagged `auto_caption`), buffers the good ones into a shard and
commits the shard when it holds `shard_frames` frames; bad clips, loader rejections, exceptions of a
source and duplicate ids become lines of rejected.jsonl, committed with the next shard.

Resume: the manifest's entry for the source records how many items were consumed at the last
commit. A positional source (the synthesiser: item i is `make_clip(cfg, i)`) restarts there; a file
source is re-read from the start and skips the ids (and rejections) its earlier runs committed.
Either way the shards come out as a clean build would write them. A second source (another key)
only adds shards, so existing shard files are never rewritten; running the same synth config with
more `hours` extends it.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from jaxschur.dataset.store import DEFAULT_SHARD_FRAMES, DatasetStore
from jaxschur.human import skeleton as S


@dataclasses.dataclass(frozen=True)
class Source:
    """Something `build` can read.

    key: identity in the manifest (same key = same source: resume / extend it).
    iterate(start): items from position `start`; for a `positional` source exactly the items a
      full run yields after its first `start` ones, otherwise `start` is always 0.
    """

    kind: str
    key: str
    iterate: Callable[[int], Iterator[S.HumanClip | S.Rejected]]
    describe: dict = dataclasses.field(default_factory=dict)  # JSON-able: config, path, options
    positional: bool = False
    total: int | None = None  # items a full run yields, when known (progress bar, resume)
    path: str = ""


@dataclasses.dataclass(frozen=True)
class BuildReport:
    source: str
    added: int
    frames: int
    rejected: int
    skipped: int  # already in the store from an earlier (killed or finished) run of this source
    shards: int
    complete: bool
    seconds: float

    @property
    def hours(self) -> float:
        return self.frames / S.FPS / 3600


# SynthConfig fields added after stores were built, with the value that makes the clips those stores
# hold: at that value a field stays out of the source key, so such a store resumes and extends as before
_SYNTH_ADDED = {"style": 0.0}


def synth_clip_count(cfg, hours: float, probe: int = 64) -> int:
    """Clips for about `hours` of synthetic motion: hours / the mean duration of the first `probe` clips.

    A count fixed up front (not a running total) keeps the source positional, so a killed build
    resumes at its position without regenerating what it already stored; the build report gives
    the exact hours.
    """
    from jaxschur.human import synth

    mean = float(np.mean([c.duration for c in synth.iter_clips(cfg, 0, probe)]))
    return max(1, int(np.ceil(hours * 3600.0 / mean)))


def synth_source(cfg=None, hours: float | None = None, clips: int | None = None) -> Source:
    """The procedural synthesiser as a positional source: `hours` of motion (or `clips` clips)."""
    from jaxschur.human import synth

    cfg = synth.SynthConfig() if cfg is None else cfg
    if clips is None:
        if hours is None:
            raise ValueError("synth source needs hours= (or clips=)")
        clips = synth_clip_count(cfg, hours)
    n = int(clips)
    seed = getattr(cfg, "seed", 0)

    def iterate(start: int):
        for i in range(start, n):
            try:
                yield synth.make_clip(cfg, i)
            except Exception as e:  # a synthesiser bug must not end the build
                yield S.Rejected(f"synth-{seed}-{i:08d}", "synth", f"synthesiser error: {type(e).__name__}: {e}")

    describe = {"config": _jsonable(dataclasses.asdict(cfg))}
    named = {k: v for k, v in describe["config"].items() if _SYNTH_ADDED.get(k, object()) != v}
    key = "synth:" + ",".join(f"{k}={json.dumps(v)}" for k, v in sorted(named.items()))
    return Source("synth", key, iterate, {**describe, "target_clips": n}, positional=True, total=n)


def file_source(kind: str, path, **options) -> Source:
    """A folder or file read by `jaxschur.human.formats.iter_source(kind, path, **options)`."""
    from jaxschur.human import formats

    if kind not in formats.SOURCE_KINDS:
        raise ValueError(f"unknown source kind {kind!r}; choose from {tuple(formats.SOURCE_KINDS)} or 'synth'")
    path = Path(path).resolve()
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file or folder")
    # a map given as a file is named by its absolute path (the source key must not depend on the cwd);
    # a ready-made map name or a dict stays as it is
    opts = {
        k: (str(Path(v).resolve()) if isinstance(v, (str, Path)) and Path(v).is_file() else v)
        for k, v in options.items()
        if v is not None
    }
    describe = {"path": str(path), "options": _jsonable(opts)}
    key = f"{kind}:{path}" + (
        ":" + json.dumps(describe["options"], sort_keys=True, separators=(",", ":")) if opts else ""
    )
    return Source(kind, key, lambda start: formats.iter_source(kind, path, **opts), describe, path=str(path))


def video_source(path, cache=None, progress: bool = False, focal: float = 1.0) -> Source:
    """A video file or folder of videos through pose estimation (`jaxschur.human.video.iter_videos`).

    cache: folder for each finished video's landmarks, so a killed build re-runs pose estimation only
    on the videos it had not finished (`build` puts it in the store as `video_cache/`).
    """
    from jaxschur.human import video

    path = Path(path).resolve()
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file or folder")
    cfg = video.VideoConfig(focal=float(focal))
    describe = {"path": str(path), "options": {"focal": cfg.focal, "backend": video.MediaPipePose.name}}
    key = f"video:{path}" + (f":focal={cfg.focal:g}" if cfg.focal != 1.0 else "")
    return Source(
        "video", key, lambda start: video.iter_videos(path, cache, progress, cfg=cfg), describe, path=str(path)
    )


def make_source(kind: str, path_or_cfg=None, *, hours: float | None = None, **options) -> Source:
    if kind == "video":
        if path_or_cfg is None:
            raise ValueError("source 'video' needs a path")
        return video_source(path_or_cfg, **options)
    if kind == "synth":
        return synth_source(path_or_cfg, hours=hours, **options)
    if path_or_cfg is None:
        raise ValueError(f"source {kind!r} needs a path")
    return file_source(kind, path_or_cfg, **options)


def _jsonable(x):
    return json.loads(json.dumps(x, default=str))


def build(
    directory,
    source: str | Source,
    path_or_cfg=None,
    *,
    hours: float | None = None,
    shard_frames: int = DEFAULT_SHARD_FRAMES,
    progress: bool = False,
    **options,
) -> BuildReport:
    """Add one source to the store at `directory` (created if missing), resuming a killed run.

    source: a `Source`, or a kind ("synth", "humanml3d", "bvh", "joints", "video") with `path_or_cfg`
    (a `SynthConfig` or a path) and `hours` / loader options (`joint_map=` for "joints").
    """
    t0 = time.time()
    if source == "video":
        options = {"cache": Path(directory) / "video_cache", "progress": progress, **options}
    src = source if isinstance(source, Source) else make_source(source, path_or_cfg, hours=hours, **options)
    with DatasetStore.open(directory, write=True, create=True) as store:
        return _Builder(store, src, shard_frames, progress).run(t0)


def _reject_key(clip_id: str, path: str, at: int) -> tuple:
    """What makes a rejection the same one on a rerun: its id, or for an id-less item its position."""
    return (clip_id, path) if clip_id else (f"@{at}", path)


class _Builder:
    def __init__(self, store: DatasetStore, src: Source, shard_frames: int, progress: bool):
        self.store, self.src, self.shard_frames, self.progress = store, src, int(shard_frames), progress
        old = next((s for s in store.manifest["sources"] if s["key"] == src.key), None)
        self.entry = (
            dict(old)
            if old
            else {
                "key": src.key,
                "kind": src.kind,
                **src.describe,
                "position": 0,
                "clips": 0,
                "frames": 0,
                "rejected": 0,
                "complete": False,
            }
        )
        self.entry.update(src.describe)  # e.g. a larger synth target
        self.mine = {r.id for r in store.clips() if r.origin == src.key}  # committed by earlier runs
        self.others = {r.id: r.origin for r in store.clips() if r.origin != src.key}
        self.mine_rejects = {
            _reject_key(d["id"], d.get("path", ""), d.get("at", -1))
            for d in store.rejected()
            if d.get("origin") == src.key
        }
        self.pos = 0  # index of the current item in the source
        self.run_ids: set[str] = set()
        self.clips: list[S.HumanClip] = []
        self.rejects: list[dict] = []
        self.frames = 0
        self.added = self.added_frames = self.rejected = self.skipped = self.shards = 0

    def run(self, t0: float) -> BuildReport:
        from tqdm import tqdm

        src = self.src
        start = int(self.entry["position"]) if src.positional else 0
        pos, complete = start, True
        it = src.iterate(start)
        with tqdm(
            total=src.total,
            initial=start if src.positional else 0,
            unit="clip",
            file=sys.stderr,
            disable=not self.progress,
            desc=src.kind,
            dynamic_ncols=True,
        ) as bar:
            while True:
                try:
                    item = next(it)
                except StopIteration:
                    break
                except Exception as e:  # a loader that raises instead of yielding Rejected
                    self.pos = pos
                    self._reject("", src.kind, src.path, f"source stopped: {type(e).__name__}: {e}")
                    complete = False
                    break
                self.pos = pos
                pos += 1
                bar.update(1)
                self._admit(item)
                if self.frames >= self.shard_frames:
                    self._commit(pos, complete=False)
                    bar.set_postfix(shards=self.shards, rejected=self.rejected)
            self._commit(pos, complete=complete)
            bar.set_postfix(shards=self.shards, rejected=self.rejected)
        return BuildReport(
            src.key, self.added, self.added_frames, self.rejected, self.skipped, self.shards, complete, time.time() - t0
        )

    def _reject(self, clip_id: str, source: str, path: str, reason: str) -> None:
        key = _reject_key(clip_id, path, self.pos)
        if key in self.mine_rejects:
            self.skipped += 1
            return
        self.mine_rejects.add(key)
        self.rejects.append(
            {"id": clip_id, "source": source, "origin": self.src.key, "path": path, "reason": reason, "at": self.pos}
        )

    def _admit(self, item) -> None:
        src, fps = self.src, self.store.fps
        if isinstance(item, S.Rejected):
            self._reject(item.clip_id, item.source or src.kind, item.path, item.reason)
            return
        if not isinstance(item, S.HumanClip):
            self._reject("", src.kind, src.path, f"source yielded {type(item).__name__}, not a HumanClip")
            return
        cid, name = str(item.clip_id), item.source or src.kind
        if not cid:
            self._reject("", name, src.path, "clip has no id")
            return
        if cid in self.run_ids:
            self._reject(cid, name, "", "duplicate clip id within the source")
            return
        self.run_ids.add(cid)
        if cid in self.mine:
            self.skipped += 1
            return
        if cid in self.others:
            self._reject(cid, name, "", f"duplicate clip id: already in the store from {self.others[cid]}")
            return
        try:
            joints = np.asarray(item.joints, np.float64)
            clip_fps = float(item.fps)
            if not np.isfinite(clip_fps) or clip_fps <= 0:
                reasons = [f"bad fps {item.fps!r}"]
            else:
                if joints.ndim == 3 and joints.shape[1:] == (S.NUM_JOINTS, 3) and abs(clip_fps - fps) > 1e-9:
                    joints = S.resample(joints, clip_fps, fps)
                reasons = S.check_clip(joints, fps)
        except Exception as e:  # an array that is not numeric, a malformed clip
            reasons = [f"unreadable clip: {type(e).__name__}: {e}"]
        if reasons:
            self._reject(cid, name, "", "; ".join(reasons))
            return
        captions = tuple(str(c) for c in item.captions if str(c).strip())
        tags = tuple(str(t) for t in item.tags)
        if not captions:  # mocap and video come without text: describe the motion from its joints
            from jaxschur.human.captioner import describe

            captions = (describe(S.HumanClip(joints=joints.astype(np.float32), fps=fps)).caption,)
            tags += ("auto_caption",)
        clip = S.HumanClip(
            joints=joints.astype(np.float32), fps=fps, captions=captions, source=name, tags=tags, clip_id=cid
        )
        self.clips.append(clip)
        self.frames += clip.num_frames

    def _commit(self, pos: int, complete: bool) -> None:
        e = self.entry
        e["position"] = pos
        e["clips"] += len(self.clips)
        e["frames"] += self.frames
        e["rejected"] += len(self.rejects)
        e["complete"] = complete
        self.store.commit_human_shard(self.src.key, self.clips, self.rejects, dict(e))
        self.added += len(self.clips)
        self.added_frames += self.frames
        self.rejected += len(self.rejects)
        self.shards += bool(self.clips)
        self.clips, self.rejects, self.frames = [], [], 0
