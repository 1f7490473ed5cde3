"""Batch-1 decode latency by how many kernels a layer's token takes (`transformer.decode_fusion`), in one
process side by side: XLA's products, 5 (fused matvecs + attention), 4 (one MLP kernel), 3 (also the
output projection inside the attention kernel); then the MLP kernel's tilings at 3 kernels, and the
same width at fewer layers, which splits the latency into a per-layer part and a fixed part
(prefill, head, sampling).

Command:   python -m experiments.decode_fusion                        (one GPU, ~1.5 min)
           python -m experiments.decode_fusion --size mu --layers 1 2 --sample-len 6 --repeats 2   (CPU smoke)
Expected:  one H200 (2026-12-13, tree 0084b84, the same calls run inline): XLA 92.3 ms, 5 kernels 58.6,
           4 kernels 55.9, 3 kernels 54.7 ms for 75 tokens; 3 kernels at 1 / 12 / 24 layers 9.8 / 32.1 /
           53-54.7 ms, so ~27 us per layer and token and ~8 ms fixed. The MLP tilings have not been
           measured (that inline run reused one compiled program for all of them; this script clears
           JAX's caches between tilings).
Writes:    results/decode_fusion.json (preset = size): rows [{variant, layers, latency_75_tokens_ms}].
"""

from __future__ import annotations

import argparse
import dataclasses
import time

from jaxschur import results

LEVELS = {
    "xla": {"attention": "xla", "matvec": "xla"},
    "fused5": {"attention": "pallas", "matvec": "pallas"},
    "fused4": {"attention": "pallas", "matvec": "pallas", "mlp": "pallas"},
    "fused3": {"attention": "pallas", "matvec": "pallas", "mlp": "pallas", "attention_out": "pallas"},
}
MLP_TILINGS = ((16, 256, 256, 4), (16, 256, 256, 8), (32, 128, 128, 4), (32, 128, 128, 8), (8, 512, 512, 4),
               (64, 64, 64, 8))


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", default="343M")
    p.add_argument("--codebook", type=int, default=15360)
    p.add_argument("--d-text", type=int, default=384)
    p.add_argument("--text-len", type=int, default=32)
    p.add_argument("--sample-len", type=int, default=75)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--layers", type=int, nargs="*", default=[1, 12], help="fewer layers, same width (fused3, fused5)")
    p.add_argument("--no-tilings", action="store_true")
    p.add_argument("--no-record", action="store_true")
    args = p.parse_args(argv)

    import jax

    import experiments.bench_generator as BG
    from jaxschur.generate import kernels as K
    from jaxschur.generate import transformer as G

    start = time.perf_counter()
    rows = []

    def bench(model, params, variant, **extra):
        med, compile_s = BG.bench_sample(params, model, 1, args.text_len, args.sample_len, 1.0, args.repeats,
                                         min_rows=1, **LEVELS[variant.split("/")[0]])
        row = {"variant": variant, "layers": model.n_layers, "latency_ms": round(med * 1e3, 2),
               "compile_s": round(compile_s, 1), **extra}
        print(row, flush=True)
        rows.append(row)

    model = BG.model_config(args.size, args.codebook, args.d_text)
    params = jax.jit(G.init_generator, static_argnums=1)(jax.random.key(0), model)
    for level in LEVELS:
        bench(model, params, level)
    if not args.no_tilings:
        default = K.default_mlp_tiling
        try:
            for t in MLP_TILINGS:
                if not K.MlpTiling(*t).fits(model.ffn_dim, model.d_model):
                    continue
                K.default_mlp_tiling = lambda f, d, t=t: K.MlpTiling(*t)
                jax.clear_caches()  # the sampler's jit would otherwise reuse the program traced with the last tiling
                bench(model, params, f"fused3/mlp_bf{t[0]}_bk{t[1]}_bd{t[2]}_w{t[3]}", mlp_tiling=list(t))
        finally:
            K.default_mlp_tiling = default
            jax.clear_caches()
    for n in args.layers:
        small = dataclasses.replace(model, n_layers=n, scan_unroll=1)
        small_params = jax.jit(G.init_generator, static_argnums=1)(jax.random.key(0), small)
        for level in ("fused3", "fused5"):
            bench(small, small_params, level)

    run = results.run_header(preset=args.size, device=results.device_name())
    run.update(size=args.size, sample_len=args.sample_len, repeats=args.repeats, rows=rows,
               wall_s=round(time.perf_counter() - start, 1))
    if not args.no_record:
        print(f"wrote {results.record_run('decode_fusion.json', run)}")
    return run


if __name__ == "__main__":
    main()
