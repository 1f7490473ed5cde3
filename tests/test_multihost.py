"""Multi-process data parallelism on CPU: two JAX processes (one CPU device each, gloo collectives,
a coordinator on localhost) train the "mu" tokenizer (and the "mu" generator with FSDP) and must end
where one process with two devices ends; only process 0 writes checkpoints and calls log_fn. Plus
the environment rules of `core.parallel.distributed_args`. JAX's own multi-process tests
(jax._src.test_multiprocess) launch processes the same way.

This file is also the worker: `python tests/test_multihost.py OUT_DIR RUN_DIR RESUME_AT STEPS` runs
one process (distributed when JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID are set).
"""

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from jaxschur.core.xla_env import cpu_flags

E = 137


# ------------------------------------------------------------------------------------- worker


def _frameset(seed):
    from jaxschur.tokenizer.data import FrameSet

    rng = np.random.default_rng(seed)
    clips = []
    for _ in range(3):
        noise = rng.normal(size=(88, E)).astype(np.float32)
        kernel = np.ones(9, np.float32) / 9.0
        clips.append(np.stack([np.convolve(noise[:, j], kernel, mode="valid") for j in range(E)], axis=1)[:80])
    return FrameSet.from_frames(clips)


def _cfg(steps):
    import dataclasses

    from jaxschur.core.optim import OptimConfig
    from jaxschur.tokenizer.conv import PRESETS
    from jaxschur.tokenizer.train import TrainConfig

    model = dataclasses.replace(PRESETS["mu"], in_dim=E)  # FSQ: compiles faster than VQ (qstate {})
    return TrainConfig(
        steps=steps,
        batch=4,
        window=16,
        seed=0,
        log_every=1,
        eval_every=4,
        ckpt_every=0,
        optim=OptimConfig(lr=3e-3, warmup_steps=2, total_steps=40),
        model=model,
    )


def _worker(out_dir: str, run_dir: str, resume_at: int, steps: int) -> None:
    """Train the tokenizer `steps` steps (first to `resume_at` and resume from that checkpoint, if
    > 0), then the FSDP generator 2 steps; write result_<process>.npz, gen_<process>.npz (final
    states, flat keys) and result_<process>.json (what this process did)."""
    import jax

    jax.config.update("jax_numpy_rank_promotion", "raise")
    from jaxschur.core import ckpt, parallel

    multi = parallel.initialize()
    from jaxschur.tokenizer import train as T

    writes, logs = [], []
    real_write = ckpt.atomic_write

    def counting_write(path, *a, **kw):
        writes.append(os.path.basename(str(path)))
        return real_write(path, *a, **kw)

    ckpt.atomic_write = counting_write
    fs, test = _frameset(0), _frameset(1)

    def log_fn(step, metrics):
        logs.append(step)

    t0 = time.perf_counter()
    if resume_at > 0:  # no test set here: one evaluation (at the end) compiles once, not twice
        T.train(_cfg(resume_at), fs, run_dir, resume=False, log_fn=log_fn)
    state = T.train(_cfg(steps), fs, run_dir, test_set=test, resume=resume_at > 0, log_fn=log_fn)
    host = parallel.to_host(state)
    t_tok, tok_writes = time.perf_counter() - t0, list(writes)
    writes.clear()
    # the generator with FSDP: its state is split across the processes, so the checkpoint all-gathers it
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from jaxschur.generate import train as G
    from tests.test_generate_train import _cfg as gen_cfg
    from tests.test_generate_train import _token_set

    gen = G.train(gen_cfg(2, fsdp=True), _token_set(), run_dir + "-gen", resume=False)
    split = sum(not x.is_fully_addressable and not x.is_fully_replicated for x in jax.tree_util.tree_leaves(gen))
    pid = jax.process_index()
    np.savez(Path(out_dir) / f"result_{pid}.npz", **ckpt.flatten_pytree(host))  # keys "params/enc/...", "opt/..."
    np.savez(Path(out_dir) / f"gen_{pid}.npz", **ckpt.flatten_pytree(parallel.to_host(gen)))
    info = {
        "multi": multi,
        "process_count": jax.process_count(),
        "device_count": jax.device_count(),
        "local_device_count": jax.local_device_count(),
        "is_main": parallel.is_main(),
        "writes": tok_writes,
        "log_steps": logs,
        "latest": T.latest_checkpoint(run_dir),
        "gen_writes": writes,
        "gen_split_leaves": split,
        "gen_latest": T.latest_checkpoint(run_dir + "-gen"),
        "tokenizer_seconds": t_tok,
        "seconds": time.perf_counter() - t0,
    }
    (Path(out_dir) / f"result_{pid}.json").write_text(json.dumps(info))


