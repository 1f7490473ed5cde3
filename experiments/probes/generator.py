"""Generator speed probe: which training remat policy / batch and which sampler loop / XLA flags move
343M towards its targets (>= 40% MFU; < 50 ms for 75 tokens at batch 1), measured side by side.

Command:   python -m experiments.probes.generator                              (one H100: every default variant)
           python -m experiments.probes.generator --list                       (the plan and estimates, runs nothing)
           python -m experiments.probes.generator --only 'sample/default/*' train/dots/b256   (a subset; fnmatch
                                                                        or substring; extras included)
           python -m experiments.probes.generator --size mu --batch-div 32 --codebook 1000 --sample-len 20 \
               --repeats 3 --steps 2 --out /tmp/gen_probe.json                        (CPU smoke, every path)
Runtime:   one H100: ~5 min estimated for the default set (~296 s, printed per group before it starts);
           --budget-s (default 280) skips a group when less than 60% of its estimate is left and caps
           each group's timeout at what is left + 20 s, so the command ends by ~5 min (the last group,
           train/none/b512, is the first to go). CPU smoke (mu, 2 cores): ~2 min (~3 on busy cores),
           90% of it subprocess start-up and compiles.
Expected:  baselines (rerun here, same card): train/dots/b256 ~33% MFU, sample/default/b1_while_k1
           ~92 ms, sample/default/cfg_while_k1 ~74 ms (bench_generator, H100, jax 0.11.2). The rest is
           what the probe is for; no result is claimed before it has run.
Writes:    --out (default results/gen_probe.json) through `jaxschur.results.record_run`: one run with
           the shared run header (device taken from a worker, since this parent never initialises
           jax) and "variants": the JSON lines printed on stdout, one per variant, in run order.

Each group of variants runs in its own subprocess (`python -m experiments.probes.generator --worker SPEC`),
so groups can use different XLA_FLAGS (appended to the inherited XLA_FLAGS; an unknown flag aborts
only that worker, which is reported as an error) and each is bounded by a timeout (the process group
is killed; finished variants of the group are kept). A training group is one variant (an OOM must
not poison the next); a sampling group shares one flag set and one set of random 343M params.

Variants (names are GROUP/ITEM; the measurement code is bench_generator's bench_train / bench_sample):
  train/REMAT/bB   remat none | dots (the default) | dots_attn (dots + the cuDNN attention forward's
                   outputs, so the backward does not re-run flash attention) | full, cuDNN attention
                   ("auto" = cuDNN on GPU in bf16, XLA on CPU), batch 256 / 512 x 128 slots (divided by
                   --batch-div); --steps (5) timed steps after --warmup (1); OOM is reported as "oom".
  sample/FLAGS/ITEM  ITEM = b1 (batch 1), cfg (CFG scale 3: batch 2 inside) or b2 (batch 2 without CFG:
                   the H200 ran cfg faster than b1, so is batch 1 itself slow?), _while (early exit,
                   the default sampler) or _fixed (SampleConfig.early_exit=False: a loop of known trip
                   count, which XLA's WhileThunk runs without copying the stop test to the host each
                   iteration), _kK (SampleConfig.tokens_per_iter: K decode steps per loop iteration,
                   so the host round trip happens every K tokens), _pallas (SampleConfig.attention
                   "pallas": each layer's cache write and attention as one fused kernel), _mvpallas
                   (SampleConfig.matvec "pallas": norms, SwiGLU and residuals fused into the layer's
                   four matrix-vector kernels; both in jaxschur/generate/kernels.py; sample/pallas
                   runs b2 with XLA's kernels beside them),
                   _prof (see profile below). 75 tokens, median of --repeats calls.
  FLAGS: default (none); cmdbuf_off (no command buffers: do the default CUDA graphs help?);
         cmdbuf_min1 (the default command types, graphs of any size); cmdbuf_while_unroll (+ WHILE and
         CONDITIONAL commands, --xla_gpu_command_buffer_unroll_loops: a loop of known trip count is
         recorded as one unrolled CUDA graph, openxla/xla#30695, so only with _fixed);
         triton_gemm_off (cuBLAS gemv instead of Triton for the batch-1 matmuls). Extras, run only when
         --only or --all names them: cmdbuf_while (WHILE without unrolling, the earlier slower
         setting), cmdbuf_excl (min1 + --xla_gpu_require_exclusive_lock, cheaper graph updates),
         double_buffer (XLA unrolls a known-trip-count loop by 2), cublaslt, default_k5, profile (b2 and
         b1 with `_prof`: one more call traced, its device time summarised by experiments.probes.trace_summary:
         busy vs idle, the largest kernels), dump_hlo (XLA's
         optimised HLO of the b1 sampler to /tmp/gen_probe_hlo: which kernels one token runs),
         train_dump_hlo (the same for the 343M training step, to /tmp/gen_probe_hlo_train), and
         train/dots/b256_u24 and _u2 (GeneratorConfig.scan_unroll: the layer loop unrolled, so saved
         activations and weights are not sliced out of stacked buffers), _split (split_products: no
         activation-sized pad + add in the backward of the fused q/k/v and gate/up products),
         train_dsfusion (cuBLAS reading dynamic slices in place), train/full/b256,
         train/dots_attn/b512, train/dots/b256_prof (one more step traced and summarised, as profile
         does for sampling).
"""

