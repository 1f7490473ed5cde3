"""Robot motions -> normalised frame arrays and random training windows for the motion tokenizer.

Follows the SCHUR data path (paper Sec. IV-B / V-A): each clip is canonicalised (frame 0's root at the
xy origin, facing +x) and packed into the 137-d frame (or the 35-d naive ablation,
`jaxschur.robot.representation`; layouts by name: `tokenizer.layouts`); a split's clips are
concatenated into one (F, E) array with clip offsets (`FrameSet`), standardised with train-split statistics. Training windows are drawn uniformly
over the valid start positions of clips at least `window` frames long (T2M-GPT-style random crops);
`WindowSampler.batch_at(step)` depends only on (seed, step), so a resumed run sees exactly the batches
an uninterrupted one would. Evaluation uses every non-overlapping window (`eval_windows`).
Departure: windows never cross clip boundaries, and shorter clips are skipped (counted), not padded.

On the device (`tokenizer.train`): when a split's normalised frames fit `device_budget()`, they are
placed on every device once and each step sends only its window starts (`WindowSampler.firsts_at`),
gathered inside the jitted step: the same float32 values as the host batches, without a host gather
and a host-to-device copy of every batch.

Streaming (issue #11): above `shards.memory_budget()`, or with `stream=True` (`--stream-data`),
`FrameSet.from_store` keeps its frames in the sharded, memory-mapped on-disk cache of
`jaxschur.tokenizer.shards` (built once per dataset version) instead of RAM. The sampling API and
the batches are the same for a seed (windows are gathered, then normalised: the same elementwise
float32 ops), so training is bit-identical either way; `WindowSampler.lazy_batch_at` lets each
process of a multi-process run read only its own devices' rows (`core.parallel.HostBatch`).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from pathlib import Path

import numpy as np

from jaxschur.core import parallel
from jaxschur.core.io import atomic_write
from jaxschur.dataset.store import DatasetStore
from jaxschur.robot.representation import FULL, FrameLayout, Normalizer, canonicalize, pack
from jaxschur.tokenizer import shards as SH
from jaxschur.tokenizer.layouts import as_layout

FORMAT_VERSION = 2  # 2: the heading-frame root and keypoints of representation.py


MIN_BUCKET = 256  # clips are padded to a power-of-two length >= this, so a few compiles serve all


@functools.cache
def _frames_fn(layout: FrameLayout):
    import jax

    def frames(root_pos, root_quat, dof, kpos, kquat):  # (T, ...) each -> (T, E)
        root_pos, root_quat, kpos, kquat = canonicalize(root_pos, root_quat, kpos, kquat)
        return pack(root_pos, root_quat, dof, kpos, kquat, layout=layout)

    return jax.jit(frames)


def motion_frames(motion, layout=FULL) -> np.ndarray:
    """A `jaxschur.robot.motion.Motion` -> canonicalised, packed frames (T, E) float32 (not normalised).

    Jitted on the clip padded (by repeating its last frame) to a power-of-two length: canonicalising
    reads frame 0 and unwrapping is causal, so the padding changes no real frame.
    """
    layout = as_layout(layout)
    T = motion.num_frames
    padded = max(MIN_BUCKET, 1 << (T - 1).bit_length())
    parts = [motion.root_pos, motion.root_quat, motion.dof_pos, motion.keypoint_pos, motion.keypoint_quat]
    parts = [np.concatenate([a, np.repeat(a[-1:], padded - T, axis=0)]).astype(np.float32) for a in parts]
    return np.asarray(_frames_fn(layout)(*parts), np.float32)[:T]


@dataclasses.dataclass(frozen=True, eq=False)
class FrameSet:
    """All clips of a split as one array.

    frames (F, E) float32, un-normalised; clip c is frames[offsets[c]:offsets[c + 1]]: a numpy array,
    or (streaming) a lazy `shards.FrameShards` whose rows are read from memory-mapped shards.
    offsets (C + 1,) int64; clip_ids (C,) str; normalizer holds the (train) mean/std.
    """

    frames: np.ndarray  # (F, E), or shards.FrameShards
    offsets: np.ndarray  # (C + 1,)
    clip_ids: tuple[str, ...]
    layout: FrameLayout
    normalizer: Normalizer
    split: str = ""

    def __post_init__(self):
        F, E = self.frames.shape
        assert E == self.layout.dim, f"{self.layout.name} frames have {self.layout.dim} features, got {E}"
        assert self.offsets.ndim == 1 and self.offsets[0] == 0 and self.offsets[-1] == F, (self.offsets[:3], F)
        assert np.all(np.diff(self.offsets) >= 0), "offsets must be non-decreasing"
        assert len(self.clip_ids) == len(self.offsets) - 1, (len(self.clip_ids), len(self.offsets))
        if self.normalizer.mean.shape != (E,):
            raise ValueError(
                f"normalizer has {self.normalizer.mean.shape[0]} features, {self.layout.name} frames have {E}"
            )

    # ------------------------------------------------------------------ building

    @classmethod
    def from_frames(
        cls, clips, clip_ids=None, layout=FULL, normalizer: Normalizer | None = None, split: str = ""
    ) -> FrameSet:
        """Clips of packed frames [(T_i, E), ...] -> FrameSet. With no `normalizer`, one is fit on these frames."""
        layout = as_layout(layout)
        clips = [np.asarray(c, np.float32) for c in clips]
        if not clips:
            raise ValueError("a FrameSet needs at least one clip")
        ids = tuple(str(i) for i in (clip_ids if clip_ids is not None else range(len(clips))))
        if len(ids) != len(clips):
            raise ValueError(f"{len(clips)} clips but {len(ids)} clip ids")
        offsets = np.concatenate([[0], np.cumsum([c.shape[0] for c in clips])]).astype(np.int64)
        frames = np.concatenate(clips, axis=0)  # (F, E)
        if normalizer is None:
            normalizer = Normalizer.fit(frames)
        return cls(frames, offsets, ids, layout, normalizer, split)

    @classmethod
    def from_motions(
        cls, motions, clip_ids=None, layout=FULL, normalizer: Normalizer | None = None, split: str = ""
    ) -> FrameSet:
        """Robot Motions -> FrameSet (canonicalised per clip). Pass the train normaliser for test/val."""
        layout = as_layout(layout)
        return cls.from_frames([motion_frames(m, layout) for m in motions], clip_ids, layout, normalizer, split)

    @classmethod
    def from_store(
        cls,
        store,
        split: str = "train",
        fraction: float | None = None,
        layout=FULL,
        normalizer: Normalizer | None = None,
        stream: bool | None = None,
        cache_dir=None,
    ) -> FrameSet:
        """Clips of a `DatasetStore` (or its folder) that have a robot stream.

        `fraction` selects the nested train subset (the data-fraction ablation; its normaliser is fit
        on that subset, the data the model sees). The normaliser is fit here only for the train split; test/val must be given the train one, so metrics use train stats.
        stream: None streams from `shards` (the on-disk cache, in `cache_dir`, default
        `<store>/frame_cache`) when the frames and their normalised copy would exceed
        `shards.memory_budget()`; True / False force it. Either way the set holds the same values.
        """

        if normalizer is None and split != "train":
            raise ValueError(
                f"split {split!r} needs the train split's normalizer (FrameSet.from_store(..., normalizer=train.normalizer))"
            )
        opened = not isinstance(store, DatasetStore)
        store = DatasetStore.open(store) if opened else store
        try:
            records = store.clips(split=split, fraction=fraction, stream="robot")
            if not records:
                raise ValueError(f"{store.root}: no clips with a robot stream in split {split!r} (fraction {fraction})")
            layout = as_layout(layout)
            frames = sum(r.streams["robot"]["stop"] - r.streams["robot"]["start"] for r in records)
            if SH.want_stream(stream, 2 * 4 * layout.dim * frames):  # frames + normalized(), float32
                fs = SH.build_frame_shards(store, split, fraction, layout, frames_of=motion_frames, cache_dir=cache_dir)
                logging.getLogger(__name__).info("%s split: %d frames streamed from %s", split, fs.shape[0], fs.folder)
                if normalizer is None:
                    normalizer = SH.fit_normalizer(fs)
                return cls(fs, fs.offsets, fs.clip_ids, layout, normalizer, split)
            motions = (store.load_robot(r.id) for r in records)
            return cls.from_motions(motions, [r.id for r in records], layout, normalizer, split)
        finally:
            if opened:
                store.close()

    # ------------------------------------------------------------------ views

    @property
    def streaming(self) -> bool:
        """Whether the frames are read from on-disk shards (`from_store(stream=...)`)."""
        return not isinstance(self.frames, np.ndarray)

    @property
    def num_clips(self) -> int:
        return len(self.clip_ids)

    @property
    def num_frames(self) -> int:
        return int(self.frames.shape[0])

    @property
    def lengths(self) -> np.ndarray:
        """(C,) frames per clip."""
        return np.diff(self.offsets)

    def clip(self, c: int) -> np.ndarray:
        """Clip c's frames (T_c, E), un-normalised."""
        return self.frames[self.offsets[c] : self.offsets[c + 1]]

    def normalized(self) -> np.ndarray:
        """All frames standardised (F, E) float32, computed once (streaming: reads every shard)."""
        cached = self.__dict__.get("_normalized")
        if cached is None:
            cached = np.asarray(self.normalizer.normalize(np.asarray(self.frames)), np.float32)
            object.__setattr__(self, "_normalized", cached)
        return cached

    def normalized_rows(self, idx) -> np.ndarray:
        """Standardised frames at global frame indices idx (any int shape) -> (*idx.shape, E) float32.
        In memory: rows of `normalized()`; streaming: the rows gathered, then normalised (same values)."""
        if not self.streaming:
            return self.normalized()[idx]
        return np.asarray(self.normalizer.normalize(self.frames.take(idx)), np.float32)

    # ------------------------------------------------------------------ files

    def save(self, path) -> Path:
        """One `.npz` (numpy alone reads it): frames, offsets, mean, std, layout, clip_ids, split."""
        arrays = dict(
            format_version=np.int32(FORMAT_VERSION),
            frames=np.asarray(self.frames, np.float32),
            offsets=self.offsets.astype(np.int64),
            layout=np.array(self.layout.name),
            clip_ids=np.array(self.clip_ids, dtype=str),
            split=np.array(self.split),
            **{k: v.astype(np.float32) for k, v in self.normalizer.to_arrays().items()},
        )

        def write(tmp):
            with open(tmp, "wb") as f:  # a file object: np.savez would append ".npz" to a path
                np.savez(f, **arrays)

        return atomic_write(path, write)

    @classmethod
    def load(cls, path) -> FrameSet:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
        version = int(d.get("format_version", -1))
        if version != FORMAT_VERSION:
            raise ValueError(f"{path}: FrameSet format {version}, this code reads {FORMAT_VERSION}")
        return cls(
            frames=d["frames"].astype(np.float32),
            offsets=d["offsets"].astype(np.int64),
            clip_ids=tuple(str(i) for i in d["clip_ids"].reshape(-1)),
            layout=as_layout(str(d["layout"])),
            normalizer=Normalizer.from_arrays(d),
            split=str(d["split"]),
        )