# --------------------------------------------------------------------------------------- tests


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(devices: int, **extra) -> dict:
    env = {
        k: v
        for k, v in os.environ.items()
        if not k.startswith(("SLURM_", "JAX_", "JAXSCHUR_DISTRIBUTED", "OMPI_", "PMI_"))
    }  # no auto-detection
    root = str(Path(__file__).resolve().parents[1])  # the checkout under test, whatever is installed
    env.update(
        PYTHONPATH=os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p),
        JAX_PLATFORMS="cpu",
        XLA_FLAGS=cpu_flags(devices=devices),
    )
    env.update(extra)
    return env


def _launch(env, out_dir, run_dir, resume_at, steps, log_path):
    args = [sys.executable, __file__, str(out_dir), str(run_dir), str(resume_at), str(steps)]
    return subprocess.Popen(
        args, env=env, cwd=Path(__file__).resolve().parents[1], stdout=open(log_path, "w"), stderr=subprocess.STDOUT
    )


def _wait(procs, logs, timeout):
    deadline = time.monotonic() + timeout
    try:
        for p in procs:
            p.wait(timeout=max(deadline - time.monotonic(), 1))
    except subprocess.TimeoutExpired:
        for p in procs:
            p.kill()
    for p, log in zip(procs, logs):
        assert p.wait() == 0, f"worker failed (rc {p.returncode}):\n{Path(log).read_text()[-4000:]}"


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Launch the workers once: 2 processes x 1 CPU device (distributed), 1 process x 2 devices (reference)."""
    tmp = tmp_path_factory.mktemp("multihost")
    dist, ref = tmp / "dist", tmp / "ref"
    dist.mkdir()
    ref.mkdir()
    port = _free_port()
    procs, logs = [], []
    for pid in range(2):
        env = _env(1, JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}", JAX_NUM_PROCESSES="2", JAX_PROCESS_ID=str(pid))
        logs.append(tmp / f"dist_{pid}.log")
        procs.append(_launch(env, dist, tmp / "dist_run", 2, 4, logs[-1]))
    logs.append(tmp / "ref.log")
    procs.append(_launch(_env(2), ref, tmp / "ref_run", 0, 4, logs[-1]))
    _wait(procs, logs, timeout=900)
    info = [json.loads((dist / f"result_{pid}.json").read_text()) for pid in range(2)]
    ref_info = json.loads((ref / "result_0.json").read_text())
    topology = [(i["multi"], i["process_count"], i["device_count"], i["local_device_count"]) for i in info]
    assert topology == [(True, 2, 2, 1)] * 2
    assert (ref_info["multi"], ref_info["process_count"], ref_info["device_count"]) == (False, 1, 2)
    assert info[0]["is_main"] and not info[1]["is_main"]
    return tmp, info, ref_info


def test_two_processes_match_one_process_with_two_devices(runs):
    """Tokenizer: 2 processes x 1 device, 2 steps, checkpoint, resume (both from process 0's files)
    to 4 steps == 1 process x 2 devices, 4 steps straight; one writer, one logger."""
    tmp, info, ref_info = runs
    # process 0 wrote both checkpoints (steps 2 and 4), process 1 nothing; both resumed and see step 4
    assert info[0]["writes"].count("config.json") == 2 and info[1]["writes"] == [], info
    assert sorted(os.listdir(tmp / "dist_run")) == ["step_00000002", "step_00000004"]
    assert all(i["latest"].endswith("step_00000004") for i in info)
    # log_fn on process 0 only: every step of both legs (train metrics), plus the eval at step 4 (which
    # ran on both processes: its jitted work spans the global state)
    assert info[0]["log_steps"] == ref_info["log_steps"] == [1, 2, 3, 4, 4] and info[1]["log_steps"] == []

    a = [np.load(tmp / "dist" / f"result_{pid}.npz") for pid in range(2)]
    b = np.load(tmp / "ref" / "result_0.npz")
    assert len(b.files) == len(a[0].files) > 0
    for k in b.files:
        np.testing.assert_array_equal(a[0][k], a[1][k])  # both processes hold the same replicated state
        np.testing.assert_allclose(a[0][k], b[k], rtol=1e-5, atol=1e-6, err_msg=k)
    # the checkpoint on disk is that state
    from jaxschur.core.ckpt import flatten_pytree
    from jaxschur.tokenizer.run import load_tokenizer

    params, qstate = load_tokenizer(info[0]["latest"], _cfg(4).model)
    saved = flatten_pytree({"params": params, "qstate": qstate})
    assert len(saved) > 0 and set(saved) <= set(b.files)
    for k, x in saved.items():
        np.testing.assert_array_equal(x, a[0][k], err_msg=k)


def test_fsdp_state_is_gathered_across_processes(runs):
    """Generator with FSDP, 2 steps: the state is split over the 2 processes, every process all-gathers
    it for the checkpoint, process 0 writes it; it equals the one-process, two-device run."""
    from jaxschur.core.ckpt import flatten_pytree, load_checkpoint

    tmp, info, ref_info = runs
    assert info[0]["gen_split_leaves"] == info[1]["gen_split_leaves"] > 0
    assert ref_info["gen_split_leaves"] == 0  # one process: every array is addressable
    assert info[0]["gen_writes"].count("config.json") == 1 and info[1]["gen_writes"] == []
    ga = [np.load(tmp / "dist" / f"gen_{pid}.npz") for pid in range(2)]
    gb = np.load(tmp / "ref" / "gen_0.npz")
    params, meta = load_checkpoint(info[0]["gen_latest"])
    on_disk = {**flatten_pytree({"params": params}), **flatten_pytree({"opt": meta["opt_state"]})}
    assert sorted(on_disk) == sorted(gb.files) and len(gb.files) > 0
    for k in gb.files:
        np.testing.assert_array_equal(ga[0][k], ga[1][k])
        np.testing.assert_allclose(ga[0][k], gb[k], rtol=1e-5, atol=1e-6, err_msg=k)
        np.testing.assert_array_equal(on_disk[k], ga[0][k], err_msg=k)


def test_distributed_args_rules():
    from jaxschur.core.parallel import distributed_args

    slurm = {
        "SLURM_JOB_ID": "7",
        "SLURM_STEP_NODELIST": "node[01-02]",
        "SLURM_PROCID": "5",
        "SLURM_LOCALID": "1",
        "SLURM_NODEID": "1",
    }
    assert distributed_args({}) is None
    assert distributed_args({**slurm, "SLURM_NTASKS": "1", "SLURM_STEP_NUM_TASKS": "1"}) is None
    assert distributed_args({**slurm, "SLURM_NTASKS": "8"}) is None  # a batch script's shell, not srun
    assert distributed_args({"JAXSCHUR_DISTRIBUTED": ""}) is None
    assert distributed_args({"JAX_COORDINATOR_ADDRESS": "h:1234", "JAX_NUM_PROCESSES": "4", "JAX_PROCESS_ID": "3"}) == {
        "coordinator_address": "h:1234",
        "num_processes": 4,
        "process_id": 3,
    }
    assert distributed_args({"JAX_COORDINATOR_ADDRESS": "h:1", "JAXSCHUR_DISTRIBUTED": "0"}) is None
    explicit = {"coordinator_address": "h:1", "num_processes": 2, "process_id": 0}
    assert distributed_args({"JAXSCHUR_DISTRIBUTED": "0"}, **explicit) == explicit  # explicit arguments win
    assert distributed_args({}, num_processes=1) is None
    assert distributed_args({"JAXSCHUR_DISTRIBUTED": "1"}) == {}  # JAX's own cluster auto-detection
    # one task per GPU: JAX's default ([SLURM_LOCALID]) unless SLURM bound one GPU to the task
    per_gpu = {
        **slurm,
        "SLURM_NTASKS": "8",
        "SLURM_STEP_NUM_TASKS": "8",
        "SLURM_STEP_TASKS_PER_NODE": "4(x2)",
        "CUDA_VISIBLE_DEVICES": "0,1,2,3",
    }
    assert distributed_args(per_gpu) == {}
    assert distributed_args({**per_gpu, "CUDA_VISIBLE_DEVICES": "1"}) == {"local_device_ids": [0]}
    # one task per host: every GPU of the host, not just the first
    per_host = {**slurm, "SLURM_NTASKS": "2", "SLURM_STEP_NUM_TASKS": "2", "SLURM_STEP_TASKS_PER_NODE": "1(x2)"}
    assert distributed_args({**per_host, "CUDA_VISIBLE_DEVICES": "0,1,2,3"}) == {"local_device_ids": [0, 1, 2, 3]}
    assert distributed_args({**per_host, "SLURM_GPUS_ON_NODE": "8"}) == {"local_device_ids": list(range(8))}
    assert distributed_args({**per_host, "JAX_LOCAL_DEVICE_IDS": "0,1", "CUDA_VISIBLE_DEVICES": "0,1,2,3"}) == {}
    with pytest.raises(ValueError, match="JAXSCHUR_DISTRIBUTED"):
        distributed_args({"JAXSCHUR_DISTRIBUTED": "maybe"})


def test_initialize_is_a_no_op_on_one_process(monkeypatch):
    import jax

    from jaxschur.core import parallel

    for k in list(os.environ):
        if k.startswith(("SLURM_", "JAX_COORDINATOR", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID", "JAXSCHUR_DISTRIBUTED")):
            monkeypatch.delenv(k)
    assert parallel.initialize() is False and parallel.initialize() is False
    assert not jax.distributed.is_initialized() and parallel.is_main()
    x = np.arange(8.0, dtype=np.float32).reshape(4, 2)
    from jax.sharding import Mesh, NamedSharding
    from jax.sharding import PartitionSpec as P

    mesh = Mesh(np.asarray(jax.devices()[:2]), ("data",))
    g = parallel.global_array(x, NamedSharding(mesh, P("data")))
    assert g.sharding == NamedSharding(mesh, P("data")) and len(g.addressable_shards) == 2
    np.testing.assert_array_equal(parallel.to_host({"g": g})["g"], x)
    parallel.barrier("no-op")


if __name__ == "__main__":
    _worker(sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))
