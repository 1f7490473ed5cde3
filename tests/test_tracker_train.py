"""Tracker training (jaxschur/tracker): a tiny real Brax PPO run on the MJX tracking env whose reward
rises, the checkpoint and exported policy round trip, and chunked resume (with ppo.train stubbed,
so the chunk logic is tested without a second compilation)."""

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np
import pytest

from jaxschur.envs.g1.reference import ReferenceClips, synthetic_motions
from jaxschur.tracker import train as T
from jaxschur.tracker.brax_adapter import device_put_replicated, unpmap, with_optimizer_state
from jaxschur.tracker.policy import load_policy, params_to_tree

STEPS = 8192
ROOT = Path(__file__).resolve().parents[1]


def _cfg(**kw):
    """The mu preset without the persistent compilation cache: this module compiles its PPO program
    once, so the cache saves nothing here, and late in the full CPU suite (jax 0.9.2) writing Brax's
    pmap executable to it segfaulted in `put_executable_and_time`, twice in a row.
    Uniform clip sampling: the failure-weighted default shifts the episode mix toward the clip the
    policy fails on, so the logged per-step reward would not measure learning alone (the
    two-process test in test_tracker_multihost trains with the default)."""
    cfg = T.get_config("mu")
    assert cfg.total_steps == STEPS and cfg.env.sampling.mode == "failure"
    env = dataclasses.replace(cfg.env, sampling=dataclasses.replace(cfg.env.sampling, mode="uniform"))
    return dataclasses.replace(cfg, compile_cache=None, env=env, **kw)


def _clips():
    return ReferenceClips.from_motions(synthetic_motions(2, seconds=1.0))


PRIV_STEPS = 4096


def _privileged_cfg():
    """The mu run with an asymmetric actor-critic and the robot's own velocity in the actor's view."""
    cfg = _cfg(total_steps=PRIV_STEPS, chunk_steps=PRIV_STEPS)
    return dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, privileged_critic=True, observe_root_lin_vel=True))


@pytest.fixture(scope="module")
def clips():
    return _clips()


_TRAIN = """
import json, sys
import jax
jax.config.update("jax_numpy_rank_promotion", "raise")  # as tests/conftest.py sets it
from jaxschur.tracker import train as T
from jaxschur.tracker.brax_adapter import device_put_replicated, unpmap, with_optimizer_state
from tests.test_tracker_train import _cfg, _clips
out = sys.argv[1]
logs = []
cfg = _cfg()
summary = T.train(cfg, _clips(), out, chunks=1, log_fn=lambda s, m: logs.append((s, m)))
with open(out + "/summary.json", "w") as f:
    keep = {k: summary[k] for k in ("env_steps", "done", "chunks_run", "history")}  # not the params
    json.dump({"summary": keep, "logs": logs}, f, default=float)
"""


