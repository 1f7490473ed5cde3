"""Curation rollout (jaxschur/curate): padded frames are never read, finished and failed clips are
frozen, one env on one device rolls out like an env per clip on two, success and metrics per clip, the store round trip, sim-to-sim
in C MuJoCo, and the curate CLI, in this process and as two jax.distributed processes.

The policy is Brax's PPO network with its output layer zeroed, so the action is 0: the robot follows
the reference through its position actuators alone, which keeps a standing clip up and cannot
follow a flying one. The MJX rollouts in this process compile four times: 2 clips x 100 padded
frames over the 2 host devices (one clip each, `curate_motions`'s program too), the same on one
device, the CLI's (its policy read from disk, 50 frames), and one clip for a policy that observes
its root velocity. The CLI's two worker processes (one CPU device each, gloo collectives,
a coordinator on localhost: tests/test_multihost.py's launch) compile once each; they start with the
module's first test, so they compile side by side with this process; this file is their worker."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxschur.curate import select
from jaxschur.curate.rollout import (
    CurateConfig,
    curate_motions,
    evaluate_cpu,
    make_env,
    make_mesh,
    rollout_bank,
    rollout_cpu,
    rollout_motions,
)
from jaxschur.envs.g1.reference import ReferenceClips, synthetic_motions
from jaxschur.envs.g1.tracking import observation_size
from jaxschur.tracker.policy import TrackerPolicy, init_params
from jaxschur.tracker.train import PRESETS
from tests.test_envs_g1 import _compile_cache, flying_motion  # noqa: F401  (module fixture: persistent cache)

CFG = CurateConfig(chunk_clips=2, pad_frames=100)


@pytest.fixture(scope="module")
def policy():
    cfg = PRESETS["mu"]
    obs = observation_size(cfg.env)
    norm, pol, val = init_params(jax.random.PRNGKey(0), obs, 23, cfg.network)
    last = sorted(pol["params"])[-1]
    pol = {"params": {**pol["params"], last: jax.tree.map(jnp.zeros_like, pol["params"][last])}}
    return TrackerPolicy(cfg, (norm, pol, val), obs, 23)


@pytest.fixture(scope="module")
def motions():
    return [synthetic_motions(1, seconds=1.0)[0], flying_motion()]


@pytest.fixture(scope="module")
def rolled(policy, motions):
    """The same 2-clip bank twice: padded by holding the last frame, and padded with garbage."""
    clips = ReferenceClips.from_motions(motions, pad_to=CFG.pad_frames)
    bank = clips.bank()
    garbage = dict(bank)
    mask = np.arange(CFG.pad_frames)[None] >= clips.length[:, None]  # (C, T) padded frames
    garbage["qpos"] = jnp.where(mask[..., None], 50.0, bank["qpos"])
    garbage["kpos"] = jnp.where(mask[..., None, None], -50.0, bank["kpos"])
    env, mesh = make_env(policy), make_mesh()
    # one env a device (one clip each), as `curate_motions` rolls these chunks of 2 out: the same
    # program, which test_curate_motions_results then reads from the persistent cache
    a = rollout_bank(env, policy, policy.params, bank, mesh, lanes=1)
    b = rollout_bank(env, policy, policy.params, garbage, mesh, lanes=1)
    return clips, a, b


def test_padded_frames_are_never_read(rolled):
    _, a, b = rolled
    for k in ("qpos", "success", "tracked"):
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_finished_and_failed_clips_are_frozen(rolled):
    clips, a, _ = rolled
    length = clips.length
    assert a["qpos"].shape == (2, CFG.pad_frames, 36)
    assert bool(a["success"][0]) and int(a["tracked"][0]) == length[0], "standing with zero residual succeeds"
    assert not bool(a["success"][1]) and 1 < int(a["tracked"][1]) < length[1], "the flying clip fails early"
    for i in range(2):
        n = int(a["tracked"][i])
        assert np.all(a["qpos"][i, n:] == 0), "no frame is recorded after a clip ends or fails"
        assert np.isfinite(a["qpos"][i, :n]).all()
    np.testing.assert_allclose(a["qpos"][:, 0], clips.qpos[:, 0], atol=1e-6)  # starts on frame 0


def test_one_lane_on_one_device_rolls_out_like_two_devices(policy, motions, rolled):
    """The `rolled` bank split over the 2 host devices (one clip each) == both clips on one device
    through a single env (lanes=1): the flying clip first, and when it fails the env takes the
    standing clip from its frame 0. Not bit for bit (XLA vectorises batches differently, contacts
    grow the ulps to ~3e-5 over a clip); a clip on the wrong device's share, or a refilled env that
    kept the failed clip's state, would be metres off."""
    clips, a, _ = rolled
    mesh = make_mesh(1)
    assert mesh.devices.size == 1 and make_mesh().devices.size == 2
    rev = ReferenceClips.from_motions(motions[::-1], pad_to=CFG.pad_frames).bank()  # fly, then stand
    one = rollout_bank(make_env(policy), policy, policy.params, rev, mesh, lanes=1)
    for k, tol in (("success", 0), ("tracked", 0), ("qpos", 2e-4)):
        np.testing.assert_allclose(one[k][::-1], a[k], atol=tol, err_msg=k)


