"""MJX tracking env (jaxschur/envs/g1): shapes and finiteness, the real reset, truncation vs termination,
observation invariance, domain randomisation. One MJX compilation for the whole module (a jitted
reset + scan of wrapped steps, shared through a module fixture); JAX's persistent compilation
cache is on, so a second run of the module skips it."""

import dataclasses
import os
import tempfile

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxschur.envs.g1 import constants as C
from jaxschur.envs.g1.reference import ReferenceClips, frame, synthetic_motions
from jaxschur.envs.g1.tracking import TrackingEnv, default_config, observation_size, observe, wrap_for_training
from jaxschur.robot import constants as RC
from jaxschur.robot import rotations as R
from jaxschur.robot.motion import Motion

B, STEPS = 8, 45


_SESSION_CACHE: list[str] = []


def compile_cache_dir() -> str:
    """$JAXSCHUR_JAX_CACHE, else one fresh folder for this test session: the MJX test modules share
    their compilations, and nothing compiled by an earlier run (another process) is ever loaded."""
    if "JAXSCHUR_JAX_CACHE" in os.environ:
        return os.environ["JAXSCHUR_JAX_CACHE"]
    if not _SESSION_CACHE:
        _SESSION_CACHE.append(tempfile.mkdtemp(prefix="jaxschur-jax-cache-"))
    return _SESSION_CACHE[0]


@pytest.fixture(scope="module", autouse=True)
def _compile_cache():
    """The persistent compilation cache for the MJX modules only: on for the module, off after it."""
    from jaxschur.core.compile_cache import disable_compile_cache, enable_compile_cache

    enable_compile_cache(compile_cache_dir())
    yield
    disable_compile_cache()


def flying_motion(frames: int = 30, fps: float = 30.0) -> Motion:
    """A reference the robot cannot follow: the pelvis rises 3 m a second (terminates on keypoint error)."""
    q = np.tile(RC.stand_qpos(), (frames, 1))
    q[:, 2] += 3.0 * np.arange(frames) / fps
    return Motion.from_qpos(q, fps=fps)


def test_reference_bank_pads_and_differentiates():
    ms = synthetic_motions(2, seconds=0.6)
    clips = ReferenceClips.from_motions(ms)
    assert clips.qpos.shape == (2, clips.max_frames, 36) and clips.kpos.shape == (2, clips.max_frames, 17, 3)
    expect = [round((m.num_frames - 1) * 50 / 30) + 1 for m in ms]  # 30 fps -> 50 Hz (core.timeseries)
    assert list(clips.length) == expect and clips.max_frames == max(expect)
    n = expect[0]
    np.testing.assert_array_equal(clips.qpos[0, n:], np.repeat(clips.qpos[0, n - 1 : n], clips.max_frames - n, 0))
    bank = clips.bank()
    f = jax.jit(lambda t: frame(bank, 1, t, C.CTRL_DT))
    mid, late = f(10), f(1000)  # clipped to the last valid frame
    np.testing.assert_allclose(np.asarray(late["qpos"]), clips.qpos[1, expect[1] - 1], atol=1e-6)
    fd = (clips.qpos[1, 11, 7:] - clips.qpos[1, 9, 7:]) / (2 * C.CTRL_DT)
    np.testing.assert_allclose(np.asarray(mid["dof_vel"]), fd, atol=1e-4)