class WindowSampler:
    """Random normalised windows (B, window, E), a pure function of (seed, step).

    Starts are uniform over all valid start positions (so a clip is drawn in proportion to
    `length - window + 1`); clips shorter than `window` are skipped and counted in `skipped`.
    """

    def __init__(self, frameset: FrameSet, window: int = 64, batch: int = 32, seed: int = 0):
        assert window >= 1 and batch >= 1, (window, batch)
        self.frameset, self.window, self.batch, self.seed = frameset, int(window), int(batch), int(seed)
        lengths = frameset.lengths
        self.clips = np.flatnonzero(lengths >= window)  # (C',) usable clip indices
        self.skipped = int(frameset.num_clips - self.clips.size)
        if self.clips.size == 0:
            raise ValueError(
                f"no clip is at least {window} frames long (longest {int(lengths.max())}); {self.skipped} clips skipped"
            )
        counts = lengths[self.clips] - window + 1  # (C',) start positions per clip
        self._cum = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)  # (C' + 1,)
        self.num_starts = int(self._cum[-1])

    def starts_at(self, step: int) -> tuple[np.ndarray, np.ndarray]:
        """(clip index (B,), start frame within the clip (B,)) of batch `step`."""
        rng = np.random.default_rng([self.seed, int(step)])
        u = rng.integers(0, self.num_starts, size=self.batch)  # (B,)
        k = np.searchsorted(self._cum, u, side="right") - 1  # (B,) position among usable clips
        return self.clips[k], u - self._cum[k]

    def _windows(self, first: np.ndarray) -> np.ndarray:
        """Global first frames (n,) -> normalised windows (n, window, E) float32."""
        return self.frameset.normalized_rows(first[:, None] + np.arange(self.window)[None, :])  # (n, window, E)

    def firsts_at(self, step: int) -> np.ndarray:
        """Global first frames (B,) int64 of batch `step`'s windows (rows of `FrameSet.frames`)."""
        clip, start = self.starts_at(step)
        return self.frameset.offsets[clip] + start

    def batch_at(self, step: int) -> np.ndarray:
        """Normalised windows (B, window, E) float32 for training step `step`."""
        return self._windows(self.firsts_at(step))  # (B, window, E)

    def lazy_batch_at(self, step: int) -> parallel.HostBatch:
        """`batch_at(step)` as a `HostBatch`: the windows are gathered only for the rows asked for
        (`core.parallel.global_array` asks for this process's devices' rows)."""
        first = self.firsts_at(step)  # (B,) global frame index
        E = self.frameset.layout.dim
        return parallel.HostBatch((self.batch, self.window, E), np.float32, lambda rows: self._windows(first[rows]))

    def __iter__(self):
        step = 0
        while True:
            yield self.batch_at(step)
            step += 1