from __future__ import annotations

import argparse
import dataclasses
import fnmatch
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from jaxschur import results  # stdlib-only at import: this parent must not initialise jax

REPO = Path(__file__).resolve().parents[2]
TAG = "@@gen_probe "  # prefix of a worker's result lines on its stdout

_CMDBUF = "FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN"  # XLA's default command types


@dataclasses.dataclass(frozen=True)
class Train:
    remat: str
    batch: int  # before --batch-div
    attention: str = "auto"
    profile: bool = False  # one more step under jax.profiler.trace, summarised (experiments.probes.trace_summary)
    unroll: int = 1  # GeneratorConfig.scan_unroll
    split: bool = False  # GeneratorConfig.split_products

    def name(self, div: int) -> str:
        u = (f"_u{self.unroll}" if self.unroll != 1 else "") + ("_split" if self.split else "")
        return f"{self.remat}/b{self.batch // div}{u}{'_prof' if self.profile else ''}"


@dataclasses.dataclass(frozen=True)
class Sample:
    rows: str = "b1"  # "b1": batch 1; "cfg": batch 1 with CFG scale 3 (batch 2 inside); "b2": batch 2
    tokens_per_iter: int = 1
    early_exit: bool = True
    profile: bool = False  # one more call under jax.profiler.trace, summarised (experiments.probes.trace_summary)
    attention: str = "xla"  # SampleConfig.attention: "pallas" = the fused decode-attention kernel (its
    #                         default is "auto", pallas on GPU; the probe's baseline variants stay on XLA's)
    matvec: str = "xla"  # SampleConfig.matvec: "pallas" = fused norm / SwiGLU / residual matrix-vector kernels
    mlp: str = "xla"  # SampleConfig.mlp: "pallas" = each layer's MLP as one kernel (with matvec "pallas")
    attention_out: str = "xla"  # SampleConfig.attention_out: "pallas" = wo inside the attention kernel (with mlp too)

    def name(self, div: int = 1) -> str:
        prof = "_prof" if self.profile else ""
        attn = "" if self.attention == "xla" else f"_{self.attention}"
        mv = "" if self.matvec == "xla" else f"_mv{self.matvec}"
        mlp = "" if self.mlp == "xla" else f"_mlp{self.mlp}"
        ao = "" if self.attention_out == "xla" else f"_ao{self.attention_out}"
        return f"{self.rows}_{'while' if self.early_exit else 'fixed'}_k{self.tokens_per_iter}{attn}{mv}{mlp}{ao}{prof}"