def _train_in_subprocess(out: str):
    proc = subprocess.run([sys.executable, "-c", _TRAIN, out], cwd=ROOT, capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    with open(os.path.join(out, "summary.json")) as f:
        got = json.load(f)
    return out, got["summary"], got["logs"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """The real PPO run, in a fresh process (it inherits conftest's environment): compiling Brax's
    PPO program late in the full CPU suite, in a process that had compiled everything before it,
    segfaulted inside XLA's CPU compiler (jax 0.9.2) on three fresh-clone runs; alone it never did."""
    return _train_in_subprocess(str(tmp_path_factory.mktemp("tracker")))


def check_privileged_policy(policy, tmp_path):
    """A policy trained with TrackingConfig.privileged_critic and observe_root_lin_vel (the shipped
    layout): the value network reads the whole observation, the policy network only the actor's part
    (extras changed or dropped, same action), the export for deployment carries the actor's part,
    and the env puts `privileged` after it. tests/test_tracker_multihost.py's two-process run is the
    real PPO run it checks (one PPO compilation for both tests)."""
    from jaxschur.envs.g1 import tracking
    from jaxschur.tracker.deploy import DeployPolicy, export_deploy, observation_layout

    n = tracking.actor_observation_size(policy.config.env)
    assert policy.actor_size == n == tracking.actor_observation_size(tracking.TrackingConfig()) + 3
    assert policy.obs_size == n + tracking.PRIVILEGED_SIZE == tracking.observation_size(policy.config.env)
    norm, pol, val = policy.params
    assert pol["params"]["hidden_0"]["kernel"].shape[0] == n
    assert val["params"]["hidden_0"]["kernel"].shape[0] == policy.obs_size
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(4, policy.obs_size)).astype(np.float32)
    other = obs.copy()
    other[:, n:] = 5.0 * rng.normal(size=(4, policy.obs_size - n))
    a = np.asarray(policy.act(policy.params, obs))
    np.testing.assert_allclose(np.asarray(policy.act(policy.params, other)), a, atol=1e-6)
    np.testing.assert_allclose(np.asarray(policy.act(policy.params, obs[:, :n])), a, atol=1e-6)
    value = policy.networks.value_network.apply
    with jax.numpy_rank_promotion("allow"):
        assert np.abs(np.asarray(value(norm, val, obs)) - np.asarray(value(norm, val, other))).max() > 1e-4
    deployed = DeployPolicy.load(export_deploy(policy, tmp_path / "deploy"))
    assert deployed.obs_size == n
    np.testing.assert_allclose(deployed.act(obs[:, :n]), a, atol=1e-4)
    env = tracking.TrackingEnv(_clips(), policy.config.env)
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    o, q = np.asarray(state.obs), np.asarray(state.pipeline_state.qpos)
    assert o.shape == (policy.obs_size,) and np.isfinite(o).all()
    assert o[n + 3] == pytest.approx(q[2])  # the privileged pelvis height, after the actor's part
    lin = {p["name"]: p for p in observation_layout(policy.config.env)}["base_lin_vel"]["offset"]
    np.testing.assert_allclose(o[n : n + 3], o[lin : lin + 3], atol=1e-6)  # both: the robot's own velocity


def _curve(history, key="episode/reward_per_step"):
    return [h[key] for h in history if key in h]


def test_ppo_reward_rises(trained):
    _, summary, logs = trained
    assert summary["env_steps"] >= STEPS and summary["done"] and summary["chunks_run"] == 1
    curve = _curve(summary["history"])
    assert len(curve) >= 6 and logs
    first, last = max(curve[:2]), float(np.mean(curve[-2:]))
    assert last > first + 0.1, f"per-step reward did not rise: {curve}"
    rate = _curve(summary["history"], "episode/reward/action_rate")  # summed over episodes: per step below
    length = _curve(summary["history"], "episode/length")
    assert rate[-1] / length[-1] < rate[0] / length[0], "actions should get smoother"
    assert np.isfinite(_curve(summary["history"], "episode/sum_reward")).all()


def test_checkpoint_and_exported_policy(trained, tmp_path):
    from brax.training.agents.ppo import networks as ppo_networks

    out, summary, _ = trained
    policy = T.load_latest_policy(out)
    assert policy.env_steps == summary["env_steps"] and policy.action_size == 23
    dest = T.export_policy(out, tmp_path / "tracker")
    back = load_policy(dest)
    a, b = params_to_tree(policy.params), params_to_tree(back.params)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)
    assert back.config == policy.config
    obs = np.random.default_rng(0).normal(size=(4, policy.obs_size)).astype(np.float32)
    brax_policy = ppo_networks.make_inference_fn(back.networks)(back.params, deterministic=True)
    np.testing.assert_allclose(
        np.asarray(back.act(back.params, obs)), np.asarray(brax_policy(obs, jax.random.PRNGKey(1))[0]), atol=1e-6
    )
    total = sum(p.stat().st_size for p in dest.iterdir())
    assert total < 1e6  # the "mu" networks; the H100 preset's are a few MB
    # the checkpoint keeps brax's Adam state (what the next chunk starts from): its step count is the
    # number of minibatch updates the run made, its moments those of the policy and value networks
    cfg = _cfg().ppo
    updates = (
        summary["env_steps"]
        // (cfg.batch_size * cfg.num_minibatches * cfg.unroll_length)
        * cfg.num_minibatches
        * cfg.num_updates_per_batch
    )
    leaves = T.load_optimizer_state(T.latest_checkpoint(out))
    counts = [x for x in leaves if x.ndim == 0]
    assert counts and all(int(c) == updates for c in counts), (counts, updates)
    n_params = sum(x.size for x in jax.tree.leaves((policy.params[1], policy.params[2])))
    assert sum(x.size for x in leaves if x.ndim) == 2 * n_params  # Adam's mu and nu
    assert not (tmp_path / "tracker" / "opt_state.safetensors").exists()  # the exported policy has none