def test_curate_motions_results(policy, motions):
    stats = {}
    res = curate_motions(policy, [("stand", motions[0]), ("fly", motions[1])], CFG, stats=stats)
    ok, bad = res
    assert ok.success and not bad.success
    assert ok.motion.num_frames == motions[0].num_frames and ok.tracked_frames == motions[0].num_frames
    assert ok.motion.fk_error()[0] < 1e-5  # keypoints by FK of the simulated root + DoF
    assert ok.mpkpe < 0.08 and ok.mpjpe < 0.08
    assert 0 < bad.tracked_frames < motions[1].num_frames and bad.motion.num_frames == bad.tracked_frames
    assert ok.failure is None and "failure" not in ok.curation()
    # the flying reference leaves the robot on the floor: "fell" by the pelvis' drop below the reference
    assert bad.failure["mode"] == "fell" and bad.failure["drop_m"] > 0.15 and bad.curation()["failure"] == "fell"
    assert stats["steps"] > 0 and stats["chunk_clips"] == 2
    # the ordering of inputs does not matter (clips are sorted by length inside); three clips are two
    # chunks of 2, the second filled up by a copy whose results are dropped
    rev = curate_motions(
        policy, [("fly", motions[1]), ("stand", motions[0]), ("again", motions[0])], CFG, stats=(more := {})
    )
    assert [r.clip_id for r in rev] == ["fly", "stand", "again"] and rev[1].mpkpe == pytest.approx(ok.mpkpe, abs=1e-6)
    assert rev[2].success and rev[2].mpkpe == pytest.approx(ok.mpkpe, abs=1e-4)
    from jaxschur.curate.rollout import control_lengths

    again = control_lengths([motions[0]], policy.config.env.ctrl_dt)[0] - 1  # its control steps, all tracked
    assert more["steps"] == stats["steps"] + again, "the filler copy's step is not counted"


def test_sim2sim_matches_mjx(policy, motions):
    mjx_res = rollout_motions(policy, motions, CFG)
    stats = {}
    cpu = evaluate_cpu(policy, [("stand", motions[0]), ("fly", motions[1])], threads=2, stats=stats)
    assert cpu[0].success and not cpu[1].success
    assert stats["threads"] == 2 and stats["physics_steps"] > 0
    q_mjx, q_cpu = mjx_res[0]["qpos"], None
    from jaxschur.curate.rollout import rollout_cpu

    q_cpu = rollout_cpu(policy, motions, threads=1)[0]["qpos"]
    assert q_cpu.shape == q_mjx.shape
    assert np.abs(q_cpu - q_mjx).max() < 5e-3, "C MuJoCo and MJX agree on the same model and policy"


def test_sim2sim_matches_mjx_with_root_velocity(motions):
    """A policy that observes its own root velocity (observe_root_lin_vel) and acts on it: MJX and
    C MuJoCo build the same observation (else their actions, and so their trajectories, part)."""
    base = PRESETS["mu"]
    cfg = dataclasses.replace(base, env=dataclasses.replace(base.env, observe_root_lin_vel=True))
    obs = observation_size(cfg.env)
    assert obs == observation_size(base.env) + 3
    norm, pol, val = init_params(jax.random.PRNGKey(1), obs, 23, cfg.network)
    last = sorted(pol["params"])[-1]
    pol = {"params": {**pol["params"], last: jax.tree.map(lambda x: 0.3 * x, pol["params"][last])}}
    policy = TrackerPolicy(cfg, (norm, pol, val), obs, 23)
    moving = motions[:1]
    q_mjx = rollout_motions(policy, moving, CFG)[0]["qpos"]
    q_cpu = rollout_cpu(policy, moving, threads=1)[0]["qpos"]
    assert q_cpu.shape == q_mjx.shape
    assert np.abs(q_cpu - q_mjx).max() < 5e-3


