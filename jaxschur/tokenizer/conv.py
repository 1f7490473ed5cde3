"""The motion tokenizer: 1-D convolutional encoder / decoder over frames with an FSQ or VQ bottleneck.

Layout of T2M-GPT (Zhang et al. 2023, `models/encdec.py`): the encoder is conv(E -> W, 3), ReLU, then
per level a stride-2 conv (kernel 4, pad 1) and `depth` residual blocks, then conv(W -> code_dim, 3);
the decoder mirrors it with nearest-neighbour x2 upsampling followed by conv(W, 3). A residual block is
x + conv1x1(relu(conv3_dilated(relu(x)))), dilations growth^(depth-1) ... growth^0 (T2M-GPT's
`reverse_dilation`), so with width 512, depth 3, growth 3 and two levels this is T2M-GPT's VQ-VAE
(temporal downsampling x4: T frames -> S = T/4 tokens). T2M-GPT's velocity loss term is not included.

Bottleneck: cfg.quantizer "fsq" projects code_dim -> len(levels) (dense), FSQ-quantises (fsq.py) and
projects back (params "fsq_in", "fsq_out"); "vq" looks up a codebook of size codebook_size x code_dim
kept in a separate EMA state (vq.py), not in params. `qstate` is {} for FSQ.
Shapes: x (B, T, E) with T divisible by 2^down; z, zq (B, S, code_dim); indices (B, S) int32.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxschur.core import nn
from jaxschur.tokenizer import fsq as fsq_lib
from jaxschur.tokenizer import vq as vq_lib


@dataclasses.dataclass(frozen=True)
class TokenizerConfig:
    """Tokenizer sizes and bottleneck. code_dim None -> width. levels None -> fsq_levels_for(codebook_size)."""

    in_dim: int = 137  # E: 137 (full G1 frame) or 35
    width: int = 512  # W
    depth: int = 3  # residual blocks per level
    down: int = 2  # stride-2 levels (2 -> x4)
    dilation_growth: int = 3
    code_dim: int | None = None  # latent width at the bottleneck (C)
    quantizer: str = "fsq"  # "fsq" | "vq"
    levels: tuple[int, ...] | None = (8, 5, 5, 5)
    codebook_size: int = 1024  # vq codebook size (and fsq target when levels is None)
    fsq_bound: str = "tanh"  # "tanh" (reference) | "sigmoid" (paper)
    commitment: float = 0.02  # vq commitment weight (T2M-GPT)
    ema_decay: float = 0.99
    dead_threshold: float = 1.0  # EMA count below which a vq code is reset (T2M-GPT)
    dead_steps: int = 100  # ... or unused for this many training steps
    recon: str = "smooth_l1"  # "smooth_l1" (T2M-GPT, beta 1) | "l1"
    compute_dtype: str = "float32"  # encoder/decoder activations and matmuls: "float32" | "bfloat16"

    @property
    def latent(self) -> int:
        return self.width if self.code_dim is None else self.code_dim

    @property
    def fsq_levels(self) -> tuple[int, ...]:
        return tuple(self.levels) if self.levels is not None else fsq_lib.fsq_levels_for(self.codebook_size)

    @property
    def stride(self) -> int:
        """Frames per token, 2^down."""
        return 2**self.down


PRESETS: dict[str, TokenizerConfig] = {
    "mu": TokenizerConfig(width=32, depth=1, code_dim=16, levels=(8, 5, 5, 5), codebook_size=64),
    "small": TokenizerConfig(width=128, depth=2, code_dim=128),
    "2M": TokenizerConfig(width=160, depth=3, code_dim=160),  # 2.0M params: 3.9 MB in bf16 (assets/tokenizer)
    "t2m": TokenizerConfig(width=512, depth=3, code_dim=512, codebook_size=512),
}


def fsq_levels_for(codebook_size: int) -> tuple[int, ...]:
    """FSQ levels for the nearest listed size: 256 -> (8, 6, 5), 1024 -> (8, 5, 5, 5), ..."""
    return fsq_lib.fsq_levels_for(codebook_size)


def num_codes(cfg: TokenizerConfig) -> int:
    """Actual vocabulary size: prod(levels) for FSQ, codebook_size for VQ."""
    if cfg.quantizer == "fsq":
        return fsq_lib.codebook_size(cfg.fsq_levels)
    if cfg.quantizer == "vq":
        return cfg.codebook_size
    raise ValueError(f"quantizer must be 'fsq' or 'vq', got {cfg.quantizer!r}")


# ------------------------------------------------------------------------------- residual stack


def _dilations(cfg: TokenizerConfig) -> list[int]:
    return [cfg.dilation_growth**i for i in range(cfg.depth)][::-1]


def _init_resblocks(key, cfg: TokenizerConfig) -> list:
    keys = jax.random.split(key, 2 * cfg.depth)
    w = cfg.width
    return [
        {"conv1": nn.init_conv1d(keys[2 * i], w, w, 3), "conv2": nn.init_conv1d(keys[2 * i + 1], w, w, 1)}
        for i in range(cfg.depth)
    ]


def _resblocks(blocks: list, cfg: TokenizerConfig, x: jax.Array) -> jax.Array:
    """x (B, T, W) -> (B, T, W) through `depth` dilated residual blocks."""
    for p, d in zip(blocks, _dilations(cfg)):
        h = nn.conv1d(p["conv1"], jax.nn.relu(x), dilation=d)
        x = x + nn.conv1d(p["conv2"], jax.nn.relu(h))
    return x


# ------------------------------------------------------------------------------- encoder/decoder


def init_encoder(key, cfg: TokenizerConfig) -> dict:
    """Params {"conv_in", "levels": [{"down", "res"}...], "conv_out"}."""
    k_in, k_out, *k_lv = jax.random.split(key, 2 + 2 * cfg.down)
    return {
        "conv_in": nn.init_conv1d(k_in, cfg.in_dim, cfg.width, 3),
        "levels": [
            {"down": nn.init_conv1d(k_lv[2 * i], cfg.width, cfg.width, 4), "res": _init_resblocks(k_lv[2 * i + 1], cfg)}
            for i in range(cfg.down)
        ],
        "conv_out": nn.init_conv1d(k_out, cfg.width, cfg.latent, 3),
    }


def init_decoder(key, cfg: TokenizerConfig) -> dict:
    """Params {"conv_in", "levels": [{"res", "up"}...], "conv_mid", "conv_out"}."""
    k_in, k_mid, k_out, *k_lv = jax.random.split(key, 3 + 2 * cfg.down)
    return {
        "conv_in": nn.init_conv1d(k_in, cfg.latent, cfg.width, 3),
        "levels": [
            {"res": _init_resblocks(k_lv[2 * i], cfg), "up": nn.init_conv1d(k_lv[2 * i + 1], cfg.width, cfg.width, 3)}
            for i in range(cfg.down)
        ],
        "conv_mid": nn.init_conv1d(k_mid, cfg.width, cfg.width, 3),
        "conv_out": nn.init_conv1d(k_out, cfg.width, cfg.in_dim, 3),
    }


def encode(params: dict, cfg: TokenizerConfig, x: jax.Array) -> jax.Array:
    """x (B, T, E) -> z (B, T / 2^down, code_dim)."""
    assert x.ndim == 3 and x.shape[-1] == cfg.in_dim, (x.shape, cfg.in_dim)
    assert x.shape[1] % cfg.stride == 0, f"T={x.shape[1]} must be divisible by {cfg.stride}"
    p = params["encoder"]
    h = jax.nn.relu(nn.conv1d(p["conv_in"], x))  # (B, T, W)
    for lv in p["levels"]:
        h = nn.conv1d(lv["down"], h, stride=2)  # (B, T/2, W); SAME pads 1 each side, as T2M-GPT's pad=1
        h = _resblocks(lv["res"], cfg, h)
    return nn.conv1d(p["conv_out"], h)  # (B, S, C)


def decode(params: dict, cfg: TokenizerConfig, zq: jax.Array) -> jax.Array:
    """zq (B, S, code_dim) -> x (B, S * 2^down, E)."""
    assert zq.ndim == 3 and zq.shape[-1] == cfg.latent, (zq.shape, cfg.latent)
    p = params["decoder"]
    h = jax.nn.relu(nn.conv1d(p["conv_in"], zq))  # (B, S, W)
    for lv in p["levels"]:
        h = _resblocks(lv["res"], cfg, h)
        h = nn.conv1d(lv["up"], nn.upsample_nearest(h, 2))  # (B, 2S, W)
    h = jax.nn.relu(nn.conv1d(p["conv_mid"], h))
    return nn.conv1d(p["conv_out"], h)  # (B, T, E)


# ------------------------------------------------------------------------------------ tokenizer


def init_tokenizer(key, cfg: TokenizerConfig) -> tuple[dict, dict]:
    """(params, qstate). params {"encoder", "decoder"} (+ "fsq_in" (C, len(levels)), "fsq_out" for FSQ);
    qstate is the VQ EMA state of vq.init_vq_state, or {} for FSQ."""
    k_enc, k_dec, k_q1, k_q2 = jax.random.split(key, 4)
    del key
    params = {"encoder": init_encoder(k_enc, cfg), "decoder": init_decoder(k_dec, cfg)}
    if cfg.quantizer == "fsq":
        n = len(cfg.fsq_levels)
        params["fsq_in"] = nn.init_dense(k_q1, cfg.latent, n)
        params["fsq_out"] = nn.init_dense(k_q2, n, cfg.latent)
        return params, {}
    if cfg.quantizer == "vq":
        return params, vq_lib.init_vq_state(k_q1, cfg.codebook_size, cfg.latent)
    raise ValueError(f"quantizer must be 'fsq' or 'vq', got {cfg.quantizer!r}")


def _histogram_aux(indices: jax.Array, v: int) -> dict:
    counts = jnp.zeros((v,), jnp.float32).at[indices.reshape(-1)].add(1.0)
    probs = counts / jnp.sum(counts)
    return {
        "usage": jnp.mean((counts > 0).astype(jnp.float32)),
        "perplexity": jnp.exp(-jnp.sum(probs * jnp.log(probs + 1e-10))),
    }


def quantize(
    params: dict, qstate: dict, cfg: TokenizerConfig, z: jax.Array, key=None, train: bool = False
) -> tuple[jax.Array, jax.Array, dict, dict]:
    """z (B, S, C) -> (zq (B, S, C), indices (B, S) int32, aux, new_qstate).

    aux: "commit_loss" (0 for FSQ), "usage" (fraction of the vocabulary used in the batch),
    "perplexity", and for VQ "n_reset". VQ with train=True updates the EMA codebook (needs key).
    """
    assert z.ndim == 3 and z.shape[-1] == cfg.latent, (z.shape, cfg.latent)
    if cfg.quantizer == "fsq":
        levels = cfg.fsq_levels
        codes = fsq_lib.quantize(nn.dense(params["fsq_in"], z), levels, bound_kind=cfg.fsq_bound)  # (B, S, n)
        indices = fsq_lib.codes_to_indices(codes, levels)
        zq = nn.dense(params["fsq_out"], codes.astype(z.dtype))  # (B, S, C)
        aux = {"commit_loss": jnp.zeros((), jnp.float32), **_histogram_aux(indices, num_codes(cfg))}
        return zq, indices, aux, qstate
    return vq_lib.vq_quantize(
        qstate, z, key, train=train, decay=cfg.ema_decay, dead_threshold=cfg.dead_threshold, dead_steps=cfg.dead_steps
    )


def indices_to_codes(cfg: TokenizerConfig, indices: jax.Array) -> jax.Array:
    """FSQ only: indices (B, S) -> grid codes (B, S, len(levels))."""
    assert cfg.quantizer == "fsq", cfg.quantizer
    return fsq_lib.indices_to_codes(indices, cfg.fsq_levels)


def codes_to_indices(cfg: TokenizerConfig, codes: jax.Array) -> jax.Array:
    """FSQ only: grid codes (B, S, len(levels)) -> indices (B, S) int32."""
    assert cfg.quantizer == "fsq", cfg.quantizer
    return fsq_lib.codes_to_indices(codes, cfg.fsq_levels)


def indices_to_latent(params: dict, qstate: dict, cfg: TokenizerConfig, indices: jax.Array) -> jax.Array:
    """indices (B, S) -> zq (B, S, code_dim), the decoder input, for either quantizer."""
    if cfg.quantizer == "fsq":
        return nn.dense(params["fsq_out"], indices_to_codes(cfg, indices))
    return vq_lib.lookup(qstate, indices)


def tokens_to_motion(params: dict, qstate: dict, cfg: TokenizerConfig, indices: jax.Array) -> jax.Array:
    """indices (B, S) int -> motion (B, S * 2^down, E)."""
    assert indices.ndim == 2, indices.shape
    zq = indices_to_latent(params, qstate, cfg, indices).astype(compute_dtype(cfg))
    return decode(params, cfg, zq).astype(jnp.float32)


def motion_to_tokens(params: dict, qstate: dict, cfg: TokenizerConfig, x: jax.Array) -> jax.Array:
    """x (B, T, E) -> indices (B, T / 2^down) (inference: no EMA update)."""
    z = encode(params, cfg, x.astype(compute_dtype(cfg))).astype(jnp.float32)
    _, indices, _, _ = quantize(params, qstate, cfg, z)
    return indices


def compute_dtype(cfg: TokenizerConfig):
    if cfg.compute_dtype not in ("float32", "bfloat16"):
        raise ValueError(f"compute_dtype must be 'float32' or 'bfloat16', got {cfg.compute_dtype!r}")
    return jnp.dtype(cfg.compute_dtype)


def apply(
    params: dict, qstate: dict, cfg: TokenizerConfig, x: jax.Array, key=None, train: bool = False
) -> tuple[jax.Array, jax.Array, dict, dict]:
    """x (B, T, E) -> (recon (B, T, E) float32, indices (B, S), aux, new_qstate).

    The convolutions run in cfg.compute_dtype (parameters stay float32 and are cast per use); the
    bottleneck (projection, bounding, rounding, codebook distances) always runs in float32.
    """
    dt = compute_dtype(cfg)
    z = encode(params, cfg, x.astype(dt)).astype(jnp.float32)
    zq, indices, aux, qstate = quantize(params, qstate, cfg, z, key=key, train=train)
    return decode(params, cfg, zq.astype(dt)).astype(jnp.float32), indices, aux, qstate


def _smooth_l1(d: jax.Array, beta: float = 1.0) -> jax.Array:
    a = jnp.abs(d)
    return jnp.where(a < beta, 0.5 * a * a / beta, a - 0.5 * beta)


def tokenizer_loss(
    params: dict, qstate: dict, cfg: TokenizerConfig, x: jax.Array, key=None, train: bool = True
) -> tuple[jax.Array, tuple[dict, dict]]:
    """Training loss, jittable with cfg static: reconstruction (cfg.recon) + commitment * commit (VQ only).

    Returns (loss, (aux, new_qstate)); aux adds "recon" (the cfg.recon term), "recon_l1" (mean |x - recon|)
    and "loss". Use with jax.value_and_grad(..., has_aux=True); qstate gets no gradient.
    """
    recon, _, aux, qstate = apply(params, qstate, cfg, x, key=key, train=train)
    d = recon.astype(jnp.float32) - x.astype(jnp.float32)
    if cfg.recon == "smooth_l1":
        rec = jnp.mean(_smooth_l1(d))
    elif cfg.recon == "l1":
        rec = jnp.mean(jnp.abs(d))
    else:
        raise ValueError(f"recon must be 'smooth_l1' or 'l1', got {cfg.recon!r}")
    loss = rec + (cfg.commitment * aux["commit_loss"] if cfg.quantizer == "vq" else 0.0)
    aux = dict(aux, recon=rec, recon_l1=jnp.mean(jnp.abs(d)), loss=loss)
    return loss, (aux, qstate)