def test_resuming_with_another_observation_is_refused(trained, clips):
    """A run dir's checkpoint whose networks do not fit the env (other --set env.* flags) is a clear
    error before any training, not a shape error inside Brax."""
    out, _, _ = trained
    with pytest.raises(ValueError, match="its networks take .* from scratch"):
        T.train(_privileged_cfg(), clips, out, chunks=1)


def test_init_with_fewer_inputs_is_widened(trained, clips, tmp_path, monkeypatch):
    """--init from a policy trained without the velocity input and the privileged critic, into a run
    with both (ppo.train stubbed): the networks Brax starts from take the new observation and give
    exactly the old actions and values whatever the new inputs hold; env steps go on; the new inputs'
    normaliser entries start at mean 0, std 1. An --init whose observation lacks one of the old
    pieces is refused."""
    from brax.training.agents.ppo import train as ppo

    from jaxschur.envs.g1 import tracking

    run, summary, _ = trained
    out = T.latest_checkpoint(run)  # --init takes a checkpoint or an exported policy
    old = T.load_latest_policy(run)
    seen = []

    def fake_train(**kw):
        seen.append(kw["restore_params"])
        kw["policy_params_fn"](0, None, kw["restore_params"])
        kw["policy_params_fn"](kw["num_timesteps"], None, kw["restore_params"])
        return None, kw["restore_params"], {}

    monkeypatch.setattr(ppo, "train", fake_train)
    cfg = dataclasses.replace(_privileged_cfg(), total_steps=summary["env_steps"] + 1024, chunk_steps=1024)
    s = T.train(cfg, clips, str(tmp_path / "wide"), chunks=1, init=out)
    assert s["env_steps"] == summary["env_steps"] + 1024
    new = T.load_latest_policy(str(tmp_path / "wide"))
    assert new.obs_size == tracking.observation_size(cfg.env) == old.obs_size + 3 + tracking.PRIVILEGED_SIZE
    assert new.meta["data"]["init_widened"]["gained"] == ["base_lin_vel", "privileged"]
    # a later chunk of the run resumes its own checkpoint and still records where the run came from
    more = T.train(
        dataclasses.replace(cfg, total_steps=cfg.total_steps + 1024),
        clips,
        str(tmp_path / "wide"),
        chunks=1,
        data={"store": "s"},
    )
    assert more["env_steps"] == s["env_steps"] + 1024
    again = T.load_latest_policy(str(tmp_path / "wide")).meta["data"]
    assert again["store"] == "s" and again["init_widened"] == new.meta["data"]["init_widened"]
    norm, pol, val = seen[0]
    rows = T.observation_rows(cfg.env)
    lin, priv = slice(rows["base_lin_vel"][0], rows["base_lin_vel"][0] + 3), slice(rows["privileged"][0], None)
    np.testing.assert_array_equal(np.asarray(norm.mean)[lin], 0.0)
    np.testing.assert_array_equal(np.asarray(norm.std)[priv], 1.0)
    rng = np.random.default_rng(1)
    wide = rng.normal(size=(6, new.obs_size)).astype(np.float32)
    narrow = np.delete(wide, np.r_[lin.start : lin.stop, priv.start : new.obs_size], axis=1)
    assert narrow.shape[1] == old.obs_size
    np.testing.assert_allclose(
        np.asarray(new.act(new.params, wide)), np.asarray(old.act(old.params, narrow)), atol=1e-5
    )
    value = lambda p, o: np.asarray(p.networks.value_network.apply(p.params[0], p.params[2], o))  # noqa: E731
    with jax.numpy_rank_promotion("allow"):
        np.testing.assert_allclose(value(new, wide), value(old, narrow), atol=1e-4)
        assert np.abs(value(new, wide)).max() > 1e-3  # a real value network, not zeros
    # the rows really are the old ones moved, not zeros everywhere: a changed old input changes the action
    moved = wide.copy()
    moved[:, 0] += 3.0
    assert np.abs(np.asarray(new.act(new.params, moved)) - np.asarray(new.act(new.params, wide))).max() > 1e-4
    # losing a piece (one future frame fewer) cannot be widened: the fit check's error, before training
    fewer = dataclasses.replace(cfg.env, future_frames=cfg.env.future_frames[:-1])
    with pytest.raises(ValueError, match="its networks take"):
        T.train(dataclasses.replace(cfg, env=fewer), clips, str(tmp_path / "fewer"), chunks=1, init=out)
    with pytest.raises(ValueError, match="lacks or resizes"):
        T._source_rows(old.config.env, fewer)