def test_cpu_rollout_of_a_clip_does_not_depend_on_its_batch(motions, monkeypatch):
    """The C MuJoCo loop calls its jitted pieces on fixed blocks of CPU_BLOCK clips (2 here, so
    three clips take two blocks, the second filled up with clip 0): a clip rolled out alone and
    beside others, in another row and with a bank of another shape, follows the same trajectory
    bit for bit under a policy whose actions are not zero."""
    from jaxschur.curate import rollout as R

    base = PRESETS["mu"]
    obs = observation_size(base.env)
    norm, pol, val = init_params(jax.random.PRNGKey(2), obs, 23, base.network)
    last = sorted(pol["params"])[-1]
    pol = {"params": {**pol["params"], last: jax.tree.map(lambda x: 0.3 * x, pol["params"][last])}}
    policy = TrackerPolicy(base, (norm, pol, val), obs, 23)
    seen = []
    blocks = R._in_blocks

    def spy(fn, n, *args, rows=()):
        seen.append(n)
        return blocks(fn, n, *args, rows=rows)

    monkeypatch.setattr(R, "CPU_BLOCK", 2)
    monkeypatch.setattr(R, "_in_blocks", spy)
    alone = R.rollout_cpu(policy, motions[:1], threads=1)[0]
    beside = R.rollout_cpu(policy, [motions[1], motions[0], motions[0]], threads=2)
    assert set(seen) == {1, 3}
    assert alone["success"] and beside[1]["success"] and not beside[0]["success"]
    assert np.abs(np.diff(alone["qpos"][:, 7:], axis=0)).max() > 1e-3  # it moves: the actions are not zero
    np.testing.assert_array_equal(beside[1]["qpos"], alone["qpos"])
    np.testing.assert_array_equal(beside[2]["qpos"], alone["qpos"])


def test_blocks_are_fixed_size_and_cut_back(monkeypatch):
    from jaxschur.curate import rollout as R

    calls = []

    def fn(scale, clips, x):
        calls.append((np.asarray(clips).tolist(), np.asarray(x).shape))
        return clips * scale, x.sum(axis=1)

    x = np.arange(5 * 3, dtype=np.float32).reshape(5, 3)
    monkeypatch.setattr(R, "CPU_BLOCK", 2)
    a, b = R._in_blocks(fn, 5, 10, rows=(x,))
    assert calls == [([0, 1], (2, 3)), ([2, 3], (2, 3)), ([4, 0], (2, 3))]  # the last block filled up with clip 0
    np.testing.assert_array_equal(a, [0, 10, 20, 30, 40])
    np.testing.assert_array_equal(b, x.sum(axis=1))
    assert R._in_blocks(lambda clips: clips + 1, 3).tolist() == [1, 2, 3]  # one output: an array, not a tuple


def _store(tmp_path, motions):
    from jaxschur.dataset import DatasetStore, Source, build
    from jaxschur.human import skeleton as S
    from tests.test_dataset_store import standing_joints

    # clip-000 is in test, clip-001 and clip-003 in train, clip-002 in val (sha1 splits)
    tags = {"clip-000": (), "clip-001": (), "clip-002": (), "clip-003": ("infeasible", "floating")}

    def iterate(start):
        for i, (cid, t) in enumerate(list(tags.items())[start:]):
            yield S.HumanClip(standing_joints(30, i), captions=(f"clip {cid}",), source="t", tags=t, clip_id=cid)

    build(tmp_path / "ds", Source("t", "t:4", iterate, positional=True, total=4))
    with DatasetStore.open(tmp_path / "ds", write=True) as store:
        store.add_robot(
            [("clip-000", motions[0]), ("clip-001", motions[0]), ("clip-002", motions[0]), ("clip-003", motions[1])]
        )
    return tmp_path / "ds", tags


