"""Sampling motion tokens from the generator: KV cache, temperature / top-k / top-p, classifier-free
guidance, per-row stopping, and long-horizon "A, then B, then C" prompts.

One jitted function per (model config, sampling config): the prefix [text | START | context] is run
once (`transformer.prefill`), then a `lax.while_loop` appends one token per row per iteration
(`transformer.decode_step`) until every row has emitted END or max_len tokens are out, so latency is
not bound by Python dispatch. Row b's next token at step t uses the key fold_in(key, t) (categorical
over the batch), so results depend on the key, not on how many rows finished early.

Loop shape (`SampleConfig.tokens_per_iter` k, `early_exit`; outputs are identical for every setting):
on GPU each while_loop iteration ends with its stop test copied to the host, which waits for the
device, so the next iteration's kernels are launched only after the previous ones ran. k > 1 unrolls
k decode steps per iteration (the stop test every k tokens; steps past max_len in the last iteration
are computed and thrown away, steps after every row ended emit PAD). early_exit=False runs a fixed
ceil(max_len / k) iterations with no stop test at all (a loop of known trip count, which XLA runs
without the per-iteration host copy), at the cost of decoding to max_len even when every row ended.

Classifier-free guidance (Ho & Salimans 2022, as T2M-GPT / ScaMo apply it to logits): the batch is
doubled, the second half with every text slot masked (only START remains, the "null prefix" the
model was trained on 10% of the time), and logits = uncond + scale * (cond - uncond); both halves are
fed the same sampled token. Scale 1 skips the unconditional half unless `guided=True` is forced.

Filtering order follows Hugging Face `generate`: temperature, then top-k, then top-p (nucleus,
Holtzman et al. 2020: keep the smallest set of most likely tokens whose mass reaches top_p). PAD is
never sampled, and END not before min_len tokens. temperature 0 is greedy (argmax).

Long horizon: `generate_long` samples part i conditioned on its own text and on the last `window`
tokens generated so far as motion context (in the KV cache after START), and concatenates the parts'
tokens into one sequence per row. Keep window + max_len within the training sequence length, where
the RoPE positions have been seen.

Outputs: tokens (B, max_len) int32, PAD after each row's end (END itself is not included), and
lengths (B,) int32 = number of motion tokens before END (max_len if END never came).
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import re
import weakref
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxschur.core.compile_cache import persistent
from jaxschur.generate import kernels, transformer
from jaxschur.generate.transformer import GeneratorConfig, decode_step, prefill, prepare_decode


@dataclasses.dataclass(frozen=True)
class SampleConfig:
    """Sampling settings; static under jit (a new value compiles a new sampler), except cfg_scale
    (traced: guidance sweeps reuse one compiled sampler) and window (used outside the jit)."""

    max_len: int = 50  # motion-token cap per prompt (or per part); 50 tokens = 200 frames at x4
    min_len: int = 1  # END is masked before this many tokens
    temperature: float = 1.0  # 0 -> greedy
    top_k: int = 0  # 0 -> off
    top_p: float = 1.0  # 1 -> off
    cfg_scale: float = 1.0  # classifier-free guidance; 1 -> conditional only
    window: int = 32  # long horizon: context = the last `window` tokens so far (0: parts independent)
    tokens_per_iter: int = 1  # decode steps unrolled per while_loop iteration (stop test every k tokens)
    early_exit: bool = True  # False: fixed trip count, no stop test (decodes max_len tokens every time)
    min_rows: int = 0  # unguided batches smaller than this run padded to it (0: 1 where the decode
    # runs the fused matvec kernels, else 2 on GPU and 1 elsewhere: with XLA's
    # kernels a GPU decodes 2 rows faster than 1)
    attention: str = "auto"  # decode attention (kernels.decode_attention): "xla" | "pallas" (one fused
    # kernel per layer and token; interpreted, so slow, off GPU) | "auto" (pallas
    # on a GPU where kernels.kernel_works checks it once per process, else xla)
    matvec: str = "auto"  # decode products (kernels.matvec): "xla" | "pallas" (norms, SwiGLU and
    # residuals fused into each layer's four matrix-vector kernels; faster than
    # XLA's for one row, slower for two) | "auto" (pallas for a one-row
    # decode on a GPU where kernels.kernel_works checks it, else xla)
    mlp: str = "auto"  # with the fused products: each layer's MLP as two kernels ("xla") or one
    # ("pallas": kernels.decode_mlp, the hidden units split over programs that
    # add their shares of the output by atomics) | "auto" (pallas where
    # kernels.kernel_works checks it)
    attention_out: str = "auto"  # with the fused MLP too: the output projection inside the attention
    # kernel ("pallas": each (row, head, column block) program adds its share by
    # atomics; three kernels per layer) | "xla" | "auto"
    # (timings of each level: results/decode_fusion.json, docs/results.md)


def filter_logits(logits, sc: SampleConfig, step, cfg: GeneratorConfig):
    """Masked logits (B, V) float32 after the PAD/END rules, temperature, top-k and top-p
    (-inf outside the kept set). step: the index of the token being chosen (scalar)."""
    v = logits.shape[-1]
    ids = jnp.arange(v)[None, :]  # (1, V)
    banned = (ids == cfg.pad_id) | ((ids == cfg.end_id) & (step < sc.min_len))
    logits = jnp.where(banned, -jnp.inf, logits.astype(jnp.float32))
    if sc.temperature > 0:
        logits = logits / sc.temperature
    if 0 < sc.top_k < v:
        kth = jax.lax.top_k(logits, sc.top_k)[0][:, -1:]  # (B, 1)
        logits = jnp.where(logits < kth, -jnp.inf, logits)
    if sc.top_p < 1.0:
        srt = jnp.sort(logits, axis=-1)[:, ::-1]  # (B, V) descending
        probs = jax.nn.softmax(srt, axis=-1)
        before = jnp.cumsum(probs, axis=-1) - probs  # mass of the strictly more likely tokens
        keep = before < sc.top_p  # the top token is always kept
        cutoff = jnp.min(jnp.where(keep, srt, jnp.inf), axis=-1, keepdims=True)  # (B, 1)
        logits = jnp.where(logits < cutoff, -jnp.inf, logits)
    return logits


def _choose(key, logits, sc: SampleConfig):
    """One token per row; row i draws with fold_in(key, i), so a row's token does not depend on how
    many rows are sampled beside it (padding rows change nothing)."""
    if sc.temperature == 0:
        return jnp.argmax(logits, axis=-1).astype(jnp.int32)
    keys = jax.vmap(jax.random.fold_in, (None, 0))(key, jnp.arange(logits.shape[0]))
    return jax.vmap(jax.random.categorical)(keys, logits).astype(jnp.int32)


PREPARED_CACHE = 2  # how many parameter sets keep their decode layout (`prepared`) between sampler calls


_prepared_cache: collections.OrderedDict = collections.OrderedDict()


def prepared(params, cfg: GeneratorConfig, sc: SampleConfig):
    """(`transformer.prepare_decode(params, ...)` for the sampler's resolved settings, the layer weights
    cast to the compute dtype for the prefill: L per-layer dicts for a model that unrolls its layers
    (scan_unroll >= n_layers), so the straight-line prefill reads each layer's weights where they are,
    else the stack its layer scan slices), computed once per parameter set and kept (the
    PREPARED_CACHE most recent; two copies of the weights each) instead of re-slicing, re-transposing
    and re-casting every weight in every call.
    Keyed on the identity of the parameter arrays, which jax never changes in place; a set that is
    freed drops out. Under a trace (params are tracers) nothing is kept."""
    leaves = jax.tree.leaves(params)
    if any(isinstance(x, jax.core.Tracer) for x in leaves):
        return _prepare(params, cfg, sc.matvec, sc.mlp, sc.attention_out)
    for k in [k for k, (refs, _) in _prepared_cache.items() if any(r() is None for r in refs)]:
        del _prepared_cache[k]  # a freed parameter set's layout goes with it
    key = (tuple(map(id, leaves)), cfg, sc.matvec, sc.mlp, sc.attention_out)
    hit = _prepared_cache.get(key)
    if hit is not None and all(r() is x for r, x in zip(hit[0], leaves)):
        _prepared_cache.move_to_end(key)
        return hit[1]
    out = _prepare_jit(params, cfg=cfg, matvec=sc.matvec, mlp=sc.mlp, attention_out=sc.attention_out)
    try:
        refs = [weakref.ref(x) for x in leaves]
    except TypeError:  # a leaf that cannot be weakly referenced (a Python scalar): not kept
        return out
    _prepared_cache[key] = (refs, out)
    while len(_prepared_cache) > PREPARED_CACHE:
        _prepared_cache.popitem(last=False)
    return out


@functools.partial(jax.jit, static_argnames=("cfg", "matvec", "mlp", "attention_out"))
def _prepare_jit(params, *, cfg, matvec, mlp, attention_out):
    return _prepare(params, cfg, matvec, mlp, attention_out)


def _prepare(params, cfg, matvec, mlp, attention_out):
    dt = transformer.compute_dtype(cfg)
    if cfg.scan_unroll >= cfg.n_layers:  # the model unrolls its layers anyway: per-layer dicts, so the
        # prefill reads each layer's weights where they are (a rolled scan stays a scan)
        layers = transformer._cast(transformer.split_layers(params)["layers"], dt)
    else:  # the stack the prefill's layer scan slices
        layers = transformer._cast(transformer._stacked(params["layers"]), dt)
    return prepare_decode(params, cfg, matvec, mlp, attention_out), layers


@persistent(static_argnums=())
@functools.partial(jax.jit, static_argnames=("cfg", "sc", "guided", "pad_rows", "seeded"))
def _sample_jit(
    key,
    params,
    prep,
    text_states,
    text_mask,
    context,
    context_lengths,
    cfg_scale,
    *,
    cfg,
    sc,
    guided,
    pad_rows=0,
    seeded=False,
):
    # everything a call needs is made here, in one program: an eager op before it costs a dispatch each
    key = jax.random.key(key) if seeded else key
    decode_params, prefill_layers = prep
    text_mask = text_mask.astype(jnp.bool_)
    context = context.astype(jnp.int32)
    context_valid = jnp.arange(context.shape[1])[None, :] < context_lengths[:, None]  # (B, C)
    b_out = text_states.shape[0]
    if pad_rows:  # copies of row 0, done from the start (they never hold the loop), sliced off at the end
        rep = lambda x: jnp.concatenate([x, jnp.repeat(x[:1], pad_rows, axis=0)], axis=0)  # noqa: E731
        text_states, text_mask, context, context_valid = map(rep, (text_states, text_mask, context, context_valid))
    b, s, _ = text_states.shape
    c = context.shape[1]
    if guided:
        text_states = jnp.concatenate([text_states, text_states], axis=0)  # (2B, S, d_text)
        text_mask = jnp.concatenate([text_mask, jnp.zeros_like(text_mask)], axis=0)
        context = jnp.concatenate([context, context], axis=0)
        context_valid = jnp.concatenate([context_valid, context_valid], axis=0)
    cache_len = s + 1 + c + sc.max_len
    attention = kernels.resolve(sc.attention)
    if attention == "pallas":  # Triton block shapes are powers of two; the extra slots stay masked
        cache_len = 1 << (cache_len - 1).bit_length()
    logits, cache = prefill(
        dict(params, layers=prefill_layers),
        cfg,
        text_states,
        text_mask,
        context,
        context_valid,
        cache_len,
        head=decode_params,
    )  # the head cast once, in `prepared`
    params = decode_params  # `prepared`: split, cast (and transposed) once, outside the loop and this call

    def guide(lg):
        if not guided:
            return lg
        cond, uncond = lg[:b], lg[b:]
        return uncond + cfg_scale * (cond - uncond)

    k = sc.tokens_per_iter
    if k < 1:
        raise ValueError(f"tokens_per_iter must be >= 1, got {k}")
    n_iter = -(-sc.max_len // k)
    cols = n_iter * k  # out gets the unrolled tail's columns too, sliced off at the end

    def token(carry):
        t, lg, cache, done, out, lengths = carry
        tok = _choose(jax.random.fold_in(key, t), filter_logits(guide(lg), sc, t, cfg), sc)  # (B,)
        is_end = (tok == cfg.end_id) & ~done
        if cols > sc.max_len:  # steps past max_len (the last iteration's tail) must not end a row
            is_end = is_end & (t < sc.max_len)
        lengths = jnp.where(is_end, t, lengths)
        tok = jnp.where(done | is_end, cfg.pad_id, tok)
        done = done | is_end
        out = jax.lax.dynamic_update_slice(out, tok[:, None], (jnp.zeros((), jnp.int32), t))
        feed = jnp.concatenate([tok, tok], axis=0) if guided else tok
        lg, cache = decode_step(
            params, cfg, cache, feed, attention, sc.matvec, sc.mlp, sc.attention_out
        )  # past the cache end: clamped writes, results unused
        return t + 1, lg, cache, done, out, lengths

    def body(carry):
        for _ in range(k):
            carry = token(carry)
        return carry

    def cond_fn(carry):
        t, _, _, done, _, _ = carry
        return (t < sc.max_len) & ~jnp.all(done)

    init = (
        jnp.zeros((), jnp.int32),
        logits,
        cache,
        jnp.arange(b) >= b_out,
        jnp.full((b, cols), cfg.pad_id, jnp.int32),
        jnp.full((b,), sc.max_len, jnp.int32),
    )
    if sc.early_exit:
        carry = jax.lax.while_loop(cond_fn, body, init)
    else:
        carry = jax.lax.fori_loop(0, n_iter, lambda i, c: body(c), init)
    out, lengths = carry[4][:b_out, : sc.max_len], carry[5][:b_out]
    return out, lengths


def decode_matvec(sc: SampleConfig, rows: int) -> str:
    """The decode products' implementation for a decode of `rows` rows: sc.matvec, where "auto" is the
    fused kernels for one row (the case they were measured faster in) and XLA's otherwise."""
    if sc.matvec == "auto" and rows != 1:
        return "xla"
    return kernels.resolve(sc.matvec, "matvec")


