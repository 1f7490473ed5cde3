"""VQ-VAE bottleneck with an EMA codebook and dead-code reset (the T2M-GPT baseline).

Nearest codebook vector by Euclidean distance (van den Oord et al. 2017), straight-through gradients,
commitment loss ||z - sg(e)||^2 (T2M-GPT weights it 0.02; the weight is applied by the caller). The
codebook is not trained by gradients but by exponential moving averages (Razavi et al. 2019, VQ-VAE-2,
as T2M-GPT's `QuantizeEMAReset`), with decay `ema_decay`:
    cluster_size <- decay * cluster_size + (1 - decay) * counts            (V,)
    embed_sum    <- decay * embed_sum    + (1 - decay) * onehot^T z        (V, C)
    n = sum(cluster_size);  smoothed = (cluster_size + eps) / (n + V * eps) * n   (Laplace smoothing)
    codebook     <- embed_sum / smoothed
Dead codes (EMA count < `dead_threshold`, T2M-GPT's `code_count >= 1` usage test, or unused for
`dead_steps` consecutive training steps) are re-initialised to random encoder outputs of the current
batch, as T2M-GPT does. Departures from T2M-GPT: Laplace smoothing of the counts (T2M-GPT divides by the
raw count, which it may do only because it resets every code below 1); a reset code also gets its EMA
statistics reset (cluster_size = 1, embed_sum = the new vector, steps-unused = 0) so the new vector is
what the next EMA step starts from; the step counter criterion is an addition. The codebook is
initialised from the first training batch (T2M-GPT's `init_codebook`), tracked by the `initialised` flag.

All of this is state, not params: `vq_state` = {"codebook": (V, C), "cluster_size": (V,),
"embed_sum": (V, C), "unused": (V,) int32, "initialised": () bool}, returned updated by `vq_quantize`
so the train step carries it. Shapes: z (B, S, C), indices (B, S).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def init_vq_state(key, codebook_size: int, code_dim: int) -> dict:
    """Fresh EMA state; the codebook starts N(0, 1) and is replaced by batch vectors at the first train step."""
    cb = jax.random.normal(key, (codebook_size, code_dim), jnp.float32)
    return {
        "codebook": cb,
        "cluster_size": jnp.ones((codebook_size,), jnp.float32),
        "embed_sum": jnp.array(cb, copy=True),
        "unused": jnp.zeros((codebook_size,), jnp.int32),
        "initialised": jnp.zeros((), jnp.bool_),
    }


def nearest(codebook: jax.Array, flat: jax.Array) -> jax.Array:
    """Index of the nearest codebook row (Euclidean) for each row of flat (N, C) -> (N,) int32."""
    d = (
        jnp.sum(flat * flat, axis=-1, keepdims=True)
        - 2.0 * jnp.einsum("nc,vc->nv", flat, codebook)
        + jnp.sum(codebook * codebook, axis=-1)[None, :]
    )  # (N, V)
    return jnp.argmin(d, axis=-1).astype(jnp.int32)


def _random_rows(key, flat: jax.Array, n: int) -> jax.Array:
    """n rows drawn (with replacement) from flat (N, C) -> (n, C)."""
    return flat[jax.random.randint(key, (n,), 0, flat.shape[0])]


def ema_update(
    state: dict,
    flat: jax.Array,
    idx: jax.Array,
    key,
    *,
    decay: float,
    eps: float = 1e-5,
    dead_threshold: float = 1.0,
    dead_steps: int = 100,
) -> tuple[dict, jax.Array]:
    """One EMA codebook step from encoder outputs flat (N, C) assigned to idx (N,).

    Returns (new state, reset mask (V,) bool of the codes re-initialised this step).
    """
    v = state["codebook"].shape[0]
    flat = jax.lax.stop_gradient(flat.astype(jnp.float32))
    onehot = jax.nn.one_hot(idx, v, dtype=jnp.float32)  # (N, V)
    counts = jnp.sum(onehot, axis=0)  # (V,)
    sums = jnp.einsum("nv,nc->vc", onehot, flat)  # (V, C)
    cluster_size = decay * state["cluster_size"] + (1.0 - decay) * counts
    embed_sum = decay * state["embed_sum"] + (1.0 - decay) * sums
    n = jnp.sum(cluster_size)
    smoothed = (cluster_size + eps) / (n + v * eps) * n
    codebook = embed_sum / smoothed[:, None]
    unused = jnp.where(counts > 0, 0, state["unused"] + 1).astype(jnp.int32)
    dead = (cluster_size < dead_threshold) | (unused >= dead_steps)  # (V,)
    fresh = _random_rows(key, flat, v)  # (V, C)
    m = dead[:, None]
    new = {
        "codebook": jnp.where(m, fresh, codebook),
        "cluster_size": jnp.where(dead, 1.0, cluster_size),
        "embed_sum": jnp.where(m, fresh, embed_sum),
        "unused": jnp.where(dead, 0, unused).astype(jnp.int32),
        "initialised": jnp.ones((), jnp.bool_),
    }
    return new, dead


def vq_quantize(
    state: dict,
    z: jax.Array,
    key=None,
    *,
    train: bool = False,
    decay: float = 0.99,
    dead_threshold: float = 1.0,
    dead_steps: int = 100,
) -> tuple[jax.Array, jax.Array, dict, dict]:
    """Quantise z (B, S, C) to its nearest codes.

    Returns (zq (B, S, C) with straight-through gradients, indices (B, S) int32,
    aux {"commit_loss": mean ||z - sg(zq)||^2, "usage": fraction of codes used in the batch,
    "perplexity": exp(entropy of the batch code histogram), "n_reset": codes reset this step},
    new state (unchanged unless train)). train=True needs key (codebook init and dead-code reset).
    """
    b, s, c = z.shape
    assert state["codebook"].shape[1] == c, (state["codebook"].shape, z.shape)
    v = state["codebook"].shape[0]
    flat = z.reshape(b * s, c).astype(jnp.float32)  # (B*S, C)
    codebook = state["codebook"]
    n_reset = jnp.zeros((), jnp.int32)
    if train:
        assert key is not None, "vq_quantize(train=True) needs a key"
        k_init, k_reset = jax.random.split(key)
        del key
        # T2M-GPT's init_codebook: the first training batch seeds every code.
        sg_flat = jax.lax.stop_gradient(flat)
        codebook = jnp.where(state["initialised"], codebook, _random_rows(k_init, sg_flat, v))
        state = dict(state, codebook=codebook, embed_sum=jnp.where(state["initialised"], state["embed_sum"], codebook))
    idx = nearest(jax.lax.stop_gradient(codebook), jax.lax.stop_gradient(flat))  # (B*S,)
    e = jnp.take(codebook, idx, axis=0).reshape(b, s, c)  # (B, S, C)
    e = jax.lax.stop_gradient(e)
    zf = z.astype(jnp.float32)
    commit = jnp.mean(jnp.square(zf - e))
    zq = (zf + jax.lax.stop_gradient(e - zf)).astype(z.dtype)
    counts = jnp.zeros((v,), jnp.float32).at[idx].add(1.0)
    probs = counts / jnp.sum(counts)
    perplexity = jnp.exp(-jnp.sum(probs * jnp.log(probs + 1e-10)))
    if train:
        state, dead = ema_update(
            state, flat, idx, k_reset, decay=decay, dead_threshold=dead_threshold, dead_steps=dead_steps
        )
        n_reset = jnp.sum(dead.astype(jnp.int32))
    aux = {
        "commit_loss": commit,
        "usage": jnp.mean((counts > 0).astype(jnp.float32)),
        "perplexity": perplexity,
        "n_reset": n_reset,
    }
    return zq, idx.reshape(b, s), aux, state


def lookup(state: dict, indices: jax.Array) -> jax.Array:
    """Codebook vectors for indices (B, S) -> (B, S, C)."""
    return jnp.take(state["codebook"], indices, axis=0)