@dataclasses.dataclass(frozen=True)
class Group:
    name: str
    items: tuple
    est_s: float  # one H100, start-up and compiles included
    timeout_s: float
    xla_flags: str = ""
    default: bool = True

    @property
    def kind(self) -> str:
        return "train" if isinstance(self.items[0], Train) else "sample"


def _train(
    remat: str,
    batch: int,
    est: float = 23,
    default: bool = True,
    profile: bool = False,
    unroll: int = 1,
    split: bool = False,
    xla_flags: str = "",
    name: str = "train",
) -> Group:
    return Group(
        name, (Train(remat, batch, profile=profile, unroll=unroll, split=split),), est, 120, xla_flags, default=default
    )


B1, CFG = Sample("b1"), Sample("cfg")
B1_FIXED, CFG_FIXED = Sample("b1", early_exit=False), Sample("cfg", early_exit=False)

# the decode kernels per layer (transformer.decode_fusion): 5, 4 (one MLP kernel), 3 (wo inside the attention)
FUSED5 = Sample("b1", attention="pallas", matvec="pallas")
FUSED4 = dataclasses.replace(FUSED5, mlp="pallas")
FUSED3 = dataclasses.replace(FUSED4, attention_out="pallas")
# Priority order: the budget cuts from the end. Estimates: ~9 s start-up (jax, CUDA, params), ~8 s per
# k=1 sampler compile, ~16 s per k=3, ~10 s per training compile (bench_generator's measurements).
GROUPS = (
    Group("sample/default", (B1, CFG, Sample("b2"), B1_FIXED, CFG_FIXED), 70, 180),
    Group(
        "sample/pallas",
        (
            FUSED5,
            FUSED4,
            FUSED3,
            Sample("b2", attention="xla"),
            dataclasses.replace(FUSED5, rows="cfg"),
            dataclasses.replace(FUSED3, rows="cfg"),
            dataclasses.replace(FUSED3, profile=True),
        ),
        90,
        220,
    ),
    _train("dots", 256),
    _train("none", 256),
    _train("dots_attn", 256),
    Group(
        "sample/cmdbuf_while_unroll",
        (B1_FIXED, CFG_FIXED),
        27,
        120,
        f"--xla_gpu_enable_command_buffer={_CMDBUF},WHILE,CONDITIONAL --xla_gpu_graph_min_graph_size=1 "
        "--xla_gpu_command_buffer_unroll_loops=true",
    ),
    Group("sample/triton_gemm_off", (B1, CFG), 25, 100, "--xla_gpu_enable_triton_gemm=false"),
    _train("dots", 512, est=26),
    Group("sample/cmdbuf_off", (B1, CFG), 25, 100, "--xla_gpu_enable_command_buffer="),
    Group(
        "sample/cmdbuf_min1",
        (B1, CFG),
        25,
        100,
        f"--xla_gpu_enable_command_buffer={_CMDBUF} --xla_gpu_graph_min_graph_size=1",
    ),
    _train("none", 512, est=26),
    # extras: only with --only / --all
    Group(
        "sample/cmdbuf_while",
        (B1, B1_FIXED),
        25,
        100,
        f"--xla_gpu_enable_command_buffer={_CMDBUF},WHILE,CONDITIONAL",
        default=False,
    ),
    Group(
        "sample/cmdbuf_excl",
        (B1, B1_FIXED),
        25,
        100,
        f"--xla_gpu_enable_command_buffer={_CMDBUF} --xla_gpu_graph_min_graph_size=1 "
        "--xla_gpu_require_exclusive_lock=true",
        default=False,
    ),
    Group(
        "sample/double_buffer",
        (B1_FIXED, Sample("b1", 3, False)),
        33,
        120,
        "--xla_gpu_enable_while_loop_unrolling=WHILE_LOOP_UNROLLING_DOUBLE_BUFFER",
        default=False,
    ),
    Group("sample/cublaslt", (B1, CFG), 25, 100, "--xla_gpu_enable_cublaslt=true", default=False),
    Group("sample/default_k5", (Sample("b1", 5), Sample("b1", 5, False)), 60, 180, default=False),
    Group("sample/profile", (Sample("b2", profile=True), Sample("b1", profile=True)), 40, 150, default=False),
    Group(
        "sample/dump_hlo",
        (B1,),
        25,
        100,
        "--xla_dump_to=/tmp/gen_probe_hlo --xla_dump_hlo_module_re=_sample_jit",
        default=False,
    ),
    Group(
        "train_dump_hlo",
        (Train("dots", 256),),
        25,
        120,
        "--xla_dump_to=/tmp/gen_probe_hlo_train --xla_dump_hlo_module_re=step_fn",
        default=False,
    ),
    _train("dots", 256, split=True, default=False),
    _train("dots", 256, est=40, unroll=24, default=False),
    _train("dots", 256, est=40, unroll=24, split=True, default=False),
    _train("dots", 256, est=30, unroll=2, default=False),
    _train("dots", 256, default=False, name="train_dsfusion", xla_flags="--xla_gpu_enable_dynamic_slice_fusion=true"),
    _train("full", 256, default=False),
    _train("dots", 256, est=30, default=False, profile=True),
    _train("dots_attn", 512, est=26, default=False),
)


