"""Batch-1 decode latency by how many kernels a layer's token takes (`transformer.decode_fusion`), in one
process side by side: XLA's products, 5 (fused matvecs + attention), 4 (one MLP kernel), 3 (also the
output projection inside the attention kernel); then, at 3 kernels, sweeps of the MLP kernel's tilings,
the qkv product's tilings (each also with the whole weight slice preloaded), the attention_out splits
and the sampler's loop shapes (and the prefill's layers as a loop where the model unrolls them), every
sweep's fastest together
(`--tilings-out` writes them as the file $JAXSCHUR_MATVEC_TILINGS names), and the same width at fewer
layers, which splits the latency into a per-layer part and a fixed part. `--profile` traces fused3 (and
the best) and keeps experiments.probes.trace_summary's summary, idle time binned by gap length. `--lens` times
fused3 at fewer tokens (what a call costs beyond its tokens: the prefill, transfers); `--tag` names a run
under other XLA_FLAGS (its preset is "SIZE TAG", the flags kept in the run).

Command:   python -m experiments.probes.decode_fusion --profile                 (one GPU, ~4-5 min)
           python -m experiments.probes.decode_fusion --profile --levels fused3 --sweeps mlp qkv --max-tilings 3 --layers
                                                                          (a short slot, ~2 min)
           python -m experiments.probes.decode_fusion --size mu --layers 1 --sample-len 3 --repeats 1 --no-record  (CPU smoke)
Expected:  one H100 (2026-12-13, tree 8a37d62): XLA 91.9 ms, 3 kernels 53.1 ms for 75 tokens (the traced
           device is busy ~50 ms, half of it in the MLP kernel, ~14.7 us a layer); every tiling,
           preload and split within 51.3-54.5 ms (noise), 4 hidden units a program 62-74;
           fused3 at 1 / 25 tokens 7.0 / 21.5 ms: ~0.61 ms a token, ~6.4 ms a call. The one-program
           call (tree dfc1416) on an H200: 1 token 6.27 -> 4.08 ms, 75 tokens 49.06 -> 46.55 ms.
           `--sweeps loops --interleave 30` adds the loop shapes timed round-robin beside the default
           (rows fused3/interleaved/NAME with the median per-round ratio to the default). One H100
           (2026-12-21, 40 rounds): default 49.5 ms; k3 0.976, k5 0.970, fixed_k1 and fixed_k5 0.960.
Writes:    results/decode_fusion.json (preset = size): rows [{variant, layers, latency_ms, ...}].
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import tempfile
import time

from jaxschur import results

LEVELS = {  # each level names every switch (SampleConfig's defaults are "auto", i.e. the most fused)
    "xla": {"attention": "xla", "matvec": "xla", "mlp": "xla", "attention_out": "xla"},
    "fused5": {"attention": "pallas", "matvec": "pallas", "mlp": "xla", "attention_out": "xla"},
    "fused4": {"attention": "pallas", "matvec": "pallas", "mlp": "pallas", "attention_out": "xla"},
    "fused3": {"attention": "pallas", "matvec": "pallas", "mlp": "pallas", "attention_out": "pallas"},
}
# MlpTiling's fields (bf, bk, bd, warps[, stages, prefetch, preload])
MLP_TILINGS = (
    (8, 512, 512, 4),
    (8, 512, 512, 4, None, True, True),
    (4, 1024, 1024, 4),
    (4, 512, 512, 4),
    (4, 1024, 1024, 4, None, True, True),
    (4, 512, 512, 2),
    (8, 1024, 1024, 4, None, True, True),
    (8, 512, 512, 8, None, True, True),
    (16, 256, 256, 4),
)
# Tiling's fields (bn, bk, reduce, unroll, warps[, stages, preload]) for the qkv product
QKV_TILINGS = (
    (4, 512, "chunk", True, 4),
    (4, 512, "chunk", True, 4, None, True),
    (8, 256, "chunk", True, 8, None, True),
    (2, 1024, "chunk", True, 2, None, True),
)
SWEEPS = ("mlp", "qkv", "split", "loops")
SPLITS = (4, 8, 16)  # the attention_out kernel's column blocks per head
LENS = (1, 25)  # fused3 at fewer tokens: the per-call part (prefill, transfers) apart from the per-token part
LOOPS = {
    "k3": {"tokens_per_iter": 3},
    "k5": {"tokens_per_iter": 5},
    "fixed_k1": {"early_exit": False},
    "fixed_k5": {"early_exit": False, "tokens_per_iter": 5},
}  # the sampler's loop (SampleConfig)


@contextlib.contextmanager
def patched(obj, name: str, value):
    """obj.name = value for the block, with JAX's caches cleared on the way in and out (the sampler's
    jit would otherwise reuse the program traced before)."""
    import jax

    old = getattr(obj, name)
    setattr(obj, name, value)
    jax.clear_caches()
    try:
        yield
    finally:
        setattr(obj, name, old)
        jax.clear_caches()


def _name(tiling) -> str:
    """A short variant name from a tiling's fields that differ from the dataclass defaults."""
    short = {"num_warps": "w", "num_stages": "s", "reduce": "", "unroll": "unroll", "prefetch": "pre", "preload": "all"}
    parts = []
    for f in dataclasses.fields(tiling):
        v = getattr(tiling, f.name)
        if v == f.default:
            continue
        key = short.get(f.name, f.name)
        parts.append(key if v is True else f"{key}{v}")
    return "_".join(parts)