def _as_key(key):
    return jax.random.key(key) if isinstance(key, int) else key


def sample(
    key,
    params,
    cfg: GeneratorConfig,
    text_states,
    text_mask,
    sc: SampleConfig,
    *,
    context=None,
    context_lengths=None,
    guided: bool | None = None,
):
    """Sample a batch of motion-token sequences (jitted; device arrays out).

    text_states (B, S, d_text), text_mask (B, S) bool; context (B, C) int motion tokens to continue
    from (right-padded), context_lengths (B,) (default C). guided: run the unconditional half
    (default: only when sc.cfg_scale != 1). Returns (tokens (B, sc.max_len) int32, lengths (B,) int32).
    """
    # inputs go to the jitted program as they are (numpy or device arrays): no eager op per call
    text_states, text_mask = _array(text_states), _array(text_mask)
    b = text_states.shape[0]
    assert text_mask.shape == text_states.shape[:2], (text_mask.shape, text_states.shape)
    context = np.zeros((b, 0), np.int32) if context is None else _array(context)
    assert context.ndim == 2 and context.shape[0] == b, (context.shape, b)
    c = context.shape[1]
    lengths = np.full((b,), c, np.int32) if context_lengths is None else _array(context_lengths)
    guided = sc.cfg_scale != 1.0 if guided is None else bool(guided)
    matvec = decode_matvec(sc, b * 2 if guided else max(b, sc.min_rows))
    min_rows = sc.min_rows or (1 if matvec == "pallas" or jax.default_backend() != "gpu" else 2)
    pad_rows = 0 if guided else max(0, min_rows - b)
    # each fusion level needs the one before (transformer.decode_fusion): check only the kernels that can run
    mlp = kernels.resolve(sc.mlp, "mlp") if matvec == "pallas" else "xla"
    attention_out = kernels.resolve(sc.attention_out, "attention_out") if mlp == "pallas" else "xla"
    static = dataclasses.replace(
        sc,
        cfg_scale=1.0,
        window=0,
        min_rows=0,  # the scale is traced: no recompile per scale
        attention=kernels.resolve(sc.attention),
        matvec=matvec,
        mlp=mlp,
        attention_out=attention_out,
    )
    seeded = isinstance(key, (int, np.integer)) and 0 <= key < 2**31  # the key made inside (jax.random.key's own)
    return _sample_jit(
        np.int32(key) if seeded else _as_key(key),
        params,
        prepared(params, cfg, static),
        text_states,
        text_mask,
        context,
        lengths,
        np.float32(sc.cfg_scale),
        cfg=cfg,
        sc=static,
        guided=guided,
        pad_rows=pad_rows,
        seeded=seeded,
    )


