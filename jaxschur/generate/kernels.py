"""Decode-time kernels: a few rows through the model, one token at a time, fused to cut launches.

With XLA's kernels a sampler's token is many small kernels per layer, and a layer's weight product
costs about the same per launch whatever kernel streams it (experiments/probes/generator.py's profile rows,
experiments/probes/matvec.py; docs/results.md), so fewer, fused kernels are what move its latency. Two
ops, each with an "xla" reference and a "pallas" kernel (Triton on a GPU; Pallas' interpreter
elsewhere, which is how the CPU tests check one against the other):

`decode_attention(impl, qkv, ck, cv, valid, idx, rope=None)` rotates q and the new key by RoPE
(rope = (cos, sin), each (B, K/2), from `nn.rope_tables`; None: no rotation), writes the new key and
value into the caches at slot idx and attends q over the updated caches:
  * "xla": `nn.apply_rope`, two dynamic_update_slices and `jax.nn.dot_product_attention`'s XLA path
    (float32 softmax); XLA fuses what it can, several kernels per layer and token on a GPU.
  * "pallas": one kernel per layer and token, slicing, RoPE and cache write included. Each program
    owns one (row, head): it reads its q, k, v rows straight out of the fused projection's output,
    rotates q and k, stores the new key and value row in place (the caches are aliased to the
    outputs, so nothing else is copied), reads that head's cache column (S, K), and computes the
    scores, the softmax and the weighted sum in float32 registers with elementwise products and
    reductions (a single query row is too small for a matrix unit).
  Shapes: qkv (B, 3, H, K) (q | k | v of the fused projection); ck, cv (B, S, H, K) (the cache layout
  of `transformer.prefill`); valid (B, S) bool, the slots a row may attend to (slot idx included);
  idx scalar int32. Returns (out (B, H, K) in qkv's dtype, ck, cv). "pallas" needs S and K to be
  powers of two (Triton's block shapes); the sampler rounds its cache length up.

`matvec(impl, x, w_t, ...)`: y = prologue(x) @ w_t.T (+ residual), for a handful of rows. w_t (N, D)
is the weight transposed (`transformer.prepare_decode`), so each program reads whole contiguous rows
of it; programs own bn output columns and step over D in chunks of bk (`Tiling`: partial sums kept
as a (bn, bk) float32 tile reduced at the end, or reduced chunk by chunk; the chunks as a loop or
unrolled, optionally all loaded before the first reduction; Triton's warps and stages), chosen by
`default_tiling` or a measured table ($JAXSCHUR_MATVEC_TILINGS). Prologue: "rmsnorm" (scale (D,),
eps; the statistic is taken in the same kernel) or "swiglu" (x (R, 2F) gate | up -> silu(gate) * up);
epilogue: + residual (R, N).

`decode_mlp(impl, x, w_in_t, w_out, norm, ...)`: a layer's MLP with its residual in one kernel (the
hidden units split over programs that add their shares of the output by atomics; `MlpTiling`).

The interpreter is slow, so "auto" picks "pallas" only on GPU, and there only where `kernel_works`
(a small case, once per process) says Triton takes the kernel.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pltriton

from jaxschur.core import nn

IMPLS = ("auto", "xla", "pallas")
MASKED = -1e30  # the pallas kernel's score bias of a masked slot; exp underflows to exactly 0
CHECK_TIMEOUT_S = 180.0  # a kernel check that has not finished by then counts as failed (a Triton compile that hangs)


def resolve(impl: str, op: str = "attention") -> str:
    """impl for `op` ("attention", "attention_out", "matvec" or "mlp"): "auto" is "pallas" on a GPU
    where `kernel_works(op)`, else "xla"."""
    if impl not in IMPLS:
        raise ValueError(f"decode kernels must be one of {IMPLS}, got {impl!r}")
    if impl == "auto":
        return "pallas" if jax.default_backend() == "gpu" and kernel_works(op) else "xla"
    return impl


@functools.lru_cache(maxsize=None)
def kernel_works(op: str) -> bool:
    """Whether the Pallas kernel of `op` compiles and matches XLA's path here, on a small bfloat16 case
    (once per process). Triton is hardware- and version-specific: where it refuses a kernel, "auto"
    falls back to XLA with a warning instead of failing. The check runs in a thread of its own, whose
    JAX trace state is clean, so it executes even when called while a jit traces."""
    import threading
    import warnings

    if op not in ("attention", "attention_out", "matvec", "mlp"):
        raise ValueError(f"unknown decode kernel {op!r}")
    outcome: list = []

    def check():
        try:
            outcome.append(_smoke_error(op))
        except Exception as e:  # noqa: BLE001 - a Triton lowering or compile error of any kind
            outcome.append(f"{type(e).__name__}: {str(e)[:300]}")

    worker = threading.Thread(target=check, name=f"jaxschur-{op}-check", daemon=True)
    worker.start()
    worker.join(CHECK_TIMEOUT_S)
    if outcome and outcome[0] is None:
        return True
    why = outcome[0] if outcome else f"no result in {CHECK_TIMEOUT_S:.0f} s"
    warnings.warn(f"the Pallas {op} kernel does not work here ({why}); using XLA's", stacklevel=2)
    return False


def _smoke_error(op: str) -> str | None:
    """None if the kernel agrees with XLA's path on a small case (bfloat16, the 343M head width), else why not."""
    bf16 = jnp.bfloat16
    keys = jax.random.split(jax.random.key(0), 4)
    if op in ("attention", "attention_out"):
        qkv = jax.random.normal(keys[0], (2, 3, 2, 64), bf16)
        ck, cv = (jax.random.normal(k, (2, 16, 2, 64), bf16) for k in keys[1:3])
        valid = jnp.arange(16)[None, :] < jnp.asarray([[5], [16]])
        rope = nn.rope_tables(jnp.asarray([4, 7]), 64)
        kw = {}
        if op == "attention_out":
            kw = {
                "wo": jax.random.normal(keys[3], (128, 256), bf16),
                "acc": jnp.ones((2, 256), jnp.float32),
                "split": 4,
            }
        got, ref = (
            decode_attention(i, qkv, ck, cv, valid, jnp.int32(4), rope=rope, **kw)[0] for i in ("pallas", "xla")
        )
    elif op == "matvec":
        x = jax.random.normal(keys[0], (2, 256), bf16)
        w_t = jax.random.normal(keys[1], (128, 256), bf16)
        norm = jax.random.normal(keys[2], (256,), jnp.float32)
        got, ref = (matvec(i, x, w_t, norm=norm, residual=w_t[:2, :128]) for i in ("pallas", "xla"))
    else:
        x = jax.random.normal(keys[0], (2, 256), bf16)
        w_in_t = jax.random.normal(keys[1], (2 * 512, 256), bf16) * 0.1
        w_out = jax.random.normal(keys[2], (512, 256), bf16) * 0.1
        norm = jax.random.normal(keys[3], (256,), jnp.float32)
        got, ref = (decode_mlp(i, x, w_in_t, w_out, norm, acc=x.astype(jnp.float32)) for i in ("pallas", "xla"))
    got, ref = got.astype(jnp.float32), ref.astype(jnp.float32)
    err = float(jnp.max(jnp.abs(got - ref)) / jnp.max(jnp.abs(ref)))
    return None if err < 2e-2 else f"differs from XLA's path by {err:.3g} of its largest value"