@pytest.mark.parametrize("root_lin_vel", [False, True])
def test_observation_is_heading_invariant(root_lin_vel):
    """Turning and moving the robot and its reference together leaves the observation unchanged
    (with or without the robot's own linear velocity); moving the robot alone changes it."""
    from jaxschur.envs.g1.tracking import frames_ahead
    from jaxschur.robot.keypoints import keypoint_fk

    clips = ReferenceClips.from_motions(synthetic_motions(1, seconds=0.6))
    bank = clips.bank()
    rng = np.random.default_rng(0)
    qpos = jnp.asarray(
        clips.qpos[0, 3] + np.r_[0.1, -0.05, 0.0, np.zeros(4), 0.05 * rng.normal(size=29)].astype(np.float32)
    )
    qvel = jnp.asarray(rng.normal(size=35).astype(np.float32))
    offsets = (1, 5)

    @jax.jit
    def obs(yaw, shift, ref_too):
        def rot(v):  # (..., 3)
            return R.quat_rotate(jnp.broadcast_to(R.yaw_quat(yaw), v.shape[:-1] + (4,)), v)

        def move_q(q):  # (..., 36)
            turn = jnp.broadcast_to(R.yaw_quat(yaw), q.shape[:-1] + (4,))
            return q.at[..., :3].set(move_p(q[..., :3])).at[..., 3:7].set(R.quat_mul(turn, q[..., 3:7]))

        def move_p(p):  # (..., 3) positions
            return rot(p) + jnp.broadcast_to(shift, p.shape)

        refs = frames_ahead(bank, 0, 3, offsets, C.CTRL_DT)
        moved = {
            "qpos": move_q(refs["qpos"]),
            "kpos": move_p(refs["kpos"]),
            "root_lin_vel": rot(refs["root_lin_vel"]),
            "root_ang_vel": rot(refs["root_ang_vel"]),
        }
        refs = jax.tree.map(lambda a, b: jnp.where(ref_too, a, b), moved, refs)
        q = move_q(qpos)
        v = qvel.at[:3].set(rot(qvel[:3]))  # world-frame linear velocity turns; the angular part is local
        kpos, _ = keypoint_fk(q)
        return observe(q, v, kpos, jnp.zeros(C.NUM_DRIVEN), refs, root_lin_vel)

    shift = jnp.array([1.5, -2.0, 0.0], jnp.float32)
    base = obs(jnp.float32(0.0), jnp.zeros(3), True)
    cfg = dataclasses.replace(default_config(), future_frames=offsets, observe_root_lin_vel=root_lin_vel)
    assert base.shape == (observation_size(cfg),)
    np.testing.assert_allclose(np.asarray(obs(jnp.float32(1.2), shift, True)), np.asarray(base), atol=2e-4)
    assert np.abs(np.asarray(obs(jnp.float32(1.2), shift, False)) - np.asarray(base)).max() > 0.5


@pytest.fixture(scope="module")
def env():
    motions = synthetic_motions(2, seconds=0.6) + [flying_motion()]
    cfg = default_config()
    return TrackingEnv(ReferenceClips.from_motions(motions), cfg)


@pytest.fixture(scope="module")
def unrolled(env):
    """Reset B envs and take STEPS wrapped steps with random actions (the one MJX compilation)."""
    wenv = wrap_for_training(env, episode_length=1000)

    @jax.jit
    def run(key):
        k_reset, k_act = jax.random.split(key)
        s0 = wenv.reset(jax.random.split(k_reset, B))

        def body(s, k):
            a = 0.3 * jax.random.normal(k, (B, env.action_size))
            s = wenv.step(s, a)
            info = {
                n: s.info[n]
                for n in (
                    "clip",
                    "phase",
                    "since_reset",
                    "terminated",
                    "time_out",
                    "truncation",
                    "episode_metrics",
                    "episode_totals",
                    "clip_stats",
                )
            }
            return s, {
                "obs": s.obs,
                "reward": s.reward,
                "done": s.done,
                **info,
                "qpos": s.pipeline_state.qpos,
                "metrics": s.metrics,
            }

        _, out = jax.lax.scan(body, s0, jax.random.split(k_act, STEPS))
        return s0, out

    from jaxschur.envs.g1.base import allow_rank_promotion

    with allow_rank_promotion():
        s0, out = run(jax.random.PRNGKey(3))
    return jax.device_get(s0), jax.device_get(out)


def test_reset_and_step_shapes_finite(env, unrolled):
    s0, out = unrolled
    n = observation_size(env.config)
    assert s0.obs.shape == (B, n) and out["obs"].shape == (STEPS, B, n)
    assert out["reward"].shape == (STEPS, B) and out["done"].shape == (STEPS, B)
    assert out["qpos"].shape == (STEPS, B, 36)
    for k in ("obs", "reward", "qpos"):
        assert np.isfinite(out[k]).all(), k
    assert set(out["metrics"]) >= {f"reward/{name}" for name in env.reward_names} | {"keypoint_error"}
    for name in ("keypoint", "joint", "root_pos", "root_rot", "feet_contact"):
        r = out["metrics"][f"reward/{name}"]
        assert (r >= 0).all() and (r <= 1).all(), name
    lengths = np.asarray(env.clips.length)
    assert (s0.info["phase"] <= lengths[s0.info["clip"]] - env.config.min_start_frames).all()


