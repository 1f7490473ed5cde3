"""Training the generator: next-token loss on motion tokens, CFG text dropout, data/FSDP parallel step,
exact resume. The loop follows `jaxschur.tokenizer.train` (and reuses its mesh helpers).

Data: a `TokenSet` holds, per example, cached frozen text-encoder states and mask and one tokenised
clip. `batch_at(step, batch, seed)` is a pure function of its arguments (examples in a fresh
permutation each epoch), so a resumed run sees exactly the batches it would have seen. Streaming
(issue #11): the text states, the bulk of the data, may instead stay in the memory-mapped text cache
(`CachedText`, gathered per batch with the same padding, so the batches are identical), and the loop
feeds each process only its own devices' rows (`lazy_batch_at`, `core.parallel.HostBatch`).

Loss: cross-entropy at START and the motion slots only (targets m_0 .. m_{len-1}, END), averaged over
those target tokens of the whole batch; text slots and PAD slots carry no loss. With probability
cfg_dropout a row's text is dropped (every text slot masked: START alone is the null prefix), the
classifier-free guidance recipe of T2M-GPT / ScaMo (10%).

Parallelism: one 1-D mesh "data" over all devices (every process's; docs/multihost.md). Batches are
sharded along the batch axis.
Params and optimiser state are replicated by default; with TrainConfig.fsdp they are sharded instead
(ZeRO-3 / FSDP style): every array with ndim >= 2 is split over "data" along its first axis (after
the layer axis, for the stacked layer params) whose size the device count divides, and each layer
is constrained to replicated just before use inside the layer scan, so XLA all-gathers it there and
reduce-scatters its gradient. Per-step randomness is fold_in(train_key, step).

Checkpoints (jaxschur.core.ckpt, out_dir/step_XXXXXXXX): params.safetensors (the params),
opt_state.safetensors (AdamW), config.json (the TrainConfig, step, extra {"data_step": step}).
`load_generator(ckpt_dir)` -> (params, GeneratorConfig) rebuilds the model config from config.json.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import os
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from jaxschur.core import parallel
from jaxschur.core.ckpt import META_FILE, latest_checkpoint, load_checkpoint, save_checkpoint, step_dir
from jaxschur.core.config import from_dict
from jaxschur.core.loop import LoopConfig, fit, root_keys
from jaxschur.core.optim import OptimConfig, make_optimizer
from jaxschur.core.parallel import make_mesh, replicate, shard_batch
from jaxschur.core.run import logged_metric
from jaxschur.generate.transformer import PRESETS, GeneratorConfig, apply_nll, init_generator

log = logging.getLogger(__name__)

__all__ = [
    "CachedText",
    "TokenSet",
    "TrainConfig",
    "generator_loss",
    "init_state",
    "state_shardings",
    "place_state",
    "make_train_step",
    "jit_train_step",
    "evaluate",
    "save_state",
    "load_state",
    "load_generator",
    "train",
    "make_mesh",
    "latest_checkpoint",
]


# ------------------------------------------------------------------------------------------ data


class CachedText(parallel.HostBatch):
    """The (N, S, D) float32 states (part="states") or (N, S) bool mask (part="mask") that
    `cache.batch(rows, pad_to=S)` would give, read from the memory-mapped text cache on indexing.
    S defaults to the padded length of the whole `cache.batch(rows)` (that of its longest row)."""

    def __init__(self, cache, rows, part: str, pad_to: int | None = None):
        assert part in ("states", "mask"), part
        self.cache, self.rows, self.part = cache, np.asarray(rows, np.int64), part
        if pad_to is None:  # the padding rule is the cache's: ask it with the longest row alone
            longest = self.rows[np.argmax(cache.lengths[self.rows])] if self.rows.size else 0
            pad_to = cache.batch([int(longest)])[1].shape[1] if self.rows.size else 1
        self.pad_to = int(pad_to)
        n = self.rows.shape[0]
        shape = (n, self.pad_to, cache.dim) if part == "states" else (n, self.pad_to)

        def fetch(idx):  # positions in `rows` -> their states or mask
            states, mask = cache.batch(self.rows[idx].tolist(), pad_to=self.pad_to)
            return states if part == "states" else mask

        super().__init__(shape, np.float32 if part == "states" else bool, fetch)


@dataclasses.dataclass(frozen=True, eq=False)
class TokenSet:
    """Training pairs. text_states (N, S, d_text) float16/32, text_mask (N, S) bool (numpy arrays, or
    `CachedText` read from the text cache per batch: streaming), tokens (N, T_max) int32 (entries at
    or after lengths are ignored), lengths (N,) int32 in [0, T_max]."""

    text_states: np.ndarray
    text_mask: np.ndarray
    tokens: np.ndarray
    lengths: np.ndarray

    def __post_init__(self):
        n, s, _ = self.text_states.shape
        assert self.text_mask.shape == (n, s), (self.text_mask.shape, self.text_states.shape)
        assert self.tokens.ndim == 2 and self.tokens.shape[0] == n and self.lengths.shape == (n,), (
            self.tokens.shape,
            self.lengths.shape,
        )
        assert self.lengths.min(initial=0) >= 0 and self.lengths.max(initial=0) <= self.tokens.shape[1], "bad lengths"

    @classmethod
    def from_sequences(cls, text_states, text_mask, sequences, pad_id: int, max_len: int | None = None) -> TokenSet:
        """Pad a list of 1-D token arrays to (N, max_len) with pad_id (longer ones are truncated;
        max_len defaults to the longest)."""
        max_len = max_len or max((len(s) for s in sequences), default=0)
        tokens = np.full((len(sequences), max_len), pad_id, np.int32)
        lengths = np.zeros((len(sequences),), np.int32)
        for i, seq in enumerate(sequences):
            seq = np.asarray(seq, np.int32)[:max_len]
            tokens[i, : seq.size], lengths[i] = seq, seq.size
        if not isinstance(text_states, CachedText):
            text_states, text_mask = np.asarray(text_states), np.asarray(text_mask, bool)
        return cls(text_states, text_mask, tokens, lengths)

    def __len__(self) -> int:
        return int(self.tokens.shape[0])

    @property
    def streaming(self) -> bool:
        """Whether the text states are read from the text cache per batch (`CachedText`)."""
        return isinstance(self.text_states, CachedText)

    def indices_at(self, step: int, batch: int, seed: int) -> np.ndarray:
        """Example indices (batch,) of training step `step`: positions step*batch ... in a sequence of
        per-epoch permutations, permutation e drawn from default_rng([seed, e])."""
        n = len(self)
        pos = int(step) * batch + np.arange(batch)  # (batch,)
        epoch, within = pos // n, pos % n
        out = np.empty((batch,), np.int64)
        for e in np.unique(epoch):
            perm = np.random.default_rng([int(seed), int(e)]).permutation(n)
            out[epoch == e] = perm[within[epoch == e]]
        return out

    def take(self, idx) -> dict[str, np.ndarray]:
        return {
            "text_states": self.text_states[idx],
            "text_mask": self.text_mask[idx],
            "tokens": self.tokens[idx],
            "lengths": self.lengths[idx],
        }

    def batch_at(self, step: int, batch: int, seed: int) -> dict[str, np.ndarray]:
        """{"text_states" (B, S, d_text), "text_mask" (B, S), "tokens" (B, T_max), "lengths" (B,)}."""
        return self.take(self.indices_at(step, batch, seed))

    def lazy_batch_at(self, step: int, batch: int, seed: int) -> dict[str, parallel.HostBatch]:
        """`batch_at` as `HostBatch`es: a field's rows are gathered only when asked for (each process
        of a multi-process run reads its own devices' rows)."""
        idx = self.indices_at(step, batch, seed)
        fields = {
            "text_states": self.text_states,
            "text_mask": self.text_mask,
            "tokens": self.tokens,
            "lengths": self.lengths,
        }

        def lazy(a):
            return parallel.HostBatch((batch,) + tuple(a.shape[1:]), a.dtype, lambda rows: a[idx[rows]])

        return {k: lazy(a) for k, a in fields.items()}

    def save(self, path: str) -> None:
        """One .npz (a streaming set's text states are read into it in full)."""
        np.savez(path, text_states=self.text_states, text_mask=self.text_mask, tokens=self.tokens, lengths=self.lengths)

    @classmethod
    def load(cls, path: str) -> TokenSet:
        with np.load(path) as z:
            return cls(
                z["text_states"],
                z["text_mask"].astype(bool),
                z["tokens"].astype(np.int32),
                z["lengths"].astype(np.int32),
            )


