"""Decode matrix-vector products, one layer product at a time: XLA's against `kernels.matvec` tilings.

Command:   python -m experiments.probes.matvec [--size 343M] [--rows 1] [--budget-s 120] [--out ...]
Writes:    --out (default results/matvec_probe.json) through `jaxschur.results.record_run`: per product
           of one decoder layer (wqkv with the attention RMSNorm, wo with the residual, w_in with the
           MLP RMSNorm, w_out with SwiGLU and the residual) and per variant ("xla", then
           `kernels.Tiling`s), microseconds per call and the weight bytes streamed per second.
           --tilings-out FILE: the fastest tiling per product, for $JAXSCHUR_MATVEC_TILINGS (kernels.py).

Each variant is one jitted program of L independent calls, each over its own weight copy (at least
200 MB of weights in all, so the L2 cache holds none of them between calls, as in a real decoding
step); the program runs --calls times back to back and the wall time is divided by calls x L, so
the figure is the kernel plus its share of launch gaps. The kernel's output is checked against the
XLA product on the first copy. The budget cuts from the end of the variant list, which is ordered by
how likely a variant is to win and taken round-robin over the products. On CPU (interpreted
kernels) it runs only as a smoke test (--smoke).
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import math
import statistics
import sys
import time
from pathlib import Path

from jaxschur import results


def products(size: str) -> dict[str, dict]:
    """The four products of one layer of a named generator size: w_t shape and the fused extras."""
    from jaxschur.generate import transformer as T

    cfg = T.PRESETS[size]
    d, hk, f = cfg.d_model, cfg.n_heads * cfg.head_dim, cfg.ffn_dim
    return {
        "wqkv": {"n": 3 * hk, "d": d, "norm": True},
        "wo": {"n": d, "d": hk, "residual": True},
        "w_in": {"n": 2 * f, "d": d, "norm": True},
        "w_out": {"n": d, "d": f, "swiglu": True, "residual": True},
    }


def tilings(n: int, d: int, smoke: bool = False) -> list:
    """Candidate `Tiling`s for w_t (n, d), most promising first: per-chunk reduction (small register
    footprint) with tiles of 2K-16K elements, straight-line chunks with 4 and 8 warps, then the loop;
    the default tiling first, as the reference kernel."""
    from jaxschur.generate import kernels as K

    if smoke:
        return [K.Tiling(8, 16, reduce="chunk", unroll=True), K.default_tiling((n, d))]
    out = []
    for elems, bk in itertools.product((8192, 16384, 4096, 2048), (1024, 512, 256, 128)):
        bn = elems // bk
        if bn < 1 or n % bn or d % bk or n // bn < 64 or (bk == 128 and d % 256 == 0):
            continue
        out += [K.Tiling(bn, bk, "chunk", True, 4), K.Tiling(bn, bk, "chunk", True, 8)]
        if d // bk > 1:
            out.append(K.Tiling(bn, bk, "chunk", False, 4, 3))
    default = K.default_tiling((n, d))
    return ([default] if default else []) + [t for t in out if t != default]


def _name(tiling) -> str:
    if tiling is None:
        return "xla"
    return (
        f"bn{tiling.bn}_bk{tiling.bk}_{tiling.reduce}{'_unroll' if tiling.unroll else ''}"
        f"_w{tiling.num_warps or 'd'}_s{tiling.num_stages or 'd'}"
    )


def _dtype():
    """The decode's weight dtype: bfloat16 on a GPU, float32 elsewhere (the interpreted smoke run)."""
    import jax
    import jax.numpy as jnp

    return jnp.bfloat16 if jax.default_backend() == "gpu" else jnp.float32