def test_pool_heldout_and_store_round_trip(policy, motions, tmp_path):
    from jaxschur.dataset import DatasetStore

    path, tags = _store(tmp_path, motions)
    store = DatasetStore.open(path)
    assert select.training_pool(store) == ["clip-001"]  # train, robot stream, no infeasible tag
    assert select.heldout_clips(store) == ["clip-000"]
    assert select.training_pool(store, exclude_tags=()) == ["clip-001", "clip-003"]
    every = select.heldout_clips(store, split="all")  # a store that is one evaluation set: every split
    assert (
        set(every)
        == {i for s in ("train", "test", "val") for i in select.heldout_clips(store, split=s)}
        >= {"clip-000", "clip-001"}
    )
    res = select.curate(store, policy, CFG, clip_ids=["clip-000", "clip-003"], out_dir=tmp_path / "cur")
    assert [r.success for r in res] == [True, False] and res[1].motion is None  # failures are dropped
    back = select.load_results(tmp_path / "cur")
    assert [b[0] for b in back] == ["clip-000", "clip-003"] and back[1][2] is None
    np.testing.assert_allclose(back[0][2].dof_pos, res[0].motion.dof_pos, atol=1e-6)
    updates, kept = select.store_updates(res)
    assert [k for k, _ in kept] == ["clip-000"]
    _, raw = select.store_updates(res, sigma=0)
    np.testing.assert_array_equal(raw[0][1].dof_pos, res[0].motion.dof_pos)  # sigma 0: as simulated
    rough = lambda m: float(np.abs(np.diff(m.dof_pos, 2, axis=0)).mean())  # noqa: E731
    assert rough(kept[0][1]) < rough(res[0].motion)  # the stored replay smoothed, as retargeting smooths
    assert kept[0][1].num_frames == res[0].motion.num_frames and kept[0][1].fk_error()[0] < 1e-4
    with DatasetStore.open(path, write=True) as w:
        w.update_clips(updates)
    assert DatasetStore.open(path).record("clip-003").curation["success"] is False
    s = select.summary(res, tags)
    assert s["clips"] == 2 and s["dropped_share"] == 0.5 and s["infeasible_recall"] == 1.0
    assert s["clean_false_rejection"] == 0.0 and s["mpkpe"] == pytest.approx(res[0].mpkpe)
    assert s["infeasible_recall_by_kind"] == {"floating": {"clips": 1, "recall": 1.0}}
    kept_bad = select.summary(res, {"clip-000": ("infeasible", "jitter"), "clip-003": ("infeasible",)})
    assert kept_bad["infeasible_recall_by_kind"] == {
        "jitter": {"clips": 1, "recall": 0.0},
        "unspecified": {"clips": 1, "recall": 1.0},
    }
    assert "infeasible_recall_by_kind" not in select.summary(res, {})  # no tagged clip: no breakdown


def test_smoothing_the_kept_replays_filters_each_clip_on_its_own():
    """`select.smoothed`: a still clip beside a jittering one stays still (clips are filtered apart,
    edges held), the jitter is damped, and lengths, fps and text are kept."""
    from jaxschur.robot.motion import Motion

    rng = np.random.default_rng(0)
    pose = np.r_[0, 0, 0.75, 1, 0, 0, 0, np.full(29, 0.1)].astype(np.float32)
    still, shaky = np.tile(pose, (20, 1)), np.tile(pose, (30, 1))
    shaky[:, 7:] += 0.05 * rng.standard_normal((30, 29)).astype(np.float32)
    a, b = Motion.from_qpos(shaky, fps=30.0, text=("shake",)), Motion.from_qpos(still, fps=50.0)
    sa, sb = select.smoothed([a, b])
    assert (sa.num_frames, sb.num_frames, sa.fps, sb.fps, sa.text) == (30, 20, 30.0, 50.0, ("shake",))
    np.testing.assert_allclose(sb.qpos, b.qpos, atol=1e-6)
    rough = lambda m: float(np.abs(np.diff(m.dof_pos, 2, axis=0)).mean())  # noqa: E731
    assert rough(sa) < 0.5 * rough(a)
    assert select.smoothed([a], sigma=0)[0] is a


def test_tracker_evaluate_reports_how_far_clips_get(policy, motions, tmp_path):
    from jaxschur.dataset import DatasetStore
    from jaxschur.tracker import evaluate as E

    path, _ = _store(tmp_path, motions)
    rows: list = []
    store = DatasetStore.open(path)
    m = E.evaluate(policy, store, split="test", sim2sim_clips=1, cfg=CFG, per_clip=rows)
    assert m["heldout_clips"] == 1 and m["heldout_success_rate"] == 1.0  # clip-000 stands and is tracked
    assert m["sim2sim_clips"] == 1 and m["sim2sim_success_rate"] == m["sim2sim_mjx_success_rate"] == 1.0
    [row] = rows
    assert row["id"] == "clip-000" and row["success"] and row["caption"] == store.record("clip-000").captions[0]
    assert row["tracked_seconds"] == row["seconds"] > 0 and row["mpkpe"] == pytest.approx(m["heldout_mpkpe"])
    assert m["heldout_tracked_fraction"] == 1.0 and m["heldout_failure_s_median"] is None
    assert m["heldout_failures"] == {"fell": 0, "drifted": 0} and row["failure"] is None
    items = [("ok", motions[0]), ("fly", motions[1])]
    res = curate_motions(policy, items, CFG)
    assert [r.success for r in res] == [True, False]
    assert E._median_failure_s(res, items) == pytest.approx(res[1].tracked_frames / motions[1].fps)
    assert 0 < res[1].tracked_frames < res[1].num_frames
    assert E.failure_counts(res) == {"fell": 1, "drifted": 0}