def test_done_envs_really_reset(env, unrolled):
    """After done, the clip and phase are drawn afresh (Brax's AutoResetWrapper would keep info stale).
    A done step's outputs already hold the fresh state (obs, pipeline state, info)."""
    _, out = unrolled
    done = out["done"] > 0
    assert done.sum() >= 4, "the short clips should end (or fail) several times"
    lengths = np.asarray(env.clips.length)
    t, b = np.nonzero(done)
    assert (out["since_reset"][t, b] == 0).all()
    start = out["phase"][t, b]
    assert (start >= 0).all() and (start <= lengths[out["clip"][t, b]] - env.config.min_start_frames).all()
    prev = t > 0  # fresh draws: not the old phase + 1 (Brax's auto-reset keeps counting from the stale info)
    assert (out["phase"][t[prev], b[prev]] != out["phase"][t[prev] - 1, b[prev]] + 1).mean() > 0.8
    cont = ~done[1:]  # a step that does not end an episode advances one frame
    assert (out["phase"][1:][cont] == out["phase"][:-1][cont] + 1).all()
    assert (out["since_reset"][1:][cont] == out["since_reset"][:-1][cont] + 1).all()
    assert set(np.unique(out["clip"])) == {0, 1, 2}
    # the fresh physics state is the reference at the new phase
    ref = env.clips.qpos[out["clip"][t, b], out["phase"][t, b]]
    np.testing.assert_allclose(out["qpos"][t, b, :3], ref[:, :3], atol=1e-5)


def test_clip_end_is_truncation_failure_is_termination(env, unrolled):
    _, out = unrolled
    lengths = np.asarray(env.clips.length)
    t, b = np.nonzero(out["done"][1:] > 0)
    t = t + 1
    ok = out["done"][t - 1, b] == 0  # the episode's previous step is a normal one
    t, b = t[ok], b[ok]
    clip, phase = out["clip"][t - 1, b], out["phase"][t - 1, b] + 1  # the finished episode's last frame
    at_end = phase == lengths[clip] - 1
    trunc = out["truncation"][t, b] == 1
    assert at_end.any() and (trunc[at_end]).all(), "a clip's end is a time-out"
    assert (~trunc[~at_end]).all(), "ending early is a failure"
    # the flying reference (launched upwards at 3 m/s) ends by termination, unless the episode started
    # too close to its end to fall 0.3 m behind (failure sampling draws it often enough to see that)
    started = phase - 1 - out["since_reset"][t - 1, b]
    early = (clip == 2) & (started <= lengths[2] - 1 - 20)
    assert early.any() and (~at_end[early]).all(), "the flying reference ends by termination"


def test_episode_totals_add_up_finished_episodes(unrolled):
    """The on-device totals the trainer reads between epochs equal Brax's logger's per-episode
    bookkeeping: the sums of the finished episodes' metrics (per-step ones over their length)."""
    from jaxschur.tracker.train import episode_means

    _, out = unrolled
    done = out["done"] > 0
    em, totals = out["episode_metrics"], out["episode_totals"]
    np.testing.assert_array_equal(totals["episodes"][-1], done.sum(0))
    for k in ("sum_reward", "length", "reward/keypoint", "reward_per_step"):
        per_episode = em[k] / em["length"] if k.endswith("_per_step") else em[k]
        np.testing.assert_allclose(totals[k][-1], (per_episode * done).sum(0), rtol=1e-5, atol=1e-5)
    lengths = em["length"][done]
    assert lengths.min() >= 1 and np.isclose(lengths.sum(), totals["length"][-1].sum())
    t = STEPS // 2  # the means over the episodes finished between two readings
    before = {k: float(v[t].sum()) for k, v in totals.items()}
    after = {k: float(v[-1].sum()) for k, v in totals.items()}
    means = episode_means(before, after)
    late = done[t + 1 :]
    assert means["episode/count"] == late.sum() > 0
    np.testing.assert_allclose(means["episode/length"], em["length"][t + 1 :][late].mean(), rtol=1e-5)
    np.testing.assert_allclose(
        means["episode/reward_per_step"], (em["sum_reward"] / em["length"])[t + 1 :][late].mean(), rtol=1e-4
    )
    assert episode_means(after, after) == {}