def _with_default(tilings: list, default, **loads) -> list:
    """tilings, then the model's default tiling as it is and with `loads` set, each once (so a model
    none of the listed tilings fits still sweeps the load order)."""
    out = list(tilings)
    if default is not None:
        out += [default, dataclasses.replace(default, **loads)]
    return list(dict.fromkeys(out))


def _keep(best: dict, sweep: str, row: dict, tiling) -> None:
    if "latency_ms" in row and (sweep not in best or row["latency_ms"] < best[sweep][0]):
        best[sweep] = (row["latency_ms"], row, tiling)


def _interleaved(model, params, variants: dict, rounds: int, args) -> list[dict]:
    """fused3 with each variant's SampleConfig fields, all compiled first, then one call of each per
    round (the order rotated every round): per variant the median latency and the median of its
    per-round ratio to the first variant's (paired, so clock and thermal drift cancel)."""
    import statistics

    import experiments.bench.generator as BG

    calls, compile_s = {}, {}
    for name, kw in variants.items():
        calls[name], compile_s[name] = BG.sample_call(
            params, model, 1, args.text_len, args.sample_len, 1.0, **LEVELS["fused3"], **kw
        )
    names = list(variants)
    times = {n: [] for n in names}
    for r in range(rounds):
        for n in names[r % len(names) :] + names[: r % len(names)]:
            t = time.perf_counter()
            calls[n](r + 1)
            times[n].append(time.perf_counter() - t)
    base = times[names[0]]
    out = []
    for n in names:
        row = {
            "variant": f"fused3/interleaved/{n}",
            "layers": model.n_layers,
            "loop": variants[n],
            "latency_ms": round(statistics.median(times[n]) * 1e3, 2),
            "min_ms": round(min(times[n]) * 1e3, 2),
            "rounds": rounds,
            f"ratio_to_{names[0]}": round(statistics.median(t / b for t, b in zip(times[n], base)), 4),
            "compile_s": round(compile_s[n], 1),
        }
        print(row, flush=True)
        out.append(row)
    return out


