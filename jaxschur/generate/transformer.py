"""The text-prefix motion-token generator: a LLaMA decoder over [text prefix | motion tokens].

Follows ScaMo (Lu et al. 2024, the closest public code of the SCHUR group) and LLaMA (Touvron et al.
2023): pre-norm blocks with RMSNorm (eps 1e-5, float32), rotary position embedding (half-split layout,
`core.nn.apply_rope`), SwiGLU MLP and no biases; the stacked layer params are applied with one
`lax.scan` (MaxText's `scan_layers`), so compile time does not grow with depth. The vocabulary is the
motion codebook plus two ids: END (= codebook_size) and PAD (= codebook_size + 1).

Sequence layout of one example (P = S + 1 prefix slots, then T motion slots):
    [ text_1 .. text_S (padded, text_mask) | START | m_0 .. m_{T-1} ]
  * text: frozen text-encoder word states (B, S, d_text) through one linear map to D (no bias).
  * START: one learned vector. It is the prefix's "null token": classifier-free guidance drops the
    text by masking every text slot, which leaves START alone as the unconditional prefix. Its output
    predicts m_0; the output at m_t predicts m_{t+1} (or END).
  * mask: causal OR (prefix x prefix), AND the key is valid (text_mask; START always; motion
    tokens of the row). So text and START attend to each other bidirectionally, motion causally.
  * RoPE positions count valid slots only (cumsum of the validity mask), so a row's output does not
    depend on how much text padding its batch carries, and padded context in the KV cache is skipped.

Departures from ScaMo / LLaMA, for speed and clarity:
  * Fused projections: "wqkv" (D, 3, H, K) and "w_in" (D, 2, F) (gate, up) are one matmul each.
  * FFN width F is LLaMA's rule: int(8/3 * D) rounded up to a multiple of 256 (`ffn_multiple_of`),
    so 512 -> 1536, 768 -> 2048, 1024 -> 2816, 1280 -> 3584, 1536 -> 4096.
  * Output projections (wo, w_out) are initialised with an extra 1/sqrt(2L) (GPT-2's residual scaling).
  * Untied input embedding and output head (LLaMA); logits and the loss are float32.

Named sizes are ScaMo's ladder (layers/heads/width); the labels are ScaMo's parameter counts, reached
at a codebook of 15360 codes (FSQ 2^14), since embedding and head grow with the codebook:
    "44M" 8/8/512 -> 43.2M, "111M" 12/12/768 -> 109M, "343M" 24/16/1024 -> 340M,
    "775M" 36/20/1280 -> 771M, "1B" 48/24/1536 -> 1.41B (the label undercounts these sizes);
at the default 1000 codes: 28.5M, 86.8M, 311M, 735M, 1.36B; "mu" (2/4/64, F 256) is 0.28M.
`count_params(init_generator(...))` gives the exact number for a given codebook.

Precision and kernels: params stay float32; matmuls run in `compute_dtype(cfg)` ("auto": bfloat16 on
GPU, float32 elsewhere); norms, softmax, logits and losses are float32. Training attention is
`jax.nn.dot_product_attention` with the boolean mask ("auto": cuDNN's fused kernel on GPU in bf16);
sampling uses its XLA path. cfg.remat "dots" (save matmul outputs only) was the fastest at 343M;
"dots_attn" also saves the cuDNN attention forward's outputs (its output and softmax statistics,
(B, S, H, K) + (B, H, S)), so the backward pass does not re-run the flash-attention forward.

Shapes: text_states (B, S, d_text), text_mask (B, S) bool, tokens (B, T) int32, lengths (B,) int32;
logits (B, T + 1, V) float32 (row j predicts motion token j, or END at j == length).
KV cache: {"k", "v": tuples of L arrays (B, S_cache, H, K), "valid": (B, S_cache) bool, "pos": (B,) int32
next RoPE position, "index": () int32 next slot}.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import jax
import jax.numpy as jnp

from jaxschur.core import nn
from jaxschur.generate import kernels

Params = dict


@dataclasses.dataclass(frozen=True)
class GeneratorConfig:
    """Decoder sizes and numerics. Set codebook_size to the tokenizer's real code count
    (`tokenizer.conv.num_codes`); V = codebook_size + 2."""

    codebook_size: int = 1000  # motion codes (FSQ (8, 5, 5, 5) = 1000)
    d_model: int = 512  # D
    n_layers: int = 8  # L
    n_heads: int = 8  # H; K = D / H
    d_ff: int | None = None  # F; None -> LLaMA's 8/3 D rounded up to ffn_multiple_of
    ffn_multiple_of: int = 256
    d_text: int = 384  # width of the text-encoder states (MiniLM-L6: 384)
    norm_eps: float = 1e-5
    rope_base: float = 10000.0
    compute_dtype: str = "auto"  # "auto" (bfloat16 on GPU, else float32) | "float32" | "bfloat16"
    attention_impl: str = "auto"  # training attention (`jax.nn.dot_product_attention`): "auto" | "xla" | "cudnn"
    remat: str = "none"  # rematerialise the layer body: "none" | "dots" (keep matmuls) | "dots_attn" | "full"
    scan_unroll: int = 1  # layers per iteration of the layer scan (n_layers: straight-line code, no loop)
    split_products: bool = False  # q / k / v and gate / up as one matmul each (weight slices) instead of one
    #                               fused matmul whose output is sliced: the backward then has no (B, S, 2F)
    #                               pad + add of the sliced activations' gradients
    head_pad: int = 128  # training head (`apply`): the vocabulary's columns padded with zeros to a
    #                               multiple of this for the matmul, logits sliced back (0: off). A row of V =
    #                               15362 bf16 columns is not 16-byte aligned, which sends cuBLAS to slow kernels
    logit_chunk_bytes: int = 1 << 30  # the training loss's head (`head_nll`) runs over chunks of slots
    #                               holding at most this many bytes of float32 logits (0: all at once)
    head_grad: str = "compute"  # the training head's backward: "compute" (the float32 logits' cotangent cast
    #                               to the compute dtype, both products bf16 x bf16 like every other layer's)
    #                               | "autodiff" (jax's transpose: float32 x bf16, run as float32 gemms)

    @property
    def vocab(self) -> int:
        return self.codebook_size + 2

    @property
    def end_id(self) -> int:
        return self.codebook_size

    @property
    def pad_id(self) -> int:
        return self.codebook_size + 1

    @property
    def head_dim(self) -> int:
        assert self.d_model % self.n_heads == 0, (self.d_model, self.n_heads)
        return self.d_model // self.n_heads

    @property
    def ffn_dim(self) -> int:
        if self.d_ff is not None:
            return self.d_ff
        m = self.ffn_multiple_of
        return m * math.ceil(int(8 * self.d_model / 3) / m)


PRESETS: dict[str, GeneratorConfig] = {
    "mu": GeneratorConfig(d_model=64, n_layers=2, n_heads=4),
    # the shipped size: 7.8M parameters at 15360 codes (two thirds of them the embedding and head), 16 MB in bf16
    "8M": GeneratorConfig(d_model=160, n_layers=8, n_heads=5),
    "44M": GeneratorConfig(d_model=512, n_layers=8, n_heads=8),
    "111M": GeneratorConfig(d_model=768, n_layers=12, n_heads=12),
    # the layer loop unrolled: faster to train than the scan at this size (gen_probe; docs/results.md)
    "343M": GeneratorConfig(d_model=1024, n_layers=24, n_heads=16, scan_unroll=24),
    "775M": GeneratorConfig(d_model=1280, n_layers=36, n_heads=20),
    "1B": GeneratorConfig(d_model=1536, n_layers=48, n_heads=24),
}


def compute_dtype(cfg: GeneratorConfig):
    """The matmul dtype: cfg.compute_dtype, with "auto" = bfloat16 on GPU and float32 elsewhere."""
    if cfg.compute_dtype == "auto":
        return jnp.bfloat16 if jax.default_backend() in ("gpu", "cuda", "rocm") else jnp.float32
    if cfg.compute_dtype not in ("float32", "bfloat16"):
        raise ValueError(f"compute_dtype must be 'auto', 'float32' or 'bfloat16', got {cfg.compute_dtype!r}")
    return jnp.dtype(cfg.compute_dtype)


def resolve_attention(cfg: GeneratorConfig) -> str:
    """The training attention: cfg.attention_impl, with "auto" = "cudnn" (fused flash attention, bias
    from the mask) on GPU in bfloat16 and "xla" otherwise (cuDNN the faster at 343M:
    experiments/bench/generator.py)."""
    if cfg.attention_impl == "auto":
        gpu = jax.default_backend() in ("gpu", "cuda", "rocm")
        return "cudnn" if gpu and compute_dtype(cfg) == jnp.bfloat16 else "xla"
    if cfg.attention_impl not in ("xla", "cudnn"):
        raise ValueError(f"attention_impl must be 'auto', 'xla' or 'cudnn', got {cfg.attention_impl!r}")
    return cfg.attention_impl


# ------------------------------------------------------------------------------------------ init


def init_generator(key, cfg: GeneratorConfig) -> Params:
    """Params (all float32):
    text_proj {"w": (d_text, D)}, start (D,), embed {"table": (V, D)}, final_norm {"scale": (D,)},
    head {"w": (D, V)}, layers {attn_norm {"scale": (L, D)}, wqkv (L, D, 3, H, K), wo (L, H, K, D),
    mlp_norm {"scale": (L, D)}, w_in (L, D, 2, F), w_out (L, F, D)}.
    """
    L, D, H, K, F, V = cfg.n_layers, cfg.d_model, cfg.n_heads, cfg.head_dim, cfg.ffn_dim, cfg.vocab
    k_text, k_start, k_embed, k_head, k_qkv, k_o, k_in, k_out = jax.random.split(key, 8)
    del key
    resid = (2 * L) ** -0.5
    normal = lambda k, shape, std: std * jax.random.normal(k, shape, jnp.float32)  # noqa: E731
    layers = {
        "attn_norm": {"scale": jnp.ones((L, D), jnp.float32)},
        "wqkv": normal(k_qkv, (L, D, 3, H, K), D**-0.5),
        "wo": normal(k_o, (L, H, K, D), (H * K) ** -0.5 * resid),
        "mlp_norm": {"scale": jnp.ones((L, D), jnp.float32)},
        "w_in": normal(k_in, (L, D, 2, F), D**-0.5),
        "w_out": normal(k_out, (L, F, D), F**-0.5 * resid),
    }
    return {
        "text_proj": nn.init_dense(k_text, cfg.d_text, D, bias=False),
        "start": normal(k_start, (D,), 0.02),
        "embed": nn.init_embedding(k_embed, V, D),
        "layers": layers,
        "final_norm": nn.init_rmsnorm(None, D),
        "head": nn.init_dense(k_head, D, V, bias=False),
    }


# ---------------------------------------------------------------------------------------- pieces


def _cast(tree, dt):
    """Matmul weights (ndim >= 2) to the compute dtype; vectors (norm scales, START) stay float32."""
    return jax.tree.map(lambda p: p.astype(dt) if p.ndim >= 2 else p, tree)


def _identity(tree):
    return tree


def _project_qkv(cfg: GeneratorConfig, lp: Params, x):
    """Pre-norm and the fused q/k/v projection. x (..., D) -> (..., 3, H, K)."""
    h = nn.rmsnorm(lp["attn_norm"], x, eps=cfg.norm_eps)
    return jnp.einsum("...d,dchk->...chk", h, lp["wqkv"])


def _qkv(cfg: GeneratorConfig, lp: Params, x, cos, sin):
    """Pre-norm, q/k/v projection and RoPE. x (B, S, D) -> q, k, v each (B, S, H, K)."""
    if cfg.split_products:
        h = nn.rmsnorm(lp["attn_norm"], x, eps=cfg.norm_eps)
        q, k, v = (jnp.einsum("bsd,dhk->bshk", h, lp["wqkv"][:, c]) for c in range(3))
    else:
        qkv = _project_qkv(cfg, lp, x)  # (B, S, 3, H, K)
        q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]
    return nn.apply_rope(q, cos, sin), nn.apply_rope(k, cos, sin), v


def _attend(impl: str, q, k, v, mask):
    """softmax(q k^T / sqrt(K)) v; q (B, Sq, H, K), k v (B, Sk, H, K), mask (B, 1, Sq, Sk) bool.
    jax.nn.dot_product_attention keeps logits and softmax in float32 for bfloat16 inputs; masked
    logits are a large negative number, so their weights underflow to exactly 0. impl: "xla" or
    "cudnn" (cfg.attention_impl, training only; sampling always uses "xla", which handles a single
    query row and any dtype)."""
    return jax.nn.dot_product_attention(q, k, v, mask=mask, implementation=impl)


def _finish(cfg: GeneratorConfig, lp: Params, x, attn):
    """Attention output projection + residual, then the SwiGLU MLP + residual. (B, S, D) -> (B, S, D)."""
    x = x + jnp.einsum("bshk,hkd->bsd", attn, lp["wo"])
    h = nn.rmsnorm(lp["mlp_norm"], x, eps=cfg.norm_eps)
    if cfg.split_products:
        gate, up = (jnp.einsum("bsd,df->bsf", h, lp["w_in"][:, c]) for c in range(2))
    else:
        gu = jnp.einsum("bsd,dcf->bscf", h, lp["w_in"])  # (B, S, 2, F)
        gate, up = gu[:, :, 0], gu[:, :, 1]
    return x + jnp.einsum("bsf,fd->bsd", nn.silu(gate) * up, lp["w_out"])


def _head(cfg: GeneratorConfig, params: Params, h):
    """Final RMSNorm and the output head, float32 logits. h (..., D) -> (..., V)."""
    return _logits(nn.rmsnorm(params["final_norm"], h, eps=cfg.norm_eps), params["head"]["w"])


def _logits(h, w):
    """h (..., D) @ w (D, V) -> float32 logits, accumulated in float32 (jax's own backward)."""
    return jnp.einsum("...d,dv->...v", h, w, preferred_element_type=jnp.float32)


@jax.custom_vjp
def head_logits(h, w):
    """`_logits`, whose backward casts the float32 cotangent to h's dtype before both products, so in
    bf16 training they run as bf16 gemms (jax's own transpose multiplies the float32 cotangent by the
    bf16 operand: float32 gemms). Equal to autodiff where h and w are float32."""
    return _logits(h, w)


def _head_logits_fwd(h, w):
    return head_logits(h, w), (h, w)


def _head_logits_bwd(res, g):
    h, w = res
    g = g.astype(h.dtype)
    dh = jnp.einsum("...v,dv->...d", g, w, preferred_element_type=jnp.float32).astype(h.dtype)
    dw = jnp.einsum("...d,...v->dv", h, g, preferred_element_type=jnp.float32).astype(w.dtype)
    return dh, dw


head_logits.defvjp(_head_logits_fwd, _head_logits_bwd)


def _train_head_weight(cfg: GeneratorConfig, params: Params):
    """The training head's (D, V') weight with cfg.head_pad's zero columns, and V."""
    if cfg.head_grad not in ("compute", "autodiff"):
        raise ValueError(f"head_grad must be 'compute' or 'autodiff', got {cfg.head_grad!r}")
    if cfg.head_pad < 0:
        raise ValueError(f"head_pad must be >= 0 (0: off), got {cfg.head_pad}")
    w = params["head"]["w"]
    v = w.shape[1]
    pad = -v % cfg.head_pad if cfg.head_pad else 0
    return (jnp.pad(w, ((0, 0), (0, pad))) if pad else w), v


def _train_logits(cfg: GeneratorConfig, h, w, v):
    """Normalised h (..., D) @ the padded head -> float32 logits (..., V), with cfg.head_grad."""
    logits = (head_logits if cfg.head_grad == "compute" else _logits)(h, w)
    return logits[..., :v] if w.shape[1] != v else logits


def _train_head(cfg: GeneratorConfig, params: Params, h):
    """`_head` for teacher-forced logits (training, evaluation), with cfg.head_pad and cfg.head_grad;
    the same values. h (B, T, D) -> (B, T, V) float32."""
    w, v = _train_head_weight(cfg, params)
    return _train_logits(cfg, nn.rmsnorm(params["final_norm"], h, eps=cfg.norm_eps), w, v)


def head_nll(cfg: GeneratorConfig, params: Params, h, targets):
    """The head's negative log-likelihood of targets and whether its argmax hits them, without the
    (B, T, V) logits: h (B, T, D) final hidden states, targets (B, T) int -> (nll (B, T) float32,
    correct (B, T) bool), the values `_train_head`'s logits give. The T slots run in chunks holding at
    most cfg.logit_chunk_bytes of logits, each recomputed in the backward, so a large codebook's head
    fits (64002 codes x 128 sequences x 319 slots: 10 GB of float32 logits, twice that with their
    cotangent). Every chunk keeps the whole batch, so a batch sharded over devices stays sharded; the
    head weight enters each chunk as float32, so its gradient sums over the chunks in float32."""
    w, v = _train_head_weight(cfg, params)
    h = nn.rmsnorm(params["final_norm"], h, eps=cfg.norm_eps)
    b, t, d = h.shape
    targets = targets.astype(jnp.int32)

    def part(w32, hc, tc):  # hc (B, t_c, D), tc (B, t_c)
        logits = _train_logits(cfg, hc, w32.astype(w.dtype), v)  # (B, t_c, V) float32
        picked = jnp.take_along_axis(logits, tc[..., None], axis=-1)[..., 0]
        return jax.nn.logsumexp(logits, axis=-1) - picked, jnp.argmax(logits, axis=-1) == tc

    chunks = min(t, -(-b * t * 4 * w.shape[1] // cfg.logit_chunk_bytes)) if cfg.logit_chunk_bytes else 1
    if chunks <= 1:
        return part(w, h, targets)
    tc = -(-t // chunks)
    extra = chunks * tc - t
    hp = jnp.pad(h, ((0, 0), (0, extra), (0, 0))).reshape(b, chunks, tc, d).swapaxes(0, 1)  # (chunks, B, t_c, D)
    tp = jnp.pad(targets, ((0, 0), (0, extra))).reshape(b, chunks, tc).swapaxes(0, 1)
    w32 = w.astype(jnp.float32)
    nll, correct = jax.lax.map(lambda a: jax.checkpoint(part)(w32, *a), (hp, tp))  # (chunks, B, t_c) each
    unchunk = lambda x: x.swapaxes(0, 1).reshape(b, chunks * tc)[:, :t]  # noqa: E731
    return unchunk(nll), unchunk(correct)


def _dots_and_fused_attention_saveable(prim, *args, **params) -> bool:
    """Remat policy: matmuls without batch dims (as "dots") and the fused attention forward's outputs.
    The cuDNN forward is a custom_vjp whose forward rule binds `dot_product_attention_fwd_wrapper`;
    saving its outputs (attention output, softmax statistics) keeps the backward from re-running it.
    Matched by name, since the primitive is private to jax; with XLA attention this equals "dots"."""
    if prim.name.startswith("dot_product_attention_fwd"):
        return True
    return jax.checkpoint_policies.dots_with_no_batch_dims_saveable(prim, *args, **params)


def _remat(cfg: GeneratorConfig, fn):
    if cfg.remat == "none":
        return fn
    if cfg.remat == "dots":
        return jax.checkpoint(fn, prevent_cse=False, policy=jax.checkpoint_policies.dots_with_no_batch_dims_saveable)
    if cfg.remat == "dots_attn":
        return jax.checkpoint(fn, prevent_cse=False, policy=_dots_and_fused_attention_saveable)
    if cfg.remat == "full":
        return jax.checkpoint(fn, prevent_cse=False)
    raise ValueError(f"remat must be 'none', 'dots', 'dots_attn' or 'full', got {cfg.remat!r}")


def embed_sequence(params: Params, cfg: GeneratorConfig, text_states, text_mask, tokens, token_valid):
    """Inputs of the layer stack. Returns (x (B, S + 1 + T, D) in the compute dtype, valid (B, S + 1 + T)).

    text_states (B, S, d_text), text_mask (B, S) bool, tokens (B, T) int, token_valid (B, T) bool.
    """
    b, s, dtext = text_states.shape
    t = tokens.shape[1]
    assert dtext == cfg.d_text, (text_states.shape, cfg.d_text)
    assert text_mask.shape == (b, s) and tokens.shape == (b, t) and token_valid.shape == (b, t), (
        text_mask.shape,
        tokens.shape,
        token_valid.shape,
    )
    dt = compute_dtype(cfg)
    text = nn.dense(params["text_proj"], text_states.astype(dt))  # (B, S, D)
    start = jnp.broadcast_to(params["start"].astype(dt)[None, None, :], (b, 1, cfg.d_model))  # (B, 1, D)
    motion = nn.embedding(params["embed"], tokens).astype(dt)  # (B, T, D)
    x = jnp.concatenate([text, start, motion], axis=1)  # (B, S + 1 + T, D)
    valid = jnp.concatenate(
        [text_mask.astype(jnp.bool_), jnp.ones((b, 1), jnp.bool_), token_valid.astype(jnp.bool_)], axis=1
    )  # (B, S + 1 + T)
    return x, valid


def rope_positions(valid) -> jax.Array:
    """RoPE position of each slot = number of valid slots before it. valid (B, S) -> (B, S) int32."""
    return jnp.maximum(jnp.cumsum(valid.astype(jnp.int32), axis=1) - 1, 0)


def prefix_mask(valid, prefix_len: int) -> jax.Array:
    """causal OR (prefix x prefix), AND key valid. valid (B, S) -> (B, 1, S, S) bool (True = attend)."""
    s = valid.shape[1]
    i = jnp.arange(s)
    causal = i[:, None] >= i[None, :]  # (S, S)
    prefix = (i[:, None] < prefix_len) & (i[None, :] < prefix_len)  # (S, S)
    return ((causal | prefix)[None] & valid[:, None, :])[:, None]  # (B, 1, S, S)


def forward(
    params: Params,
    cfg: GeneratorConfig,
    x,
    valid,
    prefix_len: int,
    *,
    gather: Callable | None = None,
    return_kv: bool = False,
    attention_impl: str | None = None,
):
    """The layer stack over a whole sequence. x (B, S, D), valid (B, S) bool.

    prefix_len: the first prefix_len slots attend bidirectionally among themselves.
    gather: applied to each layer's params inside the scan (FSDP: a sharding constraint to
    replicated, which all-gathers the layer just before use). attention_impl: default
    `resolve_attention(cfg)`. params["layers"]: stacked (L, ...) arrays, run as a `lax.scan` (cfg.scan_unroll
    layers an iteration), or a tuple of L per-layer dicts, run as straight-line code (the sampler's prefill:
    the unrolled scan would slice every layer out of the stack; not rematerialised, so meant for inference).
    Returns (h (B, S, D) before the final norm,
    (k, v) each (L, B, S, H, K), or tuples of L (B, S, H, K) for per-layer dicts, if return_kv else None).
    """
    gather = gather or _identity
    dt = compute_dtype(cfg)
    cos, sin = nn.rope_tables(rope_positions(valid), cfg.head_dim, base=cfg.rope_base)  # (B, S, K/2)
    mask = prefix_mask(valid, prefix_len)
    impl = attention_impl or resolve_attention(cfg)

    def body(h, lp):
        lp = gather(lp)
        q, k, v = _qkv(cfg, lp, h, cos, sin)
        h = _finish(cfg, lp, h, _attend(impl, q, k, v, mask))
        return h, ((k, v) if return_kv else None)

    layers = params["layers"]
    if isinstance(layers, (list, tuple)):  # per-layer dicts: straight-line code that reads each layer as it is
        h, kvs = x.astype(dt), []  # no remat: this layout is the sampler's (nothing is differentiated)
        for lp in layers:
            h, kv = body(h, _cast(lp, dt))
            kvs.append(kv)
        return h, (tuple(k for k, _ in kvs), tuple(v for _, v in kvs)) if return_kv else None
    h, kv = jax.lax.scan(_remat(cfg, body), x.astype(dt), _cast(layers, dt), unroll=cfg.scan_unroll)
    return h, kv


def _pad_slots(cfg: GeneratorConfig, n: int) -> int:
    """Masked PAD slots appended to a training sequence of n positions: cuDNN's fused attention with a
    mask takes even lengths only (1 for an odd n there, else 0)."""
    return n % 2 if resolve_attention(cfg) == "cudnn" else 0


def _teacher_forced(params, cfg, text_states, text_mask, tokens, lengths, gather):
    """The layer stack's output at START and the T motion slots (B, T + 1, D), and the top-level
    parameters in the compute dtype."""
    b, s, _ = text_states.shape
    t = tokens.shape[1]
    gather = gather or _identity
    if lengths is None:
        lengths = jnp.full((b,), t, jnp.int32)
    assert lengths.shape == (b,), lengths.shape
    top = gather({k: v for k, v in params.items() if k != "layers"})
    extra = _pad_slots(cfg, s + 1 + t)
    if extra:
        tokens = jnp.pad(tokens, ((0, 0), (0, extra)), constant_values=cfg.pad_id)
    token_valid = jnp.arange(t + extra)[None, :] < lengths[:, None]  # (B, T)
    x, valid = embed_sequence(top, cfg, text_states, text_mask, tokens, token_valid)
    h, _ = forward(params, cfg, x, valid, s + 1, gather=gather)
    return h[:, s : s + t + 1], _cast(top, compute_dtype(cfg))


def apply(
    params: Params,
    cfg: GeneratorConfig,
    text_states,
    text_mask,
    tokens,
    lengths=None,
    *,
    gather: Callable | None = None,
) -> jax.Array:
    """Teacher-forced logits. text_states (B, S, d_text), text_mask (B, S) bool, tokens (B, T) int,
    lengths (B,) (default T: all tokens valid). Returns logits (B, T + 1, V) float32 at START and the
    T motion slots: row j predicts motion token j (END at j == length)."""
    h, top = _teacher_forced(params, cfg, text_states, text_mask, tokens, lengths, gather)
    return _train_head(cfg, top, h)  # (B, T + 1, V)


def apply_nll(
    params: Params,
    cfg: GeneratorConfig,
    text_states,
    text_mask,
    tokens,
    targets,
    lengths=None,
    *,
    gather: Callable | None = None,
) -> tuple[jax.Array, jax.Array]:
    """`apply`'s logits scored against targets (B, T + 1) without holding them all (`head_nll`):
    (nll (B, T + 1) float32, correct (B, T + 1) bool). The training loss's path."""
    h, top = _teacher_forced(params, cfg, text_states, text_mask, tokens, lengths, gather)
    return head_nll(cfg, top, h, targets)


# -------------------------------------------------------------------------------------- KV cache


def split_layers(params: Params) -> Params:
    """params with "layers" as a tuple of L per-layer dicts, for `decode_step`. Do it once, outside
    the sampling loop: slicing the stacked arrays inside the loop body would copy every weight for
    every token."""
    layers = params["layers"]
    if isinstance(layers, (list, tuple)):
        return params
    n = jax.tree.leaves(layers)[0].shape[0]
    return dict(params, layers=tuple(jax.tree.map(lambda a, i=i: a[i], layers) for i in range(n)))


def prepare_decode(
    params: Params, cfg: GeneratorConfig, matvec: str = "xla", mlp: str = "xla", attention_out: str = "xla"
) -> Params:
    """`split_layers` and the matmul weights cast to the compute dtype: call once before a decoding
    loop so that each step reads the weights as they are, with no per-token slice or cast. matvec
    "pallas" (see `decode_step`): each layer's matrices as the transposed (N, D) weights
    `kernels.matvec` reads ("wqkv_t", "wo_t", "w_in_t", "w_out_t"), in place of the originals; with
    mlp "pallas" too, w_out stays (F, D), the layout `kernels.decode_mlp` reads; with attention_out
    "pallas" as well, wo is kept as (H*K, D) ("wo") for the attention kernel's output projection."""
    params = _cast(split_layers(params), compute_dtype(cfg))
    fusion = decode_fusion(matvec, mlp, attention_out)
    if fusion:
        params = dict(params, layers=tuple(_transposed(lp, fusion) for lp in params["layers"]))
    return params


def decode_fusion(matvec: str = "xla", mlp: str = "xla", attention_out: str = "xla") -> int:
    """How many kernels fuse a layer's decode step: 0 (XLA's products), 5 (`kernels.matvec` x 4 and
    the attention), 4 (the MLP as one `kernels.decode_mlp`), 3 (also the output projection inside the
    attention kernel). Each level needs the ones before it."""
    if kernels.resolve(matvec, "matvec") != "pallas":
        return 0
    if kernels.resolve(mlp, "mlp") != "pallas":
        return 5
    return 3 if kernels.resolve(attention_out, "attention_out") == "pallas" else 4


def _layout_fusion(lp: Params) -> int:
    """The fusion level a layer's weights were prepared for (`prepare_decode`): 0 for the originals."""
    if "wqkv_t" not in lp:
        return 0
    return 5 if "w_out_t" in lp else 3 if "wo" in lp else 4


def _check_layout(lp: Params, fusion: int) -> None:
    have = _layout_fusion(lp)
    if have and have != fusion:
        raise ValueError(
            f"decode params were prepared for {have} kernels a layer, but this step runs {fusion}: "
            "call prepare_decode with the same matvec / mlp / attention_out as decode_step"
        )


def _transposed(lp: Params, fusion: int = 5) -> Params:
    if "wqkv_t" in lp:  # prepared already (decode_step checked it was for this fusion level)
        return lp
    d = lp["wqkv"].shape[0]
    rest = {k: v for k, v in lp.items() if k not in ("wqkv", "wo", "w_in", "w_out")}
    out = {"w_out_t": lp["w_out"].T} if fusion == 5 else {"w_out": lp["w_out"]}
    out.update({"wo": lp["wo"].reshape(-1, d)} if fusion == 3 else {"wo_t": lp["wo"].reshape(-1, d).T})
    return dict(rest, wqkv_t=lp["wqkv"].reshape(d, -1).T, w_in_t=lp["w_in"].reshape(d, -1).T, **out)


def _decode_layer_fused(
    cfg: GeneratorConfig, lp: Params, h, cos, sin, ck, cv, valid, idx, attention: str, fusion: int = 5
):
    """One layer for one token in `fusion` kernels (`decode_fusion`): 5, `kernels.matvec` (norms,
    SwiGLU and residuals fused into the four products) and `kernels.decode_attention`; 4, the MLP's
    two products as one `kernels.decode_mlp`; 3, also the output projection inside the attention
    kernel. Below 5 the fused kernels add into float32 accumulators, so the residual stream leaves
    the layer in float32. h (B, 1, D) -> (B, 1, D), updated caches."""
    lp = _transposed(lp, fusion)
    b, eps = h.shape[0], cfg.norm_eps
    x = h[:, 0]
    rope = (cos[:, 0], sin[:, 0])
    if fusion == 3:  # the qkv kernel also writes the two accumulators: x for the attention, zeros for the MLP
        qkv, acc, acc2 = kernels.matvec(
            "pallas", x, lp["wqkv_t"], norm=lp["attn_norm"]["scale"], eps=eps, side=("x", "zeros")
        )
        qkv = qkv.reshape(b, 3, cfg.n_heads, cfg.head_dim)
        x, ck, cv = kernels.decode_attention(attention, qkv, ck, cv, valid, idx, rope=rope, wo=lp["wo"], acc=acc)
        x = kernels.decode_mlp(
            "pallas", x, lp["w_in_t"], lp["w_out"], lp["mlp_norm"]["scale"], eps=eps, acc=acc2, add_input=True
        )
        return x[:, None], ck, cv
    qkv = kernels.matvec("pallas", x, lp["wqkv_t"], norm=lp["attn_norm"]["scale"], eps=eps)
    qkv = qkv.reshape(b, 3, cfg.n_heads, cfg.head_dim)
    attn, ck, cv = kernels.decode_attention(attention, qkv, ck, cv, valid, idx, rope=rope)
    if fusion == 4:  # the attention block's output twice: the MLP reads one and adds into the other
        x, acc = kernels.matvec("pallas", attn.reshape(b, -1), lp["wo_t"], residual=x, out_dtype=jnp.float32, copies=2)
        x = kernels.decode_mlp("pallas", x, lp["w_in_t"], lp["w_out"], lp["mlp_norm"]["scale"], eps=eps, acc=acc)
        return x[:, None], ck, cv
    x = kernels.matvec("pallas", attn.reshape(b, -1), lp["wo_t"], residual=x)
    gu = kernels.matvec("pallas", x, lp["w_in_t"], norm=lp["mlp_norm"]["scale"], eps=eps)  # (B, 2F) gate | up
    x = kernels.matvec("pallas", gu, lp["w_out_t"], swiglu=True, residual=x)
    return x[:, None], ck, cv


def prefill(
    params: Params,
    cfg: GeneratorConfig,
    text_states,
    text_mask,
    context,
    context_valid,
    cache_len: int,
    head: Params | None = None,
) -> tuple[jax.Array, dict]:
    """Run the prefix [text | START | context] once and build the KV cache.

    context (B, C) int motion tokens already generated (C may be 0), context_valid (B, C) bool (any
    padding is skipped by the mask and the positions). cache_len >= S + 1 + C slots. head: params
    whose "final_norm" and "head" are cast to the compute dtype already (`prepare_decode`'s), so the
    call does not cast the float32 head again (None: cast params' own).
    Returns (logits (B, V) float32 predicting the next token after each row's last valid slot, cache).
    """
    b, s, _ = text_states.shape
    x, valid = embed_sequence(params, cfg, text_states, text_mask, context, context_valid)
    p = x.shape[1]
    assert cache_len >= p, (cache_len, p)
    h, (k, v) = forward(params, cfg, x, valid, s + 1, return_kv=True, attention_impl="xla")  # k[i], v[i] (B, P, H, K)
    last = p - 1 - jnp.argmax(valid[:, ::-1], axis=1)  # (B,) last valid slot
    h_last = jnp.take_along_axis(h, last[:, None, None], axis=1)[:, 0]  # (B, D)
    top = (
        _cast({"final_norm": params["final_norm"], "head": params["head"]}, compute_dtype(cfg))
        if head is None
        else head
    )
    logits = _head(cfg, top, h_last)  # (B, V)
    pad4 = ((0, 0), (0, cache_len - p), (0, 0), (0, 0))
    cache = {
        "k": tuple(jnp.pad(k[i], pad4) for i in range(cfg.n_layers)),
        "v": tuple(jnp.pad(v[i], pad4) for i in range(cfg.n_layers)),
        "valid": jnp.pad(valid, ((0, 0), (0, cache_len - p))),
        "pos": jnp.sum(valid, axis=1, dtype=jnp.int32),
        "index": jnp.asarray(p, jnp.int32),
    }
    return logits, cache


def _top(params: Params) -> Params:
    return {k: v for k, v in params.items() if k != "layers"}


def _stacked(layers):
    """Stacked (L, ...) layer params from either layout."""
    if isinstance(layers, (list, tuple)):
        return jax.tree.map(lambda *a: jnp.stack(a), *layers)
    return layers


def decode_step(
    params: Params,
    cfg: GeneratorConfig,
    cache: dict,
    tokens,
    attention: str = "xla",
    matvec: str = "xla",
    mlp: str = "xla",
    attention_out: str = "xla",
) -> tuple[jax.Array, dict]:
    """Append one motion token per row at slot cache["index"]. tokens (B,) int.
    Returns (logits (B, V) float32 for the following token, updated cache).

    The L layers are unrolled (per-layer caches, updated in place), which inside a while_loop lets
    XLA schedule one token's whole stack without a nested loop; pass params through `prepare_decode`
    once beforehand (else every call slices and casts all weights). attention: the cache write and
    attention of each layer, `kernels.decode_attention` ("xla", "pallas": one fused kernel per layer
    and token, which needs a power-of-two cache length, or "auto"). matvec "pallas": each layer's
    products as `kernels.matvec` with the norms, SwiGLU and residual adds fused in (pass params
    through `prepare_decode(..., matvec="pallas")`, which stores the transposed weights it reads);
    with mlp "pallas" as well, each layer's MLP is one `kernels.decode_mlp` kernel, and with
    attention_out "pallas" too the attention kernel applies the output projection (`decode_fusion`;
    prepare_decode with the same three).
    """
    fusion = decode_fusion(matvec, mlp, attention_out)
    params = split_layers(params)
    b = tokens.shape[0]
    dt = compute_dtype(cfg)
    idx, pos = cache["index"], cache["pos"]
    zero = jnp.zeros((), jnp.int32)
    h = nn.embedding(params["embed"], tokens).astype(dt)[:, None, :]  # (B, 1, D)
    valid = jax.lax.dynamic_update_slice(cache["valid"], jnp.ones((b, 1), jnp.bool_), (zero, idx))  # (B, S_cache)
    cos, sin = nn.rope_tables(pos[:, None], cfg.head_dim, base=cfg.rope_base)  # (B, 1, K/2)
    _check_layout(params["layers"][0], fusion)
    ks, vs = [], []
    for lp, ck, cv in zip(params["layers"], cache["k"], cache["v"], strict=True):
        lp = _cast(lp, dt)
        if fusion:
            h, ck, cv = _decode_layer_fused(cfg, lp, h, cos, sin, ck, cv, valid, idx, attention, fusion)
        else:
            qkv = _project_qkv(cfg, lp, h[:, 0])  # (B, 3, H, K), RoPE inside the attention
            attn, ck, cv = kernels.decode_attention(attention, qkv, ck, cv, valid, idx, rope=(cos[:, 0], sin[:, 0]))
            h = _finish(cfg, lp, h, attn[:, None])
        ks.append(ck)
        vs.append(cv)
    top = _cast(_top(params), dt)
    logits = _head(cfg, top, h[:, 0].astype(dt))  # (B, V)
    return logits, {"k": tuple(ks), "v": tuple(vs), "valid": valid, "pos": pos + 1, "index": idx + 1}


# ------------------------------------------------------------------------------------------ FLOPs


def matmul_params(cfg: GeneratorConfig) -> dict[str, int]:
    """Matmul weights applied per slot: {"layers": all L blocks, "text_proj", "head"}."""
    d, hk, f = cfg.d_model, cfg.n_heads * cfg.head_dim, cfg.ffn_dim
    return {
        "layers": cfg.n_layers * (d * 3 * hk + hk * d + d * 2 * f + f * d),
        "text_proj": cfg.d_text * d,
        "head": d * cfg.vocab,
    }


def train_flops(cfg: GeneratorConfig, batch: int, text_len: int, motion_len: int) -> float:
    """Exact matmul FLOPs of one training step (forward + backward) on (B, S + 1 + T) sequences.

    forward per sequence, with T_all = S + 1 + T slots (all computed, padding included):
      2 * N_layers * T_all + 2 * N_text_proj * S + 2 * N_head * (T + 1)       (weight matmuls)
      + L * 4 * T_all^2 * H * K                                              (q k^T and a v, full T_all^2)
    training = 3 x forward (backward = 2 x forward), i.e. the usual 6 N tokens + 12 L D T_all per slot.
    """
    n = matmul_params(cfg)
    t_all = text_len + 1 + motion_len
    fwd = (
        2 * n["layers"] * t_all
        + 2 * n["text_proj"] * text_len
        + 2 * n["head"] * (motion_len + 1)
        + cfg.n_layers * 4 * t_all**2 * cfg.n_heads * cfg.head_dim
    )
    return 3.0 * fwd * batch