def test_failure_sampling_counts_the_episodes_that_end(env, unrolled):
    """The default failure-weighted resets count every finished episode on the clip it ran
    (decayed per step), a failure where it ended without truncation; the flying clip, which always
    fails, is the most failed one."""
    s0, out = unrolled
    assert env.config.sampling.mode == "failure"
    decay = env.config.sampling.decay
    done = out["done"] > 0
    fail = done & (out["truncation"] == 0)
    ran = np.concatenate([s0.info["clip"][None], out["clip"][:-1]])  # the clip each step's episode ran
    tries, fails = np.zeros(3), np.zeros(3)
    for t in range(STEPS):
        tries = decay * tries + np.bincount(ran[t][done[t]], minlength=3)
        fails = decay * fails + np.bincount(ran[t][fail[t]], minlength=3)
    np.testing.assert_allclose(out["clip_stats"]["tries"][-1], tries, rtol=1e-5)
    np.testing.assert_allclose(out["clip_stats"]["fails"][-1], fails, rtol=1e-5)
    assert fails[2] > 0 and np.argmax(fails) == 2


def test_draw_clips_follows_failure_rates():
    from jaxschur.envs.g1.tracking import SamplingConfig, draw_clips

    cfg = SamplingConfig(uniform=0.2, prior=2.0)
    stats = {"tries": jnp.array([100.0, 100.0, 0.0, 100.0]), "fails": jnp.array([0.0, 50.0, 0.0, 100.0])}
    rate = (np.asarray(stats["fails"]) + 1.0) / (np.asarray(stats["tries"]) + 2.0)  # unseen clip 2: 0.5
    expect = 0.8 * rate / rate.sum() + 0.05
    keys = jax.random.split(jax.random.PRNGKey(0), 200_000)
    clips = np.asarray(jax.jit(lambda k: draw_clips(stats, cfg, k))(keys))
    assert clips.min() >= 0 and clips.max() <= 3
    np.testing.assert_allclose(np.bincount(clips, minlength=4) / clips.size, expect, atol=0.005)
    uniform = np.asarray(draw_clips(stats, SamplingConfig(uniform=1.0), keys[:40_000]))
    np.testing.assert_allclose(np.bincount(uniform, minlength=4) / uniform.size, 0.25, atol=0.01)


def test_reward_terms_have_methods_and_scales():
    cfg = default_config()
    names = [f.name for f in dataclasses.fields(cfg.reward.scales)]
    assert set(names) >= {"keypoint", "joint", "root_pos", "root_rot", "feet_contact", "action_rate", "torque"}
    assert observation_size(cfg) == 87 + 90 * len(cfg.future_frames)
    assert observation_size(dataclasses.replace(cfg, observe_root_lin_vel=True)) == 90 + 90 * len(cfg.future_frames)


def test_randomize_model_draws_per_env():
    from jaxschur.envs.g1 import randomize
    from jaxschur.envs.g1.base import mj_model, put_model

    sys = put_model(mj_model())
    cfg = randomize.RandomizeConfig()
    batched, axes = randomize.randomize_model(sys, jax.random.split(jax.random.PRNGKey(0), 4), cfg)
    assert batched.body_mass.shape == (4, sys.body_mass.shape[0]) and axes.body_mass == 0 and axes.pair_friction == 0
    assert axes.geom_friction is None  # the rest is shared by all envs
    f = np.asarray(batched.pair_friction[:, :, 0])
    assert (f >= cfg.friction[0]).all() and (f <= cfg.friction[1]).all() and len(np.unique(f[:, 0])) == 4
    scale = np.asarray(batched.body_mass[:, 1:]) / np.asarray(sys.body_mass[1:])
    assert (scale >= cfg.mass_scale[0] - 1e-6).all() and (scale <= cfg.mass_scale[1] + 1e-6).all()