# ------------------------------------------------------------------------------------------ loss


def targets_and_weights(cfg: GeneratorConfig, tokens, lengths) -> tuple[jax.Array, jax.Array]:
    """Targets (B, T + 1): m_j for j < length, END at j == length, PAD after; weights (B, T + 1) float32
    = 1 where j <= length."""
    b, t = tokens.shape
    j = jnp.arange(t + 1)[None, :]  # (1, T + 1)
    padded = jnp.concatenate([tokens.astype(jnp.int32), jnp.full((b, 1), cfg.pad_id, jnp.int32)], axis=1)
    len_ = lengths[:, None]
    targets = jnp.where(j < len_, padded, jnp.where(j == len_, cfg.end_id, cfg.pad_id))
    return targets, (j <= len_).astype(jnp.float32)


def generator_loss(
    params,
    cfg: GeneratorConfig,
    batch: dict,
    key=None,
    drop_prob: float = 0.0,
    *,
    token_noise: float = 0.0,
    gather: Callable | None = None,
) -> tuple[jax.Array, dict]:
    """Mean next-token cross-entropy over the batch's motion targets (incl. END). batch as
    `TokenSet.batch_at`; key drives the text dropout (none if key is None or drop_prob is 0) and the
    token noise: that share of the motion tokens fed in is replaced by random codes while the targets
    stay the clean tokens (T2M-GPT's corruption: the model learns to continue from imperfect history,
    as it must when sampling). Returns (loss, {"accuracy", "n_tokens", "dropped"})."""
    text_mask = batch["text_mask"].astype(jnp.bool_)
    b = text_mask.shape[0]
    dropped = jnp.zeros((b,), jnp.bool_)
    if key is not None and drop_prob > 0:
        dropped = jax.random.bernoulli(key, drop_prob, (b,))
        text_mask = text_mask & ~dropped[:, None]
    tokens, lengths = batch["tokens"], batch["lengths"].astype(jnp.int32)
    # PAD slots are ignored by the mask already; make them PAD so any id stored there is harmless.
    tokens = jnp.where(jnp.arange(tokens.shape[1])[None, :] < lengths[:, None], tokens, cfg.pad_id)
    inputs = tokens
    if key is not None and token_noise > 0:
        k_pick, k_code = jax.random.split(jax.random.fold_in(key, 1))  # the dropout's draw stays as it was
        noisy = jax.random.bernoulli(k_pick, token_noise, tokens.shape) & (tokens != cfg.pad_id)
        inputs = jnp.where(noisy, jax.random.randint(k_code, tokens.shape, 0, cfg.codebook_size), tokens)
    targets, weights = targets_and_weights(cfg, tokens, lengths)
    nll, correct = apply_nll(
        params, cfg, batch["text_states"], text_mask, inputs, targets, lengths, gather=gather
    )  # (B, T + 1) each
    n = jnp.maximum(jnp.sum(weights), 1.0)
    loss = jnp.sum(nll * weights) / n
    correct = correct.astype(jnp.float32)
    return loss, {
        "accuracy": jnp.sum(correct * weights) / n,
        "n_tokens": jnp.sum(weights),
        "dropped": jnp.mean(dropped.astype(jnp.float32)),
    }


