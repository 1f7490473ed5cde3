"""A trained tokenizer's run directory: load for inference, evaluate, encode, decode, export.

The artifact side only: training writes the directory (`train.train_run`) and imports this module,
never the other way round. Layout of a run directory (what `python -m jaxschur tokenizer train
--out RUN` writes):
  RUN/run.json            {"train": TrainConfig as a dict, "layout": "full"|"naive", "data": {...}}
  RUN/normalizer.npz      mean, std of the training frames (the model sees normalised frames)
  RUN/step_XXXXXXXX/      checkpoints (train.py); the highest complete one is used by default
  RUN/log.jsonl           one JSON object per logged step / eval
  RUN/metrics.json        test-split metrics of the final checkpoint
`export_run(RUN, OUT)` writes the same layout with one checkpoint, its float arrays in bfloat16 and
no optimiser state (run.json says "params_dtype": "bfloat16"): what assets/tokenizer ships.

`Tokenizer.load(RUN)` gives the model and the frame conventions together, so encode/decode need no
other arguments: motion (T frames, any length) -> S = ceil(T / stride) token indices, and back.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxschur.core.ckpt import load_checkpoint, load_meta
from jaxschur.core.compile_cache import rows_bucket
from jaxschur.core.config import from_dict
from jaxschur.core.run import METRICS_FILE, export_run_dir, open_run
from jaxschur.robot import constants as C
from jaxschur.robot.motion import Motion
from jaxschur.robot.representation import FrameLayout, Normalizer, check_frame_format, unpack
from jaxschur.tokenizer import conv
from jaxschur.tokenizer import metrics as M
from jaxschur.tokenizer.data import FrameSet, eval_window_starts, eval_windows_at, motion_frames
from jaxschur.tokenizer.layouts import as_layout

log = logging.getLogger(__name__)

NORMALIZER_FILE = "normalizer.npz"


def resolve_precision(precision: str) -> str:
    """ "auto" -> "bfloat16" on GPU/TPU, "float32" on CPU; "fp32"/"bf16" aliases accepted."""
    alias = {"fp32": "float32", "float32": "float32", "bf16": "bfloat16", "bfloat16": "bfloat16"}
    if precision == "auto":
        return "float32" if jax.default_backend() == "cpu" else "bfloat16"
    if precision not in alias:
        raise ValueError(f"precision must be auto, fp32 or bf16, got {precision!r}")
    return alias[precision]


# ------------------------------------------------------------------------------------ the model


@dataclasses.dataclass(frozen=True, eq=False)
class Tokenizer:
    """A trained tokenizer with its frame conventions (layout, normaliser)."""

    cfg: conv.TokenizerConfig
    params: dict
    qstate: dict
    normalizer: Normalizer
    layout: FrameLayout
    step: int = 0
    path: str = ""

    @classmethod
    def load(cls, run_or_ckpt, step: int | None = None, precision: str | None = None) -> Tokenizer:
        """From a run directory (its latest checkpoint, or `step`) or one step_XXXXXXXX directory.
        Of run.json's training config it reads the model's, all a tokenizer is made of."""
        run_dir, ckpt, meta = open_run(run_or_ckpt, step, "a tokenizer run")
        check_frame_format(meta, run_dir)
        model = from_dict(conv.TokenizerConfig, meta["train"]["model"])
        model = model if precision is None else dataclasses.replace(model, compute_dtype=resolve_precision(precision))
        params, qstate = load_tokenizer(str(ckpt), model, meta.get("params_dtype", "float32"))
        normalizer = Normalizer.load(run_dir / NORMALIZER_FILE)
        return cls(
            model,
            jax.device_put(params),
            jax.device_put(qstate),
            normalizer,
            as_layout(meta["layout"]),
            int(load_meta(str(ckpt))["step"]),  # its config.json only: the arrays are read once, above
            str(ckpt),
        )

    @property
    def num_codes(self) -> int:
        return conv.num_codes(self.cfg)

    @property
    def stride(self) -> int:
        return self.cfg.stride

    # -- frames <-> tokens (un-normalised frames in, un-normalised frames out)

    def encode_frames(self, frames) -> np.ndarray:
        """frames (T, E) -> indices (ceil(T / stride),) int32. The tail is padded by repeating the last
        frame, to a bucketed length (few compilations over a dataset)."""
        return self.encode_many([frames], batch=1)[0]

    def encode_many(self, frames_list, batch: int = 64) -> list[np.ndarray]:
        """encode_frames of many clips at once: clips of one length bucket share a call of `batch` rows
        (a short chunk padded with copies to a power of two), so a store costs one dispatch per `batch`
        clips instead of one per clip. Each row is padded exactly as encode_frames pads it."""
        frames_list = [np.asarray(f, np.float32) for f in frames_list]
        for f in frames_list:
            assert f.ndim == 2 and f.shape[1] == self.layout.dim, (f.shape, self.layout.dim)
        counts = [-(-len(f) // self.stride) for f in frames_list]
        fn = _encode_fn(self.cfg)
        rows = _in_buckets(
            [np.asarray(self.normalizer.normalize(f), np.float32) for f in frames_list],
            counts,
            lambda bucket: bucket * self.stride,
            batch,
            lambda x: fn(self.params, self.qstate, jnp.asarray(x)),
        )
        return [r[:c].astype(np.int32) for r, c in zip(rows, counts)]

    def decode_frames(self, indices) -> np.ndarray:
        """indices (S,) -> frames (S * stride, E), un-normalised."""
        return self.decode_many([indices], batch=1)[0]

    def decode_many(self, indices_list, batch: int = 64) -> list[np.ndarray]:
        """decode_frames of many token arrays at once, bucketed and batched as encode_many (one
        dispatch per `batch` arrays of a length bucket); each row is padded as decode_frames pads it."""
        seqs = [np.asarray(i).reshape(-1).astype(np.int32) for i in indices_list]
        for idx in seqs:
            if idx.size == 0:
                raise ValueError("no tokens to decode")
            if idx.min() < 0 or idx.max() >= self.num_codes:
                raise ValueError(
                    f"token indices span [{idx.min()}, {idx.max()}], outside the codebook [0, {self.num_codes})"
                )
        fn = _decode_fn(self.cfg)
        rows = _in_buckets(
            seqs,
            [q.size for q in seqs],
            lambda bucket: bucket,
            batch,
            lambda x: fn(self.params, self.qstate, jnp.asarray(x)),
        )
        return [
            np.asarray(self.normalizer.denormalize(r[: q.size * self.stride]), np.float32) for r, q in zip(rows, seqs)
        ]

    def encode_motion(self, motion) -> np.ndarray:
        return self.encode_frames(motion_frames(motion, self.layout))

    def decode_motion(self, indices, fps: float = 30.0, text=()):
        """indices (S,) -> robot Motion: root + DoF from the decoded frame (DoF clipped to the joint
        limits), keypoints recomputed by FK so the file is self-consistent."""
        return frames_to_motion(self.decode_frames(indices), self.layout, fps, text)


def frames_to_motion(frames, layout: FrameLayout, fps: float = 30.0, text=()):
    """Un-normalised frames (T, E) -> Motion (keypoints by FK of the root + clipped DoF)."""

    parts = {k: np.asarray(v) for k, v in unpack(jnp.asarray(frames), layout).items()}
    dof = np.clip(parts["dof"], C.JOINT_LIMITS[:, 0], C.JOINT_LIMITS[:, 1])
    qpos = np.concatenate([parts["root_pos"], parts["root_quat"], dof], axis=-1)
    return Motion.from_qpos(qpos, fps=fps, text=text)


def _bucket(n: int) -> int:
    """Round a token count up to a multiple of 16 (or the next power of two below 16)."""
    return 1 << max(n - 1, 0).bit_length() if n < 16 else -(-n // 16) * 16


def _in_buckets(arrays, counts, pad_to, batch: int, fn) -> list[np.ndarray]:
    """encode_many's and decode_many's batching: arrays grouped by the `_bucket` of their token count,
    each padded to `pad_to(bucket)` rows by repeating its last row, a group sent `batch` at a time to
    `fn` (a short chunk padded with copies to a power of two, so few shapes compile). Returns per
    array its row of fn's output, padding included (the caller cuts it)."""
    groups: dict[int, list[int]] = {}
    for i, c in enumerate(counts):
        groups.setdefault(_bucket(c), []).append(i)
    out: list[np.ndarray | None] = [None] * len(arrays)
    for bucket, rows in sorted(groups.items()):
        n = pad_to(bucket)
        for start in range(0, len(rows), batch):
            chunk = rows[start : start + batch]
            x = np.stack(
                [np.concatenate([arrays[r], np.repeat(arrays[r][-1:], n - len(arrays[r]), axis=0)]) for r in chunk]
            )
            rows_in_call = rows_bucket(len(chunk), batch)
            x = np.concatenate([x, np.repeat(x[-1:], rows_in_call - len(chunk), axis=0)])
            y = np.asarray(fn(x))
            for j, r in enumerate(chunk):
                out[r] = y[j]
    return out


