"""Curation rollout (jaxschur/curate): padded frames are never read, finished and failed clips are
frozen, success and metrics per clip, the store round trip, and sim-to-sim in C MuJoCo.

The policy is Brax's PPO network with its output layer zeroed, so the action is 0: the robot follows
the reference through its position actuators alone, which keeps a standing clip up and cannot
follow a flying one. Every MJX rollout here has the same shape (2 clips, 100 padded frames: one per
host device), so the module compiles the rollout once."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.g1.reference import ReferenceClips, synthetic_motions
from envs.g1.tracking import observation_size
from jaxschur.curate import select
from jaxschur.curate.rollout import (CurateConfig, curate_motions, evaluate_cpu, make_env, make_mesh, rollout_bank,
                                     rollout_motions)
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
    a = rollout_bank(env, policy, policy.params, bank, mesh)
    b = rollout_bank(env, policy, policy.params, garbage, mesh)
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


def test_curate_motions_results(policy, motions):
    stats = {}
    res = curate_motions(policy, [("stand", motions[0]), ("fly", motions[1])], CFG, stats=stats)
    ok, bad = res
    assert ok.success and not bad.success
    assert ok.motion.num_frames == motions[0].num_frames and ok.tracked_frames == motions[0].num_frames
    assert ok.motion.fk_error()[0] < 1e-5  # keypoints by FK of the simulated root + DoF
    assert ok.mpkpe < 0.08 and ok.mpjpe < 0.08
    assert 0 < bad.tracked_frames < motions[1].num_frames and bad.motion.num_frames == bad.tracked_frames
    assert stats["steps"] > 0 and stats["chunk_clips"] == 2
    # the ordering of inputs does not matter (clips are sorted by length inside)
    rev = curate_motions(policy, [("fly", motions[1]), ("stand", motions[0])], CFG)
    assert [r.clip_id for r in rev] == ["fly", "stand"] and rev[1].mpkpe == pytest.approx(ok.mpkpe, abs=1e-6)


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
        store.add_robot([("clip-000", motions[0]), ("clip-001", motions[0]), ("clip-002", motions[0]),
                         ("clip-003", motions[1])])  # fmt: skip
    return tmp_path / "ds", tags


def test_pool_heldout_and_store_round_trip(policy, motions, tmp_path):
    from jaxschur.dataset import DatasetStore

    path, tags = _store(tmp_path, motions)
    store = DatasetStore.open(path)
    assert select.training_pool(store) == ["clip-001"]  # train, robot stream, no infeasible tag
    assert select.heldout_clips(store) == ["clip-000"]
    assert select.training_pool(store, exclude_tags=()) == ["clip-001", "clip-003"]
    res = select.curate(store, policy, CFG, clip_ids=["clip-000", "clip-003"], out_dir=tmp_path / "cur")
    assert [r.success for r in res] == [True, False] and res[1].motion is None  # failures are dropped
    back = select.load_results(tmp_path / "cur")
    assert [b[0] for b in back] == ["clip-000", "clip-003"] and back[1][2] is None
    np.testing.assert_allclose(back[0][2].dof_pos, res[0].motion.dof_pos, atol=1e-6)
    updates, kept = select.store_updates(res)
    assert [k for k, _ in kept] == ["clip-000"]
    with DatasetStore.open(path, write=True) as w:
        w.update_clips(updates)
    assert DatasetStore.open(path).record("clip-003").curation["success"] is False
    s = select.summary(res, tags)
    assert s["clips"] == 2 and s["dropped_share"] == 0.5 and s["infeasible_recall"] == 1.0
    assert s["clean_false_rejection"] == 0.0 and s["mpkpe"] == pytest.approx(res[0].mpkpe)


def test_result_fields_are_json(policy, motions):
    import json

    r = curate_motions(policy, [("a", motions[0]), ("b", motions[1])], CFG)[0]
    assert set(json.loads(json.dumps(r.curation()))) == {"success", "mpjpe", "mpkpe", "tracked_frames", "num_frames"}


def test_curate_cli_writes_the_store(policy, motions, tmp_path, capsys):
    from jaxschur.cli import main
    from jaxschur.dataset import DatasetStore
    from jaxschur.tracker.policy import save_policy

    path, _ = _store(tmp_path, motions)
    pol = tmp_path / "policy"
    save_policy(pol, policy)
    assert main(["curate", str(path), "--policy", str(pol), "--chunk-clips", "2", "--no-record"]) == 0
    out = capsys.readouterr().out
    assert '"clips": 4' in out
    store = DatasetStore.open(path)
    recs = {r.id: r for r in store.clips()}
    assert all(r.curation is not None for r in recs.values())
    assert recs["clip-003"].curation["success"] is False and not recs["clip-003"].has("curated")  # dropped
    assert recs["clip-000"].has("curated") and recs["clip-000"].has("robot")  # raw stream kept beside it
    assert main(["curate", str(path), "--policy", str(tmp_path / "nope")]) == 1
