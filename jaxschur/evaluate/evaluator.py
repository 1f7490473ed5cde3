"""The text-motion evaluator: two transformer encoders into one latent, trained contrastively.

Follows TMR (Petrovich et al. 2023) as MotionStreamer (Xiao et al. 2025) uses it for its evaluator:
  * text encoder: the frozen MiniLM word states (jaxschur.text, 384-d) -> linear -> a learned [CLS]
    token prepended -> L pre-norm transformer blocks -> LayerNorm -> the [CLS] output -> linear to
    the latent. No position embedding: the MiniLM states already carry positions.
  * motion encoder: un-normalised 137-d frames, standardised with the evaluator's own normaliser,
    -> linear -> [CLS] + learned positions (max_len + 1) -> the same kind of blocks -> latent.
  * both embeddings are L2-normalised (B, latent); the loss is TMR's symmetric InfoNCE on
    cos / temperature (0.1), where a negative whose caption's sentence embedding is too close to the
    positive's ((cos + 1) / 2 > 0.8, TMR's `threshold_selfsim`) or that is the same clip is masked out.
    The metrics then use Euclidean distance between these unit vectors (monotone in cosine).
Departures from TMR: contrastive only (TMR also trains a VAE motion decoder and a KL term, which the
evaluator does not need); pre-norm blocks (core.nn layers) instead of PyTorch's post-norm
`nn.TransformerEncoderLayer`; no dropout. Blocks are stacked and applied with one `lax.scan`.

An `Evaluator` is a trained one loaded from its run directory (written by train.py; read here, so
loading needs nothing of training), with its config,
normaliser, frozen text encoder and the *dataset version* it was trained on: `dataset_fingerprint`
(sha256 over the sorted (clip id, split, captions, robot frame count) of every robot clip, and the
robot stream's rounded mean/std, which change when clips are re-retargeted). The store's manifest
has no version number, as jaxschur.text.cache notes; that cache's `dataset_text_key` covers captions
only, and the evaluator also depends on the motions. `check_dataset` refuses another version unless
forced.

Shapes: text states (B, S, 384), text mask (B, S) bool; motion (B, T, E) normalised, mask (B, T)
bool (True = a real frame); embeddings (B, latent) float32, unit norm.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json

import jax
import jax.numpy as jnp
import numpy as np

from jaxschur.core import nn
from jaxschur.core.ckpt import load_checkpoint
from jaxschur.core.config import from_dict
from jaxschur.core.run import open_run
from jaxschur.evaluate.data import as_frames, pad_windows
from jaxschur.robot.representation import FrameLayout, Normalizer, check_frame_format
from jaxschur.text.encoder import TextEncoderConfig, load_text_encoder
from jaxschur.tokenizer.layouts import as_layout

Params = dict

NORMALIZER_FILE = "normalizer.npz"


@dataclasses.dataclass(frozen=True)
class EvaluatorConfig:
    """Encoder sizes. text_dim: the frozen text encoder's width; motion_dim: frame features (137 full,
    35 naive); max_len: motion frames the encoder sees (longer motions are cut to their first max_len
    frames; 196 is HumanML3D's cap, 6.5 s at our 30 fps)."""

    latent: int = 256
    width: int = 256
    heads: int = 4
    mlp: int = 1024
    text_layers: int = 6
    motion_layers: int = 6
    text_dim: int = 384
    motion_dim: int = 137
    max_len: int = 196


# TMR / MotionStreamer: latent 256, 6 layers, 4 heads, FFN 1024, for both encoders.
VARIANTS = {
    "mu": EvaluatorConfig(latent=16, width=32, heads=2, mlp=64, text_layers=1, motion_layers=1, max_len=64),
    "small": EvaluatorConfig(latent=256, width=128, heads=4, mlp=512, text_layers=2, motion_layers=4),
    "base": EvaluatorConfig(),
}


# ------------------------------------------------------------------------------------- encoders


def _init_block(key, d: int, heads: int, mlp: int) -> Params:
    k_att, k_up, k_down = jax.random.split(key, 3)
    del key
    return {
        "ln1": nn.init_layernorm(None, d),
        "att": nn.init_attention(k_att, nn.AttentionConfig(d, heads, bias=True)),
        "ln2": nn.init_layernorm(None, d),
        "up": nn.init_dense(k_up, d, mlp),
        "down": nn.init_dense(k_down, mlp, d),
    }


def _block(p: Params, x: jax.Array, mask: jax.Array) -> jax.Array:
    """Pre-norm transformer block. x (B, S, D), mask (B, S) bool (valid keys)."""
    x = x + nn.attention(p["att"], nn.layernorm(p["ln1"], x), mask[:, None, :])  # (B, S, D), keys masked
    return x + nn.dense(p["down"], nn.gelu(nn.dense(p["up"], nn.layernorm(p["ln2"], x))))


def _init_tower(key, d_in: int, cfg: EvaluatorConfig, layers: int, positions: int) -> Params:
    k_in, k_cls, k_pos, k_layers, k_out = jax.random.split(key, 5)
    del key
    p = {
        "in": nn.init_dense(k_in, d_in, cfg.width),
        "cls": 0.02 * jax.random.normal(k_cls, (cfg.width,), jnp.float32),
        "layers": jax.vmap(lambda k: _init_block(k, cfg.width, cfg.heads, cfg.mlp))(jax.random.split(k_layers, layers)),
        "ln": nn.init_layernorm(None, cfg.width),
        "out": nn.init_dense(k_out, cfg.width, cfg.latent),
    }
    if positions:
        p["pos"] = nn.init_embedding(k_pos, positions, cfg.width)
    return p


def _tower(p: Params, x: jax.Array, mask: jax.Array) -> jax.Array:
    """x (B, S, d_in), mask (B, S) -> unit embeddings (B, latent) from the [CLS] slot."""
    b, s, _ = x.shape
    assert mask.shape == (b, s) and mask.dtype == jnp.bool_, (x.shape, mask.shape, mask.dtype)
    h = nn.dense(p["in"], x.astype(jnp.float32))  # (B, S, D)
    cls = jnp.broadcast_to(p["cls"][None, None, :], (b, 1, h.shape[-1]))  # (B, 1, D)
    h = jnp.concatenate([cls, h], axis=1)  # (B, S + 1, D)
    if "pos" in p:
        h = h + p["pos"]["table"][None, : s + 1]
    m = jnp.concatenate([jnp.ones((b, 1), jnp.bool_), mask], axis=1)  # (B, S + 1)
    h, _ = jax.lax.scan(lambda c, lp: (_block(lp, c, m), None), h, p["layers"])
    z = nn.dense(p["out"], nn.layernorm(p["ln"], h[:, 0]))  # (B, latent)
    return z / jnp.maximum(jnp.linalg.norm(z, axis=-1, keepdims=True), 1e-8)


def init_evaluator(key, cfg: EvaluatorConfig) -> Params:
    """{"text": tower, "motion": tower}; the motion tower has positions for [CLS] + max_len frames."""
    k_text, k_motion = jax.random.split(key)
    del key
    return {
        "text": _init_tower(k_text, cfg.text_dim, cfg, cfg.text_layers, 0),
        "motion": _init_tower(k_motion, cfg.motion_dim, cfg, cfg.motion_layers, cfg.max_len + 1),
    }


def encode_text(params: Params, states: jax.Array, mask: jax.Array) -> jax.Array:
    """Frozen text-encoder states (B, S, text_dim) and mask (B, S) -> (B, latent) unit vectors."""
    return _tower(params["text"], states, mask)


def encode_motion(params: Params, frames: jax.Array, mask: jax.Array) -> jax.Array:
    """Normalised frames (B, T, motion_dim), T <= max_len, and mask (B, T) -> (B, latent) unit vectors."""
    assert frames.shape[1] + 1 <= params["motion"]["pos"]["table"].shape[0], (frames.shape, "longer than max_len")
    return _tower(params["motion"], jnp.where(mask[..., None], frames, 0.0), mask)


def contrastive_loss(params: Params, batch: dict, temperature: float) -> tuple[jax.Array, dict]:
    """Symmetric InfoNCE (CLIP / TMR) over a batch of (text, motion) pairs.

    batch: text (B, S, text_dim), text_mask (B, S), motion (B, T, E), motion_mask (B, T),
    neg_mask (B, B) bool: True where motion j is *not* used as a negative for text i (i != j).
    Returns (loss, {"loss_t2m", "loss_m2t", "acc_t2m", "pos_sim"}), float32.
    """
    t = encode_text(params, batch["text"], batch["text_mask"])  # (B, latent)
    m = encode_motion(params, batch["motion"], batch["motion_mask"])  # (B, latent)
    b = t.shape[0]
    eye = jnp.eye(b, dtype=jnp.bool_)
    logits = jnp.einsum("il,jl->ij", t, m) / temperature  # (B, B) float32
    logits = jnp.where(batch["neg_mask"] & ~eye, -1e9, logits)
    diag = jnp.diagonal(logits)
    loss_t2m = jnp.mean(jax.nn.logsumexp(logits, axis=1) - diag)
    loss_m2t = jnp.mean(jax.nn.logsumexp(logits, axis=0) - diag)
    acc = jnp.mean((jnp.argmax(logits, axis=1) == jnp.arange(b)).astype(jnp.float32))
    aux = {"loss_t2m": loss_t2m, "loss_m2t": loss_m2t, "acc_t2m": acc, "pos_sim": jnp.mean(diag) * temperature}
    return 0.5 * (loss_t2m + loss_m2t), aux


@functools.cache
def jitted_encoders():
    """(jit(encode_text), jit(encode_motion)), built once per process."""
    return jax.jit(encode_text), jax.jit(encode_motion)


# ----------------------------------------------------------------------------- dataset version


class DatasetVersionError(ValueError):
    """The store differs from the one the evaluator was trained on."""


def _clip_items(store) -> list:
    return sorted(
        (r.id, r.split, list(r.captions), int(r.streams["robot"]["stop"]) - int(r.streams["robot"]["start"]))
        for r in store.clips(stream="robot")
    )


def _sha(obj) -> str:
    text = json.dumps(obj, ensure_ascii=False, separators=(",", ":"))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def _fingerprint(items: list, stats: dict) -> str:
    rounded = {k: np.round(np.asarray(stats[k], np.float64), 4).tolist() for k in ("mean", "std") if k in stats}
    return _sha({"clips": items, "robot_stats": rounded})


def _robot_stats(store) -> dict:
    return store.manifest["streams"].get("robot", {}).get("stats") or {}


def dataset_fingerprint(store) -> str:
    """sha256 of a DatasetStore's robot clips: sorted (id, split, captions, robot frames), plus the robot
    stream's mean/std rounded to 4 decimals (they move when the same clips are retargeted again)."""
    return _fingerprint(_clip_items(store), _robot_stats(store))


def dataset_record(store) -> dict:
    """What an evaluator records of its training store: the exact version (`dataset_fingerprint`), the
    clips alone ("clips": ids, splits, captions, frame counts) and the robot stream's train-split
    mean/std, so that a rebuild of the same store elsewhere can be recognised (`same_clips_within`)."""
    items, stats = _clip_items(store), _robot_stats(store)
    return {
        "fingerprint": _fingerprint(items, stats),
        "clips": _sha(items),
        "robot_stats": {k: [round(float(v), 6) for v in stats[k]] for k in ("mean", "std") if k in stats},
    }


# A rebuild of the same clips on another device retargets them again: the CPU and the GPU round
# differently, and roll-pitch-yaw features near +-180 degrees wrap either way (the 50 h store rebuilt
# on a CPU: means and stds of the GPU build's to a median 6e-5 of a std, a few keypoint angles by up
# to 4%). A store whose clips are the same and whose every feature's mean and std are within this
# share of the recorded std is the same dataset version.
STATS_TOLERANCE = 0.1


def same_clips_within(record: dict, found: dict, tolerance: float = STATS_TOLERANCE) -> str | None:
    """None when `found` (dataset_record of a store) has `record`'s clips and robot statistics within
    `tolerance` stds; else why not."""
    if "clips" not in record or "robot_stats" not in record:
        return "the evaluator records no clip list and statistics of its store (trained before they were kept)"
    if found["clips"] != record["clips"]:
        return "the clips differ (ids, splits, captions or lengths)"
    want, got = record["robot_stats"], found["robot_stats"]
    if set(want) != set(got) or any(len(want[k]) != len(got[k]) for k in want):
        return "the robot streams have other features"
    std = np.maximum(np.asarray(want["std"], np.float64), 1e-6)
    dmean = np.abs(np.asarray(got["mean"], np.float64) - np.asarray(want["mean"], np.float64)) / std
    dstd = np.abs(np.asarray(got["std"], np.float64) - np.asarray(want["std"], np.float64)) / std
    worst = float(max(dmean.max(initial=0.0), dstd.max(initial=0.0)))
    if worst > tolerance:
        i = int(np.argmax(np.maximum(dmean, dstd)))
        return f"the same clips, but robot feature {i}'s statistics differ by {worst:.3f} of its std (> {tolerance})"
    return None


# ------------------------------------------------------------------------------- the evaluator


@dataclasses.dataclass(frozen=True, eq=False)
class Evaluator:
    """A trained evaluator. `embed_texts` / `embed_frames` / `embed_motions` give (N, latent) float32.

    meta: the run's record (run.json): {"dataset": {"fingerprint", "text_key", "store", "preset",
    ...}, "text_encoder": {"name", "max_len", "fingerprint", "dtype"}, "layout", ...}.
    """

    cfg: EvaluatorConfig
    params: Params
    normalizer: Normalizer
    layout: FrameLayout
    text_encoder: object
    meta: dict
    step: int = 0
    path: str = ""
    batch: int = 64  # rows per encoder call (padded, so one compile per text length bucket)

    @classmethod
    def load(cls, run_or_ckpt, text_encoder=None, step: int | None = None) -> Evaluator:
        """From a run directory (its latest checkpoint, or `step`) or one of its step_XXXXXXXX folders.
        text_encoder: reuse a loaded one (must have the fingerprint the evaluator was trained with).
        Reads only what the evaluator is made of from run.json's training config: the model and the
        text encoder's config."""
        run_dir, ckpt, meta = open_run(run_or_ckpt, step, "an evaluator run")
        check_frame_format(meta, run_dir)
        model = from_dict(EvaluatorConfig, meta["train"]["model"])
        like = jax.eval_shape(lambda: init_evaluator(jax.random.key(0), model))
        params, info = load_checkpoint(str(ckpt), like=like)
        normalizer = Normalizer.load(run_dir / NORMALIZER_FILE)
        enc = (
            text_encoder
            if text_encoder is not None
            else load_text_encoder(from_dict(TextEncoderConfig, meta["train"].get("text", {})))
        )
        want = meta["text_encoder"]["fingerprint"]
        if enc.fingerprint != want:
            raise ValueError(
                f"{run_dir}: trained with text encoder {meta['text_encoder']['name']} fingerprint {want[:12]}, "
                f"the one loaded is {enc.fingerprint[:12]}; its word states would not be the ones it learned"
            )
        meta = {**meta, "dataset": {**meta["dataset"], **info["extra"].get("dataset", {})}}
        return cls(
            model,
            jax.device_put(params),
            normalizer,
            as_layout(meta["layout"]),
            enc,
            meta,
            int(info["step"]),
            str(ckpt),
        )

    # -- dataset version

    @property
    def dataset_version(self) -> str:
        return self.meta["dataset"]["fingerprint"]

    def check_dataset(self, store, force: bool = False) -> str | None:
        """Raise DatasetVersionError if `store` is another version than the training one (unless
        force, which returns the warning text instead). Returns None when the versions match."""
        found = dataset_record(store)
        if found["fingerprint"] == self.dataset_version:
            return None
        why = same_clips_within(self.meta["dataset"], found)
        if why is None:  # the same clips retargeted elsewhere: the same version within rounding
            return None
        trained_on = self.meta["dataset"].get("store", "?")
        msg = (
            f"{store.root} is dataset version {found['fingerprint'][:12]}, but this evaluator ({self.path}) was "
            f"trained on version {self.dataset_version[:12]} ({trained_on}): {why}. Its embeddings and normaliser "
            f"are fit to that data, so scores on another version are not comparable with published ones. Train an "
            f"evaluator on this store (`python -m jaxschur evaluate train --data {store.root} --out DIR`) or pass "
            f"--force to score anyway."
        )
        if not force:
            raise DatasetVersionError(msg)
        return "warning (--force): " + msg

    # -- embeddings

    def embed_texts(self, texts) -> np.ndarray:
        """Captions (N,) -> (N, latent). States go through the dtype the training cache stored
        (float16 by default), so a caption embeds exactly as it did in training."""
        texts = list(texts)
        out = np.zeros((len(texts), self.cfg.latent), np.float32)
        enc_text, _ = jitted_encoders()
        dtype = self.meta.get("text_encoder", {}).get("dtype", "float32")
        for i in range(0, len(texts), self.batch):
            chunk = texts[i : i + self.batch]
            states, mask = self.text_encoder.encode(chunk)  # (n, S, 384), (n, S)
            states = states.astype(dtype).astype(np.float32)
            n = len(chunk)
            st = np.zeros((self.batch,) + states.shape[1:], np.float32)
            mk = np.zeros((self.batch, states.shape[1]), bool)
            st[:n], mk[:n] = states, mask
            out[i : i + n] = np.asarray(enc_text(self.params, jnp.asarray(st), jnp.asarray(mk)))[:n]
        return out

    def embed_frames(self, clips) -> np.ndarray:
        """Un-normalised canonical frames [(T_i, E), ...] (first max_len used) -> (N, latent)."""

        clips = list(clips)
        out = np.zeros((len(clips), self.cfg.latent), np.float32)
        _, enc_motion = jitted_encoders()
        for i in range(0, len(clips), self.batch):
            chunk = clips[i : i + self.batch]
            x, mask = pad_windows(chunk, self.cfg.max_len, self.normalizer, rows=self.batch)  # (batch, L, E)
            out[i : i + len(chunk)] = np.asarray(enc_motion(self.params, jnp.asarray(x), jnp.asarray(mask)))[
                : len(chunk)
            ]
        return out

    def embed_motions(self, motions) -> np.ndarray:
        """Robot `Motion`s or frame arrays (T_i, E), mixed freely -> (N, latent)."""

        return self.embed_frames([as_frames(m, self.layout, self.cfg.max_len) for m in motions])
