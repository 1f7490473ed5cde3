"""`tracker train` as several JAX processes: two CPU processes (one device each, gloo collectives, a
coordinator on localhost, launched as tests/test_multihost.py does) run the "mu" Brax PPO with the
shipped observation layout (privileged critic, root velocity) on a tiny store, resume it in a second call, and must agree on the parameters, with process 0 the only writer.
Plus the single-process pieces of the multi-process path: ppo's device count, process 0's decisions.

This file is also the worker: `python tests/test_tracker_multihost.py OUT_DIR STORE RUN_DIR TOTAL_STEPS TAG
TIME_UP_AFTER` runs the CLI's `tracker train` in this process (distributed when JAX_COORDINATOR_ADDRESS /
JAX_NUM_PROCESSES / JAX_PROCESS_ID are set) and writes <TAG>_<process>.json: its exit code, the
checkpoints it saved, the env steps it reached and a hash of its final parameters. TIME_UP_AFTER > 0:
process 0's chunk clock jumps past the budget once it has saved that many checkpoints (the other
processes' clocks stay real, so only a shared decision stops them all).
"""

import dataclasses
import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
# the shipped layout (the h100 preset's): the run is also the real PPO run behind
# tests/test_tracker_train.py's check_privileged_policy
PRIVILEGED = ("env.privileged_critic=true", "env.observe_root_lin_vel=true")
EPOCH = 1024  # env steps of one "mu" PPO epoch of 1 training step: batch 16 x unroll 8 x 8 minibatches


def _params_hash(params) -> str:
    """sha256 of (normaliser, policy, value) as the checkpoint stores them (`params_to_tree`)."""
    import jax

    from jaxschur.tracker.policy import params_to_tree

    h = hashlib.sha256()
    for leaf in jax.tree.leaves(params_to_tree(params)):
        a = np.ascontiguousarray(np.asarray(leaf))
        h.update(str((a.shape, a.dtype)).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _worker(out_dir: str, store: str, run_dir: str, total_steps: int, tag: str, time_up_after: int) -> None:
    import jax

    from jaxschur.core import parallel

    multi = parallel.initialize()  # the CLI calls it again (idempotent)
    from jaxschur.cli import main
    from jaxschur.tracker import train as T

    saves, outs = [], []
    real_save, real_train, real_clock = T.save_checkpoint, T.train, T._clock
    jump = [0.0]

    def spy_save(path, *a, **kw):
        saves.append(os.path.basename(str(path)))
        if len(saves) == time_up_after:
            jump[0] = 1e12  # seen by the next epoch's time check: process 0 then stops after that epoch
        return real_save(path, *a, **kw)

    if time_up_after and jax.process_index() == 0:
        T._clock = lambda: real_clock() + jump[0]

    def spy_train(*a, **kw):
        outs.append(real_train(*a, **kw))
        return outs[-1]

    T.save_checkpoint, T.train = spy_save, spy_train
    t0 = time.perf_counter()
    code = main(
        [
            "tracker",
            "train",
            "--data",
            store,
            "--out",
            run_dir,
            "--preset",
            "mu",
            "--total-steps",
            str(total_steps),
            "--set",
            *PRIVILEGED,
        ]
    )
    out = outs[0] if outs else {}
    info = {
        "multi": multi,
        "process_count": jax.process_count(),
        "local_device_count": jax.local_device_count(),
        "code": code,
        "saves": saves,
        "env_steps": out.get("env_steps"),
        "checkpoint": out.get("checkpoint"),
        "params": _params_hash(out["params"]) if out else None,
        "seconds": time.perf_counter() - t0,
    }
    (Path(out_dir) / f"{tag}_{jax.process_index()}.json").write_text(json.dumps(info))


# --------------------------------------------------------------------------------------- tests


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """tests/test_curate.py's 4-clip store: its training pool is one standing clip."""
    from jaxschur.envs.g1.reference import synthetic_motions
    from tests.test_curate import _store
    from tests.test_envs_g1 import flying_motion

    path, _ = _store(
        tmp_path_factory.mktemp("tracker_mh_store"), [synthetic_motions(1, seconds=1.0)[0], flying_motion()]
    )
    return path


def _run_two(tmp, store, run_dir, total_steps, tag, cache, time_up_after=0):
    from tests.test_multihost import _env, _free_port, _wait

    port, procs, logs = _free_port(), [], []
    for pid in range(2):
        env = _env(
            1,
            JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}",
            JAX_NUM_PROCESSES="2",
            JAX_PROCESS_ID=str(pid),
            PYTHONPATH=str(ROOT),
            JAXSCHUR_JAX_CACHE=str(cache),
        )
        logs.append(tmp / f"{tag}_{pid}.log")
        with open(logs[-1], "w") as log:
            args = [
                sys.executable,
                __file__,
                str(tmp),
                str(store),
                str(run_dir),
                str(total_steps),
                tag,
                str(time_up_after),
            ]
            procs.append(subprocess.Popen(args, env=env, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT))
    _wait(procs, logs, timeout=1500)
    return [json.loads((tmp / f"{tag}_{pid}.json").read_text()) for pid in range(2)], logs