def test_failure_mode_tells_a_fall_from_a_drift():
    from jaxschur.curate.rollout import failure_mode
    from jaxschur.robot import constants as RC
    from jaxschur.robot.motion import Motion

    q = np.tile(RC.stand_qpos(), (10, 1))
    ref = Motion.from_qpos(q, fps=30.0)
    slid = q.copy()
    slid[:, 0] += 0.6  # upright at the reference's height, 0.6 m to the side
    f = failure_mode(ref, Motion.from_qpos(slid, fps=30.0))
    assert f["mode"] == "drifted" and f["root_xy_m"] == pytest.approx(0.6, abs=1e-5) and f["upright"] > 0.99
    assert f["keypoint_m"] == pytest.approx(0.6, abs=1e-4) and abs(f["drop_m"]) < 1e-5
    tipped = q[:6].copy()
    tipped[-1, 3:7] = [np.cos(0.5), np.sin(0.5), 0.0, 0.0]  # last tracked frame rolled 1 rad about x
    f = failure_mode(ref, Motion.from_qpos(tipped, fps=30.0))  # cut to the 6 frames tracked
    assert (
        f["mode"] == "fell"
        and f["upright"] == pytest.approx(np.cos(1.0), abs=1e-5)
        and f["drop_m"] == pytest.approx(0, abs=1e-5)
    )
    sunk = q[:4].copy()
    sunk[:, 2] -= 0.3
    assert failure_mode(ref, Motion.from_qpos(sunk, fps=30.0))["mode"] == "fell"
    lying = np.tile(RC.stand_qpos(), (10, 1))
    lying[:, 3:7] = [np.cos(0.75), np.sin(0.75), 0.0, 0.0]  # a reference lying down (1.5 rad): tipping is no fall
    assert failure_mode(Motion.from_qpos(lying, fps=30.0), Motion.from_qpos(lying, fps=30.0))["mode"] == "drifted"


def test_sim2sim_sample_spreads_over_the_list():
    from jaxschur.tracker.evaluate import sim2sim_sample

    pick = sim2sim_sample(168, 16)
    assert len(set(pick)) == 16 and pick[0] == 0 and pick[-1] == 167 and max(pick[:8]) < 84 < min(pick[8:])
    assert sim2sim_sample(3, 5) == [0, 1, 2] and sim2sim_sample(10, 1) == [0]


def test_result_fields_are_json(policy, motions):
    import json

    r = curate_motions(policy, [("a", motions[0]), ("b", motions[1])], CFG)[0]
    assert set(json.loads(json.dumps(r.curation()))) == {"success", "mpjpe", "mpkpe", "tracked_frames", "num_frames"}


def _worker(out_dir: str, store: str, policy: str) -> None:
    """One process of the curate CLI (chunks of 2 clips) on `store`, run as `python tests/test_curate.py
    OUT_DIR STORE POLICY` (distributed when JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID
    are set, as tests/test_multihost.py launches it). Writes result_<process>.json: what this process
    wrote, the shards it placed, and which clips it sees curated when the command returns."""
    import json
    import time
    from pathlib import Path

    from jaxschur import results
    from jaxschur.core import parallel

    jax.config.update("jax_numpy_rank_promotion", "raise")
    multi = parallel.initialize()  # the CLI calls it again (idempotent)
    from jaxschur.cli import main
    from jaxschur.dataset.store import DatasetStore

    writes, placed = [], []
    real_open, real_commit, real_record = DatasetStore.open.__func__, DatasetStore._commit, results.record_run
    real_global = parallel.global_array

    def spy_open(cls, directory, **kw):
        if kw.get("write"):
            writes.append("open(write=True)")
        return real_open(cls, directory, **kw)

    def spy_commit(self, *a, **kw):
        writes.append("store commit")
        return real_commit(self, *a, **kw)

    def spy_record(name, *a, **kw):
        writes.append(name)
        return real_record(name, *a, **kw)

    def spy_global(x, sharding):
        g = real_global(x, sharding)
        placed.append([list(g.shape), [list(s.data.shape) for s in g.addressable_shards]])
        return g

    DatasetStore.open, DatasetStore._commit = classmethod(spy_open), spy_commit
    results.record_run, parallel.global_array = spy_record, spy_global
    results.RESULTS_DIR = Path(out_dir) / "results"  # not the repository's results/
    t0 = time.perf_counter()
    code = main(["curate", store, "--policy", policy, "--chunk-clips", "2"])
    seconds = time.perf_counter() - t0
    with real_open(DatasetStore, store) as s:
        curated_after = sorted(r.id for r in s.clips() if r.has("curated"))
    info = {
        "multi": multi,
        "process_count": jax.process_count(),
        "device_count": jax.device_count(),
        "local_device_count": jax.local_device_count(),
        "is_main": parallel.is_main(),
        "code": code,
        "writes": writes,
        "placed": placed,
        "curated_after": curated_after,
        "seconds": seconds,
    }
    (Path(out_dir) / f"result_{jax.process_index()}.json").write_text(json.dumps(info))