def decode_attention(impl: str, qkv, ck, cv, valid, idx, rope=None, *, wo=None, acc=None, split: int | None = None):
    """See the module docstring. With wo (H*K, D) (the output projection, rows head by head) and acc
    (B, D) float32: the first output is acc + attention @ wo (float32) instead of the attention;
    the pallas kernel then runs one program per (row, head, column block of D) (split blocks,
    default `attention_out_split`), each recomputing its head and adding its block's share into acc
    by atomics, in place (pass a buffer nothing else reads meanwhile)."""
    impl = resolve(impl, "attention_out" if wo is not None else "attention")
    b, three, h, k = qkv.shape
    assert three == 3 and ck.shape[0] == b and ck.shape[2:] == (h, k), (qkv.shape, ck.shape)
    if rope is not None:
        cos, sin = rope
        assert cos.shape == sin.shape == (b, k // 2), (cos.shape, qkv.shape)
    if wo is not None:
        assert wo.shape[0] == h * k and acc is not None and acc.shape == (b, wo.shape[1]), (wo.shape, qkv.shape)
        fits = lambda c: c is not None and wo.shape[1] % c == 0 and _is_pow2(wo.shape[1] // c)  # noqa: E731
        if split is not None and impl == "pallas" and not fits(split):  # asked for: not dropped silently
            raise ValueError(f"split {split} must divide D={wo.shape[1]} into power-of-two column blocks")
        split = split or attention_out_split(h, wo.shape[1])
        if impl == "pallas" and fits(split):
            bias = jnp.where(valid, 0.0, MASKED).astype(jnp.float32)
            return _pallas(
                qkv,
                ck,
                cv,
                bias,
                jnp.asarray(idx, jnp.int32).reshape(1),
                rope,
                wo,
                acc.astype(jnp.float32),
                interpret=jax.default_backend() != "gpu",
                split=split,
            )
        attn, ck, cv = _xla(qkv, ck, cv, valid, idx, rope)
        out = jnp.einsum("bn,nd->bd", attn.reshape(b, -1).astype(wo.dtype), wo, preferred_element_type=jnp.float32)
        return acc.astype(jnp.float32) + out, ck, cv
    if impl == "xla":
        return _xla(qkv, ck, cv, valid, idx, rope)
    bias = jnp.where(valid, 0.0, MASKED).astype(jnp.float32)
    return _pallas(
        qkv, ck, cv, bias, jnp.asarray(idx, jnp.int32).reshape(1), rope, interpret=jax.default_backend() != "gpu"
    )


def attention_out_split(heads: int, d: int) -> int | None:
    """Column blocks of the output projection per head: a power of two that gives >= 128 programs
    per row where D allows (8 for the 343M's 16 heads: blocks of 128 columns) with blocks of >= 32
    columns, None if none divides."""
    ok = [c for c in (1, 2, 4, 8, 16, 32, 64) if d % c == 0 and _is_pow2(d // c) and d // c >= min(32, d)]
    return next((c for c in ok if heads * c >= 128), ok[-1] if ok else None)


def _rotate(x, cos, sin):
    """nn.apply_rope for one row per batch entry: x (B, H, K), cos / sin (B, K/2); x's dtype out."""
    return nn.apply_rope(x[:, None], cos[:, None], sin[:, None])[:, 0]


def _xla(qkv, ck, cv, valid, idx, rope):
    q, k_new, v_new = qkv[:, 0], qkv[:, 1], qkv[:, 2]
    if rope is not None:
        q, k_new = _rotate(q, *rope), _rotate(k_new, *rope)
    zero = jnp.zeros((), jnp.int32)
    ck = jax.lax.dynamic_update_slice(ck, k_new[:, None].astype(ck.dtype), (zero, idx, zero, zero))
    cv = jax.lax.dynamic_update_slice(cv, v_new[:, None].astype(cv.dtype), (zero, idx, zero, zero))
    out = jax.nn.dot_product_attention(q[:, None], ck, cv, mask=valid[:, None, None, :], implementation="xla")
    return out[:, 0], ck, cv


def _is_pow2(n: int) -> bool:
    return n > 0 and n & (n - 1) == 0


def _kernel(*refs, scale, has_rope, out_proj=False):
    """One (row, head), or with out_proj one (row, head, column block of the output projection).
    Works on the two halves of the head dim separately (RoPE's rotated pairs are (j, j + K/2), and
    Triton cannot slice a loaded block), so each half is its own load and store."""
    it = iter(refs)
    idx_ref, bias_ref = next(it), next(it)
    parts = (next(it), next(it), next(it))  # this (row, head)'s q, k, v: (K,) views of the one qkv buffer
    cos_ref, sin_ref = (next(it), next(it)) if has_rope else (None, None)
    ck_ref, cv_ref = next(it), next(it)
    if out_proj:
        wo_ref, _acc_in = next(it), next(it)
        acc_ref, ck_out, cv_out = it
    else:
        o_ref, ck_out, cv_out = it
    i = idx_ref[0]
    s_len, k_dim = ck_ref.shape
    half = k_dim // 2
    lo, hi = pl.ds(0, half), pl.ds(half, half)
    f32 = jnp.float32

    def load(part):  # (K/2,) x 2 of q, k_new or v_new, float32, rotated for q and k
        ref = parts[part]
        a, b = ref[lo].astype(f32), ref[hi].astype(f32)
        if has_rope and part < 2:
            c, s = cos_ref[...], sin_ref[...]
            a, b = a * c - b * s, b * c + a * s
        return a.astype(ref.dtype).astype(f32), b.astype(ref.dtype).astype(f32)  # rounded as XLA's path rounds it

    (q1, q2), (k1, k2), (v1, v2) = load(0), load(1), load(2)
    if out_proj:  # the projection's rows in flight while the head attends
        w1, w2 = wo_ref[lo, :], wo_ref[hi, :]
    new_row = jax.lax.broadcasted_iota(jnp.int32, (s_len, 1), 0) == i  # (S, 1)

    def column(ref, new, part):  # (S, K/2) of the cache after the write, float32
        return jnp.where(new_row, new.astype(ref.dtype)[None, :], ref[:, part]).astype(f32)

    ck1, ck2, cv1, cv2 = column(ck_ref, k1, lo), column(ck_ref, k2, hi), column(cv_ref, v1, lo), column(cv_ref, v2, hi)

    def write():
        for out, part, val in ((ck_out, lo, k1), (ck_out, hi, k2), (cv_out, lo, v1), (cv_out, hi, v2)):
            out[pl.ds(i, 1), part] = val[None, :].astype(out.dtype)  # in place: the outputs alias the caches

    if out_proj:  # every column block recomputes the head (its cache column is a few KB); one writes
        pl.when(pl.program_id(2) == 0)(write)
    else:
        write()
    sc = (jnp.sum(ck1 * q1[None, :], axis=1) + jnp.sum(ck2 * q2[None, :], axis=1)) * scale + bias_ref[...]  # (S,)
    p = jnp.exp(sc - jnp.max(sc))
    norm = jnp.sum(p)
    o1, o2 = jnp.sum(p[:, None] * cv1, axis=0) / norm, jnp.sum(p[:, None] * cv2, axis=0) / norm
    if not out_proj:
        o_ref[lo] = o1.astype(o_ref.dtype)
        o_ref[hi] = o2.astype(o_ref.dtype)
        return
    dt = parts[0].dtype  # the attention output rounded as XLA's path returns it
    o1, o2 = o1.astype(dt).astype(f32), o2.astype(dt).astype(f32)
    bd = wo_ref.shape[1]
    share = jnp.sum(w1.astype(f32) * o1[:, None], axis=0) + jnp.sum(
        w2.astype(f32) * o2[:, None], axis=0
    )  # (BD,): this head's part of the block
    start = pl.multiple_of(pl.program_id(2) * bd, bd)
    pltriton.atomic_add(acc_ref, (pl.program_id(0), pl.ds(start, bd)), share)


@functools.partial(jax.jit, static_argnames=("interpret", "split"))
def _pallas(qkv, ck, cv, bias, idx, rope, wo=None, acc=None, *, interpret: bool, split: int = 1):
    b, s, h, k = ck.shape
    if not (_is_pow2(s) and _is_pow2(k) and k >= 2):
        raise ValueError(f"pallas decode attention needs power-of-two cache length and head dim, got S={s}, K={k}")
    sq = pl.squeezed
    col = pl.BlockSpec((sq, s, sq, k), lambda i, j, *_: (i, 0, j, 0))  # one (row, head) column of a cache
    qkv = qkv.astype(ck.dtype)
    # qkv passed three times, one (K,) block of part c each: the same buffer (no copy), and every
    # block shape a power of two, as Triton's tensors must be (a (3, K) block would not be)
    part = lambda c: pl.BlockSpec((sq, sq, sq, k), lambda i, j, *_: (i, c, j, 0))  # noqa: E731
    operands = [idx, bias, qkv, qkv, qkv]
    specs = [
        pl.BlockSpec((1,), lambda *_: (0,)),
        pl.BlockSpec((sq, s), lambda i, *_: (i, 0)),
        part(0),
        part(1),
        part(2),
    ]
    if rope is not None:
        operands += [r.astype(jnp.float32) for r in rope]
        specs += [pl.BlockSpec((sq, k // 2), lambda i, *_: (i, 0))] * 2
    operands += [ck, cv]
    specs += [col, col]
    caches = [jax.ShapeDtypeStruct(ck.shape, ck.dtype), jax.ShapeDtypeStruct(cv.shape, cv.dtype)]
    n = len(operands)
    kernel = functools.partial(_kernel, scale=1.0 / float(k) ** 0.5, has_rope=rope is not None, out_proj=wo is not None)
    if wo is None:
        vec = pl.BlockSpec((sq, sq, k), lambda i, j: (i, j, 0))  # one (row, head) vector of (B, H, K)
        return pl.pallas_call(
            kernel,
            grid=(b, h),
            in_specs=specs,
            out_specs=[vec, col, col],
            out_shape=[jax.ShapeDtypeStruct((b, h, k), qkv.dtype)] + caches,
            input_output_aliases={n - 2: 1, n - 1: 2},
            interpret=interpret,
            name="decode_attention",
        )(*operands)
    d = wo.shape[1]
    bd = d // split
    whole = pl.BlockSpec((b, d), lambda *_: (0, 0))
    return pl.pallas_call(
        kernel,
        grid=(b, h, split),
        in_specs=specs + [pl.BlockSpec((k, bd), lambda i, j, c: (j, c)), whole],
        out_specs=[whole, col, col],
        out_shape=[jax.ShapeDtypeStruct((b, d), jnp.float32)] + caches,
        input_output_aliases={n + 1: 0, n - 2: 1, n - 1: 2},
        interpret=interpret,
        name="decode_attention_out",
    )(*operands, wo, acc)


# ------------------------------------------------------------------------------------ matvec

MATVEC_ROWS = 8  # more rows than this: XLA's gemm (the product is no longer a stream of the weights)


@dataclasses.dataclass(frozen=True)
class Tiling:
    """How `matvec`'s kernel walks w_t (N, D): programs own bn output rows of w_t and step over D in
    chunks of bk. reduce "end": one float32 (bn, bk) tile of partial sums per input row, reduced once
    at the end; "chunk": each chunk reduced to (bn,) at once (small register footprint, so larger
    tiles fit). unroll: the chunk loop as straight-line code (every chunk's load can be issued
    before the first product) instead of a loop. num_warps / num_stages: Triton's (None: its
    defaults). preload (with unroll): every chunk of the program's weights is loaded first, before
    the norm's statistic and the first product, so the whole tile is in flight at once (a reduction
    is a barrier the compiler does not move later loads across)."""

    bn: int
    bk: int
    reduce: str = "end"
    unroll: bool = False
    num_warps: int | None = None
    num_stages: int | None = None
    preload: bool = False

    def fits(self, shape) -> bool:
        n, d = shape
        return (
            n % self.bn == 0
            and d % self.bk == 0
            and self.reduce in ("end", "chunk")
            and (self.unroll or not self.preload)
        )


def matvec(
    impl: str,
    x,
    w_t,
    *,
    norm=None,
    eps: float = 1e-5,
    swiglu: bool = False,
    residual=None,
    tiling: Tiling | None = None,
    out_dtype=None,
    copies: int = 1,
    side: tuple[str, ...] = (),
):
    """prologue(x) (R, D_in) @ w_t.T, w_t (N, D), + residual (R, N); out in out_dtype (default w_t's).
    The prologue is rmsnorm(x) * norm when norm (D,) is given, silu(gate) * up of x = [gate | up]
    (R, 2D) with swiglu. tiling: the kernel's `Tiling` (default `default_tiling(w_t.shape)`).
    copies > 1: a tuple of that many equal outputs, separate buffers that one kernel writes (the
    second is the accumulator `decode_mlp` adds into in place, while it reads the first).
    side: more (R, D_in) float32 outputs after those, "x" (x itself) or "zeros", written by the
    kernel's first program: the accumulators of the fused kernels that follow in a layer."""
    impl = resolve(impl, "matvec")
    if any(kind not in SIDE_KINDS for kind in side):
        raise ValueError(f"side outputs are one of {SIDE_KINDS}, got {side!r}")
    tiling = tiling or default_tiling(w_t.shape)
    out_dtype = jnp.dtype(out_dtype or w_t.dtype)
    if impl == "pallas" and x.shape[0] <= MATVEC_ROWS and tiling is not None:
        if not tiling.fits(w_t.shape):
            raise ValueError(f"tiling {tiling} does not divide w_t {w_t.shape}")
        out = _matvec_pallas(
            x,
            w_t,
            norm,
            residual,
            eps=eps,
            swiglu=swiglu,
            tiling=tiling,
            out_dtype=out_dtype,
            copies=copies,
            side=tuple(side),
            interpret=jax.default_backend() != "gpu",
        )
        return out[0] if len(out) == 1 else tuple(out)
    y = _matvec_xla(x, w_t, norm, residual, eps=eps, swiglu=swiglu).astype(out_dtype)
    extra = tuple(jnp.copy(y) for _ in range(copies - 1)) + tuple(_side(x, kind) for kind in side)
    return (y,) + extra if extra else y


SIDE_KINDS = ("x", "zeros")


def _side(x, kind: str):
    return x.astype(jnp.float32) if kind == "x" else jnp.zeros(x.shape, jnp.float32)


def _prologue(x, norm, eps, swiglu):
    h = x.astype(jnp.float32)
    if swiglu:
        gate, up = jnp.split(h, 2, axis=-1)
        return gate * jax.nn.sigmoid(gate) * up
    if norm is not None:
        h = h * jax.lax.rsqrt(jnp.mean(h * h, axis=-1, keepdims=True) + eps) * norm.astype(jnp.float32)[None, :]
    return h


def _matvec_xla(x, w_t, norm, residual, *, eps, swiglu):
    """float32 out (`matvec` rounds it to its out_dtype)."""
    h = _prologue(x, norm, eps, swiglu).astype(w_t.dtype)
    y = jnp.einsum("rd,nd->rn", h, w_t, preferred_element_type=jnp.float32)
    if residual is not None:
        y = y + residual.astype(jnp.float32)
    return y


# a JSON file {"NxD": {Tiling's fields}, "mlp:FxD": {MlpTiling's fields}} (experiments.probes.matvec,
# experiments.probes.decode_fusion --tilings-out)
TILINGS_ENV = "JAXSCHUR_MATVEC_TILINGS"


@functools.lru_cache(maxsize=None)
def _tuned(path: str, mtime_ns: int = 0) -> dict:
    """{(N, D): Tiling, ("mlp", F, D): MlpTiling} of a TILINGS_ENV file (cached per modification time:
    a rewritten file is read again)."""
    import json

    out = {}
    with open(path) as f:
        for key, t in json.load(f).items():
            kind, _, shape = key.rpartition(":")
            dims = tuple(int(v) for v in shape.split("x"))
            out[(kind, *dims) if kind else dims] = MlpTiling(**t) if kind == "mlp" else Tiling(**t)
    return out


def tilings_json(tilings: dict) -> dict:
    """The TILINGS_ENV file's content for {(N, D): Tiling, ("mlp", F, D): MlpTiling}."""
    return {
        (
            f"{k[0]}:" + "x".join(map(str, k[1:])) if isinstance(k[0], str) else "x".join(map(str, k))
        ): dataclasses.asdict(t)
        for k, t in tilings.items()
    }


def _env_tiling(key):
    import os

    path = os.environ.get(TILINGS_ENV)
    return _tuned(path, os.stat(path).st_mtime_ns).get(key) if path else None


# The 343M preset's four products: the fastest tilings `experiments.probes.matvec` measured (one row,
# bf16; results/matvec_probe.json).
MEASURED_TILINGS = {
    (3072, 1024): Tiling(4, 512, "chunk", True, 4),  # wqkv
    (1024, 1024): Tiling(8, 256, "chunk", True, 8),  # wo
    (5632, 1024): Tiling(64, 256, "chunk", True, 8),  # w_in (gate | up)
    (1024, 2816): Tiling(16, 256, "chunk", True, 8),  # w_out
}


def default_tiling(shape) -> Tiling | None:
    """The `Tiling` for w_t (N, D): the file named by $JAXSCHUR_MATVEC_TILINGS where it lists the
    shape (`experiments.probes.matvec --tilings-out` measures one for a GPU), else MEASURED_TILINGS',
    else bn a power of two dividing N that leaves >= 128 programs where it can (the H100's 132 SMs
    each stream a slice), bk a power of two dividing D with a (bn, bk) tile of ~4K elements; None if
    none divides."""
    n, d = shape
    known = _env_tiling((n, d)) or MEASURED_TILINGS.get((n, d))
    if known is not None:
        return known
    bn = _rows_per_program(n)
    if bn is None:
        return None
    bk = next((b for b in (1024, 512, 256, 128, 64, 32, 16) if d % b == 0 and b * bn <= 4096), None)
    return None if bk is None else Tiling(bn, bk)


def _rows_per_program(n: int) -> int | None:
    """A power of two dividing n that leaves >= 128 programs where it can (the H100's 132 SMs each
    stream a slice), else the largest of 4, 2, 1 that divides; None if none does."""
    return next((b for b in (32, 16, 8, 4) if n % b == 0 and n // b >= 128), None) or next(
        (b for b in (4, 2, 1) if n % b == 0), None
    )


def _matvec_kernel(*refs, rows, d, tiling, eps, has_norm, swiglu, has_res, side=()):
    it = iter(refs)
    x_ref = next(it)
    g_ref = next(it) if has_norm else None
    w_ref = next(it)
    r_ref = next(it) if has_res else None
    o_refs = tuple(it)
    if side:
        o_refs, side_refs = o_refs[: -len(side)], o_refs[-len(side) :]

        @pl.when(pl.program_id(0) == 0)
        def _():
            for kind, ref in zip(side, side_refs):
                ref[...] = x_ref[...].astype(ref.dtype) if kind == "x" else jnp.zeros(ref.shape, ref.dtype)

    bk = tiling.bk
    n_chunks = d // bk
    bn = w_ref.shape[0]
    f32 = jnp.float32
    preloaded = [w_ref[:, pl.ds(k0, bk)] for k0 in range(0, d, bk)] if tiling.preload else None  # (BN, BK) each

    def chunks(fn, init):  # acc = fn(k0, acc) over the chunk starts k0, as a loop or unrolled
        if tiling.unroll:
            acc = init
            for i in range(n_chunks):
                acc = fn(i * bk, acc)
            return acc
        return jax.lax.fori_loop(0, n_chunks, lambda i, acc: fn(pl.multiple_of(i * bk, bk), acc), init)

    def x_chunk(r, k0):
        if swiglu:
            gate = x_ref[r, pl.ds(k0, bk)].astype(f32)
            return gate * jax.nn.sigmoid(gate) * x_ref[r, pl.ds(d + k0, bk)].astype(f32)
        return x_ref[r, pl.ds(k0, bk)].astype(f32)

    scale = [None] * rows
    if has_norm:
        ss = chunks(
            lambda k0, acc: tuple(a + jnp.square(x_chunk(r, k0)) for r, a in enumerate(acc)),
            tuple(jnp.zeros((bk,), f32) for _ in range(rows)),
        )
        scale = [jax.lax.rsqrt(jnp.sum(v) / d + eps) for v in ss]
    per_chunk = tiling.reduce == "chunk"

    def body(k0, acc):
        w = (preloaded[k0 // bk] if preloaded else w_ref[:, pl.ds(k0, bk)]).astype(
            f32
        )  # (BN, BK), read once for every row
        g = g_ref[pl.ds(k0, bk)].astype(f32) if has_norm else None
        out = []
        for r, a in enumerate(acc):
            h = x_chunk(r, k0)
            if has_norm:
                h = h * scale[r] * g
            p = w * h[None, :]
            out.append(a + (jnp.sum(p, axis=1) if per_chunk else p))
        return tuple(out)

    shape = (bn,) if per_chunk else (bn, bk)
    acc = chunks(body, tuple(jnp.zeros(shape, f32) for _ in range(rows)))
    for r, a in enumerate(acc):
        y = a if per_chunk else jnp.sum(a, axis=1)
        if has_res:
            y = y + r_ref[r, :].astype(f32)
        for o_ref in o_refs:
            o_ref[r, :] = y.astype(o_ref.dtype)


def _compiler_params(tiling, interpret: bool) -> dict:
    if interpret or not (tiling.num_warps or tiling.num_stages):
        return {}
    return {"compiler_params": pltriton.CompilerParams(num_warps=tiling.num_warps, num_stages=tiling.num_stages)}


@functools.partial(jax.jit, static_argnames=("eps", "swiglu", "tiling", "out_dtype", "copies", "side", "interpret"))
def _matvec_pallas(x, w_t, norm, residual, *, eps, swiglu, tiling, out_dtype, copies, side, interpret):
    rows = x.shape[0]
    n, d = w_t.shape
    assert x.shape[1] == (2 * d if swiglu else d), (x.shape, w_t.shape, swiglu)
    bn = tiling.bn
    operands = [x]
    specs = [pl.BlockSpec(x.shape, lambda j: (0, 0))]
    if norm is not None:
        operands.append(norm)
        specs.append(pl.BlockSpec((d,), lambda j: (0,)))
    operands.append(w_t)
    specs.append(pl.BlockSpec((bn, d), lambda j: (j, 0)))
    if residual is not None:
        operands.append(residual)
        specs.append(pl.BlockSpec((rows, bn), lambda j: (0, j)))
    kernel = functools.partial(
        _matvec_kernel,
        rows=rows,
        d=d,
        tiling=tiling,
        eps=eps,
        has_norm=norm is not None,
        swiglu=swiglu,
        has_res=residual is not None,
        side=side,
    )
    out = pl.BlockSpec((rows, bn), lambda j: (0, j))
    whole = pl.BlockSpec(x.shape, lambda j: (0, 0))
    return pl.pallas_call(
        kernel,
        grid=(n // bn,),
        in_specs=specs,
        out_specs=[out] * copies + [whole] * len(side),
        out_shape=[jax.ShapeDtypeStruct((rows, n), out_dtype)] * copies
        + [jax.ShapeDtypeStruct(x.shape, jnp.float32)] * len(side),
        interpret=interpret,
        name="decode_matvec",
        **_compiler_params(tiling, interpret),
    )(*operands)


# ------------------------------------------------------------------------------ decode MLP


@dataclasses.dataclass(frozen=True)
class MlpTiling:
    """How `decode_mlp`'s kernel splits the layer's MLP: each program owns bf of the F hidden units
    (their gate and up rows of w_in_t, their rows of w_out), steps over D in chunks of bk for the
    gate / up sums and in chunks of bd for its share of the output, which it adds into the
    accumulator by atomics. num_warps / num_stages: Triton's (None: its defaults). prefetch: load
    the program's w_out rows before the gate / up sums, so both weight streams are in flight at once
    (instead of w_out's loads waiting for the SwiGLU). preload: the gate / up rows too are loaded
    first, before the norm's statistic, so with prefetch the program's whole weight slice is one
    round trip (each reduction is a barrier the compiler does not move later loads across)."""

    bf: int
    bk: int
    bd: int
    num_warps: int | None = None
    num_stages: int | None = None
    prefetch: bool = False
    preload: bool = False

    def fits(self, f: int, d: int) -> bool:
        return f % self.bf == 0 and d % self.bk == 0 and d % self.bd == 0


# (F, D) -> MlpTiling, as MEASURED_TILINGS for the MLP kernel: the 343M's, the fastest of
# `experiments.probes.decode_fusion`'s MLP sweep (results/decode_fusion.json): 8 hidden units a program (352
# programs), half the heuristic's 16
MEASURED_MLP_TILINGS = {(2816, 1024): MlpTiling(8, 512, 512, 4)}


def default_mlp_tiling(f: int, d: int) -> MlpTiling | None:
    """The file named by $JAXSCHUR_MATVEC_TILINGS where it lists ("mlp:FxD"), else
    MEASURED_MLP_TILINGS', else bf a power of two dividing F with >= 128 programs where it can (16 for
    the 343M's F = 2816: 176 programs), bk = bd a power of two dividing D with a (bf, bk) tile of <= 4K
    elements."""
    known = _env_tiling(("mlp", f, d)) or MEASURED_MLP_TILINGS.get((f, d))
    if known is not None:
        return known
    bf = _rows_per_program(f)
    if bf is None:
        return None
    bk = next((b for b in (512, 256, 128, 64, 32, 16) if d % b == 0 and b * bf <= 4096), None)
    return None if bk is None else MlpTiling(bf, bk, bk, num_warps=4)


def decode_mlp(
    impl: str,
    x,
    w_in_t,
    w_out,
    norm,
    *,
    eps: float = 1e-5,
    acc=None,
    add_input: bool = False,
    tiling: MlpTiling | None = None,
):
    """A LLaMA MLP with its residual for a few rows, float32 out (R, D):
    acc + (silu(g) * u) @ w_out, [g | u] = (rmsnorm(x) * norm) @ w_in_t.T, with w_in_t (2F, D) (gate
    rows, then up rows: `transformer.prepare_decode`'s), w_out (F, D) (its own layout), norm (D,),
    acc (R, D) the residual (default x); add_input: acc + x + ... (for a zeroed acc: the kernel's first
    program adds x with its share).

    "pallas": one kernel instead of two products. Program j computes its bf hidden units' gate and up
    (rounded to the weights' dtype, as the two-kernel path rounds them), their SwiGLU, and their share
    of the output, which it adds into acc with atomics: acc is updated in place (aliased to the
    output), so pass a buffer nothing else reads meanwhile, e.g. `matvec(..., copies=2)`'s second.
    The sum order of the atomics varies from run to run, so the last bits of the output do too."""
    impl = resolve(impl, "mlp")
    r, d = x.shape
    f = w_out.shape[0]
    assert w_in_t.shape == (2 * f, d) and w_out.shape == (f, d) and norm.shape == (d,), (w_in_t.shape, w_out.shape)
    acc = x if acc is None else acc
    tiling = tiling or default_mlp_tiling(f, d)
    if impl == "pallas" and r <= MATVEC_ROWS and tiling is not None:
        if not tiling.fits(f, d):
            raise ValueError(f"tiling {tiling} does not divide F={f}, D={d}")
        return _mlp_pallas(
            x,
            w_in_t,
            w_out,
            norm,
            acc.astype(jnp.float32),
            eps=eps,
            tiling=tiling,
            add_input=add_input,
            interpret=jax.default_backend() != "gpu",
        )
    gu = _matvec_xla(x, w_in_t, norm, None, eps=eps, swiglu=False).astype(w_in_t.dtype)
    out = _matvec_xla(gu, w_out.T, None, acc, eps=eps, swiglu=True)
    return out + x.astype(jnp.float32) if add_input else out


def _mlp_kernel(x_ref, g_ref, wg_ref, wu_ref, wo_ref, _acc_in, acc_ref, *, rows, d, tiling, eps, add_input):
    f32 = jnp.float32
    bk, bd = tiling.bk, tiling.bd
    dt = wg_ref.dtype
    w_in = [(wg_ref[:, pl.ds(k0, bk)], wu_ref[:, pl.ds(k0, bk)]) for k0 in range(0, d, bk)] if tiling.preload else None
    wos = [wo_ref[:, pl.ds(c0, bd)] for c0 in range(0, d, bd)] if tiling.prefetch else None  # (BF, BD) each
    xs = [[x_ref[r, pl.ds(k0, bk)].astype(f32) for k0 in range(0, d, bk)] for r in range(rows)]
    gs = [g_ref[pl.ds(k0, bk)].astype(f32) for k0 in range(0, d, bk)]
    hs = []
    for r in range(rows):
        scale = jax.lax.rsqrt(sum(jnp.sum(c * c) for c in xs[r]) / d + eps)
        hs.append([(c * scale * g).astype(dt).astype(f32) for c, g in zip(xs[r], gs)])  # rounded as matvec's input
    gate = [jnp.zeros((wg_ref.shape[0],), f32) for _ in range(rows)]
    up = [jnp.zeros((wg_ref.shape[0],), f32) for _ in range(rows)]
    for i, k0 in enumerate(range(0, d, bk)):
        wg, wu = w_in[i] if w_in else (wg_ref[:, pl.ds(k0, bk)], wu_ref[:, pl.ds(k0, bk)])
        wg, wu = wg.astype(f32), wu.astype(f32)  # (BF, BK)
        for r in range(rows):
            gate[r] = gate[r] + jnp.sum(wg * hs[r][i][None, :], axis=1)
            up[r] = up[r] + jnp.sum(wu * hs[r][i][None, :], axis=1)
    act = []
    for r in range(rows):
        g, u = gate[r].astype(dt).astype(f32), up[r].astype(dt).astype(f32)
        act.append((g * jax.nn.sigmoid(g) * u).astype(dt).astype(f32))  # (BF,)
    first = (pl.program_id(0) == 0).astype(f32)
    for i, c0 in enumerate(range(0, d, bd)):
        w = (wos[i] if wos else wo_ref[:, pl.ds(c0, bd)]).astype(f32)  # (BF, BD)
        for r in range(rows):
            share = jnp.sum(w * act[r][:, None], axis=0)
            if add_input:
                share = share + first * x_ref[r, pl.ds(c0, bd)].astype(f32)
            pltriton.atomic_add(acc_ref, (r, pl.ds(c0, bd)), share)


@functools.partial(jax.jit, static_argnames=("eps", "tiling", "add_input", "interpret"))
def _mlp_pallas(x, w_in_t, w_out, norm, acc, *, eps, tiling, add_input, interpret):
    rows, d = x.shape
    f = w_out.shape[0]
    bf = tiling.bf
    nb = f // bf
    whole = pl.BlockSpec((rows, d), lambda j: (0, 0))
    specs = [
        whole,
        pl.BlockSpec((d,), lambda j: (0,)),
        pl.BlockSpec((bf, d), lambda j: (j, 0)),  # gate rows of w_in_t
        pl.BlockSpec((bf, d), lambda j: (j + nb, 0)),  # up rows: the same buffer, F rows on
        pl.BlockSpec((bf, d), lambda j: (j, 0)),
        whole,
    ]
    kernel = functools.partial(_mlp_kernel, rows=rows, d=d, tiling=tiling, eps=eps, add_input=add_input)
    return pl.pallas_call(
        kernel,
        grid=(nb,),
        in_specs=specs,
        out_specs=whole,
        out_shape=jax.ShapeDtypeStruct((rows, d), jnp.float32),
        input_output_aliases={5: 0},
        interpret=interpret,
        name="decode_mlp",
        **_compiler_params(tiling, interpret),
    )(x, norm, w_in_t, w_in_t, w_out, acc)