DEVICE_ENV = "JAXSCHUR_DEVICE_DATA_BYTES"


def device_budget() -> int:
    """Bytes of normalised training frames placed on each device: $JAXSCHUR_DEVICE_DATA_BYTES, else a
    quarter of the smallest local device's memory where the backend reports it (GPU, TPU), else a
    quarter of `shards.memory_budget()` (CPU devices share the host's memory)."""
    import os

    import jax

    if os.environ.get(DEVICE_ENV, "").strip():
        return int(float(os.environ[DEVICE_ENV]))
    limits = []
    for d in jax.local_devices():
        try:
            stats = d.memory_stats() or {}
        except Exception:  # backends without memory stats  # noqa: BLE001
            stats = {}
        if stats.get("bytes_limit"):
            limits.append(int(stats["bytes_limit"]))
    if limits:
        return min(limits) // 4
    return SH.memory_budget() // 4


def eval_windows(frameset: FrameSet, window: int = 64, max_windows: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Every non-overlapping window of the split, in clip order (a clip's trailing remainder is dropped),
    or the first `max_windows` of them (only those are gathered).

    Returns windows (M, window, E) normalised float32 and their clip ids (M,) str.
    """
    first, ids = eval_window_starts(frameset, window, max_windows)
    return eval_windows_at(frameset, first, window), ids


def eval_window_starts(
    frameset: FrameSet, window: int = 64, max_windows: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """`eval_windows`' windows as global first frames (M,) int64 and clip ids (M,) str, nothing gathered."""
    firsts, ids = [], []
    for c, L in enumerate(frameset.lengths):
        n = int(L) // window
        firsts.append(frameset.offsets[c] + window * np.arange(n, dtype=np.int64))
        ids += [frameset.clip_ids[c]] * n
    first = np.concatenate(firsts) if firsts else np.zeros(0, np.int64)
    if max_windows is not None:
        first, ids = first[:max_windows], ids[:max_windows]
    return first, np.array(ids, dtype=str)


def eval_windows_at(frameset: FrameSet, first: np.ndarray, window: int = 64) -> np.ndarray:
    """Normalised windows (n, window, E) float32 starting at global frames first (n,)."""
    return frameset.normalized_rows(first[:, None] + np.arange(window)[None, :]).astype(np.float32)  # (n, window, E)