@pytest.fixture(scope="module")
def cli_inputs(policy, motions, tmp_path_factory):
    """The 4-clip store (left untouched: each CLI run curates a copy) and the policy folder."""
    from jaxschur.tracker.policy import save_policy

    tmp = tmp_path_factory.mktemp("curate_cli")
    path, _ = _store(tmp, motions)
    save_policy(tmp / "policy", policy)
    return tmp, path, tmp / "policy"


@pytest.fixture(scope="module")
def dist_workers(cli_inputs):
    """The curate CLI (chunks of 2 clips) on a copy of the store as 2 jax.distributed processes of one
    CPU device each (this file as the worker, recording into its own results dir), left running:
    the test that compares them waits for them, and none outlives the module."""
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    from tests.test_multihost import _env, _free_port

    tmp, path, pol = cli_inputs
    dist, out = tmp / "dist", tmp / "out"
    shutil.copytree(path, dist)
    out.mkdir()
    root = Path(__file__).resolve().parents[1]
    port, procs, logs = _free_port(), [], []
    for pid in range(2):
        env = _env(
            1,
            JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}",
            JAX_NUM_PROCESSES="2",
            JAX_PROCESS_ID=str(pid),
            PYTHONPATH=str(root),
        )
        logs.append(tmp / f"dist_{pid}.log")
        with open(logs[-1], "w") as log:  # the worker keeps its own copy of the descriptor
            procs.append(
                subprocess.Popen(
                    [sys.executable, __file__, str(out), str(dist), str(pol)],
                    env=env,
                    cwd=root,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                )
            )
    try:
        yield {"dist": dist, "out": out, "procs": procs, "logs": logs}
    finally:
        for p in procs:  # a failed comparison leaves no worker behind
            if p.poll() is None:
                p.kill()
            p.wait()


@pytest.fixture(scope="module", autouse=True)
def _start_workers_first(request):
    """Start the workers with the module's first test when their test is selected: their compilations
    then share the 2 CPU cores with this process's (which leave one mostly idle), not follow them."""
    if any(item.name == "test_two_processes_curate_like_one" for item in request.session.items):
        request.getfixturevalue("dist_workers")


@pytest.fixture(scope="module")
def curated_cli(cli_inputs):
    """The curate CLI (chunks of 2 clips, --no-record) on a copy of the store in this process (2 devices)."""
    import contextlib
    import io
    import shutil

    from jaxschur.cli import main

    tmp, path, pol = cli_inputs
    ref = tmp / "ref"
    shutil.copytree(path, ref)
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main(["curate", str(ref), "--policy", str(pol), "--chunk-clips", "2", "--no-record"])
    return {"store": ref, "code": code, "stdout": buf.getvalue()}


def test_curate_cli_writes_the_store(curated_cli, tmp_path):
    from jaxschur.cli import main
    from jaxschur.dataset import DatasetStore

    path = curated_cli["store"]
    assert curated_cli["code"] == 0 and '"clips": 4' in curated_cli["stdout"]
    store = DatasetStore.open(path)
    recs = {r.id: r for r in store.clips()}
    assert all(r.curation is not None for r in recs.values())
    assert recs["clip-003"].curation["success"] is False and not recs["clip-003"].has("curated")  # dropped
    assert recs["clip-000"].has("curated") and recs["clip-000"].has("robot")  # raw stream kept beside it
    assert main(["curate", str(path), "--policy", str(tmp_path / "nope")]) == 1


def _contents(path) -> dict:
    """{clip_id: (curation fields, {field: curated array} or None)} of a store."""
    from jaxschur.dataset import DatasetStore

    store = DatasetStore.open(path)
    return {
        r.id: (
            r.curation,
            {k: np.asarray(v) for k, v in store.load_stream(r.id, "curated").items()} if r.has("curated") else None,
        )
        for r in store.clips()
    }