def _profile_row(summary: dict, top: int = 12) -> dict:
    """The device part of a trace summary, trimmed for the results file."""
    out = {}
    for dev, s in summary.items():
        out[dev] = {k: s[k] for k in ("span_us", "busy_us", "idle_us", "busy_frac", "events", "gaps") if k in s}
        out[dev]["top"] = s["top"][:top]
    return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", default="343M")
    p.add_argument("--codebook", type=int, default=15360)
    p.add_argument("--d-text", type=int, default=384)
    p.add_argument("--text-len", type=int, default=32)
    p.add_argument("--sample-len", type=int, default=75)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--layers", type=int, nargs="*", default=[1, 12], help="fewer layers, same width (fused3, fused5)")
    p.add_argument(
        "--sweeps",
        nargs="*",
        default=list(SWEEPS),
        choices=SWEEPS,
        help="at 3 kernels: the MLP kernel's tilings, the qkv product's, the attention_out splits, "
        "the sampler's loop shapes; then the fastest of each together",
    )
    p.add_argument(
        "--profile",
        action="store_true",
        help="also trace fused3 (full depth and the first --layers) "
        "and keep experiments.probes.trace_summary's summary in the row",
    )
    p.add_argument("--levels", nargs="*", default=list(LEVELS), choices=list(LEVELS), help="fusion levels to time")
    p.add_argument("--max-tilings", type=int, default=None, help="only the first N listed tilings of each sweep")
    p.add_argument(
        "--tilings-out",
        default=None,
        help="write every sweep's fastest tiling as the JSON file $JAXSCHUR_MATVEC_TILINGS names (kernels.TILINGS_ENV)",
    )
    p.add_argument(
        "--lens",
        type=int,
        nargs="*",
        default=list(LENS),
        help="also fused3 at these token counts (the per-call part of the latency)",
    )
    p.add_argument("--tag", default="", help="appended to the results preset (a run under other XLA_FLAGS)")
    p.add_argument(
        "--interleave",
        type=int,
        default=0,
        metavar="ROUNDS",
        help="with --sweeps loops: also time the default loop and every loop shape round-robin, one "
        "call of each per round for ROUNDS rounds (order rotated), so drift hits all alike",
    )
    p.add_argument("--no-record", action="store_true")
    args = p.parse_args(argv)

    import jax

    import experiments.bench.generator as BG
    from experiments.probes import trace_summary as TS
    from jaxschur.generate import kernels as K
    from jaxschur.generate import transformer as G

    start = time.perf_counter()
    rows = []

    def bench(model, params, variant, sample_kw=None, trace=False, **extra):
        try:
            _bench(model, params, variant, sample_kw, trace, **extra)
        except Exception as e:  # noqa: BLE001 - a tiling Triton refuses: recorded, the sweep goes on
            row = {
                "variant": variant,
                "layers": model.n_layers,
                "error": f"{type(e).__name__}: {str(e)[:300]}",
                **extra,
            }
            print(row, flush=True)
            rows.append(row)

    def _bench(model, params, variant, sample_kw, trace, n_tokens=None, **extra):
        with tempfile.TemporaryDirectory() as trace_dir:
            med, compile_s = BG.bench_sample(
                params,
                model,
                1,
                args.text_len,
                n_tokens or args.sample_len,
                1.0,
                args.repeats,
                trace_dir=trace_dir if trace else None,
                min_rows=1,
                **LEVELS[variant.split("/")[0]],
                **(sample_kw or {}),
            )
            row = {
                "variant": variant,
                "layers": model.n_layers,
                "latency_ms": round(med * 1e3, 2),
                "compile_s": round(compile_s, 1),
                **extra,
            }
            if trace:
                on_gpu = jax.default_backend() == "gpu"
                row["profile"] = _profile_row(TS.summarise(trace_dir, "/device:GPU" if on_gpu else "/host:CPU"))
                if on_gpu and n_tokens:  # a short call: where the host's part of it goes as well
                    row["host_profile"] = _profile_row(TS.summarise(trace_dir, "/host:CPU"), top=20)
        print({k: v for k, v in row.items() if k != "profile"}, flush=True)
        rows.append(row)

    model = BG.model_config(args.size, args.codebook, args.d_text)
    params = jax.jit(G.init_generator, static_argnums=1)(jax.random.key(0), model)
    for level in args.levels:
        bench(model, params, level)
    listed = lambda table: table[: args.max_tilings]  # noqa: E731
    if args.profile:
        bench(model, params, "fused3/profile", trace=True)
    if "loops" in args.sweeps:
        for name, kw in LOOPS.items():
            bench(model, params, f"fused3/{name}", sample_kw=kw, loop=kw)
        if args.interleave:
            rows.extend(_interleaved(model, params, {"default": {}, **LOOPS}, args.interleave, args))
        if model.scan_unroll != 1:  # the prefill's layers as a loop (one small graph) instead of straight-line code
            bench(dataclasses.replace(model, scan_unroll=1), params, "fused3/prefill_scan", prefill_unroll=1)
    best = {}  # sweep -> (latency, row, tiling) of its fastest tiling
    # the swept tiling replaces the default itself, so a $JAXSCHUR_MATVEC_TILINGS file does not shadow it
    mlp_patch = lambda tiling: patched(K, "default_mlp_tiling", lambda f, d: tiling)  # noqa: E731
    default = K.default_tiling
    tiling_patch = lambda table: patched(K, "default_tiling", lambda shape: table.get(tuple(shape)) or default(shape))  # noqa: E731
    if "mlp" in args.sweeps:
        for tiling in _with_default(
            [K.MlpTiling(*t) for t in listed(MLP_TILINGS)],
            K.default_mlp_tiling(model.ffn_dim, model.d_model),
            prefetch=True,
            preload=True,
        ):
            if tiling.fits(model.ffn_dim, model.d_model):
                with mlp_patch(tiling):
                    bench(model, params, f"fused3/mlp_{_name(tiling)}", mlp_tiling=list(dataclasses.astuple(tiling)))
                _keep(best, "mlp", rows[-1], tiling)
    shapes = {
        "qkv": (3 * model.n_heads * model.head_dim, model.d_model),  # the matvec product a fused3 token runs
        "mlp": ("mlp", model.ffn_dim, model.d_model),
    }  # the tilings file's keys (kernels._tuned)
    if "qkv" in args.sweeps:
        shape = shapes["qkv"]
        for tiling in _with_default(
            [K.Tiling(*t) for t in listed(QKV_TILINGS)], K.default_tiling(shape), unroll=True, preload=True
        ):
            if tiling.fits(shape):
                with tiling_patch({shape: tiling}):
                    bench(model, params, f"fused3/qkv_{_name(tiling)}", qkv_tiling=list(dataclasses.astuple(tiling)))
                _keep(best, "qkv", rows[-1], tiling)
    chosen = {shapes[k]: t for k, (_, _, t) in best.items()}
    if len(best) > 1:  # every sweep's fastest together
        mlp = mlp_patch(best["mlp"][2]) if "mlp" in best else contextlib.nullcontext()
        with tiling_patch({k: t for k, t in chosen.items() if k[0] != "mlp"}), mlp:
            bench(
                model,
                params,
                "fused3/best",
                trace=args.profile,
                **{f"{k}_tiling": list(dataclasses.astuple(t)) for k, (_, _, t) in best.items()},
            )
    if args.tilings_out and best:
        import json

        with open(args.tilings_out, "w") as f:
            json.dump(K.tilings_json(chosen), f, indent=1)
        print(f"wrote {args.tilings_out}")
    if "split" in args.sweeps:
        for split in SPLITS:
            if model.d_model % split == 0 and K._is_pow2(model.d_model // split):
                with patched(K, "attention_out_split", lambda h, d, split=split: split):
                    bench(model, params, f"fused3/split{split}", split=split)
    for n in args.lens:
        bench(model, params, f"fused3/len{n}", n_tokens=n, tokens=n)
        if args.profile and n == min(args.lens):  # where a call's fixed part goes
            bench(model, params, f"fused3/len{n}/profile", trace=True, n_tokens=n, tokens=n)
    for i, n in enumerate(args.layers):
        small = dataclasses.replace(model, n_layers=n, scan_unroll=1)
        small_params = jax.jit(G.init_generator, static_argnums=1)(jax.random.key(0), small)
        for level in ("fused3", "fused5"):
            bench(small, small_params, level)
        if args.profile and i == 0:
            bench(small, small_params, "fused3/profile", trace=True)

    run = results.run_header(preset=f"{args.size} {args.tag}".strip(), device=results.device_name())
    run.update(
        size=args.size,
        xla_flags=os.environ.get("XLA_FLAGS", ""),
        sample_len=args.sample_len,
        repeats=args.repeats,
        rows=rows,
        wall_s=round(time.perf_counter() - start, 1),
    )
    if not args.no_record:
        print(f"wrote {results.record_run('decode_fusion.json', run)}")
    return run


if __name__ == "__main__":
    main()
