"""MDM, the Human Motion Diffusion Model (Tevet et al. 2022), in pure JAX, as the paper's diffusion baseline.

What it follows (MDM's `trans_enc` model and its guided-diffusion training code):
  * Denoiser: a transformer encoder over the frame sequence. Frames (B, T, E) -> linear -> width D;
    one conditioning token is prepended, the sum of a timestep embedding (sinusoid of t, then
    Linear-SiLU-Linear) and the pooled text embedding through a linear layer; sinusoidal positions
    (MDM's interleaved sin/cos table) are added to all T + 1 slots; L encoder layers with GELU MLPs;
    a linear layer back to E on the T frame slots. Padded frames are masked out as attention keys.
  * x0 prediction: the network returns the clean sample, not the noise (MDM's `predict_xstart`).
  * Diffusion: the cosine schedule (Nichol & Dhariwal 2021, s = 0.008, betas clipped at 0.999) over
    1000 steps; t uniform in [0, 1000); x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) eps.
  * Loss: the masked MSE between predicted and clean frames over the valid frames, per sample
    (summed squares over valid frames x features / (valid frames x E)), averaged over the batch.
  * Classifier-free guidance: with probability cfg_dropout (10%) a row's text embedding is replaced
    by zeros before the text linear layer (MDM's `mask_cond`), so the null condition is that layer's
    learned bias. Sampling: x0 = x0_uncond + s (x0_cond - x0_uncond), computed as
    x0_cond + (s - 1)(x0_cond - x0_uncond), so s = 1 gives the conditional prediction exactly.
  * Sampling: DDIM with eta = 0 (deterministic) over `steps` timesteps spaced evenly over the 1000,
    from t = 999 down to 0 (rounded linspace, the "trailing" spacing; guided-diffusion's `ddimN` uses
    the stride 1000 // N from 0 and starts a little lower); the model sees the original timestep index.
    Batched; each sample has its own length (mask). The start noise of sample i, frame t is drawn from
    fold_in(fold_in(key(seed), i), t), so a sample does not depend on its batch or on the padding.
  * Sizes: "paper" is MDM's 8 layers, width 512, 4 heads, FFN 1024, dropout 0.1, AdamW at 1e-4 with
    no weight decay and a constant rate, batch 64; "small" (4/256/4) and "mu" (2/32/4, for CPU tests).

Departures from MDM, and why:
  * No geometric losses (MDM's optional joint-position / velocity / foot-contact terms, weighted 0 by
    default in its training options): this is the plain x0 reconstruction loss only.
  * Fewer-step sampling: MDM samples with all 1000 ancestral steps; this samples with DDIM (eta = 0)
    over `steps` (default 50) of them, which the x0-predicting model supports unchanged.
  * Pre-LN encoder layers (LayerNorm before attention and MLP, a final LayerNorm before the output
    layer) where PyTorch's `nn.TransformerEncoderLayer`, MDM's layer, is post-LN; dropout (rate
    cfg.dropout) after the positional encoding, on both residual branches and inside the MLP, but
    not on the attention weights (`core.nn.attention` has none).
  * Text: the frozen text encoder of this repo (all-MiniLM-L6-v2, 384-d, mean-pooled and unit-norm,
    `jaxschur.text`) where MDM uses CLIP ViT-B/32's pooled text (512-d). Training reads the pooled
    embeddings off the dataset's text cache (`evaluate.data.sentence_embeddings`: the mean of the
    cached word states); sampling pools the encoder's word states the same way, rounded through the
    cache's dtype first, so training and sampling see the same vectors.
  * Frames: the robot's 137-d frame (`robot.representation`, or the 35-d naive one) standardised
    with the train split's mean/std, instead of HumanML3D's 263-d human features. Training windows
    are random crops of at most max_frames frames, each canonicalised on its own (first frame at the
    origin facing +x, as `evaluate.data.RobotClips.windows`, but on the device inside the jitted step:
    `prepare_frames`), shorter clips padded and masked. At the store's 30 fps, so the default window
    of 196 frames (MDM's HumanML3D maximum, 9.8 s at 20 fps) is 6.5 s. A split too big for memory
    streams its robot rows from the store's frame cache (`train_from_store(stream=...)`,
    `evaluate.data.RobotClips.from_store`); the batches are the same.
  * Optimiser: the repo's AdamW with warmup then cosine (`core.optim`); the "paper" preset holds the
    rate constant after a 1000-step warmup (final_lr_frac 1.0) and does not clip, like MDM.

API (`from jaxschur.baselines import mdm`):
  MDMConfig, MDMTrainConfig, PRESETS ("mu", "small", "paper"), get_config(name), train_config(...)
  alphas_bar(cfg) (1000,), ddim_timesteps(T, steps), q_sample(cfg, x0, t, noise)
  init_params(key, cfg) -> params; apply(params, cfg, x_t, t, text_emb, mask, drop_text, key=None) -> x0
  guided_x0(params, cfg, x_t, t, text_emb, mask, scale) -> x0; mdm_loss(params, cfg, batch, key, drop_prob)
  ddim_sample(params, cfg, text_emb, mask, key, guidance, steps, sample_ids=None) -> normalised frames
  MotionTextSampler (batches pure in (seed, step)); prepare_frames (raw robot rows -> model input, jittable)
  make_train_step / jit_train_step(cfg, fields, layout) -> step(state, batch, key, stats) (state donated)
  train(cfg, sampler, out_dir, ...) -> state; train_from_store(store_dir, cfg, out_dir, ...) -> summary dict
  MDM.load(run_dir) -> .sample_frames(texts, num_frames, seed, guidance, steps) (B, T, E),
    .frames(prompts, seconds=, seed=, cfg_scale=, steps=) -> [(T, E)], .motion(prompts, ...) -> [Motion]

Run directory (`python -m jaxschur mdm train --out RUN`):
  RUN/run.json        {"train": MDMTrainConfig dict, "layout", "data": {"store", "fps", "dataset_key",
                       "text_encoder": {"name", "max_len", "fingerprint", "dtype"}}}
  RUN/normalizer.npz  mean/std of the train split's frames (the model sees standardised frames)
  RUN/step_XXXXXXXX/  checkpoints (core.ckpt: params, AdamW state, config, extra {"data_step"})
  RUN/log.jsonl       one JSON object per logged step / evaluation
A run resumes exactly from its latest checkpoint (the batch of step s and the step's key are pure
functions of (seed, s)); another config, or another dataset version, into the same directory is refused.

Shapes: x (B, T, E) standardised frames, mask (B, T) bool (True = a real frame), t (B,) int32,
text_emb (B, d_text) float32, drop_text (B,) bool; everything float32.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import math
from pathlib import Path
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxschur.core import nn, parallel
from jaxschur.core.ckpt import latest_checkpoint, load_checkpoint
from jaxschur.core.compile_cache import rows_bucket
from jaxschur.core.config import ConfigError, apply_overrides, from_dict, get_preset, to_dict
from jaxschur.core.loop import LoopConfig, fit, root_keys
from jaxschur.core.optim import OptimConfig, adamw_init, make_optimizer
from jaxschur.core.parallel import make_mesh, replicate, shard_batch
from jaxschur.core.run import RUN_FILE, log_writer, open_run, write_run_json
from jaxschur.dataset.store import DatasetStore
from jaxschur.evaluate.data import RobotClips, sentence_embeddings
from jaxschur.generate.train import load_state, save_state
from jaxschur.robot.representation import FRAME_FORMAT, Normalizer, canonicalize, check_frame_format, pack
from jaxschur.text.cache import build_text_cache, dataset_text_key
from jaxschur.text.encoder import TextEncoderConfig, load_text_encoder
from jaxschur.tokenizer.data import FrameSet
from jaxschur.tokenizer.layouts import as_layout
from jaxschur.tokenizer.run import frames_to_motion

log = logging.getLogger(__name__)

NORMALIZER_FILE = "normalizer.npz"
DEFAULT_GUIDANCE = 2.5  # MDM's HumanML3D guidance_param
DEFAULT_STEPS = 50  # DDIM steps

Params = dict


# ---------------------------------------------------------------------------------------- configs


@dataclasses.dataclass(frozen=True)
class MDMConfig:
    """Denoiser sizes and the diffusion process. d_frame: E (137 full, 35 naive); d_text: the pooled
    text width (MiniLM 384)."""

    d_frame: int = 137  # E
    d_model: int = 512  # D (MDM latent_dim)
    n_layers: int = 8  # L
    n_heads: int = 4  # H; K = D / H
    d_ff: int = 1024  # F (MDM ff_size)
    d_text: int = 384
    dropout: float = 0.1
    norm_eps: float = 1e-5
    diffusion_steps: int = 1000  # training timesteps
    cosine_s: float = 0.008  # the cosine schedule's offset
    max_beta: float = 0.999

    @property
    def head_dim(self) -> int:
        assert self.d_model % self.n_heads == 0, (self.d_model, self.n_heads)
        return self.d_model // self.n_heads


@dataclasses.dataclass(frozen=True)
class MDMTrainConfig(LoopConfig):
    """An MDM training run (LoopConfig's fields). max_frames: the training window (longer clips are
    cropped at random, shorter ones padded; when every train clip is shorter, the window is the
    longest one). eval_batches: test batches (of `batch` windows) in each evaluation."""

    steps: int = 400_000
    batch: int = 64
    max_frames: int = 196
    cfg_dropout: float = 0.1
    layout: str = "full"
    eval_every: int = 5000
    ckpt_every: int = 5000
    eval_batches: int = 4
    text: TextEncoderConfig = dataclasses.field(default_factory=TextEncoderConfig)
    optim: OptimConfig = dataclasses.field(
        default_factory=lambda: OptimConfig(
            lr=1e-4,
            b1=0.9,
            b2=0.999,
            weight_decay=0.0,
            clip_norm=None,
            warmup_steps=1000,
            total_steps=400_000,
            final_lr_frac=1.0,
        )
    )
    model: MDMConfig = dataclasses.field(default_factory=MDMConfig)


PRESETS: dict[str, MDMTrainConfig] = {
    "mu": MDMTrainConfig(
        steps=2000,
        batch=8,
        max_frames=64,
        log_every=100,
        eval_every=500,
        ckpt_every=500,
        eval_batches=1,
        optim=OptimConfig(lr=3e-3, b2=0.999, weight_decay=0.0, clip_norm=1.0, warmup_steps=50, total_steps=2000),
        model=MDMConfig(d_model=32, n_layers=2, n_heads=4, d_ff=64, dropout=0.0),
    ),
    "small": MDMTrainConfig(
        steps=50_000,
        batch=64,
        max_frames=196,
        eval_every=2000,
        ckpt_every=2000,
        optim=OptimConfig(lr=2e-4, b2=0.999, weight_decay=0.0, clip_norm=1.0, warmup_steps=1000, total_steps=50_000),
        model=MDMConfig(d_model=256, n_layers=4, n_heads=4, d_ff=512, dropout=0.1),
    ),
    "paper": MDMTrainConfig(),  # MDM: 8 layers, 512 wide, 4 heads, FFN 1024, dropout 0.1, lr 1e-4, batch 64
}


def get_config(name: str) -> MDMTrainConfig:
    """PRESETS[name], or a ConfigError listing the names."""
    return get_preset(PRESETS, name)


def train_config(
    preset: str = "mu",
    *,
    steps: int | None = None,
    batch: int | None = None,
    lr: float | None = None,
    overrides: Sequence[str] = (),
) -> MDMTrainConfig:
    """A preset with the usual command-line changes: steps (the schedule's total_steps follows, the
    warmup is capped at a tenth of the run), batch, lr, then `section.field=value` overrides."""
    cfg = get_config(preset)
    if steps is not None:
        warm = min(cfg.optim.warmup_steps, max(steps // 10, 1))
        cfg = dataclasses.replace(
            cfg, steps=steps, optim=dataclasses.replace(cfg.optim, total_steps=steps, warmup_steps=warm)
        )
    if batch is not None:
        cfg = dataclasses.replace(cfg, batch=batch)
    if lr is not None:
        cfg = dataclasses.replace(cfg, optim=dataclasses.replace(cfg.optim, lr=lr))
    return apply_overrides(cfg, list(overrides))


# ------------------------------------------------------------------------------------- diffusion


def alphas_bar(cfg: MDMConfig) -> np.ndarray:
    """abar_t, t = 0 .. diffusion_steps - 1, float64 (1000,): the cosine schedule of Nichol & Dhariwal
    (guided-diffusion's `betas_for_alpha_bar`): beta_t = min(1 - f((t+1)/T) / f(t/T), max_beta),
    f(u) = cos((u + s) / (1 + s) * pi / 2)^2, abar = cumprod(1 - beta)."""
    T, s = cfg.diffusion_steps, cfg.cosine_s
    f = lambda u: np.cos((u + s) / (1.0 + s) * np.pi / 2) ** 2  # noqa: E731
    u = np.arange(T + 1, dtype=np.float64) / T
    betas = np.minimum(1.0 - f(u[1:]) / f(u[:-1]), cfg.max_beta)
    return np.cumprod(1.0 - betas)


def ddim_timesteps(diffusion_steps: int, steps: int) -> np.ndarray:
    """The DDIM timesteps, descending (steps,) int32: round(linspace(T - 1, 0, steps)), distinct."""
    if not 1 <= steps <= diffusion_steps:
        raise ValueError(f"DDIM steps must be in [1, {diffusion_steps}], got {steps}")
    if steps == 1:
        return np.array([diffusion_steps - 1], np.int32)
    return np.round(np.linspace(diffusion_steps - 1, 0, steps)).astype(np.int32)


def _col(v: jax.Array) -> jax.Array:
    """(B,) -> (B, 1, 1), to scale (B, T, E) arrays."""
    return v.reshape(v.shape + (1, 1))


def q_sample(cfg: MDMConfig, x0: jax.Array, t: jax.Array, noise: jax.Array) -> jax.Array:
    """x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) noise; x0, noise (B, T, E), t (B,) int."""
    ab = jnp.asarray(alphas_bar(cfg), jnp.float32)[t]  # (B,)
    return _col(jnp.sqrt(ab)) * x0 + _col(jnp.sqrt(1.0 - ab)) * noise


# ----------------------------------------------------------------------------------------- model


def sinusoid(pos: jax.Array, dim: int) -> jax.Array:
    """MDM's PositionalEncoding table at `pos` (...,) -> (..., dim): even dims sin(pos w_i), odd cos(pos w_i),
    w_i = 10000^(-2i / dim)."""
    assert dim % 2 == 0, dim
    w = jnp.exp(jnp.arange(0, dim, 2, dtype=jnp.float32) * (-math.log(10000.0) / dim))  # (dim/2,)
    pos = jnp.asarray(pos, jnp.float32)
    ang = pos[..., None] * w.reshape((1,) * pos.ndim + w.shape)  # (..., dim/2)
    return jnp.stack([jnp.sin(ang), jnp.cos(ang)], axis=-1).reshape(pos.shape + (dim,))  # (..., dim)


def _init_layer(key, cfg: MDMConfig) -> Params:
    k_attn, k_fc1, k_fc2 = jax.random.split(key, 3)
    del key
    D = cfg.d_model
    return {
        "attn_norm": nn.init_layernorm(None, D),
        "attn": nn.init_attention(k_attn, nn.AttentionConfig(D, cfg.n_heads, bias=True)),
        "mlp_norm": nn.init_layernorm(None, D),
        "fc1": nn.init_dense(k_fc1, D, cfg.d_ff),
        "fc2": nn.init_dense(k_fc2, cfg.d_ff, D),
    }


def init_params(key, cfg: MDMConfig) -> Params:
    """Params (float32): input {"w": (E, D), "b"}, time {"fc1", "fc2": (D, D)}, text {"w": (d_text, D), "b"},
    layers (stacked, leading axis L): attn_norm, attn {wq, wk, wv (D, H, K), wo (H, K, D), biases},
    mlp_norm, fc1 (D, F), fc2 (F, D); final_norm; output {"w": (D, E), "b"}."""
    k_in, k_t1, k_t2, k_text, k_layers, k_out = jax.random.split(key, 6)
    del key
    E, D = cfg.d_frame, cfg.d_model
    layers = jax.vmap(lambda k: _init_layer(k, cfg))(jax.random.split(k_layers, cfg.n_layers))
    return {
        "input": nn.init_dense(k_in, E, D),
        "time": {"fc1": nn.init_dense(k_t1, D, D), "fc2": nn.init_dense(k_t2, D, D)},
        "text": nn.init_dense(k_text, cfg.d_text, D),
        "layers": layers,
        "final_norm": nn.init_layernorm(None, D),
        "output": nn.init_dense(k_out, D, E),
    }


def _dropout(key, x: jax.Array, rate: float) -> jax.Array:
    if key is None or rate <= 0.0:
        return x
    keep = jax.random.bernoulli(key, 1.0 - rate, x.shape)
    return jnp.where(keep, x / (1.0 - rate), 0.0)


def apply(
    params: Params,
    cfg: MDMConfig,
    x_t: jax.Array,
    t: jax.Array,
    text_emb: jax.Array,
    mask: jax.Array,
    drop_text: jax.Array,
    *,
    key=None,
) -> jax.Array:
    """The denoiser's x0 prediction (B, T, E).

    x_t (B, T, E) noisy standardised frames; t (B,) int timesteps in [0, diffusion_steps); text_emb
    (B, d_text); mask (B, T) bool, True at real frames (padded frames are never attended to, and their
    outputs are meaningless); drop_text (B,) bool: True -> the null condition (text zeroed). key: dropout
    randomness (None: no dropout, as at evaluation and sampling).
    """
    B, T, E = x_t.shape
    assert E == cfg.d_frame and t.shape == (B,) and text_emb.shape == (B, cfg.d_text), (
        x_t.shape,
        t.shape,
        text_emb.shape,
    )
    assert mask.shape == (B, T) and drop_text.shape == (B,), (mask.shape, drop_text.shape)
    D, L = cfg.d_model, cfg.n_layers
    k_pos, k_layers = (None, None) if key is None else jax.random.split(key)
    h = nn.dense(params["input"], x_t.astype(jnp.float32))  # (B, T, D)
    temb = nn.dense(params["time"]["fc2"], nn.silu(nn.dense(params["time"]["fc1"], sinusoid(t, D))))  # (B, D)
    text = jnp.where(drop_text[:, None], 0.0, text_emb.astype(jnp.float32))  # (B, d_text)
    cond = temb + nn.dense(params["text"], text)  # (B, D)
    x = jnp.concatenate([cond[:, None, :], h], axis=1)  # (B, T + 1, D)
    x = x + sinusoid(jnp.arange(T + 1), D)[None]  # (B, T + 1, D)
    x = _dropout(k_pos, x, cfg.dropout)
    valid = jnp.concatenate([jnp.ones((B, 1), jnp.bool_), mask.astype(jnp.bool_)], axis=1)  # (B, T + 1)
    attn_mask = valid[:, None, :]  # (B, 1, T + 1): every query sees the valid keys
    eps = cfg.norm_eps

    def layer(x, inp):
        lp, k = inp
        k1, k2, k3 = (None,) * 3 if k is None else tuple(jax.random.split(k, 3))
        a = nn.attention(lp["attn"], nn.layernorm(lp["attn_norm"], x, eps=eps), attn_mask)  # (B, T + 1, D)
        x = x + _dropout(k1, a, cfg.dropout)
        m = nn.gelu(nn.dense(lp["fc1"], nn.layernorm(lp["mlp_norm"], x, eps=eps)))  # (B, T + 1, F)
        m = nn.dense(lp["fc2"], _dropout(k2, m, cfg.dropout))  # (B, T + 1, D)
        return x + _dropout(k3, m, cfg.dropout), None

    if key is None:
        x, _ = jax.lax.scan(lambda c, lp: layer(c, (lp, None)), x, params["layers"])
    else:
        x, _ = jax.lax.scan(layer, x, (params["layers"], jax.random.split(k_layers, L)))
    x = nn.layernorm(params["final_norm"], x, eps=eps)
    return nn.dense(params["output"], x[:, 1:])  # (B, T, E)


def guided_x0(params: Params, cfg: MDMConfig, x_t, t, text_emb, mask, scale) -> jax.Array:
    """Classifier-free guidance: x0_uncond + s (x0_cond - x0_uncond), from one forward over the batch
    twice (conditional rows, then null rows); written x0_cond + (s - 1)(x0_cond - x0_uncond) so that
    s = 1 returns the conditional prediction exactly. scale: a float or traced scalar."""
    B = x_t.shape[0]
    drop = jnp.concatenate([jnp.zeros((B,), jnp.bool_), jnp.ones((B,), jnp.bool_)])  # (2B,)
    both = apply(
        params,
        cfg,
        jnp.concatenate([x_t, x_t]),
        jnp.concatenate([t, t]),
        jnp.concatenate([text_emb, text_emb]),
        jnp.concatenate([mask, mask]),
        drop,
    )  # (2B, T, E)
    cond, uncond = both[:B], both[B:]
    return cond + (jnp.asarray(scale, jnp.float32) - 1.0) * (cond - uncond)


def masked_mse(pred: jax.Array, target: jax.Array, mask: jax.Array) -> jax.Array:
    """Per-sample mean squared error over the valid frames and all features, (B,) float32."""
    w = mask.astype(jnp.float32)[..., None]  # (B, T, 1)
    sq = jnp.sum(jnp.square(pred - target) * w, axis=(1, 2))  # (B,)
    n = jnp.maximum(jnp.sum(w, axis=(1, 2)), 1.0) * pred.shape[-1]  # (B,)
    return sq / n


def mdm_loss(
    params: Params, cfg: MDMConfig, batch: dict, key, drop_prob: float = 0.0, *, dropout: bool = True
) -> tuple[jax.Array, dict]:
    """The diffusion training loss of one batch {"x0" (B, T, E), "mask" (B, T), "text" (B, d_text)}:
    t ~ U[0, diffusion_steps), noise ~ N(0, I), text dropped with probability drop_prob, masked MSE
    of the x0 prediction, averaged over the batch. dropout=False turns the network's dropout off.
    Returns (loss, {"dropped": share of rows with the null text})."""
    x0, mask, text = batch["x0"], batch["mask"].astype(jnp.bool_), batch["text"]
    B = x0.shape[0]
    k_t, k_noise, k_drop, k_net = jax.random.split(key, 4)
    t = jax.random.randint(k_t, (B,), 0, cfg.diffusion_steps)
    x_t = q_sample(cfg, x0, t, jax.random.normal(k_noise, x0.shape, jnp.float32))
    drop = jax.random.bernoulli(k_drop, drop_prob, (B,)) if drop_prob > 0 else jnp.zeros((B,), jnp.bool_)
    pred = apply(params, cfg, x_t, t, text, mask, drop, key=k_net if dropout and cfg.dropout > 0 else None)
    return jnp.mean(masked_mse(pred, x0, mask)), {"dropped": jnp.mean(drop.astype(jnp.float32))}


# -------------------------------------------------------------------------------------- sampling


def _start_noise(key, sample_ids: jax.Array, T: int, E: int) -> jax.Array:
    """(B, T, E): frame t of sample i from fold_in(fold_in(key, i), t)."""

    def one(i):
        ki = jax.random.fold_in(key, i)
        return jax.vmap(lambda f: jax.random.normal(jax.random.fold_in(ki, f), (E,), jnp.float32))(jnp.arange(T))

    return jax.vmap(one)(sample_ids)


@functools.lru_cache(maxsize=32)
def _sampler(cfg: MDMConfig, steps: int) -> Callable:
    ab = alphas_bar(cfg)
    ts = ddim_timesteps(cfg.diffusion_steps, steps)  # (steps,) descending
    a = ab[ts].astype(np.float32)
    a_prev = np.concatenate([ab[ts[1:]], [1.0]]).astype(np.float32)  # after the last step: abar = 1, x = x0

    def run(params, text_emb, mask, sample_ids, key, guidance):
        B, T = mask.shape
        x = _start_noise(key, sample_ids, T, cfg.d_frame)  # (B, T, E)

        def step(x, inp):
            t, at, ap = inp
            x0 = guided_x0(params, cfg, x, jnp.full((B,), t, jnp.int32), text_emb, mask, guidance)
            eps = (x - jnp.sqrt(at) * x0) / jnp.sqrt(1.0 - at)
            return jnp.sqrt(ap) * x0 + jnp.sqrt(1.0 - ap) * eps, None

        x, _ = jax.lax.scan(step, x, (jnp.asarray(ts), jnp.asarray(a), jnp.asarray(a_prev)))
        return x

    return jax.jit(run)


def ddim_sample(
    params: Params,
    cfg: MDMConfig,
    text_emb,
    mask,
    key,
    guidance: float = DEFAULT_GUIDANCE,
    steps: int = DEFAULT_STEPS,
    sample_ids=None,
) -> jax.Array:
    """Deterministic DDIM (eta = 0) with classifier-free guidance: standardised frames (B, T, E).

    text_emb (B, d_text); mask (B, T) bool (the lengths); key: a typed or raw key; sample_ids (B,) int:
    which noise each row starts from (default 0 .. B - 1). One jitted lax.scan per (cfg, steps, B, T).
    """
    B = mask.shape[0]
    ids = jnp.arange(B, dtype=jnp.int32) if sample_ids is None else jnp.asarray(sample_ids, jnp.int32)
    key = jax.random.key(key) if isinstance(key, int) else key
    return _sampler(cfg, int(steps))(
        params, jnp.asarray(text_emb, jnp.float32), jnp.asarray(mask, jnp.bool_), ids, key, jnp.float32(guidance)
    )


# ------------------------------------------------------------------------------------------ data


def pooled_embeddings(encoder, texts: Sequence[str], dtype: str = "float16") -> np.ndarray:
    """(B, d_text) float32 unit vectors: the mean of each text's word states, rounded through `dtype` first,
    the pooling `evaluate.data.sentence_embeddings` applies to the text cache (so sampling sees what
    training saw)."""
    states, mask = encoder.encode(list(texts))  # (B, S, D), (B, S)
    states = states.astype(dtype).astype(np.float32)
    w = mask.astype(np.float32)[..., None]  # (B, S, 1)
    mean = (states * w).sum(1) / np.maximum(w.sum(1), 1.0)  # (B, D)
    return (mean / np.maximum(np.linalg.norm(mean, axis=-1, keepdims=True), 1e-12)).astype(np.float32)


def prepare_frames(raw: jax.Array, mask: jax.Array, mean: jax.Array, std: jax.Array, fields, layout) -> jax.Array:
    """Raw robot-stream windows -> the model's input: standardised canonical frames (B, W, E), 0 past mask.

    raw (B, W, R): rows of the store's robot stream (fields root_pos, root_quat, dof_pos, keypoint_pos,
    keypoint_quat, in `fields` order); each window is canonicalised on its own (its first frame at the
    xy origin facing +x) and packed, exactly as `evaluate.data.RobotClips.windows` does on the host.
    Jittable (the train step runs it on the device); fields and layout are static.
    """

    B, W, R = raw.shape
    parts, o = {}, 0
    for name, shape in fields:
        n = int(np.prod(shape, dtype=int))
        parts[name] = raw[..., o : o + n].reshape((B, W) + tuple(shape))  # (B, W, *shape)
        o += n
    assert o == R, (o, R)

    def one(root_pos, root_quat, dof, kpos, kquat):  # (W, ...) each -> (W, E)
        root_pos, root_quat, kpos, kquat = canonicalize(root_pos, root_quat, kpos, kquat)
        return pack(root_pos, root_quat, dof, kpos, kquat, layout=layout)

    frames = jax.vmap(one)(
        parts["root_pos"], parts["root_quat"], parts["dof_pos"], parts["keypoint_pos"], parts["keypoint_quat"]
    )  # (B, W, E)
    z = (frames - mean.reshape(1, 1, -1)) / std.reshape(1, 1, -1)
    return jnp.where(mask[..., None], z, 0.0)


class MotionTextSampler:
    """Random (motion window, pooled caption) batches, a pure function of (seed, step), as
    `evaluate.data.PairSampler`: B clips drawn (without replacement when there are at least B), a
    window of at most `window` frames at a uniform start (past the clip's end its last frame repeats,
    masked), and one of the clip's captions at random. Clips without a caption are skipped (counted in
    `skipped`). Windows stay raw robot-stream rows; `prepare_frames` canonicalises and standardises
    them on the device (on the host this cost more than a GPU train step).

    clips: `evaluate.data.RobotClips`; text_emb (N_rows, d_text); rows[c]: caption rows of clip c;
    normalizer: the train frames' mean/std (`stats`).
    """

    def __init__(
        self,
        clips,
        text_emb: np.ndarray,
        rows: Sequence[Sequence[int]],
        normalizer,
        *,
        batch: int,
        window: int,
        seed: int = 0,
    ):
        self.clips, self.text_emb = clips, np.asarray(text_emb, np.float32)
        self.rows = [np.asarray(r, np.int64) for r in rows]
        assert len(self.rows) == clips.num_clips, (len(self.rows), clips.num_clips)
        self.items = np.array([c for c, r in enumerate(self.rows) if r.size], np.int64)  # (C',) captioned clips
        self.skipped = int(clips.num_clips - self.items.size)
        if self.items.size == 0:
            raise ValueError("no clip has a caption; MDM trains on (caption, motion) pairs")
        self.batch, self.window, self.seed = int(batch), int(window), int(seed)
        self.fields = tuple((str(n), tuple(int(d) for d in s)) for n, s in clips.spec.fields)
        self.stats = {"mean": np.asarray(normalizer.mean, np.float32), "std": np.asarray(normalizer.std, np.float32)}

    def __len__(self) -> int:
        return int(self.items.size)

    def _rows(self, clip: np.ndarray, start: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(global robot-stream rows (B, W) of each window, mask (B, W))."""
        W = self.window
        take = np.minimum(self.clips.lengths[clip] - start, W)  # (B,)
        first = self.clips.offsets[clip] + start  # (B,)
        rows = first[:, None] + np.minimum(np.arange(W)[None, :], take[:, None] - 1)  # (B, W)
        return rows, np.arange(W)[None, :] < take[:, None]

    def _take(self, clip: np.ndarray, start: np.ndarray, cap: np.ndarray) -> dict[str, np.ndarray]:
        rows, mask = self._rows(clip, start)
        return {"raw": np.asarray(self.clips.frames[rows], np.float32), "mask": mask, "text": self.text_emb[cap]}

    def _draw(self, step: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(clip (B,), start (B,), caption row (B,)) of training step `step`."""
        rng = np.random.default_rng([self.seed, int(step)])
        n, B, W = self.items.size, self.batch, self.window
        clip = self.items[rng.choice(n, size=B, replace=n < B)]  # (B,)
        start = rng.integers(0, np.maximum(self.clips.lengths[clip] - W, 0) + 1)  # (B,)
        cap = np.array([self.rows[c][rng.integers(self.rows[c].size)] for c in clip], np.int64)  # (B,)
        return clip, start, cap

    def batch_at(self, step: int) -> dict[str, np.ndarray]:
        """{"raw" (B, W, R) robot-stream rows, "mask" (B, W) bool, "text" (B, d_text)} of training step `step`."""
        return self._take(*self._draw(step))

    def lazy_batch_at(self, step: int) -> dict:
        """`batch_at(step)` with "raw" a `core.parallel.HostBatch`: each process gathers only its own
        devices' windows (a streaming set reads only those rows from disk); the same values."""

        clip, start, cap = self._draw(step)
        rows, mask = self._rows(clip, start)
        raw = parallel.HostBatch(
            rows.shape + (self.clips.spec.dim,),
            np.float32,
            lambda r: np.asarray(self.clips.frames[rows[r]], np.float32),
        )
        return {"raw": raw, "mask": mask, "text": self.text_emb[cap]}

    def fixed_batches(self, n_batches: int) -> list[dict[str, np.ndarray]]:
        """Evaluation batches: the captioned clips in order from frame 0 with their first caption, in
        batches of `batch` (the last one wrapped around to full size), at most n_batches."""
        order = np.resize(self.items, -(-self.items.size // self.batch) * self.batch)[: n_batches * self.batch]
        out = []
        for i in range(0, order.size, self.batch):
            clip = order[i : i + self.batch]
            out.append(self._take(clip, np.zeros_like(clip), np.array([self.rows[c][0] for c in clip], np.int64)))
        return out


# ---------------------------------------------------------------------------------- state, step


@functools.lru_cache(maxsize=16)
def _init_fn(model: MDMConfig) -> Callable:
    def init(key):
        params = init_params(key, model)
        return {"params": params, "opt": adamw_init(params)}

    return jax.jit(init)


def init_state(cfg: MDMTrainConfig) -> dict:
    """Fresh {"params", "opt"} from cfg.seed (the init half of `tokenizer.train.root_keys`). Jitted and
    cached on the sizes alone (dropout, the optimiser's settings and the run length change nothing here):
    each distinct jax.random shape costs a compile, several seconds in all on a CPU."""

    k_init, _ = root_keys(cfg.seed)
    return _init_fn(dataclasses.replace(cfg.model, dropout=0.0))(k_init)


def make_train_step(cfg: MDMTrainConfig, fields, layout) -> Callable:
    """step_fn(state, batch, key, stats) -> (state, metrics {loss, dropped, grad_norm, lr}); jit with
    donate_argnums=0. batch as `MotionTextSampler.batch_at`, stats {"mean", "std"} (E,) the normaliser;
    fields: the robot stream's (name, shape) fields; layout: the frame layout."""
    return _step_fn(cfg.model, cfg.optim, cfg.cfg_dropout, tuple(fields), layout)


def _step_fn(model: MDMConfig, optim: OptimConfig, drop_prob: float, fields, layout) -> Callable:
    _, opt_update = make_optimizer(optim)

    def loss_fn(params, batch, key, stats):
        x0 = prepare_frames(batch["raw"], batch["mask"], stats["mean"], stats["std"], fields, layout)
        return mdm_loss(params, model, {"x0": x0, "mask": batch["mask"], "text": batch["text"]}, key, drop_prob)

    grad_fn = jax.value_and_grad(loss_fn, has_aux=True)

    def step_fn(state, batch, key, stats):
        (loss, aux), grads = grad_fn(state["params"], batch, key, stats)
        params, opt, opt_stats = opt_update(grads, state["opt"], state["params"])
        return {"params": params, "opt": opt}, {"loss": loss, **aux, **opt_stats}

    return step_fn


def jit_train_step(cfg: MDMTrainConfig, fields, layout) -> Callable:
    """jax.jit(make_train_step(...), donate_argnums=0), cached on what the step depends on, so runs that
    differ in length or logging (a resume, a sweep over steps) reuse one compile."""
    return _jitted_step(cfg.model, cfg.optim, cfg.cfg_dropout, tuple(fields), layout)


@functools.lru_cache(maxsize=16)
def _jitted_step(model: MDMConfig, optim: OptimConfig, drop_prob: float, fields, layout) -> Callable:
    return jax.jit(_step_fn(model, optim, drop_prob, fields, layout), donate_argnums=0)


@functools.lru_cache(maxsize=16)
def _eval_fn(model: MDMConfig, fields, layout) -> Callable:
    def loss(params, batch, key, stats):
        x0 = prepare_frames(batch["raw"], batch["mask"], stats["mean"], stats["std"], fields, layout)
        return mdm_loss(
            params, model, {"x0": x0, "mask": batch["mask"], "text": batch["text"]}, key, 0.0, dropout=False
        )[0]

    return jax.jit(loss)


def evaluate(cfg: MDMTrainConfig, params: Params, sampler: MotionTextSampler, batches: Sequence[dict]) -> dict:
    """{"eval_loss"}: the x0 loss (conditional, no dropout) over fixed batches of `sampler`'s clips with
    fixed t and noise (key fold_in(key(seed + 1), i) for batch i), so evaluations of one run compare."""

    fn, key = _eval_fn(cfg.model, sampler.fields, as_layout(cfg.layout)), jax.random.key(cfg.seed + 1)
    losses = [float(fn(params, b, jax.random.fold_in(key, i), sampler.stats)) for i, b in enumerate(batches)]
    return {"eval_loss": float(np.mean(losses))} if losses else {}


# ------------------------------------------------------------------------------------------ loop


def train(
    cfg: MDMTrainConfig,
    sampler: MotionTextSampler,
    out_dir,
    *,
    test_sampler: MotionTextSampler | None = None,
    resume: bool = True,
    mesh=None,
    log_fn: Callable[[int, dict], None] | None = None,
) -> dict:
    """Train to cfg.steps; returns the final state {"params", "opt"}.

    `core.loop.fit`, placed as every model here is: a 1-D "data" mesh over the local devices, the state
    replicated and donated, the batch of step s = sampler.batch_at(s) sharded, the step's key
    fold_in(train_key, s); resumes from latest_checkpoint(out_dir) (unless resume=False), checkpoints
    through `generate.train.save_state` (params, AdamW state, extra {"data_step"}). test_sampler: its
    `fixed_batches(cfg.eval_batches)` are evaluated every eval_every steps.
    """

    out_dir = str(out_dir)
    mesh = make_mesh() if mesh is None else mesh
    n_dev = mesh.devices.size
    assert cfg.batch % n_dev == 0 and sampler.batch == cfg.batch, (
        f"batch {cfg.batch} (sampler {sampler.batch}) must be divisible by the device count {n_dev}"
    )
    _, k_train = root_keys(cfg.seed)
    eval_batches = test_sampler.fixed_batches(cfg.eval_batches) if test_sampler is not None else []

    state, start = init_state(cfg), 0
    ckpt = latest_checkpoint(out_dir) if resume else None
    if ckpt is not None:
        state, start = load_state(ckpt, state)
        log.info("resumed from %s at step %d", ckpt, start)
    state = replicate(state, mesh)
    stats = replicate(sampler.stats, mesh)
    jitted = jit_train_step(cfg, sampler.fields, as_layout(cfg.layout))

    def step_fn(st, step):
        batch = {k: shard_batch(x, mesh) for k, x in sampler.lazy_batch_at(step).items()}
        return jitted(st, batch, jax.random.fold_in(k_train, step), stats)

    eval_fn = (lambda st: evaluate(cfg, st["params"], test_sampler, eval_batches)) if eval_batches else None
    return fit(
        state,
        step_fn,
        lambda st, step: save_state(out_dir, cfg, st, step),
        start=start,
        cfg=cfg,
        eval_fn=eval_fn,
        log_fn=log_fn,
        has_checkpoint=lambda: latest_checkpoint(out_dir) is not None,
        name="mdm.train",
    )


def _samplers(store, cfg: MDMTrainConfig, cache, normalizer, stream: bool | None = None):
    """(train sampler, test sampler or None) over the store's captioned robot clips; stream: as
    `evaluate.data.RobotClips.from_store` (None: on-disk shards when a split is too big for memory)."""

    emb = sentence_embeddings(cache)  # (N_rows, d_text)
    train_clips = RobotClips.from_store(store, "train", stream=stream)
    train_rows = [cache.rows(c) for c in train_clips.clip_ids]
    longest = max((int(n) for n, r in zip(train_clips.lengths, train_rows) if r), default=1)
    window = min(cfg.max_frames, longest)  # no window wider than every clip: no compute on padding alone
    train_s = MotionTextSampler(train_clips, emb, train_rows, normalizer, batch=cfg.batch, window=window, seed=cfg.seed)
    try:
        test_clips = RobotClips.from_store(store, "test", stream=stream)
        test_s = MotionTextSampler(
            test_clips,
            emb,
            [cache.rows(c) for c in test_clips.clip_ids],
            normalizer,
            batch=cfg.batch,
            window=window,
            seed=cfg.seed,
        )
    except ValueError:  # no test clip, or none with a caption
        test_s = None
    return train_s, test_s


def train_from_store(
    store_dir,
    cfg: MDMTrainConfig,
    out_dir,
    *,
    resume: bool = True,
    text_encoder=None,
    mesh=None,
    log_fn: Callable[[int, dict], None] | None = None,
    stream: bool | None = None,
) -> dict:
    """Train MDM on a store's captioned robot clips (train split; the test split is evaluated) into the run
    directory `out_dir` (module docstring), resuming from its latest checkpoint. Logs to RUN/log.jsonl.
    stream: read the robot rows from the store's on-disk frame cache (None: when a split is too big for
    memory; `evaluate.data.RobotClips.from_store`); the batches, and so the run, are the same either way.

    Returns {"run", "step", "loss" (last logged), "eval_loss" (final, if a test split), "train_clips",
    "train_captions", "window", "params"}.
    """

    layout = as_layout(cfg.layout)
    if cfg.model.d_frame != layout.dim:
        raise ValueError(f"model.d_frame={cfg.model.d_frame} but {layout.name} frames have {layout.dim} numbers")
    out = Path(out_dir)
    with DatasetStore.open(store_dir) as store:
        enc = text_encoder if text_encoder is not None else load_text_encoder(cfg.text)
        if enc.dim != cfg.model.d_text:
            raise ValueError(f"model.d_text={cfg.model.d_text} but the text encoder {enc.name} is {enc.dim} wide")
        key = dataset_text_key(store)

        def check(old):  # an existing run: the same frame format and dataset version
            check_frame_format(old, out)
            if old.get("data", {}).get("dataset_key") not in (None, key):  # None: runs before the key
                raise ValueError(
                    f"{out} was trained on another version of the dataset (its clips or captions "
                    f"changed); use a new --out"
                )

        if (out / RUN_FILE).exists():  # refused before any caption is encoded
            check(json.loads((out / RUN_FILE).read_text()))
        cache = build_text_cache(store, enc)
        if (out / RUN_FILE).exists() and (out / NORMALIZER_FILE).exists():  # resuming: its own statistics
            normalizer = Normalizer.load(out / NORMALIZER_FILE)
        else:
            normalizer = FrameSet.from_store(store, "train", layout=layout, stream=stream).normalizer
        data = {
            "store": str(Path(store.root).resolve()),
            "fps": float(store.fps),
            "dataset_key": key,
            "text_encoder": {
                "name": enc.name,
                "max_len": int(enc.max_len),
                "fingerprint": enc.fingerprint,
                "dtype": cache.dtype,
            },
        }
        write_run_json(
            out,
            {"train": to_dict(cfg), "layout": layout.name, "data": data, "frame_format": FRAME_FORMAT},
            {"config": lambda m: m.get("train"), "layout": lambda m: m.get("layout")},
            what="an MDM run",
            check=check,
            first=lambda d: normalizer.save(d / NORMALIZER_FILE),
        )
        normalizer = Normalizer.load(out / NORMALIZER_FILE)  # float32 as saved, resumed or not
        train_s, test_s = _samplers(store, cfg, cache, normalizer, stream)
    if train_s.skipped:
        log.warning("%d train clips have no caption; skipped", train_s.skipped)
    last: dict = {}

    to_log = log_writer(out, log_fn)

    def write_log(step, m):
        last.update(m)
        to_log(step, m)

    state = train(cfg, train_s, out, test_sampler=test_s, resume=resume, mesh=mesh, log_fn=write_log)
    summary = {
        "run": str(out),
        "step": int(cfg.steps),
        "train_clips": len(train_s),
        "train_captions": int(sum(train_s.rows[c].size for c in train_s.items)),
        "window": train_s.window,
        "params": nn.count_params(state["params"]),
    }
    if "loss" in last:
        summary["loss"] = last["loss"]
    if test_s is not None:
        summary.update(evaluate(cfg, state["params"], test_s, test_s.fixed_batches(cfg.eval_batches)))
    return summary


# ------------------------------------------------------------------------------------ inference


@dataclasses.dataclass(frozen=True, eq=False)
class MDM:
    """A trained MDM with its frame conventions and text encoder, ready to sample."""

    cfg: MDMConfig
    params: Params
    normalizer: object  # robot.representation.Normalizer
    layout: object  # robot.representation.FrameLayout
    encoder: object  # the frozen text encoder
    fps: float = 30.0
    text_dtype: str = "float16"
    step: int = 0
    path: str = ""

    @classmethod
    def load(cls, run_or_ckpt, step: int | None = None, text_encoder=None) -> MDM:
        """From a run directory (its latest checkpoint, or `step`) or one of its step_XXXXXXXX folders."""

        run_dir, ckpt, meta = open_run(run_or_ckpt, step, "an MDM run")
        check_frame_format(meta, run_dir)
        try:
            tcfg = from_dict(MDMTrainConfig, meta["train"])
        except (ConfigError, KeyError) as e:
            raise ValueError(f"{run_dir}: {RUN_FILE} is not an MDM run ({e})") from None
        like = jax.eval_shape(lambda: init_params(jax.random.key(0), tcfg.model))
        params, info = load_checkpoint(str(ckpt), like=like)
        enc = text_encoder if text_encoder is not None else load_text_encoder(tcfg.text)
        text_meta = meta.get("data", {}).get("text_encoder", {})
        want = text_meta.get("fingerprint")
        if want is not None and enc.fingerprint != want:
            raise ValueError(
                f"{run_dir}: trained with text encoder {text_meta.get('name')} fingerprint {want[:12]}, "
                f"the one loaded is {enc.fingerprint[:12]}"
            )
        return cls(
            tcfg.model,
            jax.device_put(params),
            Normalizer.load(run_dir / NORMALIZER_FILE),
            as_layout(meta["layout"]),
            enc,
            float(meta.get("data", {}).get("fps", 30.0)),
            text_meta.get("dtype", "float16"),
            int(info["step"]),
            str(ckpt),
        )

    def embed(self, texts: Sequence[str]) -> np.ndarray:
        """Texts -> (B, d_text) pooled embeddings, as training saw them."""
        return pooled_embeddings(self.encoder, texts, self.text_dtype)

    def sample_frames(
        self,
        texts: Sequence[str],
        num_frames,
        seed: int = 0,
        guidance: float = DEFAULT_GUIDANCE,
        steps: int = DEFAULT_STEPS,
        batch_size: int = 64,
    ) -> np.ndarray:
        """Texts -> de-normalised frames (B, T, E), T = max(num_frames).

        num_frames: one length for all, or one per text; rows past their length repeat the row's last
        frame. guidance: the classifier-free guidance scale (1 = conditional only). steps: DDIM steps.
        Sample i starts from the noise of (seed, i) whatever the batching; texts are run in chunks of
        batch_size (padded to a power-of-two row count, lengths to a multiple of 16: few compiles).
        """
        texts = list(texts)
        lengths = np.broadcast_to(np.asarray(num_frames, np.int64), (len(texts),)).copy()
        if len(texts) == 0:
            return np.zeros((0, 0, self.cfg.d_frame), np.float32)
        if lengths.min() < 1:
            raise ValueError(f"every sample needs at least one frame, got lengths {lengths.tolist()}")
        T = int(lengths.max())
        T_pad = -(-T // 16) * 16
        emb = self.embed(texts)  # (B, d_text)
        key = jax.random.key(seed)
        out = np.zeros((len(texts), T, self.cfg.d_frame), np.float32)
        for start in range(0, len(texts), batch_size):
            n = min(batch_size, len(texts) - start)
            rows = rows_bucket(n, batch_size)
            e = np.zeros((rows, self.cfg.d_text), np.float32)
            e[:n] = emb[start : start + n]
            mask = np.zeros((rows, T_pad), bool)
            mask[:n] = np.arange(T_pad)[None, :] < lengths[start : start + n, None]
            mask[n:, 0] = True  # filler rows: one frame, discarded
            ids = np.arange(start, start + rows, dtype=np.int32)
            x = np.asarray(ddim_sample(self.params, self.cfg, e, mask, key, guidance, steps, ids))[:n, :T]
            out[start : start + n] = np.asarray(self.normalizer.denormalize(x), np.float32)
        last = out[np.arange(len(texts)), lengths - 1]  # (B, E)
        past = np.arange(T)[None, :] >= lengths[:, None]  # (B, T)
        return np.where(past[..., None], last[:, None, :], out).astype(np.float32)

    def frames(
        self,
        prompts: Sequence[str],
        *,
        seconds=10.0,
        seed: int = 0,
        cfg_scale: float = DEFAULT_GUIDANCE,
        steps: int = DEFAULT_STEPS,
    ) -> list[np.ndarray]:
        """Prompts -> de-normalised frames [(T_i, E)], T_i = round(seconds * fps) (seconds: one value or one per
        prompt); the keywords of `generate.pipeline.TextToMotion.tokens`."""
        secs = np.broadcast_to(np.asarray(seconds, np.float64), (len(prompts),))
        lengths = np.maximum(np.round(secs * self.fps).astype(np.int64), 1)
        x = self.sample_frames(prompts, lengths, seed=seed, guidance=cfg_scale, steps=steps)
        return [x[i, :n] for i, n in enumerate(lengths)]

    def motion(
        self,
        prompts: Sequence[str],
        *,
        seconds=10.0,
        seed: int = 0,
        cfg_scale: float = DEFAULT_GUIDANCE,
        steps: int = DEFAULT_STEPS,
        fps: float | None = None,
        consistent: bool = True,
    ) -> list:
        """Prompts -> robot Motions (each with its prompt as text). consistent=True re-solves root + DoF
        against the sampled keypoints by the retargeting IK (`generate.pipeline.consistent_motion`, as
        `TextToMotion.motion`); False takes the sampled root + DoF (clipped to the joint limits) and
        recomputes the keypoints by FK. fps: the motion's frame rate (default the training data's)."""

        fps = self.fps if fps is None else fps
        out = []
        for prompt, f in zip(
            prompts, self.frames(prompts, seconds=seconds, seed=seed, cfg_scale=cfg_scale, steps=steps)
        ):
            if consistent and self.layout.keypoints:
                from jaxschur.generate.pipeline import consistent_motion

                out.append(consistent_motion(f, self.layout, fps, (prompt,)))
            else:
                out.append(frames_to_motion(f, self.layout, fps, (prompt,)))
        return out
