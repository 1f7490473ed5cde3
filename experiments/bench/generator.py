"""Generator benchmark: training tokens/s and MFU, KV-cache sampling latency and throughput.

Command:   python -m experiments.bench.generator --size 44M 343M          (one H100; one run per size)
           python -m experiments.bench.generator --size mu --batch 8 --steps 3 --sample-batch 8   (CPU smoke)
Runtime:   one H100: ~1 min for 44M, ~1.5 min for 343M (compiles ~30 s); CPU smoke test: ~20-30 s on the
           2-core CPU. The script lets XLA take 95% of GPU memory (XLA_PYTHON_CLIENT_MEM_FRACTION).
Expected:  targets >= 40% MFU at 343M and < 50 ms for 75 tokens at batch 1. Measured on one H100 80GB
           (jax 0.11.2, bf16, codebook 15360, batch 256 x 128 slots, 2026-12-12, --no-record runs):
             44M:  14.5% MFU / 697K tok/s (xla attention, no remat), 17.2% / 826K (cudnn);
                   75 tokens at batch 1 in 23 ms (CFG 23 ms); 382K sampled tok/s at batch 256.
             343M: 24.6% MFU (xla, no remat, needs 62 GB), 28.7% (remat dots), 33.0% / 167K tok/s
                   (remat dots + cudnn: the defaults here); batch 1 latency 92 ms (CFG 75 ms: batch 2 is
                   faster than the batch-1 gemv path), 86K sampled tok/s at batch 256.
           So 343M misses both targets (33% MFU, 92 ms); 44M meets the latency one. XLA command buffers
           for the while loop (--xla_gpu_enable_command_buffer=...,WHILE) made sampling slower.
           experiments/probes/generator.py on one H200 (2026-12-13, results/gen_probe.json): batch 1 89 ms, CFG
           72 ms; 3 or 5 tokens per loop iteration (SampleConfig.tokens_per_iter) or a fixed-count loop
           (early_exit=False): 88.6-91.0 ms. The loop's per-token host sync is not the bottleneck; the
           ~13 kernels per layer per token are (~40 us per layer at any width).
           gen_probe on one H100 (2026-12-13, tree bd7d9ef): 343M training at 40.5% MFU (160.4 ms/step)
           with the layer loop unrolled (model.scan_unroll=24, now the 343M preset's), 33.5% with the
           scan, in one run. This script on one H200 (2026-12-13, tree 0084b84): 343M 41.3% MFU (157.2
           ms/step), batch 1 59.6 ms (the 5-kernel decode default of that tree; 3 kernels per layer,
           now the default, 54.7 ms in experiments/probes/decode_fusion.py the same session).
           This script on one H100 (2026-12-21, tree 060e848): 343M 43.5% MFU (149.2 ms/step), batch 1
           49.2 ms (CFG 67.3 ms); with the old head (--head-pad 0 --head-grad autodiff) 40.6% (159.9 ms/step).
Writes:    results/bench_generator.json, preset = size (or "SIZE TAG" with --tag), keys: size, params, mfu, train_tokens_per_s,
           latency_75_tokens_ms, sample_tokens_per_s_b256 (+ train_motion_tokens_per_s, step_ms,
           latency_75_tokens_cfg_ms, shapes, compile seconds).

Training data are random: every row has text_len valid text slots and motion_len motion tokens, so
each sequence is text_len + 1 + motion_len slots (32 + 1 + 95 = 128 by default) and nothing is padding.
train_tokens_per_s counts all slots; train_motion_tokens_per_s only the loss targets (motion_len + 1).

FLOPs (`transformer.train_flops`, exact matmul count, stated per step):
    3 * B * [ 2 * N_layers * T_all + 2 * N_text_proj * S + 2 * N_head * (T + 1) + L * 4 * T_all^2 * H * K ]
with T_all = S + 1 + T, N_layers = L * (D*3HK + HK*D + D*2F + F*D) the block matmul weights, N_head = D*V,
N_text_proj = d_text*D; i.e. 6 N tokens plus the attention 12 L D T_all per slot (the full T_all^2
score matrix is computed under the mask, so it is counted). Norms, softmax, RoPE, the optimiser and
the embedding gather are not counted. MFU = FLOPs / step time / (devices * peak); peak = 989 TFLOP/s
(H100 SXM bf16 dense) on GPU, none on CPU unless --peak-tflops is given (mfu is then null).

Sampling: temperature 1, no top-k/top-p, END masked until 75 tokens (min_len = max_len) so every run
produces exactly 75 tokens; latency is the median wall time of the whole call (prefill + 75 steps,
device to host included) at batch 1; throughput = 256 * 75 / median time at batch 256. The CFG
variant (scale 3) runs the doubled batch.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import time

os.environ.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", "0.95")  # before jax allocates (default 0.75)

import jax
import jax.numpy as jnp
import numpy as np

from jaxschur import results
from jaxschur.core.config import get_preset
from jaxschur.core.nn import count_params
from jaxschur.core.parallel import shard_batch
from jaxschur.generate import sample as S
from jaxschur.generate import train as TR
from jaxschur.generate import transformer as G

H100_BF16_PEAK = 989e12


def random_batch(cfg: G.GeneratorConfig, batch: int, text_len: int, motion_len: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    return {
        "text_states": rng.normal(size=(batch, text_len, cfg.d_text)).astype(np.float32),
        "text_mask": np.ones((batch, text_len), bool),
        "tokens": rng.integers(0, cfg.codebook_size, size=(batch, motion_len)).astype(np.int32),
        "lengths": np.full((batch,), motion_len, np.int32),
    }


def bench_train(
    cfg: TR.TrainConfig, text_len: int, motion_len: int, steps: int, warmup: int, trace_dir: str | None = None
) -> dict:
    """Seconds per training step (mean of `steps` after `warmup`), compile seconds, the last loss.
    trace_dir: one more step after the timed ones, under `jax.profiler.trace` (perfetto trace kept)."""
    mesh = TR.make_mesh()
    state = TR.place_state(TR.init_state(cfg), mesh, cfg.fsdp)
    step = TR.jit_train_step(cfg, mesh)
    batch = jax.tree.map(lambda x: shard_batch(x, mesh), random_batch(cfg.model, cfg.batch, text_len, motion_len))
    key = jax.random.key(0)
    t = time.perf_counter()
    state, metrics = step(state, batch, key)
    jax.block_until_ready(metrics["loss"])
    compile_s = time.perf_counter() - t
    for i in range(warmup):
        state, metrics = step(state, batch, jax.random.fold_in(key, i))
    jax.block_until_ready(metrics["loss"])
    t = time.perf_counter()
    for i in range(steps):
        state, metrics = step(state, batch, jax.random.fold_in(key, i))
    jax.block_until_ready(metrics["loss"])
    dt = (time.perf_counter() - t) / steps
    if trace_dir:
        with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
            state, metrics = step(state, batch, jax.random.fold_in(key, steps))
            jax.block_until_ready(metrics["loss"])
    return {"state": state, "step_s": dt, "compile_s": compile_s, "loss": float(metrics["loss"]), "devices": mesh.size}


def model_config(
    size: str, codebook: int, d_text: int, dtype: str = "auto", attention: str = "auto", remat: str = "dots", **fields
) -> G.GeneratorConfig:
    """The benchmarked model: preset `size` with the given codebook, text width and kernels (and any
    further GeneratorConfig fields)."""
    return dataclasses.replace(
        get_preset(G.PRESETS, size),
        codebook_size=codebook,
        d_text=d_text,
        compute_dtype=dtype,
        attention_impl=attention,
        remat=remat,
        **fields,
    )


def peak_flops(peak_tflops: float | None) -> float | None:
    """Per-device peak FLOP/s: the given TFLOP/s, else the H100 bf16 peak on GPU, else None (no MFU)."""
    if peak_tflops:
        return peak_tflops * 1e12
    return H100_BF16_PEAK if jax.default_backend() == "gpu" else None


def sample_call(
    params, cfg: G.GeneratorConfig, batch: int, text_len: int, n_tokens: int, cfg_scale: float, **sample_kw
):
    """(call, compile seconds): call(seed) samples `batch` rows of exactly n_tokens tokens and waits for
    them, with the program already compiled. sample_kw: further SampleConfig fields (tokens_per_iter,
    early_exit). Each call gets an int seed, as `generate` passes one (the key is made inside the
    sampler's program, not by an eager op)."""
    rng = np.random.default_rng(1)
    states = jnp.asarray(rng.normal(size=(batch, text_len, cfg.d_text)).astype(np.float32))
    mask = jnp.ones((batch, text_len), bool)
    sc = S.SampleConfig(max_len=n_tokens, min_len=n_tokens, temperature=1.0, cfg_scale=cfg_scale, **sample_kw)

    def call(seed: int):
        toks, lens = S.sample(seed, params, cfg, states, mask, sc)
        np.asarray(toks)
        return lens

    t = time.perf_counter()
    lens = call(0)
    compile_s = time.perf_counter() - t
    assert int(np.min(np.asarray(lens))) == n_tokens
    return call, compile_s


def bench_sample(
    params,
    cfg: G.GeneratorConfig,
    batch: int,
    text_len: int,
    n_tokens: int,
    cfg_scale: float,
    repeats: int,
    trace_dir: str | None = None,
    **sample_kw,
) -> tuple[float, float]:
    """(median seconds per call, compile seconds) for `batch` rows of exactly n_tokens tokens
    (`sample_call`). trace_dir: one more call after the timed ones, under `jax.profiler.trace` (perfetto
    trace kept)."""
    call, compile_s = sample_call(params, cfg, batch, text_len, n_tokens, cfg_scale, **sample_kw)
    times = []
    for i in range(repeats):
        t = time.perf_counter()
        call(i + 1)
        times.append(time.perf_counter() - t)
    if trace_dir:
        with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
            call(repeats + 1)
    return statistics.median(times), compile_s


def run_size(size: str, args) -> dict:
    head = {k: v for k, v in (("head_pad", args.head_pad), ("head_grad", args.head_grad)) if v is not None}
    model = model_config(size, args.codebook, args.d_text, args.dtype, args.attention, args.remat, **head)
    attention = G.resolve_attention(model)
    cfg = TR.TrainConfig(batch=args.batch, fsdp=args.fsdp, model=model)
    n_params = count_params(jax.eval_shape(lambda: G.init_generator(jax.random.key(0), model)))
    tr = bench_train(cfg, args.text_len, args.motion_len, args.steps, args.warmup)
    t_all = args.text_len + 1 + args.motion_len
    flops = G.train_flops(model, args.batch, args.text_len, args.motion_len)
    peak = peak_flops(args.peak_tflops)
    mfu = flops / tr["step_s"] / (peak * tr["devices"]) if peak else None
    params = tr.pop("state")["params"]
    train = dict(
        size=size,
        params=n_params,
        mfu=None if mfu is None else round(mfu, 4),
        train_tokens_per_s=round(args.batch * t_all / tr["step_s"]),
        step_ms=round(tr["step_s"] * 1e3, 2),
        batch=args.batch,
        head_pad=model.head_pad,
        head_grad=model.head_grad,
    )
    if args.train_only:
        return train
    lat, lat_compile = bench_sample(params, model, 1, args.text_len, args.sample_len, 1.0, args.repeats)
    lat_cfg, _ = bench_sample(params, model, 1, args.text_len, args.sample_len, 3.0, args.repeats)
    thr, thr_compile = bench_sample(
        params, model, args.sample_batch, args.text_len, args.sample_len, 1.0, max(2, args.repeats // 2)
    )
    run = results.run_header(preset=f"{size} {args.tag}".strip())
    run.update(
        **train,
        train_motion_tokens_per_s=round(args.batch * (args.motion_len + 1) / tr["step_s"]),
        latency_75_tokens_ms=round(lat * 1e3, 2),
        latency_75_tokens_cfg_ms=round(lat_cfg * 1e3, 2),
        sample_tokens_per_s_b256=round(args.sample_batch * args.sample_len / thr),
        train_tflops_per_s=round(flops / tr["step_s"] / 1e12, 2),
        devices=tr["devices"],
        text_len=args.text_len,
        motion_len=args.motion_len,
        sample_len=args.sample_len,
        sample_batch=args.sample_batch,
        codebook=args.codebook,
        compute_dtype=str(jnp.dtype(G.compute_dtype(model))),
        attention=attention,
        remat=args.remat,
        fsdp=args.fsdp,
        compile_s={
            "train": round(tr["compile_s"], 1),
            "sample_b1": round(lat_compile, 1),
            "sample_batch": round(thr_compile, 1),
        },
        final_loss=round(tr["loss"], 4),
        note="mfu: exact matmul FLOPs (transformer.train_flops) over peak; latency: median of whole sampler calls",
    )
    return run


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", nargs="+", default=["44M", "343M"], help=f"any of {', '.join(G.PRESETS)}")
    p.add_argument("--codebook", type=int, default=15360, help="motion codes (15360 = FSQ 2^14, ScaMo's sizes)")
    p.add_argument("--d-text", type=int, default=384)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--text-len", type=int, default=32)
    p.add_argument("--motion-len", type=int, default=95)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--sample-len", type=int, default=75)
    p.add_argument("--sample-batch", type=int, default=256)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--dtype", default="auto", choices=["auto", "float32", "bfloat16"])
    p.add_argument(
        "--attention",
        default="auto",
        choices=["auto", "xla", "cudnn"],
        help="training attention; auto = cudnn on GPU in bf16, else xla",
    )
    p.add_argument(
        "--remat",
        default="dots",
        choices=["none", "dots", "dots_attn", "full"],
        help="dots: keep matmul outputs, recompute the rest (fastest measured at 343M); "
        "dots_attn: also keep the cuDNN attention forward",
    )
    p.add_argument(
        "--head-pad", type=int, default=None, help="GeneratorConfig.head_pad (default: the model's, 128; 0: off)"
    )
    p.add_argument(
        "--head-grad",
        default=None,
        choices=["compute", "autodiff"],
        help="GeneratorConfig.head_grad (default: the model's, compute)",
    )
    p.add_argument("--fsdp", action="store_true")
    p.add_argument("--peak-tflops", type=float, default=None, help="per-device peak (default: 989 on GPU)")
    p.add_argument(
        "--tag",
        default="",
        help="appended to the results preset (SIZE TAG), so a run at other settings "
        "(another --batch) is kept beside the default one",
    )
    p.add_argument("--train-only", action="store_true", help="time training only and print it (never recorded)")
    p.add_argument("--no-record", action="store_true", help="print only, do not write results/")
    args = p.parse_args(argv)
    for size in args.size:
        run = run_size(size, args)
        if args.train_only:
            print(run, flush=True)
            continue
        path = None if args.no_record else results.record_run("bench_generator.json", run)
        mfu = "n/a" if run["mfu"] is None else f"{100 * run['mfu']:.1f}%"
        print(
            f"{size}: {run['params'] / 1e6:.1f}M params  train {run['train_tokens_per_s']:,} tok/s "
            f"({run['step_ms']} ms/step, {run['train_tflops_per_s']} TFLOP/s, MFU {mfu})  "
            f"75 tokens b1 {run['latency_75_tokens_ms']} ms (cfg {run['latency_75_tokens_cfg_ms']} ms)  "
            f"b{run['sample_batch']} {run['sample_tokens_per_s_b256']:,} tok/s  compile {run['compile_s']}"
            + (f"  -> {path}" if path else ""),
            flush=True,
        )


if __name__ == "__main__":
    main()