@functools.cache
def _encode_fn(cfg):
    return jax.jit(lambda p, q, x: conv.motion_to_tokens(p, q, cfg, x))


@functools.cache
def _decode_fn(cfg):
    return jax.jit(lambda p, q, i: conv.tokens_to_motion(p, q, cfg, i))


@functools.cache
def _recon_fn(cfg):
    def f(p, q, x):
        recon, indices, _, _ = conv.apply(p, q, cfg, x)
        return recon, indices

    return jax.jit(f)


def load_tokenizer(ckpt_dir: str, cfg: conv.TokenizerConfig, stored_dtype: str = "float32") -> tuple[dict, dict]:
    """(params, qstate) of a checkpoint, for inference, as float32. stored_dtype: the dtype its float
    arrays were written in ("bfloat16" for an export, `export_run`)."""
    like = dict(zip(("params", "qstate"), jax.eval_shape(lambda: conv.init_tokenizer(jax.random.key(0), cfg))))
    stored = jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(x.shape, stored_dtype if jnp.issubdtype(x.dtype, jnp.floating) else x.dtype),
        like,
    )
    tree, _ = load_checkpoint(ckpt_dir, like=stored)
    tree = jax.tree.map(lambda x, want: np.asarray(x, want.dtype), tree, like)
    return tree["params"], tree["qstate"]