def _array(x):
    """x as it is where it is an array (numpy or jax), else as numpy (a list)."""
    return x if isinstance(x, (np.ndarray, jax.Array)) else np.asarray(x)


def generate_tokens(
    params,
    cfg: GeneratorConfig,
    text_states,
    text_mask,
    *,
    key,
    sample_cfg: SampleConfig | None = None,
    context=None,
    context_lengths=None,
) -> tuple[np.ndarray, np.ndarray]:
    """The CLI's entry point: text-encoder states -> motion tokens, as numpy.

    text_states (B, S, d_text), text_mask (B, S) bool; key: a PRNG key or an int seed.
    Returns (tokens (B, max_len) int32 with PAD after each row's end, lengths (B,) int32).
    """
    sc = sample_cfg or SampleConfig()
    out, lengths = sample(
        key, params, cfg, text_states, text_mask, sc, context=context, context_lengths=context_lengths
    )
    return np.asarray(out), np.asarray(lengths)


def split_horizon(prompt: str) -> list[str]:
    """'A, then B, and then C' -> ['A', 'B', 'C'] (splits on 'then', keeps a prompt without it whole)."""
    parts = re.split(r"\s*[,;.]?\s*\b(?:and\s+)?then\b\s*[,]?\s*", prompt.strip(), flags=re.IGNORECASE)
    return [p.strip() for p in parts if p.strip()]