def test_finished_run_does_nothing(trained, clips):
    out, summary, _ = trained
    again = T.train(_cfg(), clips, out, chunks=1)
    assert again["chunks_run"] == 0 and again["env_steps"] == summary["env_steps"]


def test_chunks_resume_from_the_last_checkpoint(clips, tmp_path, monkeypatch):
    """ppo.train stubbed: each chunk restores the previous chunk's params, gets a new seed, and stops
    after the epoch that would overrun chunk_seconds."""
    from brax.training.agents.ppo import train as ppo

    calls = []

    def fake_train(**kw):
        calls.append(kw)
        norm, pol, val = kw["restore_params"]
        kw["policy_params_fn"](0, None, kw["restore_params"])
        per_epoch = kw["num_timesteps"] // (kw["num_evals"] - 1)
        for e in range(1, kw["num_evals"]):
            pol = jax.tree.map(lambda x: x + 1.0, pol)  # "training"
            kw["progress_fn"](e * per_epoch, {"episode/reward_per_step": float(e)})
            kw["policy_params_fn"](e * per_epoch, None, (norm, pol, val))
        return None, (norm, pol, val), {}

    monkeypatch.setattr(ppo, "train", fake_train)
    cfg = _cfg(total_steps=3 * 1024, chunk_steps=1024, epochs_per_chunk=4)
    assert cfg.chunk_seconds > 100
    out = str(tmp_path / "run")
    s1 = T.train(cfg, clips, out, chunks=1)
    s2 = T.train(cfg, clips, out, chunks=1)
    assert s1["env_steps"] == 1024 and s2["env_steps"] == 2048 and not s2["done"]
    assert [c["seed"] for c in calls] == [cfg.seed, cfg.seed + 1]
    bias = lambda p: np.asarray(jax.tree.leaves(p[1])[0])  # noqa: E731
    np.testing.assert_allclose(bias(calls[1]["restore_params"]), bias(calls[0]["restore_params"]) + 4.0)  # 4 epochs
    assert T.load_state(s2["checkpoint"])[1:3] == (2048, 2)
    # a new run dir continued from the exported policy (init): the same params, steps and chunk go on
    shipped = T.export_policy(out, tmp_path / "shipped")
    s_init = T.train(cfg, clips, str(tmp_path / "continued"), chunks=1, init=str(shipped))
    assert s_init["env_steps"] == 3072 and calls[-1]["seed"] == cfg.seed + 2
    np.testing.assert_allclose(bias(calls[-1]["restore_params"]), bias(calls[1]["restore_params"]) + 4.0)
    assert (
        T.train(cfg, clips, str(tmp_path / "continued"), chunks=1, init="/nonexistent")["chunks_run"] == 0
    )  # own ckpt first
    # --init a training run dir: its latest checkpoint (the 3072-step one of "continued")
    T.train(
        dataclasses.replace(cfg, total_steps=4096),
        clips,
        str(tmp_path / "from_run"),
        chunks=1,
        init=str(tmp_path / "continued"),
    )
    np.testing.assert_allclose(bias(calls[-1]["restore_params"]), bias(calls[2]["restore_params"]) + 4.0)
    with pytest.raises(ValueError, match="observations"):
        T._checked_init(str(shipped), 1, 23)
    calls.clear()
    s1 = T.train(cfg, clips, str(tmp_path / "again"), chunks=1)  # the rest as before, on a fresh run
    s2 = T.train(cfg, clips, str(tmp_path / "again"), chunks=1)
    out = str(tmp_path / "again")
    assert s2["train_seconds"] >= s1["train_seconds"] > 0
    # the time budget: a fake clock, 10 s an epoch; with 25 s the chunk stops after its second epoch
    # (the first epoch also compiles, so it does not predict the next one)
    clock = {"t": 0.0}
    monkeypatch.setattr(T, "_clock", lambda: clock["t"])
    real_fake = fake_train

    def slow_train(**kw):
        fn = kw["policy_params_fn"]

        def timed(step, mp, p):
            clock["t"] += 10.0 if step else 0.0
            fn(step, mp, p)

        return real_fake(**{**kw, "policy_params_fn": timed})

    monkeypatch.setattr(ppo, "train", slow_train)
    s3 = T.train(dataclasses.replace(cfg, chunk_seconds=25.0), clips, out, chunks=None)
    assert s3["env_steps"] == 2048 + 2 * 256 and s3["chunks_run"] == 1 and not s3["done"]