def test_two_processes_train_and_resume(store, tmp_path):
    """2 processes x 1 CPU device: 4 epochs (4096 env steps), then a second call resumes towards 8192
    but process 0's clock says the time is up after its second epoch. Both calls exit 0 on both
    processes; process 0 alone saves (one checkpoint an epoch), process 1 none; both end with the same
    parameters, which are the ones on disk; the second call starts from the first call's checkpoint
    (the step count continues) and both processes stop after the same epoch (process 1 alone would
    have run on into the next epoch's collectives and waited there for ever)."""
    from jaxschur.core.ckpt import latest_checkpoint
    from jaxschur.tracker.train import load_state

    run, cache = tmp_path / "run", tmp_path / "jax-cache"  # one cache: the second call reuses what it can
    first, logs = _run_two(tmp_path, store, run, 4 * EPOCH, "first", cache)
    assert [(i["multi"], i["process_count"], i["local_device_count"], i["code"]) for i in first] == [
        (True, 2, 1, 0)
    ] * 2
    assert first[0]["saves"] == [f"step_{s * EPOCH:08d}" for s in (1, 2, 3, 4)] and first[1]["saves"] == []
    assert first[0]["env_steps"] == first[1]["env_steps"] == 4 * EPOCH
    assert first[0]["params"] == first[1]["params"], "the processes' parameters differ"
    assert all(i["checkpoint"].endswith(f"step_{4 * EPOCH:08d}") for i in first)
    params, steps, chunk, _, _ = load_state(latest_checkpoint(str(run)))
    assert (steps, chunk) == (4 * EPOCH, 1) and _params_hash(params) == first[0]["params"]  # what is on disk

    second, logs = _run_two(tmp_path, store, run, 8 * EPOCH, "second", cache, time_up_after=1)
    assert [i["code"] for i in second] == [0, 0]
    assert second[0]["saves"] == [f"step_{s * EPOCH:08d}" for s in (5, 6)] and second[1]["saves"] == []
    assert second[0]["env_steps"] == second[1]["env_steps"] == 6 * EPOCH  # resumed at 4096, 2 of 4 epochs
    assert second[0]["params"] == second[1]["params"] != first[0]["params"]
    assert all(i["checkpoint"].endswith(f"step_{6 * EPOCH:08d}") for i in second)
    assert "resuming from" in logs[1].read_text()  # process 1 read process 0's checkpoint
    assert sorted(os.listdir(run)) == [f"step_{s * EPOCH:08d}" for s in (5, 6)]  # keep_checkpoints=2
    params, steps, chunk, _, _ = load_state(latest_checkpoint(str(run)))
    assert (steps, chunk) == (6 * EPOCH, 2) and _params_hash(params) == second[0]["params"]
    from jaxschur.tracker.train import load_latest_policy
    from tests.test_tracker_train import check_privileged_policy

    check_privileged_policy(load_latest_policy(str(run)), tmp_path)


# ------------------------------------------------------------------ one process, several pretended


def test_device_count_spans_processes(monkeypatch, tmp_path):
    """ppo's device count is local devices x processes: the env count must divide it, and the
    wrapper's per-device randomised models are num_envs // that (brax's randomization batch)."""
    import jax

    from jaxschur.envs.g1.reference import ReferenceClips, synthetic_motions
    from jaxschur.tracker import train as T

    cfg = dataclasses.replace(T.get_config("mu"), compile_cache=None)
    monkeypatch.setattr(jax, "process_count", lambda: 3)  # 2 local devices x 3 = 6 does not divide 16
    clips = ReferenceClips.from_motions(synthetic_motions(1, seconds=0.5))
    with pytest.raises(ValueError, match=r"divisible by the 6 devices \(2 per process x 3 processes\)"):
        T.train(cfg, clips, str(tmp_path / "run"))

    # brax's randomization batch: one model per env of a device, on every process alike
    seen, fns = [], []
    monkeypatch.setattr(T.rnd, "randomize_model", lambda sys_, keys, rc: seen.append(keys.shape))
    monkeypatch.setattr(T, "wrap_for_training", lambda env, length, repeat, fn: fns.append(fn))
    rand = dataclasses.replace(cfg.env.randomize, model=True)
    T._wrap_fn(dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, randomize=rand)), 2 * 4)(None, 100, 1)
    fns[0]("sys")
    assert seen == [(cfg.ppo.num_envs // 8, 2)]


def test_decisions_follow_process_0(monkeypatch):
    """`_from_main` is the value itself on one process and process 0's broadcast on several."""
    import jax
    from jax.experimental import multihost_utils

    from jaxschur.tracker import train as T

    assert T._from_main(True) is True and T._from_main(7) == 7
    sent = []
    monkeypatch.setattr(jax, "process_count", lambda: 2)
    monkeypatch.setattr(multihost_utils, "broadcast_one_to_all", lambda x: sent.append(x) or np.int32(0))
    assert T._from_main(True) is False and T._from_main(5) == 0  # process 0 said 0
    assert [np.asarray(s).dtype for s in sent] == [np.int32, np.int32]


if __name__ == "__main__":
    _worker(sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]), sys.argv[5], int(sys.argv[6]))