def generate_long(
    params, cfg: GeneratorConfig, parts: Sequence[tuple], *, key, sample_cfg: SampleConfig | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Long-horizon generation: one part per (text_states (B, S, d_text), text_mask (B, S)) in order.

    Part i is sampled with its own text as prefix and the last sc.window tokens of the sequence so
    far as context (none for the first part, or when window is 0), using fold_in(key, i).
    Returns (tokens (B, len(parts) * max_len) int32, PAD-padded, lengths (B,)): the parts concatenated.
    """
    sc = sample_cfg or SampleConfig()
    key = _as_key(key)
    b = np.shape(parts[0][0])[0]
    seqs = [np.zeros((0,), np.int32) for _ in range(b)]
    for i, (states, mask) in enumerate(parts):
        ctx = ctx_len = None
        if i > 0 and sc.window > 0:
            ctx = np.full((b, sc.window), cfg.pad_id, np.int32)  # (B, window), right-padded
            ctx_len = np.zeros((b,), np.int32)
            for r, seq in enumerate(seqs):
                tail = seq[-sc.window :]
                ctx[r, : tail.size], ctx_len[r] = tail, tail.size
        toks, lens = generate_tokens(
            params,
            cfg,
            states,
            mask,
            key=jax.random.fold_in(key, i),
            sample_cfg=sc,
            context=ctx,
            context_lengths=ctx_len,
        )
        seqs = [np.concatenate([seq, toks[r, : lens[r]]]) for r, seq in enumerate(seqs)]
    lengths = np.array([seq.size for seq in seqs], np.int32)
    out = np.full((b, len(parts) * sc.max_len), cfg.pad_id, np.int32)
    for r, seq in enumerate(seqs):
        out[r, : seq.size] = seq
    return out, lengths