def test_two_processes_curate_like_one(dist_workers, curated_cli):
    """jax.distributed, 2 processes x 1 CPU device == 1 process x 2 devices, bit for bit (each device
    rolls out one clip of a chunk either way): the same curation fields and curated trajectories in
    the store. Each process placed only its own clip of a chunk; process 0 alone opened the store for
    writing, committed and recorded results/curation.json; process 1 returned only after that."""
    import json

    from tests.test_multihost import _wait

    _wait(dist_workers["procs"], dist_workers["logs"], timeout=1200)
    out = dist_workers["out"]
    info = [json.loads((out / f"result_{pid}.json").read_text()) for pid in range(2)]
    topology = [(i["multi"], i["process_count"], i["device_count"], i["local_device_count"], i["code"]) for i in info]
    assert topology == [(True, 2, 2, 1, 0)] * 2, topology
    for i in info:  # the (2, T, 36) qpos bank of each of the 2 chunks, as one (1, T, 36) shard here
        banks = [p for p in i["placed"] if len(p[0]) == 3 and p[0][0] == 2 and p[0][2] == 36]
        assert len(banks) == 2 and all(p[1] == [[1, *p[0][1:]]] for p in banks), i["placed"]
    assert info[0]["writes"][0] == "open(write=True)" and info[0]["writes"].count("curation.json") == 1
    assert info[0]["writes"].count("store commit") >= 2 and info[1]["writes"] == [], info
    assert json.loads((out / "results" / "curation.json").read_text())["runs"][0]["clips"] == 4
    a, b = _contents(dist_workers["dist"]), _contents(curated_cli["store"])
    kept = sorted(k for k, (_, m) in b.items() if m is not None)
    assert kept == ["clip-000", "clip-001", "clip-002"] and info[1]["curated_after"] == kept
    assert sorted(a) == sorted(b) == ["clip-000", "clip-001", "clip-002", "clip-003"]
    for cid, (cur, motion) in b.items():
        assert a[cid][0] == cur, cid  # success, tracked frames, MPJPE, MPKPE
        assert (a[cid][1] is None) == (motion is None), cid
        for k in motion or {}:
            np.testing.assert_array_equal(a[cid][1][k], motion[k], err_msg=f"{cid}/{k}")


if __name__ == "__main__":
    import sys

    _worker(*sys.argv[1:4])


def test_tracker_evaluate_cli_writes_per_clip_rows(policy, motions, tmp_path, monkeypatch):
    import functools
    import json

    from jaxschur.cli import main
    from jaxschur.tracker import evaluate as E
    from jaxschur.tracker.policy import save_policy

    path, _ = _store(tmp_path, motions)
    save_policy(tmp_path / "policy", policy)
    monkeypatch.setattr(E, "evaluate", functools.partial(E.evaluate, cfg=CFG))  # the module's rollout shapes
    out = tmp_path / "heldout.jsonl"
    assert (
        main(
            [
                "tracker",
                "evaluate",
                "--policy",
                str(tmp_path / "policy"),
                "--data",
                str(path),
                "--sim2sim-clips",
                "0",
                "--no-record",
                "--per-clip",
                str(out),
            ]
        )
        == 0
    )
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["id"] for r in rows] == ["clip-000"] and rows[0]["caption"] == "clip clip-000"
    assert rows[0]["success"] and rows[0]["tags"] == [] and rows[0]["tracked_seconds"] == rows[0]["seconds"]
    m = motions[0]  # clip-000's robot stream: how fast its reference travels
    assert rows[0]["top_speed"] == pytest.approx(E.top_speed(m.root_pos, m.fps), abs=1e-4)
    assert rows[0]["ground_speed"] == pytest.approx(E.ground_speed(m.root_pos, m.fps), abs=1e-4)


def test_evaluate_and_curate_find_the_shipped_policy_from_any_directory(tmp_path, monkeypatch):
    from pathlib import Path

    from jaxschur.cli import build_parser
    from jaxschur.tracker.policy import load_policy

    monkeypatch.chdir(tmp_path)  # not the checkout: a relative default would point at tmp_path/assets
    parser = build_parser()
    ev = parser.parse_args(["tracker", "evaluate", "--data", "store"]).policy
    cu = parser.parse_args(["curate", "store"]).policy
    assert ev == cu and Path(ev).is_absolute()
    assert load_policy(ev).env_steps > 0  # the committed policy loads from here


def test_tracker_train_set_overrides_reach_the_config(monkeypatch):
    """`tracker train --set` changes the trained config (an A/B of a reward kernel is one flag), and an
    unknown field is refused before any training starts."""
    from jaxschur.cli import main
    from jaxschur.tracker import train as T

    calls = []
    monkeypatch.setattr(T, "train_from_store", lambda data, cfg, out, **kw: calls.append(cfg) or {"env_steps": 0})
    assert (
        main(
            [
                "tracker",
                "train",
                "--data",
                "store",
                "--preset",
                "h100",
                "--set",
                "env.reward.keypoint_sigma=0.09",
                "ppo.learning_rate=1e-4",
            ]
        )
        == 0
    )
    (cfg,) = calls
    assert cfg.env.reward.keypoint_sigma == 0.09 and cfg.ppo.learning_rate == 1e-4
    assert cfg.env.reward.root_pos_sigma == T.get_config("h100").env.reward.root_pos_sigma
    assert main(["tracker", "train", "--data", "store", "--set", "env.reward.nope=1"]) != 0
    assert len(calls) == 1  # the refused override never reached training


