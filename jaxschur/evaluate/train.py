"""Training the evaluator: jitted donated contrastive step, resumable loop, run directory.

MotionStreamer's recipe (TMR's contrastive objective): symmetric InfoNCE at temperature 0.1 with
near-duplicate negatives masked, AdamW at 1e-4 (PyTorch's defaults otherwise: betas 0.9/0.999,
weight decay 0.01; a constant rate after a short warmup), batch 256, on the train split.
The step is the tokenizer's pattern (jaxschur.tokenizer.train): a 1-D "data" mesh over all devices
(every process's; docs/multihost.md), state replicated, batch sharded, state donated; the batch of
step s is `PairSampler.batch_at(s)`, so a run resumed from a checkpoint continues exactly.

Run directory (what `python -m jaxschur evaluate train --out RUN` writes):
  RUN/run.json          {"train": TrainConfig, "layout", "dataset": {"fingerprint", "text_key", "store",
                         "preset", "train_clips"}, "text_encoder": {"name", "max_len", "fingerprint", "dtype"}}
  RUN/normalizer.npz    mean, std of the train split's frames (the evaluator's own normaliser)
  RUN/step_XXXXXXXX/    checkpoints (core.ckpt); extra = {"data_step", "dataset": fingerprint ...}
  RUN/log.jsonl         one JSON object per logged step / validation
  RUN/metrics.json      the final checkpoint's reference row (ground truth of the test split)
Resuming into a directory with another config or another dataset version is refused.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jaxschur.core import parallel
from jaxschur.core.ckpt import latest_checkpoint, load_checkpoint, save_checkpoint, step_dir
from jaxschur.core.config import to_dict
from jaxschur.core.loop import LoopConfig, fit
from jaxschur.core.optim import OptimConfig, make_optimizer
from jaxschur.core.parallel import make_mesh, replicate, shard_batch
from jaxschur.core.run import METRICS_FILE, export_run_dir, log_writer, open_run, write_run_json
from jaxschur.dataset.store import DatasetStore
from jaxschur.evaluate.data import PairSampler, RobotClips, pad_windows
from jaxschur.evaluate.evaluator import (
    NORMALIZER_FILE,
    VARIANTS,
    Evaluator,
    EvaluatorConfig,
    contrastive_loss,
    dataset_record,
    init_evaluator,
    jitted_encoders,
)
from jaxschur.evaluate.metrics import evaluate_embeddings
from jaxschur.robot.representation import FRAME_FORMAT, Normalizer, check_frame_format
from jaxschur.text.cache import build_text_cache
from jaxschur.text.encoder import TextEncoderConfig, load_text_encoder
from jaxschur.tokenizer.data import FrameSet

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class TrainConfig(LoopConfig):
    """Evaluator training run (LoopConfig's fields). neg_threshold: TMR's `threshold_selfsim` on
    (cos + 1) / 2."""

    steps: int = 20_000
    batch: int = 256
    temperature: float = 0.1
    neg_threshold: float = 0.8
    layout: str = "full"
    eval_repeats: int = 5
    text: TextEncoderConfig = dataclasses.field(default_factory=TextEncoderConfig)
    optim: OptimConfig = dataclasses.field(
        default_factory=lambda: OptimConfig(
            lr=1e-4, b2=0.999, weight_decay=0.01, clip_norm=1.0, warmup_steps=100, final_lr_frac=1.0
        )
    )
    model: EvaluatorConfig = dataclasses.field(default_factory=lambda: VARIANTS["base"])


# --------------------------------------------------------------------------------- state, step


def init_state(cfg: TrainConfig) -> dict:
    """Fresh {"params", "opt"} from cfg.seed."""
    k_init, _ = jax.random.split(jax.random.key(cfg.seed))
    params = init_evaluator(k_init, cfg.model)
    opt_init, _ = make_optimizer(cfg.optim)
    return {"params": params, "opt": opt_init(params)}


def make_train_step(cfg: TrainConfig) -> Callable:
    """step_fn(state, batch) -> (state, metrics); jit it with donate_argnums=0. No randomness inside
    (no dropout): the batch alone decides the step."""
    return _step_fn(cfg.optim, cfg.temperature)


def _step_fn(optim: OptimConfig, temperature: float) -> Callable:
    _, opt_update = make_optimizer(optim)
    grad_fn = jax.value_and_grad(contrastive_loss, has_aux=True)

    def step_fn(state, batch):
        (loss, aux), grads = grad_fn(state["params"], batch, temperature)
        params, opt, stats = opt_update(grads, state["opt"], state["params"])
        return {"params": params, "opt": opt}, {"loss": loss, **aux, **stats}

    return step_fn


@functools.cache
def _jitted_step(optim: OptimConfig, temperature: float) -> Callable:
    """One jitted step per (optimiser, temperature): runs that differ only in length or logging reuse its compile."""
    return jax.jit(_step_fn(optim, temperature), donate_argnums=0)


# --------------------------------------------------------------------------------- validation


def make_scorer(cfg: TrainConfig, cache, frameset, normalizer: Normalizer, repeats: int) -> Callable[[dict], dict]:
    """params -> the protocol's metrics on `frameset` (first max_len frames, every caption from the
    cache), without running the text encoder again."""

    ids = [c for c in frameset.clip_ids if cache.rows(c)]
    idx = {c: i for i, c in enumerate(frameset.clip_ids)}
    x, mask = pad_windows([frameset.clip(idx[c]) for c in ids], cfg.model.max_len, normalizer)
    rows = [cache.rows(c) for c in ids]
    flat = sorted({r for rr in rows for r in rr})
    states, smask = cache.batch(flat)
    enc_t, enc_m = jitted_encoders()

    def chunks(fn, params, a, m, n=64):  # fixed-size calls: one compile
        out = []
        for i in range(0, a.shape[0], n):
            aa, mm = a[i : i + n], m[i : i + n]
            k = aa.shape[0]
            aa = np.concatenate([aa, np.zeros((n - k,) + aa.shape[1:], aa.dtype)])
            mm = np.concatenate([mm, np.zeros((n - k,) + mm.shape[1:], bool)])
            out.append(np.asarray(fn(params, jnp.asarray(aa), jnp.asarray(mm)))[:k])
        return np.concatenate(out)

    def score(params) -> dict:
        t = chunks(enc_t, params, states, smask)  # (R, latent)
        where = {r: i for i, r in enumerate(flat)}
        text_sets = [t[[where[r] for r in rr]] for rr in rows]
        emb = chunks(enc_m, params, x, mask)
        return evaluate_embeddings(text_sets, emb, emb, None, repeats=repeats, seed=cfg.seed)

    return score


# --------------------------------------------------------------------------------- run directory


def write_run_file(out_dir, cfg: TrainConfig, meta: dict, normalizer: Normalizer) -> None:
    """run.json + normalizer.npz; an existing run must have the same config and dataset version."""
    write_run_json(
        out_dir,
        {"train": to_dict(cfg), **meta},
        {
            "config": lambda m: m.get("train"),
            "layout": lambda m: m.get("layout"),
            "dataset version": lambda m: m.get("dataset", {}).get("fingerprint"),
        },
        what="an evaluator run",
        check=lambda old: check_frame_format(old, out_dir),
        first=lambda out: normalizer.save(out / NORMALIZER_FILE),
    )


def save_state(out_dir: str, cfg: TrainConfig, state: dict, step: int, dataset: dict) -> str:
    """Checkpoint `state` at `step`: call on every process, process 0 writes (core.ckpt)."""
    host = parallel.to_host(state)
    return save_checkpoint(
        step_dir(out_dir, step),
        host["params"],
        config=cfg,
        step=step,
        opt_state=host["opt"],
        extra_state={"data_step": int(step), "dataset": dataset},
    )


def export_run(run_or_ckpt, dst, step: int | None = None) -> Path:
    """Copy a run's checkpoint (latest, or `step`) to `dst` without the optimiser state, with its
    run.json, normaliser and metrics.json: the folder to commit as the default evaluator."""
    run_dir, ckpt, meta = open_run(run_or_ckpt, step, "an evaluator run")
    params, info = load_checkpoint(str(ckpt))
    return export_run_dir(
        dst,
        params,
        config=info["config"],
        step=info["step"],
        meta=meta,
        copy_from=run_dir,
        files=(NORMALIZER_FILE, METRICS_FILE),
        extra=info["extra"],
    )


# --------------------------------------------------------------------------------- loop


def train(
    cfg: TrainConfig,
    store,
    out_dir,
    *,
    resume: bool = True,
    text_encoder=None,
    preset: str | None = None,
    mesh=None,
    log_fn: Callable[[int, dict], None] | None = None,
    val_split: str = "val",
    stream: bool | None = None,
) -> Evaluator:
    """Train on `store`'s train split (a DatasetStore or its folder) to cfg.steps; returns the Evaluator.

    Writes the run directory (module docstring), validates every eval_every steps on `val_split`
    (the test split if val has no captioned robot clip), logs to log.jsonl. preset: the dataset's
    name in results files (default the store folder's name). stream: read the splits' frames from the
    store's on-disk frame cache (`RobotClips.from_store`, `FrameSet.from_store`; None: when a split is
    too big for memory); the batches, and so the run, are the same either way.
    """

    opened = not isinstance(store, DatasetStore)
    store = DatasetStore.open(store) if opened else store
    try:
        enc = text_encoder if text_encoder is not None else load_text_encoder(cfg.text)
        if enc.dim != cfg.model.text_dim:
            raise ValueError(f"model.text_dim={cfg.model.text_dim} but the text encoder {enc.name} is {enc.dim} wide")
        cache = build_text_cache(store, enc)
        train_fs = FrameSet.from_store(store, "train", layout=cfg.layout, stream=stream)  # whole clips: the normaliser
        normalizer, layout, n_train = train_fs.normalizer, train_fs.layout, train_fs.num_clips
        del train_fs
        val_fs = None
        for split in dict.fromkeys((val_split, "test")):
            if any(r.captions for r in store.clips(split=split, stream="robot")):
                val_fs = FrameSet.from_store(store, split, layout=layout, normalizer=normalizer, stream=stream)
                break
        dataset = {
            **dataset_record(store),
            "text_key": cache.dataset_key,
            "store": str(Path(store.root).resolve()),
            "preset": preset or Path(store.root).resolve().name,
            "train_clips": int(n_train),
        }
        text_meta = {
            "name": enc.name,
            "max_len": int(enc.max_len),
            "fingerprint": enc.fingerprint,
            "dtype": cache.dtype,
        }
        meta = {"layout": layout.name, "dataset": dataset, "text_encoder": text_meta, "frame_format": FRAME_FORMAT}
        write_run_file(out_dir, cfg, meta, normalizer)
        sampler = PairSampler(
            RobotClips.from_store(store, "train", stream=stream),
            normalizer,
            layout,
            cache,
            batch=cfg.batch,
            max_len=cfg.model.max_len,
            seed=cfg.seed,
            neg_threshold=cfg.neg_threshold,
        )
        score = make_scorer(cfg, cache, val_fs, normalizer, cfg.eval_repeats) if val_fs is not None else None
    finally:
        if opened:
            store.close()

    mesh = make_mesh() if mesh is None else mesh
    assert cfg.batch % mesh.devices.size == 0, (
        f"batch {cfg.batch} must be divisible by the device count {mesh.devices.size}"
    )
    state, start = init_state(cfg), 0
    ckpt = latest_checkpoint(str(out_dir)) if resume else None
    if ckpt is not None:
        tree, info = load_checkpoint(ckpt, like=state["params"], opt_like=state["opt"])
        state, start = {"params": tree, "opt": info["opt_state"]}, int(info["step"])
        log.info("resumed from %s at step %d", ckpt, start)
    state = replicate(state, mesh)
    jitted = _jitted_step(cfg.optim, cfg.temperature)

    def step_fn(st, step):
        return jitted(st, jax.tree.map(lambda a: shard_batch(a, mesh), sampler.batch_at(step)))

    def eval_fn(st):
        r = score(st["params"])
        return {f"val_{k}": r[k] for k in ("r1", "r2", "r3", "matching", "diversity")}

    fit(
        state,
        step_fn,
        lambda st, step: save_state(str(out_dir), cfg, st, step, dataset),
        start=start,
        cfg=cfg,
        eval_fn=eval_fn if score is not None else None,
        log_fn=log_writer(out_dir, log_fn),
        has_checkpoint=lambda: latest_checkpoint(str(out_dir)) is not None,
        name="evaluate.train",
    )  # every process loads it next
    return Evaluator.load(out_dir, text_encoder=enc)
