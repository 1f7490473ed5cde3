"""Training of the motion tokenizer: its jitted data-parallel step and data, run by `core.loop.fit`.

State is a dict pytree {"params", "qstate", "opt"}. One code path for 1 CPU, N devices or N hosts:
a 1-D mesh over all (global) devices with axis "data"; batches are sharded along their batch axis
(NamedSharding(mesh, P("data"))), the state is replicated (P()), and XLA inserts the gradient
all-reduce. Per-step randomness is jax.random.fold_in(train_key, step), and the data of step s is
WindowSampler.batch_at(s), so a run resumed from a checkpoint at step s continues exactly. Across
processes (jaxschur.core.parallel, docs/multihost.md) every process draws the same global batch's
window starts and gathers only its own devices' rows (`WindowSampler.lazy_batch_at`, which matters
when the frames stream from disk); process 0 alone writes checkpoints and calls log_fn.

Checkpoint layout (jaxschur.core.ckpt, one directory per step, out_dir/step_XXXXXXXX):
  params.safetensors    {"params": model params, "qstate": quantiser state} -- qstate is {} for FSQ
                        (contributes no keys) and the VQ EMA codebook state for VQ
  opt_state.safetensors the optimiser state (AdamW moments + count)
  config.json           the TrainConfig, step, and extra {"data_step": step}
`train_run` writes a run directory around it (run.json, normalizer.npz, log.jsonl, metrics.json;
`tokenizer.run`'s docstring); load for inference with `run.load_tokenizer(ckpt_dir, cfg)` -> (params,
qstate) or `run.Tokenizer.load(run_dir)`.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from jaxschur.core import parallel
from jaxschur.core.ckpt import latest_checkpoint, load_checkpoint, save_checkpoint, step_dir
from jaxschur.core.config import to_dict
from jaxschur.core.io import atomic_write_text
from jaxschur.core.loop import LoopConfig, fit, root_keys
from jaxschur.core.optim import make_optimizer
from jaxschur.core.parallel import make_mesh, replicate, shard_batch
from jaxschur.core.run import log_writer, write_run_json
from jaxschur.robot.representation import FRAME_FORMAT, Normalizer, check_frame_format
from jaxschur.tokenizer.conv import PRESETS, TokenizerConfig, init_tokenizer, tokenizer_loss
from jaxschur.tokenizer.data import FrameSet, WindowSampler, device_budget, eval_windows
from jaxschur.tokenizer.layouts import as_layout
from jaxschur.tokenizer.run import METRICS_FILE, NORMALIZER_FILE, code_statistics, evaluate_split

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class TrainConfig(LoopConfig):
    """Tokenizer training run (LoopConfig's fields and defaults, plus the window and the model)."""

    window: int = 64
    model: TokenizerConfig = dataclasses.field(default_factory=lambda: PRESETS["small"])


# --------------------------------------------------------------------------------- state, step


def init_state(cfg: TrainConfig) -> dict:
    """Fresh {"params", "qstate", "opt"} from cfg.seed (host/default-device arrays)."""
    k_init, _ = root_keys(cfg.seed)
    params, qstate = init_tokenizer(k_init, cfg.model)
    opt_init, _ = make_optimizer(cfg.optim)
    return {"params": params, "qstate": qstate, "opt": opt_init(params)}


def make_train_step(cfg: TrainConfig) -> Callable:
    """step_fn(state, batch (B, window, E), key) -> (state, metrics). Jit it by the caller:
    jax.jit(make_train_step(cfg), donate_argnums=0). metrics: loss, recon, recon_l1, usage,
    perplexity, commit_loss (+ n_reset for VQ), grad_norm, lr -- scalar arrays."""
    _, opt_update = make_optimizer(cfg.optim)
    grad_fn = jax.value_and_grad(tokenizer_loss, has_aux=True)
    model = cfg.model

    def step_fn(state, batch, key):
        (loss, (aux, qstate)), grads = grad_fn(state["params"], state["qstate"], model, batch, key, True)
        params, opt, stats = opt_update(grads, state["opt"], state["params"])
        metrics = {k: jnp.asarray(v, jnp.float32) for k, v in aux.items()}
        metrics.update(loss=loss, **stats)
        return {"params": params, "qstate": qstate, "opt": opt}, metrics

    return step_fn


DEVICE_BLOCK = 256  # steps whose window starts go to the devices in one copy (device-resident data)


def gather_windows(frames: jax.Array, first: jax.Array, window: int) -> jax.Array:
    """Device-resident normalised frames (F, E) and window starts (B,) -> windows (B, window, E)."""
    return frames[first[:, None] + jnp.arange(window, dtype=first.dtype)[None, :]]  # (B, window, E)


def use_device_data(train_set: FrameSet, device_data: bool | None) -> bool:
    """Whether `train` keeps the split's normalised frames on the devices: None decides by size
    (in memory, not streamed, and within `data.device_budget()`); True / False force it."""
    if device_data is not None:
        return bool(device_data)
    return not train_set.streaming and 4 * train_set.num_frames * train_set.layout.dim <= device_budget()


def make_eval_fn(cfg: TrainConfig) -> Callable:
    """eval_fn(params, qstate, x) -> aux of tokenizer_loss with train=False (no EMA update)."""

    def eval_fn(params, qstate, x):
        _, (aux, _) = tokenizer_loss(params, qstate, cfg.model, x, None, False)
        return aux

    return jax.jit(eval_fn)


def evaluate(cfg: TrainConfig, state: dict, test_set: FrameSet, eval_fn=None, max_windows: int = 4096) -> dict:
    """Mean eval metrics over the test set's non-overlapping windows (weighted by window count)."""
    eval_fn = eval_fn or make_eval_fn(cfg)
    windows, _ = eval_windows(test_set, cfg.window, max_windows)
    if windows.shape[0] == 0:
        return {}
    sums, n = {}, 0
    for i in range(0, windows.shape[0], cfg.batch):
        x = windows[i : i + cfg.batch]
        aux = jax.device_get(eval_fn(state["params"], state["qstate"], jnp.asarray(x)))
        for k, v in aux.items():
            sums[k] = sums.get(k, 0.0) + float(v) * x.shape[0]
        n += x.shape[0]
    return {f"eval_{k}": v / n for k, v in sums.items()}


# --------------------------------------------------------------------------------- checkpoints


def save_state(out_dir: str, cfg: TrainConfig, state: dict, step: int) -> str:
    """Checkpoint `state` at `step`: call on every process, process 0 writes (core.ckpt)."""
    host = parallel.to_host(state)
    return save_checkpoint(
        step_dir(out_dir, step),
        {"params": host["params"], "qstate": host["qstate"]},
        config=cfg,
        step=step,
        opt_state=host["opt"],
        extra_state={"data_step": int(step)},
    )


def load_state(ckpt_dir: str, like: dict) -> tuple[dict, int]:
    """Restore {"params", "qstate", "opt"} shaped like `like`; returns (state (numpy), step)."""
    tmpl = {"params": like["params"], "qstate": like["qstate"]}
    tree, meta = load_checkpoint(ckpt_dir, like=tmpl, opt_like=like["opt"])
    if meta["opt_state"] is None:
        raise ValueError(f"{ckpt_dir} has no optimiser state; cannot resume training from it")
    return {"params": tree["params"], "qstate": tree["qstate"], "opt": meta["opt_state"]}, int(meta["step"])


# --------------------------------------------------------------------------------- loop


def train(
    cfg: TrainConfig,
    train_set: FrameSet,
    out_dir: str,
    test_set: FrameSet | None = None,
    resume: bool = True,
    *,
    mesh: Mesh | None = None,
    log_fn: Callable[[int, dict], None] | None = None,
    eval_fn: Callable[[dict], dict] | None = None,
    device_data: bool | None = None,
) -> dict:
    """Train to cfg.steps; returns the final state (replicated device arrays).

    device_data (`use_device_data`): the normalised frames are replicated on the mesh once and each
    step sends its window starts (B,) only, gathered inside the jitted step; otherwise each step's
    windows are gathered on the host (from RAM or the streamed shards) and copied over. The batches
    are the same values either way, so the trained parameters are too.

    resume: continue from latest_checkpoint(out_dir) if there is one (params, qstate, opt, step;
    the data position is the step). mesh: defaults to make_mesh() over all devices.
    log_fn(step, metrics dict of floats) is called every log_every steps and after each eval
    (default: logging.info), on process 0 only. eval_fn(state) -> metrics dict runs every eval_every
    steps on every process (its jitted work spans the global state; default with a test_set: the
    loss terms of `evaluate`; `train_run` passes MPJPE/MPKPE/L1/usage). Multi-process: every
    process calls train with the same arguments; it returns once the final checkpoint is on disk.
    """
    mesh = make_mesh() if mesh is None else mesh
    n_dev = mesh.devices.size
    assert cfg.batch % n_dev == 0, f"batch {cfg.batch} must be divisible by the device count {n_dev}"
    sampler = WindowSampler(train_set, cfg.window, cfg.batch, cfg.seed)
    _, k_train = root_keys(cfg.seed)

    state, start = init_state(cfg), 0
    ckpt = latest_checkpoint(out_dir) if resume else None
    if ckpt is not None:
        state, start = load_state(ckpt, state)
        log.info("resumed from %s at step %d", ckpt, start)
    state = replicate(state, mesh)

    if use_device_data(train_set, device_data):
        frames = parallel.global_array(train_set.normalized(), NamedSharding(mesh, P()))  # (F, E) on every device
        inner = make_train_step(cfg)

        def device_step(st, fr, block, i, key, step):  # one dispatch a step: no host gather, no host fold_in
            return inner(st, gather_windows(fr, block[i], cfg.window), jax.random.fold_in(key, step))

        gathered = jax.jit(
            device_step, donate_argnums=0
        )  # frames passed, not closed over: a closure would be a constant
        starts = {}  # the window starts of DEVICE_BLOCK steps, sent at once: {"first": step, "block": (K, B)}

        def step_fn(st, step):
            b0 = step - step % DEVICE_BLOCK
            if starts.get("first") != b0:
                block = np.stack([sampler.firsts_at(s) for s in range(b0, b0 + DEVICE_BLOCK)]).astype(
                    np.int32
                )  # (K, B)
                starts.update(first=b0, block=parallel.global_array(block, NamedSharding(mesh, P(None, "data"))))
            return gathered(st, frames, starts["block"], np.int32(step - b0), k_train, np.int32(step))

        log.info("training frames on the devices (%d frames, %.0f MB)", train_set.num_frames, frames.nbytes / 1e6)
    else:
        jitted = jax.jit(make_train_step(cfg), donate_argnums=0)

        def step_fn(st, step):
            return jitted(st, shard_batch(sampler.lazy_batch_at(step), mesh), jax.random.fold_in(k_train, step))

    if eval_fn is None and test_set is not None:
        loss_eval = make_eval_fn(cfg)
        eval_fn = lambda st: evaluate(cfg, st, test_set, loss_eval)  # noqa: E731
    return fit(
        state,
        step_fn,
        lambda st, step: save_state(out_dir, cfg, st, step),
        start=start,
        cfg=cfg,
        eval_fn=eval_fn,
        log_fn=log_fn,
        has_checkpoint=lambda: latest_checkpoint(out_dir) is not None,
        name="tokenizer.train",
    )


# --------------------------------------------------------------------------------- run directory


def write_run_file(out_dir, tcfg, layout, data: dict, normalizer: Normalizer) -> None:
    """run.json + normalizer.npz; an existing run must have the same config (resume) or it is an error."""
    meta = {"train": to_dict(tcfg), "layout": as_layout(layout).name, "data": data, "frame_format": FRAME_FORMAT}
    write_run_json(
        out_dir,
        meta,
        {"config": lambda m: m.get("train"), "layout": lambda m: m.get("layout")},
        check=lambda old: check_frame_format(old, out_dir),
        first=lambda out: normalizer.save(out / NORMALIZER_FILE),
    )


def train_run(
    tcfg,
    train_set: FrameSet,
    out_dir,
    test_set: FrameSet | None = None,
    data: dict | None = None,
    eval_windows_max: int = 2048,
    resume: bool = True,
    score=None,
    device_data: bool | None = None,
) -> dict:
    """Train (resuming if out_dir has checkpoints), log to log.jsonl, evaluate the final checkpoint
    and write metrics.json (with the train split's `code_statistics` as train_usage, ...). Returns the final metrics (empty without a test set or `score`).
    device_data: keep the training frames on the devices (`train.use_device_data`; None: if they fit).

    score(params, qstate, max_windows) -> metrics dict; default: `evaluate_split` on test_set (the
    periodic evaluation caps it at eval_windows_max windows, the final one uses every window).
    """
    write_run_file(out_dir, tcfg, train_set.layout, data or {}, train_set.normalizer)
    log_fn = log_writer(out_dir)

    if score is None and test_set is not None:

        def score(params, qstate, max_windows):
            return evaluate_split(tcfg.model, params, qstate, test_set, tcfg.window, max_windows=max_windows)

    eval_fn = None
    if score is not None:

        def eval_fn(state):
            m = score(state["params"], state["qstate"], eval_windows_max)
            return {f"eval_{k}": v for k, v in m.items()}

    state = train(tcfg, train_set, str(out_dir), resume=resume, log_fn=log_fn, eval_fn=eval_fn, device_data=device_data)
    if score is None:
        return {}
    metrics = score(state["params"], state["qstate"], None)
    train_codes = code_statistics(tcfg.model, state["params"], state["qstate"], train_set, tcfg.window)
    metrics.update({f"train_{k}": v for k, v in train_codes.items() if k != "codebook"})
    metrics.update(steps=tcfg.steps, train_clips=train_set.num_clips, train_frames=train_set.num_frames)
    atomic_write_text(Path(out_dir) / METRICS_FILE, json.dumps(metrics, indent=2))
    return metrics


def framesets_from_store(
    store, layout="full", fraction: float | None = None, test_split: str = "test", stream: bool | None = None
) -> tuple[FrameSet, FrameSet | None]:
    """(train, test) FrameSets of a store's robot stream; test uses the train normaliser (None if empty).
    stream: read frames from the on-disk shard cache (None: when a split is too big for memory;
    `FrameSet.from_store`); the batches are the same either way."""
    train = FrameSet.from_store(store, "train", fraction=fraction, layout=layout, stream=stream)
    try:
        test = FrameSet.from_store(store, test_split, layout=layout, normalizer=train.normalizer, stream=stream)
    except ValueError as e:
        log.warning("no %s split to evaluate on: %s", test_split, e)
        test = None
    return train, test