def test_track_cli_says_whether_each_file_tracks(policy, motions, tmp_path, monkeypatch, capsys):
    """`track FILE...`: one MJX replay of every file, a line (or a JSON object) each, the simulated motion saved."""
    import json

    from jaxschur.cli import main
    from jaxschur.robot.motion import load_motion, save_motion
    from jaxschur.tracker import policy as P

    paths = [str(save_motion(tmp_path / n, m)) for n, m in zip(("stand.npz", "fly.npz"), motions)]
    monkeypatch.setattr(P, "load_policy", lambda path: policy)
    assert main(["track", *paths, "--out", str(tmp_path / "sim.npz")]) == 0
    lines = capsys.readouterr().out.strip().splitlines()[-2:]
    assert lines[0].startswith(f"{paths[0]}: tracked to the end; MPJPE")
    assert lines[1].startswith(f"{paths[1]}: fell at ") and "of 1.0 s" in lines[1]
    sim = load_motion(tmp_path / "sim_0.npz")
    assert sim.num_frames == motions[0].num_frames and sim.fk_error()[0] < 1e-5
    from jaxschur.tracker import cli as tracker_cli

    real_rows = tracker_cli.track_rows

    def noisy(*a, **k):  # a library that prints on the way (MJX does when warp is missing)
        print("Failed to import warp: No module named 'warp'")
        return real_rows(*a, **k)

    monkeypatch.setattr(tracker_cli, "track_rows", noisy)
    assert main(["track", *paths, "--json"]) == 0
    out = capsys.readouterr()
    rows = json.loads(out.out)  # stdout is the JSON alone
    assert "warp" in out.err
    assert [(r["file"], r["tracked"], r["failure"]) for r in rows] == [
        (paths[0], True, None),
        (paths[1], False, "fell"),
    ]
    assert rows[1]["tracked_seconds"] < rows[1]["seconds"] and rows[0]["mpkpe"] < 0.08
    # the same verdicts in C MuJoCo (the sim-to-sim engine)
    assert main(["track", *paths, "--json", "--engine", "mujoco"]) == 0
    cpu = json.loads(capsys.readouterr().out)
    assert [(r["tracked"], r["failure"], r["engine"]) for r in cpu] == [
        (True, None, "mujoco"),
        (False, "fell", "mujoco"),
    ]
    assert cpu[0]["mpkpe"] < 0.08
    assert main(["track", str(tmp_path / "missing.npz")]) == 1


def test_tracker_pool_from_several_stores(motions, tmp_path, monkeypatch):
    """`tracker train --data A B:all`: one pool of A's train clips and every feasible clip of B (a
    real-motion store beside a synthetic one), each store's share recorded; the cap falls on the first
    store and keeps the others whole; a colon that names no split stays part of the path."""
    from jaxschur.dataset.store import StoreError
    from jaxschur.tracker import train as T

    a, _ = _store(tmp_path / "a", motions)
    b, _ = _store(tmp_path / "b", motions)
    assert T.pool_source(str(a)) == (str(a), "train")
    assert T.pool_source(f"{b}:all") == (str(b), "all")
    assert T.pool_source("C:/stores/x", "val") == ("C:/stores/x", "val")  # "/stores/x" is no split
    seen = {}

    def fake_train(cfg, clips, out, **kw):
        seen["n"], seen["data"] = int(clips.length.shape[0]), kw["data"]
        return {"env_steps": 0}

    monkeypatch.setattr(T, "train", fake_train)
    cfg = T.get_config("mu")
    T.train_from_store([str(a), f"{b}:all"], cfg, str(tmp_path / "run"))
    # a: clip-001 (train, feasible); b: clip-000, -001, -002 (every split, clip-003 infeasible)
    assert seen["n"] == 4 and seen["data"]["pool_clips"] == 4
    assert [(s["split"], s["clips"]) for s in seen["data"]["sources"]] == [("train", 1), ("all", 3)]
    T.train_from_store(str(a), cfg, str(tmp_path / "run"))  # one store: the record as before
    assert seen["n"] == 1 and "sources" not in seen["data"] and seen["data"]["store"] == "ds"
    capped = T.train_from_store([f"{b}:all", str(a)], dataclasses.replace(cfg, max_clips=3), str(tmp_path / "r"))
    assert [s["clips"] for s in seen["data"]["sources"]] == [2, 1] and capped["pool_clips"] == seen["n"] == 3
    T.train_from_store([str(a), f"{b}:all"], dataclasses.replace(cfg, max_clips=2), str(tmp_path / "r"))
    assert [s["clips"] for s in seen["data"]["sources"]] == [0, 2]  # the others alone pass the cap: sampled too
    with pytest.raises(StoreError, match="not a dataset store"):  # "test:x" names no split: part of the path
        T.train_from_store([str(a), f"{b}:test:x"], cfg, str(tmp_path / "run"))