class _TS(NamedTuple):
    """The part of brax's ppo TrainingState the per-epoch hooks read (a pytree with .replace)."""

    optimizer_state: Any

    def replace(self, **kw):
        return self._replace(**kw)


def _adam_like(count, mu):
    return _TS(device_put_replicated((np.int32(count), {"mu": np.full(3, mu, np.float32)}), jax.local_devices()[:1]))


def test_adam_state_carries_over_chunks(clips, tmp_path, monkeypatch):
    """ppo.train stubbed as brax runs its epochs (each begins and ends in `_strip_weak_type`, and
    starts from a fresh optimizer.init): every chunk after the first starts its first epoch from the
    optimiser state the last checkpoint saved; a fresh run, an exported policy (--init) and
    resume_optimizer=False start from the fresh one."""
    from brax.training.agents.ppo import train as ppo

    seen = []

    def fake_train(**kw):
        kw["policy_params_fn"](0, None, kw["restore_params"])
        ts, per_epoch = _adam_like(0, 0.0), kw["num_timesteps"] // (kw["num_evals"] - 1)
        for e in range(1, kw["num_evals"]):
            ts, _ = ppo._strip_weak_type((ts, None))
            count, mu = unpmap(ts.optimizer_state)
            seen.append(int(count))
            ts = _adam_like(int(count) + 1, float(mu["mu"][0]) + 0.5)  # "one update"
            ppo._strip_weak_type((ts, env_state({}), {}))
            kw["policy_params_fn"](e * per_epoch, None, kw["restore_params"])
        return None, kw["restore_params"], {}

    import collections

    env_state = collections.namedtuple("EnvState", "info")
    monkeypatch.setattr(ppo, "train", fake_train)
    cfg = _cfg(total_steps=3 * 1024, chunk_steps=1024, epochs_per_chunk=4)
    out = str(tmp_path / "run")
    T.train(cfg, clips, out, chunks=1)
    s2 = T.train(cfg, clips, out, chunks=1)
    assert seen == list(range(8))
    count, mu = T.load_optimizer_state(s2["checkpoint"])
    assert int(count) == 8 and np.allclose(mu, 4.0)
    seen.clear()  # a new run dir from the exported policy: params go on, Adam starts afresh
    T.train(cfg, clips, str(tmp_path / "continued"), chunks=1, init=str(T.export_policy(out, tmp_path / "shipped")))
    assert seen == [0, 1, 2, 3]
    seen.clear()
    off = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, resume_optimizer=False))
    s = T.train(off, clips, str(tmp_path / "off"), chunks=2)
    assert seen == [0, 1, 2, 3] * 2 and T.load_optimizer_state(s["checkpoint"]) is None
    # a saved state that does not fit this optimiser (another network): a fresh Adam, not an error
    ts = _adam_like(0, 0.0)
    assert with_optimizer_state(ts, [np.int32(5), np.zeros(4, np.float32)]) is None
    assert with_optimizer_state(ts, None) is None
    put = with_optimizer_state(ts, [np.int32(5), np.ones(3, np.float32)])
    count, mu = unpmap(put.optimizer_state)
    assert int(count) == 5 and count.dtype == np.int32 and np.allclose(mu["mu"], 1.0)
    assert put.optimizer_state[0].sharding == ts.optimizer_state[0].sharding