def variant_names(group: Group, div: int) -> list[str]:
    return [f"{group.name}/{item.name(div)}" for item in group.items]


def select(groups, only, run_all: bool, div: int) -> list[Group]:
    """The groups to run, each cut to its chosen items: --only patterns (fnmatch, or substring) over
    every variant name, extras included; else the default groups (every group with --all)."""
    chosen = []
    for g in groups:
        names = variant_names(g, div)
        if only:
            idx = [i for i, n in enumerate(names) if any(fnmatch.fnmatch(n, p) or p in n for p in only)]
        else:
            idx = list(range(len(names))) if (g.default or run_all) else []
        if idx:
            chosen.append(dataclasses.replace(g, items=tuple(g.items[i] for i in idx)))
    return chosen


# ---------------------------------------------------------------------------------------- worker


def _emit(row: dict) -> None:
    print(TAG + json.dumps(row), flush=True)


def _is_oom(err: Exception) -> bool:
    msg = str(err)
    return "RESOURCE_EXHAUSTED" in msg or "out of memory" in msg.lower()


def _peak_gb():
    import jax

    stats = jax.local_devices()[0].memory_stats() or {}
    peak = stats.get("peak_bytes_in_use")
    return None if peak is None else round(peak / 2**30, 2)


def _trace_summary(trace_dir: str, backend: str) -> dict:
    """experiments.probes.trace_summary of a traced call: the GPU's processes, or the host's where there is
    no GPU (the CPU smoke run)."""
    from experiments.probes import trace_summary as TS

    return TS.summarise(trace_dir, "/device:GPU" if backend == "gpu" else "/host:CPU")


def _decode_diff(
    params,
    model,
    attention: str,
    matvec: str,
    text_len: int,
    mlp: str = "xla",
    attention_out: str = "xla",
    rows: int = 2,
) -> dict:
    """One decode step after a prefill (`rows` rows, random text) with XLA's kernels and with the given
    ones, each against a float32 run of the same step: the GPU check that the fused kernels compute
    what XLA does, to within the compute dtype's rounding. Values are max |logits - f32| / max |f32|
    ("xla_err", "fused_err") and between the two ("fused_vs_xla")."""
    import dataclasses

    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxschur.generate import transformer as G

    rng = np.random.default_rng(2)
    states = jnp.asarray(rng.normal(size=(rows, text_len, model.d_text)).astype(np.float32))
    mask = jnp.ones((rows, text_len), bool)
    cache_len = 1 << (text_len + 8 - 1).bit_length()
    f32 = dataclasses.replace(model, compute_dtype="float32")

    def step(m, att, mv, mlp="xla", ao="xla"):
        logits, cache = G.prefill(
            params, m, states, mask, jnp.zeros((rows, 0), jnp.int32), jnp.zeros((rows, 0), bool), cache_len
        )
        tok = jnp.argmax(logits, axis=-1).astype(jnp.int32)
        return G.decode_step(G.prepare_decode(params, m, mv, mlp, ao), m, cache, tok, att, mv, mlp, ao)[0]

    @jax.jit
    def run():
        ref, xla, got = (
            step(f32, "xla", "xla"),
            step(model, "xla", "xla"),
            step(model, attention, matvec, mlp, attention_out),
        )
        rel = lambda a, b: jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(b))  # noqa: E731
        return {"xla_err": rel(xla, ref), "fused_err": rel(got, ref), "fused_vs_xla": rel(got, xla)}

    return {k: round(float(v), 5) for k, v in run().items()}