# ---------------------------------------------------------------------------------------- config


@dataclasses.dataclass(frozen=True)
class TrainConfig(LoopConfig):
    """Generator training run (LoopConfig's fields). token_noise: see generator_loss; fsdp: shard
    params and optimiser state over the devices; patience: end the run once this many evaluations in
    a row have not lowered the val loss (core.loop's early stop; 0: all steps)."""

    steps: int = 20_000
    batch: int = 64
    cfg_dropout: float = 0.1
    token_noise: float = 0.0  # share of input motion tokens replaced by random codes (generator_loss)
    fsdp: bool = False
    patience: int = 0
    optim: OptimConfig = dataclasses.field(
        default_factory=lambda: OptimConfig(lr=2e-4, warmup_steps=1000, total_steps=20_000)
    )
    model: GeneratorConfig = dataclasses.field(default_factory=lambda: PRESETS["44M"])


# ---------------------------------------------------------------------------------- state, step


@functools.lru_cache(maxsize=16)
def _init_fn(model: GeneratorConfig, optim: OptimConfig) -> Callable:
    opt_init, _ = make_optimizer(optim)

    def init(key):
        params = init_generator(key, model)
        return {"params": params, "opt": opt_init(params)}

    return jax.jit(init)


def init_state(cfg: TrainConfig) -> dict:
    """Fresh {"params", "opt"} from cfg.seed (jitted: eager init dispatches op by op and is slow;
    the values are the same)."""
    k_init, _ = root_keys(cfg.seed)
    return _init_fn(cfg.model, cfg.optim)(k_init)