def test_adaptive_kl_schedule_reaches_brax_and_its_rate_carries_over(clips, tmp_path, monkeypatch):
    """ppo.learning_rate_schedule=adaptive_kl is passed to brax's ppo.train with its bounds; an unknown
    name is refused before training; and the adapted rate, a leaf of the optimiser state (optax's
    inject_hyperparams, as brax builds it), goes back with Adam's moments at the next chunk."""
    import optax
    from brax.training.agents.ppo import optimizer as ppo_optimizer
    from brax.training.agents.ppo import train as ppo

    got = []

    def fake_train(**kw):
        got.append(
            {
                k: kw[k]
                for k in (
                    "learning_rate_schedule",
                    "desired_kl",
                    "learning_rate_schedule_min_lr",
                    "learning_rate_schedule_max_lr",
                )
            }
        )
        kw["policy_params_fn"](0, None, kw["restore_params"])
        return None, kw["restore_params"], {}

    monkeypatch.setattr(ppo, "train", fake_train)
    cfg = _cfg(total_steps=1024, chunk_steps=1024, epochs_per_chunk=1)
    T.train(cfg, clips, str(tmp_path / "none"), chunks=1)
    kl = dataclasses.replace(cfg.ppo, learning_rate_schedule="adaptive_kl", desired_kl=0.02, lr_min=1e-6, lr_max=1e-3)
    T.train(dataclasses.replace(cfg, ppo=kl), clips, str(tmp_path / "kl"), chunks=1)
    assert got == [
        {
            "learning_rate_schedule": ppo_optimizer.LRSchedule.NONE,
            "desired_kl": 0.01,
            "learning_rate_schedule_min_lr": 1e-5,
            "learning_rate_schedule_max_lr": 1e-2,
        },
        {
            "learning_rate_schedule": ppo_optimizer.LRSchedule.ADAPTIVE_KL,
            "desired_kl": 0.02,
            "learning_rate_schedule_min_lr": 1e-6,
            "learning_rate_schedule_max_lr": 1e-3,
        },
    ]
    bad = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, learning_rate_schedule="cosine"))
    with pytest.raises(ValueError, match="learning_rate_schedule 'cosine'"):
        T.train(bad, clips, str(tmp_path / "bad"), chunks=1)
    assert len(got) == 2 and not (tmp_path / "bad" / "step_00001024").exists()
    # brax's optimiser under the schedule; one minibatch far above the KL target: the rate / 1.5
    opt = optax.chain(optax.clip_by_global_norm(1.0), optax.inject_hyperparams(optax.adam)(learning_rate=3e-4))
    adapted, lr = ppo_optimizer.adaptive_kl_learning_rate(opt.init({"w": np.ones(3, np.float32)}), 1.0, 0.01)
    saved = [np.asarray(x) for x in jax.tree.leaves(adapted)]  # what after_epoch writes to the checkpoint
    fresh = _TS(device_put_replicated(opt.init({"w": np.ones(3, np.float32)}), jax.local_devices()[:1]))
    put = with_optimizer_state(fresh, saved)
    restored = unpmap(put.optimizer_state)[-1].hyperparams["learning_rate"]
    assert np.isclose(float(restored), 2e-4) and np.isclose(float(lr), 2e-4)
    # a checkpoint from the other schedule does not fit: a fresh optimiser, not an error
    plain = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(3e-4)).init({"w": np.ones(3, np.float32)})
    assert with_optimizer_state(fresh, [np.asarray(x) for x in jax.tree.leaves(plain)]) is None


def test_episode_curve_without_host_callback(clips, tmp_path, monkeypatch):
    """With Brax's logger off (the h100 preset), each epoch's end reads the env state's on-device
    episode totals (ppo.train stubbed; its epoch ends in `_strip_weak_type` of a 3-tuple) and the
    history gets that epoch's episode means at the epoch's step."""
    import collections

    from brax.training.agents.ppo import train as ppo

    calls, env_state = [], collections.namedtuple("EnvState", "info")

    def fake_train(**kw):
        calls.append(kw)
        kw["policy_params_fn"](0, None, kw["restore_params"])
        per_epoch = kw["num_timesteps"] // (kw["num_evals"] - 1)
        for e in range(1, kw["num_evals"]):  # epoch e: e more episodes, each 10 steps long, reward 2e
            done = np.full(2, 0.5 * e * (e + 1))
            totals = {
                "episodes": done,
                "length": 10 * done,
                "sum_reward": np.full(2, 10.0 * e * (e + 1) * (2 * e + 1) / 6),
            }
            ppo._strip_weak_type((_adam_like(e, 0.0), env_state({"episode_totals": totals}), {}))
            kw["policy_params_fn"](e * per_epoch, None, kw["restore_params"])
        return None, kw["restore_params"], {}

    monkeypatch.setattr(ppo, "train", fake_train)
    cfg = _cfg(total_steps=1024, chunk_steps=1024, epochs_per_chunk=4)
    cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, log_episode_metrics=False))
    out = T.train(cfg, clips, str(tmp_path / "run"), chunks=1)
    assert calls[0]["log_training_metrics"] is False
    curve = [h for h in out["history"] if "episode/sum_reward" in h]
    assert [h["step"] for h in curve] == [256, 512, 768, 1024]
    assert [h["episode/count"] for h in curve] == [2, 4, 6, 8]  # e episodes in each of 2 envs
    np.testing.assert_allclose([h["episode/length"] for h in curve], 10.0)
    np.testing.assert_allclose([h["episode/sum_reward"] for h in curve], [10, 20, 30, 40])  # 10 steps x 2e / 2
    assert T.plot_curve(out["history"], tmp_path / "c.png") is not None