def worker(spec: dict) -> None:
    import faulthandler

    # a variant that hangs (a Triton compile, a deadlock) shows its Python stacks in the parent's
    # stderr_tail: the parent kills the group at its timeout, which prints nothing by itself
    faulthandler.dump_traceback_later(60, repeat=True, file=sys.stderr)
    """Run one group (spec from the parent) and emit one result line per item."""
    import jax

    from experiments.bench import generator as BG
    from jaxschur.generate import train as TR
    from jaxschur.generate import transformer as G

    a = spec["args"]
    device = results.device_name()
    common = {"device": device, "xla_flags": spec["xla_flags"], "backend": jax.default_backend()}
    if spec["kind"] == "train":
        for name, item in zip(spec["names"], spec["items"], strict=True):
            model = dataclasses.replace(
                BG.model_config(
                    a["size"], a["codebook"], a["d_text"], attention=item["attention"], remat=item["remat"]
                ),
                scan_unroll=item["unroll"],
                split_products=item["split"],
            )
            batch = item["batch"] // a["batch_div"]
            cfg = TR.TrainConfig(batch=batch, model=model)
            row = {
                "name": name,
                "kind": "train",
                **common,
                "remat": item["remat"],
                "unroll": item["unroll"],
                "split": item["split"],
                "batch": batch,
                "attention": G.resolve_attention(model),
            }
            trace_dir = tempfile.mkdtemp(prefix="gen_probe_trace_") if item["profile"] else None
            try:
                tr = BG.bench_train(cfg, a["text_len"], a["motion_len"], a["steps"], a["warmup"], trace_dir=trace_dir)
                if trace_dir:
                    row["profile"] = _trace_summary(trace_dir, common["backend"])
            except Exception as err:  # noqa: BLE001 - an OOM or a compile failure is a result here
                _emit(
                    {
                        **row,
                        "status": "oom" if _is_oom(err) else "error",
                        "error": str(err)[-800:],
                        "peak_gb": _peak_gb(),
                    }
                )
                continue
            finally:
                if trace_dir:
                    shutil.rmtree(trace_dir, ignore_errors=True)
            del tr["state"]
            flops = G.train_flops(model, batch, a["text_len"], a["motion_len"])
            peak = BG.peak_flops(a["peak_tflops"])
            mfu = flops / tr["step_s"] / (peak * tr["devices"]) if peak else None
            _emit(
                {
                    **row,
                    "status": "ok",
                    "mfu": None if mfu is None else round(mfu, 4),
                    "step_ms": round(tr["step_s"] * 1e3, 2),
                    "train_tokens_per_s": round(batch * (a["text_len"] + 1 + a["motion_len"]) / tr["step_s"]),
                    "train_tflops_per_s": round(flops / tr["step_s"] / 1e12, 2),
                    "compile_s": round(tr["compile_s"], 1),
                    "loss": round(tr["loss"], 4),
                    "peak_gb": _peak_gb(),
                    "devices": tr["devices"],
                }
            )
        return
    model = BG.model_config(a["size"], a["codebook"], a["d_text"])
    params = jax.jit(G.init_generator, static_argnums=1)(jax.random.key(0), model)
    for name, item in zip(spec["names"], spec["items"], strict=True):
        row = {
            "name": name,
            "kind": "sample",
            **common,
            "rows": item["rows"],
            "attention": item["attention"],
            "matvec": item["matvec"],
            "mlp": item["mlp"],
            "attention_out": item["attention_out"],
            "tokens_per_iter": item["tokens_per_iter"],
            "early_exit": item["early_exit"],
        }
        trace_dir = tempfile.mkdtemp(prefix="gen_probe_trace_") if item["profile"] else None
        try:
            med, compile_s = BG.bench_sample(
                params,
                model,
                2 if item["rows"] == "b2" else 1,
                a["text_len"],
                a["sample_len"],
                3.0 if item["rows"] == "cfg" else 1.0,
                a["repeats"],
                trace_dir=trace_dir,
                tokens_per_iter=item["tokens_per_iter"],
                early_exit=item["early_exit"],
                attention=item["attention"],
                matvec=item["matvec"],
                mlp=item["mlp"],
                attention_out=item["attention_out"],
                min_rows=1,
            )  # b1 unpadded (the sampler pads to 2 on GPU by default)
            prof = {}
            if item["attention"] != "xla" or item["matvec"] != "xla":
                prof["logits_rel"] = _decode_diff(
                    params,
                    model,
                    item["attention"],
                    item["matvec"],
                    a["text_len"],
                    item["mlp"],
                    item["attention_out"],
                    1 if item["rows"] == "b1" else 2,
                )
            if trace_dir:
                prof["profile"] = _trace_summary(trace_dir, common["backend"])
        except Exception as err:  # noqa: BLE001
            _emit({**row, "status": "oom" if _is_oom(err) else "error", "error": str(err)[-800:]})
            continue
        finally:
            if trace_dir:
                shutil.rmtree(trace_dir, ignore_errors=True)
        _emit(
            {
                **row,
                "status": "ok",
                "latency_ms": round(med * 1e3, 2),
                "per_token_ms": round(med * 1e3 / a["sample_len"], 3),
                "compile_s": round(compile_s, 1),
                "sample_len": a["sample_len"],
                **prof,
            }
        )