def _fsdp_spec(path, x, n: int) -> P:
    shape = np.shape(x)
    if len(shape) < 2:
        return P()
    first = 1 if any(getattr(e, "key", None) == "layers" for e in path) else 0
    for axis in range(first, len(shape)):
        if shape[axis] % n == 0:
            return P(*([None] * axis + ["data"]))
    return P()


def state_shardings(state: dict, mesh: Mesh, fsdp: bool):
    """NamedSharding per leaf of a {"params", "opt"} state: all replicated, or FSDP (see module doc).
    AdamW moments follow their params; the step count is replicated."""
    n = mesh.devices.size
    if not fsdp:
        return jax.tree.map(lambda _: NamedSharding(mesh, P()), state)
    return jax.tree_util.tree_map_with_path(lambda path, x: NamedSharding(mesh, _fsdp_spec(path, x, n)), state)


def place_state(state: dict, mesh: Mesh, fsdp: bool) -> dict:
    """Put the state on the mesh (replicated, or sharded for FSDP); host copies first (donation)."""
    if not fsdp:
        return replicate(state, mesh)
    host = jax.tree.map(lambda a: np.array(a, copy=True), parallel.to_host(state))
    return jax.tree.map(parallel.global_array, host, state_shardings(host, mesh, True))


def make_train_step(cfg: TrainConfig, mesh: Mesh | None = None) -> Callable:
    """step_fn(state, batch, key) -> (state, metrics {loss, accuracy, n_tokens, dropped, grad_norm, lr}).
    With cfg.fsdp, mesh is required and the new state is constrained to the FSDP shardings."""
    _, opt_update = make_optimizer(cfg.optim)
    gather = None
    if cfg.fsdp:
        assert mesh is not None, "fsdp needs the mesh"
        replicated = NamedSharding(mesh, P())
        gather = functools.partial(jax.lax.with_sharding_constraint, shardings=replicated)

    def loss_fn(params, batch, key):
        return generator_loss(
            params, cfg.model, batch, key, cfg.cfg_dropout, token_noise=cfg.token_noise, gather=gather
        )

    grad_fn = jax.value_and_grad(loss_fn, has_aux=True)

    def step_fn(state, batch, key):
        (loss, aux), grads = grad_fn(state["params"], batch, key)
        params, opt, stats = opt_update(grads, state["opt"], state["params"])
        new = {"params": params, "opt": opt}
        if cfg.fsdp:
            new = jax.lax.with_sharding_constraint(new, state_shardings(new, mesh, True))
        return new, {"loss": loss, **aux, **stats}

    return step_fn


def jit_train_step(cfg: TrainConfig, mesh: Mesh | None = None) -> Callable:
    """jax.jit(make_train_step(cfg, mesh), donate_argnums=0), cached per step-relevant config and
    mesh, so repeated `train` calls in one process (resume, sweeps over steps) reuse the compiled step."""
    relevant = dataclasses.replace(cfg, steps=0, batch=0, seed=0, log_every=0, eval_every=0, ckpt_every=0)
    return _jit_train_step(relevant, mesh if cfg.fsdp else None)


@functools.lru_cache(maxsize=16)
def _jit_train_step(cfg: TrainConfig, mesh: Mesh | None) -> Callable:
    return jax.jit(make_train_step(cfg, mesh), donate_argnums=0)


@functools.lru_cache(maxsize=16)
def _eval_fn(model: GeneratorConfig) -> Callable:
    return jax.jit(lambda params, batch: generator_loss(params, model, batch))