def test_thin_history_spans_the_whole_run_and_keeps_the_newest_rows():
    kinds = ("training/sps", "episode/length", "train/epoch_seconds")  # one row of each per epoch, as ppo logs
    rows = [{"step": e * 1000, k: float(e)} for e in range(1000) for k in kinds]
    kept: list = []
    for chunk in range(10):  # each chunk's checkpoint thins what the last one kept plus its own 100 epochs
        kept = T.thin_history(kept + rows[chunk * 300 : (chunk + 1) * 300], 300)
        assert len(kept) <= 300
    assert kept[-60:] == rows[-60:]  # the newest rows in full
    for k in kinds:
        steps = [r["step"] for r in kept if k in r]
        assert steps[0] == 0 and steps[-1] == 999_000  # each curve still starts at the run's first epoch
        assert len(steps) >= 50 and steps == sorted(steps)
    assert T.thin_history(rows[:90], 300) == rows[:90]  # short histories untouched
    marks = [
        {"step": e * 1000, "train/env_steps_per_s": 7e4, "train/compiled_in_epoch": float(e % 100 == 1)}
        for e in range(1000)
    ]  # chunks of 100 epochs: the one at 1 of every 100 compiled
    thinned = T.thin_history(marks, 200)
    assert len(thinned) <= 200 and T.chunk_starts(thinned) == T.chunk_starts(marks) == [
        e * 1000 for e in range(1, 1000, 100)
    ]


def test_steady_rate_leaves_out_the_first_epoch_of_every_chunk():
    epoch = lambda step, sps, first: [
        {"step": step, "training/sps": sps},  # noqa: E731
        {"step": step, "train/env_steps_per_s": sps, "train/compiled_in_epoch": float(first)},
    ]
    two_chunks = epoch(1, 18e3, True) + epoch(2, 73e3, False) + epoch(3, 19e3, True) + epoch(4, 75e3, False)
    assert T.steady_env_steps_per_s(two_chunks) == pytest.approx(74e3)
    brax_only = [h for h in two_chunks if "training/sps" in h]  # a history from before our record
    assert T.steady_env_steps_per_s(brax_only) == pytest.approx((73e3 + 19e3 + 75e3) / 3)
    assert T.steady_env_steps_per_s(epoch(1, 18e3, True)[1:]) is None


def test_curve_leaves_out_episode_totals_of_each_chunks_first_epochs(tmp_path):
    # two chunks of three epochs; a chunk's first epochs see only the short episodes begun at its restart
    epoch = lambda step, length, first: [
        {"step": step, "episode/length": length, "training/entropy_loss": 0.1},  # noqa: E731
        {"step": step, "train/env_steps_per_s": 7e4, "train/compiled_in_epoch": float(first)},
    ]
    lengths = {10: 90.0, 20: 220.0, 30: 290.0, 40: 100.0, 50: 230.0, 60: 300.0}
    history = [r for s, v in lengths.items() for r in epoch(s, v, s in (10, 40))]
    assert T.chunk_starts(history) == [10, 40] and T.CURVE_SKIP_EPOCHS == 2
    assert T.curve_points(history, "episode/length") == [(30, 290.0), (60, 300.0)]
    assert [s for s, _ in T.curve_points(history, "training/entropy_loss")] == list(lengths)  # losses are kept
    legacy = [h for h in history if "episode/length" in h]  # no per-epoch record and no rates: nothing to leave out
    assert [s for s, _ in T.curve_points(legacy, "episode/length")] == list(lengths)
    brax = [
        {**h, "training/sps": 2e4 if h["step"] in (10, 40) else 7e4} for h in legacy
    ]  # the compiling epochs are slow
    assert T.curve_points(brax, "episode/length") == [(30, 290.0), (60, 300.0)]
    assert T.plot_curve(history, tmp_path / "c.png").is_file()