def export_run(run_or_ckpt, out, step: int | None = None, dtype: str = "bfloat16") -> Path:
    """A run's checkpoint (latest, or `step`) -> a loadable run directory `out` holding only it, its
    float arrays cast to `dtype` (no optimiser state), with run.json ("params_dtype", "source"),
    normalizer.npz and the run's metrics.json (core.run.export_run_dir)."""
    run_dir, ckpt, meta = open_run(run_or_ckpt, step, "a tokenizer run")
    model = from_dict(conv.TokenizerConfig, meta["train"]["model"])
    params, qstate = load_tokenizer(str(ckpt), model, meta.get("params_dtype", "float32"))
    cast = jax.tree.map(
        lambda x: np.asarray(x, dtype) if np.issubdtype(x.dtype, np.floating) else x,
        {"params": params, "qstate": qstate},
    )
    step = int(load_meta(str(ckpt))["step"])
    meta.update(params_dtype=dtype, source={"run": str(run_dir), "step": step})
    return export_run_dir(
        out, cast, config=meta["train"], step=step, meta=meta, copy_from=run_dir, files=(NORMALIZER_FILE, METRICS_FILE)
    )


# ------------------------------------------------------------------------------------ evaluation


def reconstruct_windows(cfg, params, qstate, windows, batch: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """Normalised windows (N, T, E) -> (reconstructions (N, T, E), indices (N, S)), in fixed-size batches."""
    fn = _recon_fn(cfg)
    N = windows.shape[0]
    recons, idx = [], []
    for i in range(0, N, batch):
        x = windows[i : i + batch]
        n = x.shape[0]
        if n < batch:  # pad to the compiled shape
            x = np.concatenate([x, np.repeat(x[-1:], batch - n, axis=0)])
        r, k = jax.device_get(fn(params, qstate, jnp.asarray(x)))
        recons.append(np.asarray(r)[:n])
        idx.append(np.asarray(k)[:n])
    return np.concatenate(recons), np.concatenate(idx)


EVAL_WINDOWS = 2048  # windows `evaluate_split` holds in RAM at once (72 MB of 64-frame 137-d windows)


def evaluate_split(
    cfg,
    params,
    qstate,
    frameset: FrameSet,
    window: int = 64,
    batch: int = 64,
    max_windows: int | None = None,
    chunk: int = EVAL_WINDOWS,
) -> dict:
    """Paper Sec. V-B metrics over the split's non-overlapping windows.

    The windows are gathered, reconstructed and scored `chunk` at a time (rounded down to a multiple
    of `batch`, so the reconstruction batches are the all-at-once ones), so a split bigger than memory
    is scored too: MPJPE / MPKPE are means of the same per-frame errors, the code statistics count the
    same indices, and L1 is summed in float64 (equal to `metrics.l1` of all windows up to rounding).
    Returns {"mpjpe", "mpkpe", "mpjpe_aligned" (m, per window: `metrics`), "l1", "usage" (share of
    the real code count), "usage_ceiling" (`metrics.usage_ceiling` of the split's token count),
    "perplexity", "dead_codes" (codes never used on the split), "codebook", "windows", "frames"}.
    """
    first, _ = eval_window_starts(frameset, window, max_windows)
    if first.size == 0:
        raise ValueError(f"split {frameset.split!r} has no clip of at least {window} frames")
    step = max(batch, int(chunk) // batch * batch)
    errors, indices, abs_sum = [], [], 0.0
    for a in range(0, first.size, step):
        windows = eval_windows_at(frameset, first[a : a + step], window)  # (n, T, E)
        recon, idx = reconstruct_windows(cfg, params, qstate, windows, batch)
        o, r = (np.asarray(frameset.normalizer.denormalize(x), np.float32) for x in (windows, recon))  # (n, T, E)
        errors.append(np.stack(M.per_frame_errors(o, r, frameset.layout), axis=-1))  # (n T, 3)
        indices.append(idx)
        abs_sum += float(np.abs(windows - np.asarray(recon, np.float32)).sum(dtype=np.float64))
    N = int(first.size)
    indices = np.concatenate(indices)
    err = np.concatenate(errors).mean(0)  # (3,)
    n = conv.num_codes(cfg)
    return {
        "mpjpe": float(err[0]),
        "mpkpe": float(err[1]),
        "mpjpe_aligned": float(err[2]),
        "l1": abs_sum / (N * window * frameset.layout.dim),
        **_code_stats(indices, n),
        "windows": N,
        "frames": N * window,
    }


def _code_stats(indices, n: int) -> dict:
    return {
        "usage": M.usage(indices, n),
        "usage_ceiling": M.usage_ceiling(int(np.size(indices)), n),
        "perplexity": M.perplexity(indices, n),
        "dead_codes": M.dead_codes(indices, n),
        "codebook": n,
    }


def code_statistics(
    cfg,
    params,
    qstate,
    frameset: FrameSet,
    window: int = 64,
    batch: int = 64,
    max_windows: int | None = None,
    chunk: int = EVAL_WINDOWS,
) -> dict:
    """Codebook statistics of a split's non-overlapping windows (as `evaluate_split` counts them, no
    errors): {"usage", "usage_ceiling", "perplexity", "dead_codes", "codebook", "tokens"}. On the train
    split it tells whether codes unused on a small test split are dead or only not drawn there."""
    first, _ = eval_window_starts(frameset, window, max_windows)
    if first.size == 0:
        raise ValueError(f"split {frameset.split!r} has no clip of at least {window} frames")
    step = max(batch, int(chunk) // batch * batch)
    indices = np.concatenate(
        [
            reconstruct_windows(cfg, params, qstate, eval_windows_at(frameset, first[a : a + step], window), batch)[1]
            for a in range(0, first.size, step)
        ]
    )
    return {**_code_stats(indices, conv.num_codes(cfg)), "tokens": int(indices.size)}
