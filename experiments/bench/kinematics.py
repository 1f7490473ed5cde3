"""Batched pure-JAX forward kinematics vs a loop of `mujoco.mj_kinematics`.

Command:   python -m experiments.bench.kinematics [--batch 4096] [--repeats 20]
Runtime:   ~30 s on the 2-core CPU (compile ~5 s); ~1 min on one H100 (compile dominates).
Expected:  on the 2-core CPU, jitted+vmapped FK of all 31 bodies plus the 17 keypoints runs at a
           few hundred thousand frames/s, a small multiple of C MuJoCo's single-thread loop
           (which computes the same body poses, without keypoints).
Writes:    results/bench_kinematics.json (keys: ours_frames_per_s, mujoco_frames_per_s, batch).
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from jaxschur import results
from jaxschur.robot import constants as C
from jaxschur.robot import g1
from jaxschur.robot.keypoints import keypoint_fk


def random_qpos(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    q = np.zeros((n, C.QPOS_SIZE), np.float32)
    q[:, :3] = rng.normal(size=(n, 3))
    quat = rng.normal(size=(n, 4))
    q[:, 3:7] = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    q[:, 7:] = rng.uniform(C.JOINT_LIMITS[:, 0], C.JOINT_LIMITS[:, 1], size=(n, C.NUM_DOF))
    return q


def bench_ours(qpos: np.ndarray, repeats: int) -> float:
    fk = jax.jit(jax.vmap(keypoint_fk))
    x = jnp.asarray(qpos)
    jax.block_until_ready(fk(x))  # compile
    t = time.perf_counter()
    for _ in range(repeats):
        out = fk(x)
    jax.block_until_ready(out)
    return qpos.shape[0] * repeats / (time.perf_counter() - t)


def bench_mujoco(qpos: np.ndarray, seconds: float = 3.0) -> float:
    model = g1.load_model("g1")
    data = mujoco.MjData(model)
    n, t = 0, time.perf_counter()
    while time.perf_counter() - t < seconds:
        for q in qpos[:1000]:
            data.qpos[:] = q
            mujoco.mj_kinematics(model, data)
        n += min(1000, len(qpos))
    return n / (time.perf_counter() - t)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=4096)
    p.add_argument("--repeats", type=int, default=20)
    args = p.parse_args(argv)
    qpos = random_qpos(args.batch)
    ours = bench_ours(qpos, args.repeats)
    ref = bench_mujoco(qpos)
    run = results.run_header(preset=f"batch{args.batch}")
    run.update(
        ours_frames_per_s=round(ours),
        mujoco_frames_per_s=round(ref),
        batch=args.batch,
        ratio=round(ours / ref, 2),
        note="ours: 31 bodies + 17 keypoints, float32; mujoco: mj_kinematics, one thread",
    )
    path = results.record_run("bench_kinematics.json", run)
    print(f"ours {ours:,.0f} frames/s  mujoco {ref:,.0f} frames/s  ratio {ours / ref:.2f}  -> {path}")


if __name__ == "__main__":
    main()
