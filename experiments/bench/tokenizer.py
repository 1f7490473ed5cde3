"""Tokenizer training throughput: ours (JAX) against the same architecture in PyTorch, side by side.

Command:   python -m experiments.bench.tokenizer [--preset t2m] [--batch 256] [--window 64] [--steps 50]
           [--precision bf16] [--no-torch] [--no-compile] [--data STORE [--data-steps 400]]
Runtime:   ~3 min on one H100 (JAX compile ~30 s, torch.compile ~1 min); CPU smoke:
           `--preset mu --batch 8 --steps 5 --no-torch` in ~20 s.
Expected:  the target is ours >= 1.5x PyTorch's frames/s at the same batch, window and precision.
           --data: ~1 min more on one H100 for a 50 h store (building its frames ~30 s).
Writes:    results/bench_tokenizer.json (keys: ours_frames_per_s, torch_frames_per_s, batch, precision;
           plus torch_eager_frames_per_s, torch_compiled_frames_per_s, ratio; with --data the real-data
           rates of `tokenizer.train.train` on the store's train split in the same run:
           store_device_frames_per_s (frames on the devices), store_host_frames_per_s (windows gathered
           on the host each step), store_frames, and store_device_vs_ours = store_device / ours).
Expected (--data): store_device_vs_ours >= 0.9 (the input pipeline costs under 10%).

Both sides train the same network from the same config for the same number of steps on the same
random normalised windows: T2M-GPT's conv encoder/decoder (conv.py), the FSQ bottleneck (tanh bound,
straight-through rounding), smooth-L1 reconstruction, AdamW with gradient clipping at 1.0. Precision
"bf16" means bf16 activations and matmuls with fp32 parameters, bottleneck and loss on both sides
(JAX: compute_dtype; PyTorch: torch.autocast(bfloat16) with the bottleneck and loss outside it).
PyTorch is measured eager and with torch.compile; `torch_frames_per_s` is the faster of the two.
PyTorch is imported only inside `bench_torch` and is never a dependency of the project: the GPU
image has it, the project's own environment does not.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import numpy as np

from jaxschur import results
from jaxschur.core.config import get_preset
from jaxschur.core.parallel import make_mesh, replicate, shard_batch
from jaxschur.tokenizer.conv import PRESETS, TokenizerConfig
from jaxschur.tokenizer.run import resolve_precision
from jaxschur.tokenizer.train import TrainConfig, init_state, make_train_step


def batches(n: int, batch: int, window: int, dim: int, seed: int = 0) -> np.ndarray:
    """(n, B, window, E) smooth random windows (cumulative sums, standardised)."""
    rng = np.random.default_rng(seed)
    x = np.cumsum(rng.normal(size=(n, batch, window, dim)), axis=2).astype(np.float32)
    return (x - x.mean(axis=2, keepdims=True)) / (x.std(axis=2, keepdims=True) + 1e-3)


def bench_ours(model: TokenizerConfig, data: np.ndarray, steps: int) -> float:
    cfg = TrainConfig(steps=steps, batch=data.shape[1], window=data.shape[2], model=model)
    mesh = make_mesh()
    state = replicate(init_state(cfg), mesh)
    step_fn = jax.jit(make_train_step(cfg), donate_argnums=0)
    xs = [shard_batch(b, mesh) for b in data]
    key = jax.random.key(0)
    for i in range(3):  # compile + warm up
        state, m = step_fn(state, xs[i % len(xs)], jax.random.fold_in(key, i))
    jax.block_until_ready(m)
    t = time.perf_counter()
    for i in range(steps):
        state, m = step_fn(state, xs[i % len(xs)], jax.random.fold_in(key, i))
    jax.block_until_ready(m)
    return steps * data.shape[1] * data.shape[2] / (time.perf_counter() - t)


def bench_store(model: TokenizerConfig, store: str, batch: int, window: int, steps: int) -> dict:
    """Frames/s of the product training loop (`train`) on the store's train split, with the frames on
    the devices and with host-gathered windows, timed from the first logged step to the last (the
    compile and the first steps excluded; each log syncs on the step's metrics)."""
    import tempfile

    from jaxschur.tokenizer.data import FrameSet
    from jaxschur.tokenizer.train import train

    fs = FrameSet.from_store(store, "train", stream=False)
    fs.normalized()  # built once, outside the timing
    warm = max(steps // 4, 5)
    out = {"store_frames": fs.num_frames}
    for name, device_data in (("device", True), ("host", False)):
        stamps = []
        cfg = TrainConfig(
            steps=warm + steps, batch=batch, window=window, model=model, log_every=warm, eval_every=0, ckpt_every=0
        )
        with tempfile.TemporaryDirectory() as tmp:
            train(
                cfg,
                fs,
                tmp,
                resume=False,
                device_data=device_data,
                log_fn=lambda s, m: stamps.append((s, time.perf_counter())),
            )
        (s0, t0), (s1, t1) = stamps[0], stamps[-1]
        out[f"store_{name}_frames_per_s"] = round((s1 - s0) * batch * window / (t1 - t0))
        print(
            f"store ({name} data) {out[f'store_{name}_frames_per_s']:,} frames/s, {fs.num_frames:,} train frames",
            flush=True,
        )
    return out


def torch_model(model: TokenizerConfig):
    """The same network in PyTorch (channels-first Conv1d), built inside a function so importing this
    module never imports torch."""
    import torch
    from torch import nn

    W, D, C = model.width, model.depth, model.latent
    dil = [model.dilation_growth**i for i in range(D)][::-1]
    levels = model.fsq_levels

    class Res(nn.Module):
        def __init__(self, d):
            super().__init__()
            self.c1 = nn.Conv1d(W, W, 3, padding=d, dilation=d)
            self.c2 = nn.Conv1d(W, W, 1)

        def forward(self, x):
            return x + self.c2(torch.relu(self.c1(torch.relu(x))))

    def stack():
        return nn.Sequential(*[Res(d) for d in dil])

    class Tok(nn.Module):
        def __init__(self):
            super().__init__()
            enc = [nn.Conv1d(model.in_dim, W, 3, padding=1), nn.ReLU()]
            for _ in range(model.down):
                enc += [nn.Conv1d(W, W, 4, stride=2, padding=1), stack()]
            enc += [nn.Conv1d(W, C, 3, padding=1)]
            self.enc = nn.Sequential(*enc)
            dec = [nn.Conv1d(C, W, 3, padding=1), nn.ReLU()]
            for _ in range(model.down):
                dec += [stack(), nn.Upsample(scale_factor=2, mode="nearest"), nn.Conv1d(W, W, 3, padding=1)]
            dec += [nn.Conv1d(W, W, 3, padding=1), nn.ReLU(), nn.Conv1d(W, model.in_dim, 3, padding=1)]
            self.dec = nn.Sequential(*dec)
            self.fsq_in, self.fsq_out = nn.Linear(C, len(levels)), nn.Linear(len(levels), C)
            lv = torch.tensor(levels, dtype=torch.float32)
            half_l = (lv - 1) * (1 - 1e-3) / 2
            offset = torch.where(lv % 2 == 0, 0.5, 0.0)
            self.register_buffer("half_l", half_l)
            self.register_buffer("offset", offset)
            self.register_buffer("shift", torch.atanh(offset / half_l))
            self.register_buffer("half_w", torch.floor(lv / 2))

        def forward(self, x):  # x (B, T, E) float32
            with torch.autocast("cuda", dtype=torch.bfloat16, enabled=self.bf16):
                z = self.enc(x.transpose(1, 2)).transpose(1, 2)
            z = self.fsq_in(z.float())
            b = torch.tanh(z + self.shift) * self.half_l - self.offset
            codes = (b + (torch.round(b) - b).detach()) / self.half_w
            zq = self.fsq_out(codes)
            with torch.autocast("cuda", dtype=torch.bfloat16, enabled=self.bf16):
                recon = self.dec(zq.transpose(1, 2)).transpose(1, 2)
            return torch.nn.functional.smooth_l1_loss(recon.float(), x)

    return Tok()


def bench_torch(model: TokenizerConfig, data: np.ndarray, steps: int, bf16: bool, compile_: bool) -> float:
    import torch

    dev = "cuda" if torch.cuda.is_available() else "cpu"
    torch.backends.cudnn.benchmark = True
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False  # fp32 means fp32, as ours
    net = torch_model(model).to(dev)
    net.bf16 = bf16 and dev == "cuda"
    opt = torch.optim.AdamW(net.parameters(), lr=2e-4, betas=(0.9, 0.95), weight_decay=0.1, fused=dev == "cuda")

    def step(x):
        opt.zero_grad(set_to_none=True)
        loss = net(x)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
        opt.step()
        return loss

    if compile_:
        step = torch.compile(step)
    xs = [torch.from_numpy(b).to(dev) for b in data]
    for i in range(3):
        loss = step(xs[i % len(xs)])
    if dev == "cuda":
        torch.cuda.synchronize()
    t = time.perf_counter()
    for i in range(steps):
        loss = step(xs[i % len(xs)])
    loss.item()
    if dev == "cuda":
        torch.cuda.synchronize()
    return steps * data.shape[1] * data.shape[2] / (time.perf_counter() - t)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="t2m")
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--window", type=int, default=64)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--precision", default="auto", help="auto (bf16 on GPU) | fp32 | bf16")
    p.add_argument("--no-torch", action="store_true")
    p.add_argument("--no-compile", action="store_true", help="skip torch.compile (eager only)")
    p.add_argument("--data", default=None, help="also time the training loop on this retargeted store's train split")
    p.add_argument("--data-steps", type=int, default=400, help="timed steps of each --data arm")
    args = p.parse_args(argv)
    precision = resolve_precision(args.precision)
    model = dataclasses.replace(get_preset(PRESETS, args.preset), compute_dtype=precision)
    data = batches(8, args.batch, args.window, model.in_dim)
    ours = bench_ours(model, data, args.steps)
    print(f"ours  {ours:,.0f} frames/s ({precision}, batch {args.batch} x {args.window})", flush=True)
    run = results.run_header(preset=f"{args.preset}-b{args.batch}-{precision}")
    run.update(
        ours_frames_per_s=round(ours),
        batch=args.batch,
        window=args.window,
        precision=precision,
        steps=args.steps,
        devices=jax.device_count(),
    )
    if args.data:
        run.update(bench_store(model, args.data, args.batch, args.window, args.data_steps))
        run["store_device_vs_ours"] = round(run["store_device_frames_per_s"] / ours, 3)
    if not args.no_torch:
        import torch

        eager = bench_torch(model, data, args.steps, precision == "bfloat16", False)
        print(f"torch eager {eager:,.0f} frames/s", flush=True)
        compiled = None
        if not args.no_compile:
            try:
                compiled = bench_torch(model, data, args.steps, precision == "bfloat16", True)
                print(f"torch compiled {compiled:,.0f} frames/s", flush=True)
            except Exception as e:  # noqa: BLE001 -- compile failing is a result, not a crash
                print(f"torch.compile failed: {type(e).__name__}: {e}")
        best = max(eager, compiled or 0.0)
        run.update(
            torch_frames_per_s=round(best),
            torch_eager_frames_per_s=round(eager),
            torch_compiled_frames_per_s=None if compiled is None else round(compiled),
            torch_version=torch.__version__,
            ratio=round(ours / best, 3),
        )
        print(f"ratio ours / torch(best) = {ours / best:.2f}")
    path = results.record_run("bench_tokenizer.json", run)
    print(f"-> {path}")


if __name__ == "__main__":
    main()