def evaluate(cfg: TrainConfig, params, test_set: TokenSet, max_examples: int = 4096) -> dict:
    """Token-weighted mean eval loss and accuracy over the test set, no text dropout."""
    fn = _eval_fn(cfg.model)
    tot = {"loss": 0.0, "accuracy": 0.0}
    count = 0.0
    for i in range(0, min(len(test_set), max_examples), cfg.batch):
        idx = np.arange(i, min(i + cfg.batch, len(test_set), max_examples))
        loss, aux = jax.device_get(fn(params, test_set.take(idx)))
        n = float(aux["n_tokens"])
        tot["loss"] += float(loss) * n
        tot["accuracy"] += float(aux["accuracy"]) * n
        count += n
    return {f"eval_{k}": v / max(count, 1.0) for k, v in tot.items()}


# ----------------------------------------------------------------------------------- checkpoints


def save_state(out_dir: str, cfg: TrainConfig, state: dict, step: int) -> str:
    """Checkpoint `state` at `step`: call on every process (FSDP shards are all-gathered), process 0 writes."""
    host = parallel.to_host(state)
    return save_checkpoint(
        step_dir(out_dir, step),
        host["params"],
        config=cfg,
        step=step,
        opt_state=host["opt"],
        extra_state={"data_step": int(step)},
    )


def load_state(ckpt_dir: str, like: dict) -> tuple[dict, int]:
    """Restore {"params", "opt"} shaped like `like`; returns (state (numpy), step)."""
    params, meta = load_checkpoint(ckpt_dir, like=like["params"], opt_like=like["opt"])
    if meta["opt_state"] is None:
        raise ValueError(f"{ckpt_dir} has no optimiser state; cannot resume training from it")
    return {"params": params, "opt": meta["opt_state"]}, int(meta["step"])


def load_generator(
    ckpt_dir: str, cfg: GeneratorConfig | None = None, stored_dtype: str = "float32"
) -> tuple[dict, GeneratorConfig]:
    """(params as float32, model config) of a checkpoint, for sampling; cfg defaults to the one saved.
    stored_dtype: the dtype its arrays were written in ("bfloat16" for an export, pipeline.export_run)."""
    if cfg is None:
        with open(os.path.join(ckpt_dir, META_FILE)) as f:
            cfg = from_dict(TrainConfig, json.load(f)["config"]).model
    like = jax.eval_shape(lambda: init_generator(jax.random.key(0), cfg))
    stored = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, stored_dtype), like)
    params, _ = load_checkpoint(ckpt_dir, like=stored)
    return jax.tree.map(lambda x: np.asarray(x, np.float32), params), cfg


# ------------------------------------------------------------------------------------------ loop


def train(
    cfg: TrainConfig,
    train_set: TokenSet,
    out_dir: str,
    test_set: TokenSet | None = None,
    resume: bool = True,
    *,
    mesh: Mesh | None = None,
    log_fn: Callable[[int, dict], None] | None = None,
) -> dict:
    """Train to cfg.steps; returns the final state {"params", "opt"} (device arrays on the mesh).

    resume: continue from latest_checkpoint(out_dir) if there is one. mesh: defaults to make_mesh().
    log_fn(step, metrics of floats) every log_every steps and after each eval (default logging.info).
    """
    mesh = make_mesh() if mesh is None else mesh
    n_dev = mesh.devices.size
    assert cfg.batch % n_dev == 0, f"batch {cfg.batch} must be divisible by the device count {n_dev}"
    _, k_train = root_keys(cfg.seed)

    state, start = init_state(cfg), 0
    ckpt = latest_checkpoint(out_dir) if resume else None
    if ckpt is not None:
        state, start = load_state(ckpt, state)
        log.info("resumed from %s at step %d", ckpt, start)
    state = place_state(state, mesh, cfg.fsdp)
    jitted = jit_train_step(cfg, mesh)

    def step_fn(st, step):
        batch = {k: shard_batch(x, mesh) for k, x in train_set.lazy_batch_at(step, cfg.batch, cfg.seed).items()}
        return jitted(st, batch, jax.random.fold_in(k_train, step))

    eval_fn = (lambda st: evaluate(cfg, st["params"], test_set)) if test_set is not None else None
    return fit(
        state,
        step_fn,
        lambda st, step: save_state(out_dir, cfg, st, step),
        start=start,
        cfg=cfg,
        eval_fn=eval_fn,
        log_fn=log_fn,
        has_checkpoint=lambda: latest_checkpoint(out_dir) is not None,
        name="generate.train",
        monitor="eval_loss",
        patience=cfg.patience,
        history={s: v for s, v in logged_metric(out_dir, "eval_loss").items() if s <= start},
    )