# ---------------------------------------------------------------------------------------- parent


def run_group(group: Group, names: list[str], args, timeout: float) -> list[dict]:
    spec = {
        "kind": group.kind,
        "xla_flags": group.xla_flags,
        "names": names,
        "items": [dataclasses.asdict(i) for i in group.items],
        "args": {
            k: getattr(args, k)
            for k in (
                "size",
                "codebook",
                "d_text",
                "text_len",
                "motion_len",
                "steps",
                "warmup",
                "sample_len",
                "repeats",
                "batch_div",
                "peak_tflops",
            )
        },
    }
    env = dict(os.environ)
    env["XLA_FLAGS"] = " ".join(f for f in (os.environ.get("XLA_FLAGS", ""), group.xla_flags) if f)
    t = time.perf_counter()
    proc = subprocess.Popen(
        [sys.executable, "-m", "experiments.probes.generator", "--worker", json.dumps(spec)],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )  # own process group: a timeout kills its compilers too
    status = None
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        status = "timeout"
    wall = round(time.perf_counter() - t, 1)
    done = {}
    for line in out.splitlines():
        if line.startswith(TAG):
            row = json.loads(line[len(TAG) :])
            done[row["name"]] = row
    rows = []
    for name in names:
        if name in done:
            rows.append(done[name])
        else:
            why = status or ("error" if proc.returncode else "missing")
            rows.append(
                {
                    "name": name,
                    "kind": group.kind,
                    "xla_flags": group.xla_flags,
                    "status": why,
                    "returncode": proc.returncode,
                    "timeout_s": round(timeout),
                    "stderr_tail": err[-1500:],
                }
            )
    for row in rows:
        row["group_wall_s"] = wall
    return rows


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    p.add_argument("--size", default="343M")
    p.add_argument("--only", nargs="+", default=None, help="variant-name patterns (fnmatch or substring)")
    p.add_argument("--all", action="store_true", help="the extras too")
    p.add_argument("--list", action="store_true", help="print the plan and exit")
    p.add_argument("--budget-s", type=float, default=280.0, help="skip groups that would start after this (0: none)")
    p.add_argument("--out", default=str(results.RESULTS_DIR / "gen_probe.json"))
    p.add_argument("--codebook", type=int, default=15360)
    p.add_argument("--d-text", type=int, default=384)
    p.add_argument("--text-len", type=int, default=32)
    p.add_argument("--motion-len", type=int, default=95)
    p.add_argument("--batch-div", type=int, default=1, help="divide every training batch (CPU smoke: 32)")
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--sample-len", type=int, default=75)
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--peak-tflops", type=float, default=None, help="per-device peak (default: 989 on GPU)")
    args = p.parse_args(argv)
    if args.worker is not None:
        worker(json.loads(args.worker))
        return

    plan = select(GROUPS, args.only, args.all, args.batch_div)
    total = sum(g.est_s for g in plan)
    log = lambda *a: print(*a, file=sys.stderr, flush=True)  # noqa: E731 - stdout carries only JSON lines
    log(
        f"gen_probe {args.size}: {len(plan)} groups, {sum(len(g.items) for g in plan)} variants, "
        f"estimated {total:.0f} s on one H100 (budget {args.budget_s:.0f} s)"
    )
    for g in plan:
        log(
            f"  ~{g.est_s:>3.0f} s  {', '.join(variant_names(g, args.batch_div))}"
            + (f"   XLA_FLAGS+={g.xla_flags}" if g.xla_flags else "")
        )
    if args.list or not plan:
        return

    start = time.perf_counter()
    rows = []
    for g in plan:
        names = variant_names(g, args.batch_div)
        left = args.budget_s - (time.perf_counter() - start) if args.budget_s > 0 else float("inf")
        if left < 0.6 * g.est_s:
            group_rows = [
                {
                    "name": n,
                    "kind": g.kind,
                    "xla_flags": g.xla_flags,
                    "status": "skipped",
                    "why": f"budget: {max(left, 0):.0f} s left, ~{g.est_s:.0f} s needed",
                }
                for n in names
            ]
        else:
            group_rows = run_group(g, names, args, min(g.timeout_s, left + 20))
        for row in group_rows:
            print(json.dumps(row), flush=True)
        rows += group_rows
        log(f"  [{time.perf_counter() - start:5.0f} s] " + "  ".join(_summary(r) for r in group_rows))

    device = next((r["device"] for r in rows if r.get("device")), "unknown")
    preset = args.size if not args.only else f"{args.size} only={','.join(args.only)}"
    run = results.run_header(preset=preset, device=device)
    run.update(
        size=args.size,
        variants=rows,
        wall_s=round(time.perf_counter() - start, 1),
        budget_s=args.budget_s,
        batch_div=args.batch_div,
        text_len=args.text_len,
        motion_len=args.motion_len,
        sample_len=args.sample_len,
        repeats=args.repeats,
        steps=args.steps,
        codebook=args.codebook,
        note="train: bench_generator.bench_train (random data, MFU = exact matmul FLOPs / 989 TFLOP/s); "
        "sample: bench_generator.bench_sample (median whole-call latency, exactly sample_len tokens)",
    )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    path = results.record_run(out.name, run, results_dir=out.parent)
    log(f"wrote {path} ({run['wall_s']} s)")


def _summary(row: dict) -> str:
    short = row["name"]
    if row["status"] != "ok":
        return f"{short}: {row['status']}"
    if row["kind"] == "train":
        mfu = "n/a" if row["mfu"] is None else f"{100 * row['mfu']:.1f}%"
        return f"{short}: MFU {mfu}, {row['step_ms']} ms/step, {row['peak_gb']} GB"
    return f"{short}: {row['latency_ms']} ms"


if __name__ == "__main__":
    main()
