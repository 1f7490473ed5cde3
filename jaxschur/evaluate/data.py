"""Motion windows and contrastive (text, motion) batches for the evaluator.

Frames are the canonical 137-d frames `FrameSet` gives (frame 0's root at the xy origin, facing +x).
The evaluator sees at most `max_len` frames, padded with a mask:
  * scoring (real or generated motion): the first `max_len` frames, so a score is deterministic
    and a motion needs no cropping decision (Guo et al. crop ground truth at random instead);
  * training: a random window of `max_len` frames (the whole clip if shorter), canonicalised on
    its own (`RobotClips.windows`): its first frame at the origin facing +x, so it looks like the
    start of a clip, which is what scoring shows the encoder.
`PairSampler.batch_at(step)` is a pure function of (seed, step) (exact resume); each row takes one
of its clip's captions at random, and `neg_mask` marks the negatives TMR filters out: pairs whose
captions' sentence embeddings are near-identical ((cos + 1) / 2 > threshold), or the same clip.
Sentence embeddings are MiniLM's own (the mean of a caption's word states, as `minilm.mean_pool`),
read from the text cache, where TMR uses a separate MPNet.
A split too big for memory streams (issue #11): `RobotClips.from_store(stream=...)` keeps the robot
stream's rows in `tokenizer.shards`' frame cache (layout "raw") and a batch gathers only its windows'
rows, so batches are the in-memory ones exactly.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from jaxschur.dataset.store import robot_spec
from jaxschur.human.skeleton import HumanClip
from jaxschur.retarget.pipeline import RetargetConfig, retarget_clip
from jaxschur.robot.motion import Motion
from jaxschur.robot.representation import FrameLayout, Normalizer, canonicalize, pack
from jaxschur.text.vocab import DEFAULT_BUCKET, bucket_len
from jaxschur.tokenizer import shards as SH

HUMAN_ROUTE_RETARGET = None  # RetargetConfig for the human route (None: one lane, the default IK)


def human_route_frames(clip, layout: FrameLayout, max_len: int) -> np.ndarray:
    """The human route (Table II's "Human Motion" column): a motion generated in human space (a
    `HumanClip`) is retargeted to the G1 by #5's IK (calibrated from the clip itself, smoothed,
    height-corrected) and its first max_len frames packed like any robot motion."""

    clip = clip if isinstance(clip, HumanClip) else HumanClip(joints=np.asarray(clip.joints, np.float32))
    clip = HumanClip(joints=np.asarray(clip.joints[:max_len], np.float32), fps=clip.fps, captions=clip.captions)
    motion = retarget_clip(clip, HUMAN_ROUTE_RETARGET or RetargetConfig(lanes=1)).motion
    return as_frames(motion, layout, max_len)


def as_frames(motion, layout: FrameLayout, max_len: int) -> np.ndarray:
    """A robot `Motion`, or un-normalised canonical frames (T, E) -> its first max_len frames (T', E) float32.

    A Motion's first max_len frames canonicalise exactly as the whole clip's do (frame 0 decides, and
    angle unwrapping is causal), so only those are packed.
    """

    if isinstance(motion, Motion):
        from jaxschur.tokenizer.data import motion_frames

        return motion_frames(motion.slice(0, min(motion.num_frames, max_len)), layout)
    if hasattr(motion, "joints"):  # a human clip
        return human_route_frames(motion, layout, max_len)
    frames = np.asarray(motion, np.float32)
    if frames.ndim != 2 or frames.shape[1] != layout.dim or frames.shape[0] < 1:
        raise ValueError(f"motion frames must be (T >= 1, {layout.dim}) ({layout.name} layout), got {frames.shape}")
    return frames[:max_len]


def pad_windows(clips, max_len: int, normalizer: Normalizer, rows: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Un-normalised clips [(T_i, E), ...] -> (x (rows, max_len, E) normalised, 0 at padding; mask (rows, max_len)).

    Each clip contributes its first max_len frames; rows (default len(clips)) pads the batch with
    empty rows so every call has one shape.
    """
    clips = list(clips)
    rows = len(clips) if rows is None else rows
    assert rows >= len(clips), (rows, len(clips))
    dim = normalizer.mean.shape[0]
    x = np.zeros((rows, max_len, dim), np.float32)  # (B, L, E)
    mask = np.zeros((rows, max_len), bool)  # (B, L)
    for i, c in enumerate(clips):
        c = np.asarray(c, np.float32)[:max_len]
        assert c.ndim == 2 and c.shape[1] == dim, (c.shape, dim)
        x[i, : c.shape[0]] = normalizer.normalize(c)
        mask[i, : c.shape[0]] = True
    return x, mask


@functools.cache
def _windows_fn(layout: FrameLayout):
    import jax

    def one(root_pos, root_quat, dof, kpos, kquat):  # (L, ...) each -> (L, E), as motion_frames
        root_pos, root_quat, kpos, kquat = canonicalize(root_pos, root_quat, kpos, kquat)
        return pack(root_pos, root_quat, dof, kpos, kquat, layout=layout)

    return jax.jit(jax.vmap(one))


@dataclasses.dataclass(frozen=True, eq=False)
class RobotClips:
    """The raw robot stream (root, DoF, keypoint poses) of a split's clips as one (F, D) array.

    Windows are packed from these rather than cut from whole-clip frames: re-canonicalising packed
    frames cannot reproduce the roll/yaw split of keypoints near pitch +-90 degrees (gimbal lock),
    while canonicalising the window's own quaternions is exactly what packing that motion gives.
    frames is a numpy array, or (streaming) a lazy `tokenizer.shards.FrameShards` of the same rows.
    """

    frames: np.ndarray  # (F, D) the store's robot stream rows, or shards.FrameShards
    offsets: np.ndarray  # (C + 1,)
    clip_ids: tuple[str, ...]
    spec: object  # jaxschur.dataset.store.StreamSpec of the robot stream

    @classmethod
    def from_store(cls, store, split: str, stream: bool | None = None, cache_dir=None) -> RobotClips:
        """stream: None reads the rows from `tokenizer.shards`' frame cache (in `cache_dir`, default
        `<store>/frame_cache`) when they would exceed `shards.memory_budget()`; True / False force it."""

        records = store.clips(split=split, stream="robot")
        if not records:
            raise ValueError(f"{store.root}: no clips with a robot stream in split {split!r}")
        spec = store.streams["robot"]
        rows = sum(r.streams["robot"]["stop"] - r.streams["robot"]["start"] for r in records)
        if SH.want_stream(stream, 4 * spec.dim * rows):
            fs = SH.build_frame_shards(store, split, None, SH.raw_layout(store), cache_dir=cache_dir)
            return cls(fs, fs.offsets, fs.clip_ids, spec)
        parts = [np.asarray(store.load_frames(r.id, "robot"), np.float32) for r in records]
        offsets = np.concatenate([[0], np.cumsum([p.shape[0] for p in parts])]).astype(np.int64)
        return cls(np.concatenate(parts), offsets, tuple(r.id for r in records), store.streams["robot"])

    @classmethod
    def from_motions(cls, motions, clip_ids=None) -> RobotClips:
        motions = list(motions)
        spec = robot_spec(motions[0].fps)
        parts = [spec.pack({f: getattr(m, f) for f, _ in spec.fields}) for m in motions]
        offsets = np.concatenate([[0], np.cumsum([p.shape[0] for p in parts])]).astype(np.int64)
        ids = tuple(str(i) for i in (clip_ids if clip_ids is not None else range(len(motions))))
        return cls(np.concatenate(parts), offsets, ids, spec)

    @property
    def num_clips(self) -> int:
        return len(self.clip_ids)

    @property
    def streaming(self) -> bool:
        """Whether the rows are read from on-disk shards (`from_store(stream=...)`)."""
        return not isinstance(self.frames, np.ndarray)

    @property
    def lengths(self) -> np.ndarray:
        return np.diff(self.offsets)

    def windows(
        self, clip: np.ndarray, start: np.ndarray, max_len: int, layout: FrameLayout
    ) -> tuple[np.ndarray, np.ndarray]:
        """Canonical frames (B, max_len, E), un-normalised, of clip[b] from frame start[b] (the window's own
        first frame at the origin facing +x), and mask (B, max_len). Past a clip's end the last frame
        repeats (as motion_frames pads), masked out."""
        clip, start = np.asarray(clip, np.int64), np.asarray(start, np.int64)
        take = np.minimum(self.lengths[clip] - start, max_len)  # (B,)
        assert np.all(take >= 1), "a window starts past its clip's end"
        first = self.offsets[clip] + start  # (B,) global row of each window's first frame
        rows = first[:, None] + np.minimum(np.arange(max_len)[None, :], take[:, None] - 1)  # (B, L)
        b = clip.size
        raw = np.asarray(self.frames[rows.reshape(-1)], np.float32)  # (B * L, D)
        parts = {k: v.reshape((b, max_len) + v.shape[1:]) for k, v in self.spec.unpack(raw).items()}  # (B, L, ...)
        frames = _windows_fn(layout)(
            parts["root_pos"], parts["root_quat"], parts["dof_pos"], parts["keypoint_pos"], parts["keypoint_quat"]
        )
        return np.asarray(frames, np.float32), np.arange(max_len)[None, :] < take[:, None]


def sentence_embeddings(cache, chunk: int = 1 << 14) -> np.ndarray:
    """(N_rows, D) float32 unit vectors: the mean of each cached caption's word states (MiniLM's pooling).

    Read `chunk` captions at a time from the memory-mapped cache, never all its word states at once (a
    caption's sum does not depend on the others, so the values are the whole-array ones); a caption
    without word states gets the zero vector."""
    lengths = np.asarray(cache.lengths, np.int64)
    sums = np.zeros((len(lengths), cache.dim), np.float32)  # (N_rows, D)
    for i in range(0, len(lengths), chunk):
        j = min(i + chunk, len(lengths))
        a, b = int(cache.offsets[i]), int(cache.offsets[j])
        full = np.flatnonzero(lengths[i:j] > 0)  # reduceat needs non-empty segments
        if full.size:
            states = np.asarray(cache.states[a:b], np.float32)  # (n_tokens, D)
            sums[i + full] = np.add.reduceat(states, cache.offsets[i + full] - a, axis=0)
    mean = sums / np.maximum(lengths, 1)[:, None]
    return (mean / np.maximum(np.linalg.norm(mean, axis=-1, keepdims=True), 1e-12)).astype(np.float32)


class PairSampler:
    """Random (caption, motion window) batches from a split's `RobotClips` and the text cache; pure
    in (seed, step). normalizer: the evaluator's (train frames). Clips without captions are skipped
    (counted in `skipped`). text_len: the padded token length of every batch (default: the longest
    caption used, rounded up to the vocabulary's bucket).
    """

    def __init__(
        self,
        clips: RobotClips,
        normalizer: Normalizer,
        layout: FrameLayout,
        cache,
        *,
        batch: int,
        max_len: int,
        seed: int = 0,
        neg_threshold: float = 0.8,
        text_len: int | None = None,
    ):
        self.clips, self.normalizer, self.layout, self.cache = clips, normalizer, layout, cache
        self.batch, self.max_len, self.seed, self.neg_threshold = (
            int(batch),
            int(max_len),
            int(seed),
            float(neg_threshold),
        )
        rows = [np.asarray(cache.rows(cid), np.int64) for cid in clips.clip_ids]
        self.items = np.array([c for c, r in enumerate(rows) if r.size], np.int64)  # (C',) clip indices
        self.skipped = int(clips.num_clips - self.items.size)
        if self.items.size == 0:
            raise ValueError("no clip of the split has a caption; the evaluator trains on (caption, motion) pairs")
        self.rows = rows
        self.sent = sentence_embeddings(cache)  # (N_rows, D)
        used = np.concatenate([rows[c] for c in self.items])
        longest = int(cache.lengths[used].max())
        self.text_len = bucket_len(longest, DEFAULT_BUCKET, 1 << 30) if text_len is None else int(text_len)

    def batch_at(self, step: int) -> dict:
        """{"text" (B, S, D), "text_mask" (B, S), "motion" (B, L, E) normalised, 0 at padding,
        "motion_mask" (B, L), "neg_mask" (B, B)} as numpy arrays, for training step `step`."""
        rng = np.random.default_rng([self.seed, int(step)])
        n, B, L = self.items.size, self.batch, self.max_len
        clip = self.items[rng.choice(n, size=B, replace=n < B)]  # (B,)
        start = rng.integers(0, np.maximum(self.clips.lengths[clip] - L, 0) + 1)  # (B,)
        w, mask = self.clips.windows(clip, start, L, self.layout)  # (B, L, E), (B, L)
        x = np.where(mask[..., None], self.normalizer.normalize(w), 0.0).astype(np.float32)
        cap = np.array([self.rows[c][rng.integers(self.rows[c].size)] for c in clip], np.int64)  # (B,)
        text, text_mask = self.cache.batch(cap, pad_to=self.text_len)
        sent = self.sent[cap]  # (B, D)
        near = (np.einsum("id,jd->ij", sent, sent) + 1.0) / 2.0 > self.neg_threshold
        neg = near | (clip[:, None] == clip[None, :])
        np.fill_diagonal(neg, False)
        return {"text": text, "text_mask": text_mask, "motion": x, "motion_mask": mask, "neg_mask": neg}