def measure(spec: dict, rows: int, tiling, copies: int, calls: int, repeats: int, seed: int = 0) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxschur.generate import kernels as K

    n, d = spec["n"], spec["d"]
    dt = _dtype()
    keys = jax.random.split(jax.random.key(seed), copies + 3)
    ws = [jax.random.normal(k, (n, d), dt) * d**-0.5 for k in keys[:copies]]
    x = jax.random.normal(keys[-1], (rows, 2 * d if spec.get("swiglu") else d), dt)
    kw = {"swiglu": bool(spec.get("swiglu"))}
    extra = {
        "norm": jax.random.normal(keys[-2], (d,), jnp.float32) if spec.get("norm") else None,
        "residual": jax.random.normal(keys[-3], (rows, n), dt) if spec.get("residual") else None,
    }
    impl = "xla" if tiling is None else "pallas"

    @jax.jit
    def run(x, ws, extra):
        return [K.matvec(impl, x, w, tiling=tiling, **extra, **kw) for w in ws]

    t0 = time.perf_counter()
    out = jax.block_until_ready(run(x, ws, extra))
    compile_s = time.perf_counter() - t0
    ref = K.matvec("xla", x, ws[0], **extra, **kw)
    err = float(
        jnp.max(jnp.abs(out[0].astype(jnp.float32) - ref.astype(jnp.float32)))
        / (jnp.max(jnp.abs(ref.astype(jnp.float32))) + 1e-30)
    )
    per_call = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(calls):
            out = run(x, ws, extra)
        jax.block_until_ready(out)
        per_call.append((time.perf_counter() - t) / (calls * copies) * 1e6)
    us = statistics.median(per_call)
    wbytes = n * d * np.dtype(dt).itemsize
    return {
        "us_per_call": round(us, 2),
        "weight_tb_per_s": round(wbytes / (us * 1e-6) / 1e12, 3),
        "rel_err": round(err, 5),
        "compile_s": round(compile_s, 2),
    }


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", default="343M")
    p.add_argument("--rows", type=int, nargs="+", default=[1])
    p.add_argument("--only", nargs="+", default=None, help="products to run (default: all four)")
    p.add_argument("--calls", type=int, default=20)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--min-bytes", type=float, default=200e6, help="weight bytes over all copies")
    p.add_argument("--budget-s", type=float, default=120.0)
    p.add_argument("--smoke", action="store_true", help="CPU: two tilings, 2 copies, 1 call")
    p.add_argument("--out", default=str(results.RESULTS_DIR / "matvec_probe.json"))
    p.add_argument(
        "--tilings-out",
        default=None,
        help="write the fastest tiling of each product (first --rows) as kernels.TILINGS_ENV's JSON file",
    )
    args = p.parse_args(argv)

    import numpy as np

    start = time.perf_counter()
    prods = products(args.size)
    lists = {
        (name, rows): [None] + tilings(spec["n"], spec["d"], args.smoke)
        for rows in args.rows
        for name, spec in prods.items()
        if args.only is None or name in args.only
    }
    # round-robin over the products, so that a budget cut leaves each with its likeliest variants
    todo = [
        (name, rows, ts[i])
        for i in range(max(map(len, lists.values())))
        for (name, rows), ts in lists.items()
        if i < len(ts)
    ]
    rows_out = []
    for name, rows, tiling in todo:
        if time.perf_counter() - start > args.budget_s:
            rows_out.append({"product": name, "rows": rows, "variant": _name(tiling), "status": "skipped (budget)"})
            continue
        spec = prods[name]
        itemsize = np.dtype(_dtype()).itemsize
        copies = 2 if args.smoke else max(8, math.ceil(args.min_bytes / (spec["n"] * spec["d"] * itemsize)))
        row = {
            "product": name,
            "rows": rows,
            "variant": _name(tiling),
            "n": spec["n"],
            "d": spec["d"],
            "copies": copies,
            "tiling": None if tiling is None else dataclasses.asdict(tiling),
        }
        try:
            row.update(
                measure(spec, rows, tiling, copies, 1 if args.smoke else args.calls, 1 if args.smoke else args.repeats),
                status="ok",
            )
        except Exception as e:  # noqa: BLE001 - a tiling Triton rejects is a result, not a crash
            row.update(status="error", error=f"{type(e).__name__}: {str(e)[:400]}")
        rows_out.append(row)
        print(
            f"  {name:6s} r{rows} {row['variant']:34s} {row.get('us_per_call', '-'):>8} us "
            f"{row.get('weight_tb_per_s', '-'):>6} TB/s err {row.get('rel_err', '-')} {row['status']}",
            file=sys.stderr,
            flush=True,
        )
    best = {}
    for r in rows_out:
        if r["status"] == "ok" and r["rel_err"] < 2e-2:
            key = f"{r['product']}/r{r['rows']}"
            if key not in best or r["us_per_call"] < best[key]["us_per_call"]:
                best[key] = {"variant": r["variant"], "us_per_call": r["us_per_call"]}
    if args.tilings_out:
        fastest = {}  # the fastest kernel tiling per product (even where XLA's product is faster)
        for r in rows_out:
            if r["rows"] == args.rows[0] and r["status"] == "ok" and r["tiling"] and r["rel_err"] < 2e-2:
                key = f"{r['n']}x{r['d']}"
                if key not in fastest or r["us_per_call"] < fastest[key]["us_per_call"]:
                    fastest[key] = r
        chosen = {key: r["tiling"] for key, r in fastest.items()}
        Path(args.tilings_out).write_text(json.dumps(chosen, indent=1))
        print(f"wrote {args.tilings_out}: {chosen}", file=sys.stderr)
    run = results.run_header(
        preset=f"{args.size} rows={','.join(map(str, args.rows))}" + (" smoke" if args.smoke else ""),
        device=results.device_name(),
    )
    run.update(
        size=args.size,
        variants=rows_out,
        best=best,
        wall_s=round(time.perf_counter() - start, 1),
        calls=args.calls,
        repeats=args.repeats,
    )
    out = Path(args.out)
    path = results.record_run(out.name, run, results_dir=out.parent)
    print(f"wrote {path}; best: {best}", file=sys.stderr)


if __name__ == "__main__":
    main()
