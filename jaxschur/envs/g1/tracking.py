"""Whole-body motion tracking for the G1 in MJX (paper Sec. III-D; ExBody2 / PHC-style tracker).

One env follows one reference clip of a bank (`reference.py`): its clip index and phase sit in
`state.info` and are drawn at reset (a random clip, a random start phase), so the 23 driven joints
track the clip from there while the 6 wrists are held at the reference by their actuators.

Action (23,) in [-1, 1] -> position targets `ref_dof[t+1] + action_scale * a` on the driven joints
(a residual on the reference, as most trackers use; `residual_action=False` gives the default pose
as the base instead). Observation: proprioception (29 joint positions about the stand pose, 29 joint
velocities, base angular velocity, with `observe_root_lin_vel` the base linear velocity in the
heading frame, gravity in the base frame, last action) and, for each offset in
`future_frames`, the reference's frame: keypoint positions relative to the robot's own keypoints,
in the robot's heading frame (PHC's local diff), root linear velocity and yaw rate in that frame,
heading relative to the robot (cos, sin), root height, the reference's gravity in its base frame, and
the target DoF; with `privileged_critic` the critic's extras (`privileged`) follow, which only the value
network reads. Rewards are `_reward_<name>` methods weighted by `config.reward.scales.<name>`
and logged as `reward/<name>`. Termination: the robot fell (pelvis more than `fall_drop` below
the reference's, or tipped over while the reference is upright), the mean keypoint distance
exceeds 0.5 m (PHC), or the physics went non-finite. Reaching the clip's last frame ends the
episode as a time-out (truncation, not failure).

Brax's AutoResetWrapper restores a cached first state and keeps the old `info`, so a clip index
kept there would never change; `wrap_for_training` replaces it with `FullResetWrapper`, which
really resets every env that is done (new clip, new phase, fresh physics; the done step's outputs
already hold the fresh state, as with Brax), and with `TrackingEpisodeWrapper`, which counts a
clip's end as truncation.

Departures and choices: clips are drawn uniformly (not by length); foot contact, for reference and
robot alike, is the ankle keypoint's height (`constants.FOOT_CONTACT_HEIGHT`), not MJX's contact
list, so both sides use one rule and the env does not depend on the MJX backend's contact layout.
Through Brax's interface (`reset`/`step`) the bank is closed over and becomes a constant of the
compiled training program; the curation rollout passes it as an argument (`step_with`).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from brax.envs.base import State, Wrapper
from brax.envs.wrappers.training import DomainRandomizationVmapWrapper, VmapWrapper

from jaxschur.robot import constants as RC
from jaxschur.robot import rotations as R
from jaxschur.robot.keypoints import NUM_KEYPOINTS, keypoints_from_bodies, load_keypoints

from . import constants as C
from . import randomize
from .base import G1Env
from .reference import ReferenceClips, frame


@dataclasses.dataclass(frozen=True)
class RewardScales:
    keypoint: float = 1.0
    joint: float = 0.5
    joint_vel: float = 0.1
    root_pos: float = 0.5
    root_rot: float = 0.5
    root_vel: float = 0.3
    feet_contact: float = 0.2
    action_rate: float = -0.02
    torque: float = -2e-5
    termination: float = -5.0


@dataclasses.dataclass(frozen=True)
class RewardConfig:
    scales: RewardScales = dataclasses.field(default_factory=RewardScales)
    keypoint_sigma: float = 0.01  # m^2, mean squared keypoint distance
    joint_sigma: float = 0.1  # rad^2
    joint_vel_sigma: float = 10.0  # (rad/s)^2
    root_pos_sigma: float = 0.01  # m^2
    root_rot_sigma: float = 0.1  # rad^2
    root_vel_sigma: float = 0.25  # (m/s)^2


@dataclasses.dataclass(frozen=True)
class SamplingConfig:
    """How the training resets pick clips (`FullResetWrapper`).

    "uniform": every clip alike. "failure": in proportion to each clip's recent failure rate, so the
    clips the policy cannot yet track come up more often (PHC's hard-negative mining, BeyondMimic's
    adaptive sampling), mixed with a `uniform` share of uniform draws so mastered clips stay in the
    mix. Each clip's rate is (fails + prior/2) / (tries + prior) over the episodes that started on it
    and ended, counted per device and decaying by `decay` per control step (a memory of about
    1/(1-decay) steps); the counts start afresh with each `ppo.train` call (a training chunk)."""

    mode: str = "failure"  # "failure" | "uniform"
    uniform: float = 0.2  # share of uniform draws in "failure" mode
    decay: float = 0.999  # per control step: ~1000 steps (20 s) of memory
    prior: float = 2.0  # pseudo-episodes at failure rate 0.5 for a clip not yet seen


@dataclasses.dataclass(frozen=True)
class TrackingConfig:
    impl: str = "jax"  # mjx.put_model(..., impl=): "jax" or "warp"
    variant: str = C.SCENE_VARIANT
    ctrl_dt: float = C.CTRL_DT
    action_scale: float = 0.5  # rad per unit action
    residual_action: bool = True
    future_frames: tuple[int, ...] = (1, 5, 10)  # reference frames ahead, in control steps
    # the robot's own pelvis linear velocity (heading frame) in the proprioception, as BeyondMimic's
    # actor observes it (a state estimator's output on the robot); off, the policy reads its speed
    # only off joint velocities and the keypoint offsets. Off by default: the policies trained
    # without it (the shipped one) keep their observation layout
    observe_root_lin_vel: bool = False
    # an asymmetric actor-critic: the value network also reads `privileged()` (the robot's true
    # velocity, height, foot contacts and heights, keypoint error, actuator forces), appended after
    # the actor's observation; the policy network reads only the actor's part
    # (jaxschur.tracker.policy), so the deployed actor needs nothing a robot cannot measure
    privileged_critic: bool = False
    random_start: bool = True  # False: every reset starts at the clip's frame 0
    min_start_frames: int = 10  # a random start leaves at least this many frames to track
    init_noise: float = 0.02  # rad, uniform on the DoF at reset
    max_keypoint_error: float = C.MAX_KEYPOINT_ERROR
    fall_drop: float = 0.3  # m, pelvis below the reference's pelvis
    min_upright: float = 0.3  # pelvis z-axis . world z below this while the reference's is above 0.7
    reward: RewardConfig = dataclasses.field(default_factory=RewardConfig)
    randomize: randomize.RandomizeConfig = dataclasses.field(default_factory=randomize.RandomizeConfig)
    sampling: SamplingConfig = dataclasses.field(default_factory=SamplingConfig)  # training resets only


def default_config() -> TrackingConfig:
    return TrackingConfig()


def eval_config(cfg: TrackingConfig) -> TrackingConfig:
    """The same task for evaluation and curation: frame 0 start, no noise, no pushes, nominal model."""
    rnd = dataclasses.replace(cfg.randomize, model=False, push=False)
    return dataclasses.replace(cfg, random_start=False, init_noise=0.0, randomize=rnd)


PROPRIO_SIZE = 2 * RC.NUM_DOF + 3 + 3 + C.NUM_DRIVEN  # 87 (+3 with observe_root_lin_vel)
FRAME_OBS_SIZE = 3 * NUM_KEYPOINTS + 3 + 1 + 2 + 1 + 3 + RC.NUM_DOF  # 90


PRIVILEGED_SIZE = 3 + 1 + 2 + 2 + 1 + RC.NUM_DOF  # 38: `privileged`


def actor_observation_size(cfg: TrackingConfig) -> int:
    """What the policy reads (`observe`)."""
    return PROPRIO_SIZE + 3 * bool(cfg.observe_root_lin_vel) + FRAME_OBS_SIZE * len(cfg.future_frames)


def observation_size(cfg: TrackingConfig) -> int:
    """The env's observation: the actor's, plus `privileged` for the critic with privileged_critic."""
    return actor_observation_size(cfg) + PRIVILEGED_SIZE * bool(cfg.privileged_critic)


def actor_share(cfg: TrackingConfig) -> int | None:
    """The policy network's share of the observation where the critic is privileged; None where
    both networks read all of it (`jaxschur.tracker.policy`'s actor_size)."""
    return actor_observation_size(cfg) if cfg.privileged_critic else None


# ----------------------------------------------------------------------------- pure per-env pieces


def _heading_inv(quat):
    return R.yaw_quat(-R.heading(quat))


def _upright(quat):
    """z component of the body's z axis in the world (1 upright, 0 lying)."""
    return R.quat_rotate(quat, jnp.array([0.0, 0.0, 1.0], quat.dtype))[2]


def _feet_contact(kpos):
    """(N, 3) keypoints -> (2,) float: ankle below FOOT_CONTACT_HEIGHT (left, right)."""
    z = kpos[jnp.array([C.LEFT_ANKLE_KEYPOINT, C.RIGHT_ANKLE_KEYPOINT]), 2]
    return (z < C.FOOT_CONTACT_HEIGHT).astype(kpos.dtype)


def observe(qpos, qvel, kpos, last_action, refs: dict, root_lin_vel: bool = False):
    """One env's observation.

    Args:
      qpos (36,), qvel (35,), kpos (N, 3) the robot's keypoints (world), last_action (23,);
      refs: reference frames ahead, each leaf stacked (K, ...): qpos (K, 36), kpos (K, N, 3),
        root_lin_vel (K, 3), root_ang_vel (K, 3);
      root_lin_vel: `TrackingConfig.observe_root_lin_vel` (the robot's pelvis velocity after its
        angular velocity, in its heading frame as the reference's velocities are).
    Returns (actor_observation_size(cfg),): PROPRIO_SIZE (+3) + K * FRAME_OBS_SIZE.
    """
    assert qpos.shape == (RC.QPOS_SIZE,) and kpos.shape == (NUM_KEYPOINTS, 3), (qpos.shape, kpos.shape)
    quat = R.quat_normalize(qpos[3:7])
    inv_yaw = _heading_inv(quat)
    gravity = R.quat_rotate(R.quat_conj(quat), jnp.array([0.0, 0.0, -1.0], qpos.dtype))
    proprio = [
        qpos[C.QPOS_DOF :] - jnp.asarray(RC.STAND_DOF),
        0.05 * qvel[C.QVEL_DOF :],
        0.25 * qvel[3:6],  # a free joint's angular velocity is in the body frame
        *([R.quat_rotate(inv_yaw, qvel[:3])] if root_lin_vel else []),  # its linear velocity is in the world
        gravity,
        last_action,
    ]
    K = refs["qpos"].shape[0]
    rq = R.quat_normalize(refs["qpos"][:, 3:7])  # (K, 4)
    inv_k = jnp.broadcast_to(inv_yaw, (K, 4))
    diff = R.quat_rotate(inv_k[:, None, :], refs["kpos"] - kpos[None])  # (K, N, 3)
    vel = R.quat_rotate(inv_k, refs["root_lin_vel"])  # (K, 3)
    dyaw = R.heading(rq) - R.heading(quat)  # (K,)
    ref_gravity = R.quat_rotate(R.quat_conj(rq), jnp.broadcast_to(jnp.array([0.0, 0.0, -1.0], qpos.dtype), (K, 3)))
    per_frame = jnp.concatenate(
        [
            diff.reshape(K, 3 * NUM_KEYPOINTS),  # (K, 3N)
            vel,
            0.25 * refs["root_ang_vel"][:, 2:3],
            jnp.stack([jnp.cos(dyaw), jnp.sin(dyaw)], axis=-1),
            refs["qpos"][:, 2:3],
            ref_gravity,
            refs["qpos"][:, C.QPOS_DOF :] - jnp.asarray(RC.STAND_DOF)[None],
        ],
        axis=-1,
    )  # (K, FRAME_OBS_SIZE)
    return jnp.concatenate(proprio + [per_frame.reshape(-1)])


def privileged(qpos, qvel, kpos, force, kp_err):
    """The critic's extras (PRIVILEGED_SIZE,): the pelvis linear velocity in the robot's heading
    frame (3), pelvis height (1), foot contacts and ankle-keypoint heights (2 + 2, left, right), the
    mean keypoint error `kp_err` (1, `keypoint_error`, which the step computes anyway) and 0.01 x the
    29 actuator forces (N m; zeros in a reset state, which `mjx.kinematics` fills without computing
    forces)."""
    quat = R.quat_normalize(qpos[3:7])
    feet = kpos[jnp.array([C.LEFT_ANKLE_KEYPOINT, C.RIGHT_ANKLE_KEYPOINT]), 2]
    return jnp.concatenate(
        [
            R.quat_rotate(_heading_inv(quat), qvel[:3]),
            qpos[2:3],
            _feet_contact(kpos),
            feet,
            jnp.reshape(kp_err, (1,)),
            0.01 * force,
        ]
    ).astype(jnp.float32)


def frames_ahead(bank, clip, phase, offsets, dt) -> dict:
    """Reference frames at phase + each offset, stacked (K, ...)."""
    fs = [frame(bank, clip, phase + o, dt) for o in offsets]
    return {k: jnp.stack([f[k] for f in fs]) for k in ("qpos", "kpos", "root_lin_vel", "root_ang_vel")}


def keypoint_error(kpos, ref_kpos):
    """Mean keypoint distance (m), (N, 3) each."""
    return jnp.mean(jnp.linalg.norm(kpos - ref_kpos, axis=-1))


def fallen(cfg: TrackingConfig, qpos, ref_qpos):
    """The pelvis dropped `fall_drop` below the reference's, or tipped over while the reference is upright."""
    drop = ref_qpos[2] - qpos[2] > cfg.fall_drop
    tipped = (_upright(R.quat_normalize(qpos[3:7])) < cfg.min_upright) & (
        _upright(R.quat_normalize(ref_qpos[3:7])) > 0.7
    )
    return drop | tipped


def targets(cfg: TrackingConfig, action, ref_dof):
    """Action (23,) and reference DoF (29,) -> position targets (29,); wrists held at the reference."""
    base = ref_dof if cfg.residual_action else jnp.asarray(RC.STAND_DOF)
    driven = jnp.asarray(C.DRIVEN_INDICES)
    a = jnp.clip(action, -1.0, 1.0)
    return ref_dof.at[driven].set(base[driven] + cfg.action_scale * a)


def reset_qvel(ref: dict):
    """Reference velocities -> MuJoCo qvel (35,): world linear, body-frame angular, DoF rates."""
    quat = R.quat_normalize(ref["qpos"][3:7])
    return jnp.concatenate([ref["root_lin_vel"], R.quat_rotate(R.quat_conj(quat), ref["root_ang_vel"]), ref["dof_vel"]])


# ----------------------------------------------------------------------------- the env


class TrackingEnv(G1Env):
    """Single-env tracking task (vmap it, or wrap it with `wrap_for_training`)."""

    def __init__(self, clips: ReferenceClips | None, config: TrackingConfig | None = None):
        """clips: the bank that `reset`/`step` close over (Brax's interface); None for an env driven
        only through `reset_with`/`init_state`/`step_with`, which take the bank as an argument."""
        config = config or default_config()
        super().__init__(config.variant, config.impl, config.ctrl_dt)
        self._config = config
        self._clips = clips
        self._bank = None if clips is None else clips.bank()
        self._kps = load_keypoints()
        names = tuple(f.name for f in dataclasses.fields(config.reward.scales))
        missing = [n for n in names if not hasattr(self, f"_reward_{n}")]
        if missing:
            raise ValueError(f"reward scales without a _reward_ method: {missing}")
        self._reward_names = names

    @property
    def config(self) -> TrackingConfig:
        return self._config

    @property
    def clips(self) -> ReferenceClips:
        return self._clips

    @property
    def observation_size(self) -> int:
        return observation_size(self._config)

    @property
    def reward_names(self) -> tuple[str, ...]:
        return self._reward_names

    # -------------------------------------------------------------- Brax interface (closed-over bank)

    def reset(self, rng, clip=None) -> State:
        return self.reset_with(self._closed_bank(), rng, clip)

    def step(self, state: State, action) -> State:
        return self.step_with(self._closed_bank(), state, action)

    def _closed_bank(self):
        if self._bank is None:
            raise ValueError("this TrackingEnv has no clips of its own; use reset_with/step_with(bank, ...)")
        return self._bank

    # -------------------------------------------------------------- bank as an argument

    def reset_with(self, bank, rng, clip=None) -> State:
        """A random clip of `bank` (or clip index `clip`) at a random phase (frame 0 when
        `random_start` is off)."""
        k_clip, k_phase, k_init = jax.random.split(rng, 3)
        n_clips = bank["length"].shape[0]
        if clip is None:
            clip = jax.random.randint(k_clip, (), 0, n_clips)
        if self._config.random_start:
            span = jnp.maximum(bank["length"][clip] - self._config.min_start_frames, 1)
            phase = jax.random.randint(k_phase, (), 0, 1 << 30) % span
        else:
            phase = jnp.zeros((), jnp.int32)
        return self.init_state(bank, clip, phase, k_init)

    def init_state(self, bank, clip, phase, rng) -> State:
        """The robot placed on reference frame `phase` of clip `clip`, with the reference's velocities."""
        cfg = self._config
        k_noise, k_next = jax.random.split(rng)
        clip = jnp.asarray(clip, jnp.int32)
        phase = jnp.asarray(phase, jnp.int32)
        ref = frame(bank, clip, phase, self.dt)
        qpos = ref["qpos"]
        if cfg.init_noise > 0:
            noise = jax.random.uniform(k_noise, (RC.NUM_DOF,), minval=-cfg.init_noise, maxval=cfg.init_noise)
            lim = jnp.asarray(RC.JOINT_LIMITS)
            qpos = qpos.at[C.QPOS_DOF :].set(jnp.clip(qpos[C.QPOS_DOF :] + noise, lim[:, 0], lim[:, 1]))
        qpos = qpos.at[3:7].set(R.quat_normalize(qpos[3:7]))
        data = self.pipeline_init(qpos, reset_qvel(ref), ref["qpos"][C.QPOS_DOF :])
        last_action = jnp.zeros(C.NUM_DRIVEN, jnp.float32)
        kpos, _ = keypoints_from_bodies(self._kps, data.xpos, data.xquat)
        kp_err = keypoint_error(kpos, ref["kpos"])
        obs = observe(
            data.qpos,
            data.qvel,
            kpos,
            last_action,
            frames_ahead(bank, clip, phase, cfg.future_frames, self.dt),
            cfg.observe_root_lin_vel,
        )
        if cfg.privileged_critic:
            obs = jnp.concatenate([obs, privileged(data.qpos, data.qvel, kpos, data.actuator_force, kp_err)])
        zero = jnp.zeros((), jnp.float32)
        info = {
            "rng": k_next,
            "clip": clip,
            "phase": phase,
            "since_reset": jnp.zeros((), jnp.int32),
            "last_action": last_action,
            "time_out": zero,
            "terminated": zero,
            "keypoint_error": kp_err,
        }
        metrics = {f"reward/{n}": zero for n in self._reward_names}
        metrics.update(keypoint_error=zero, reward_per_step=zero)
        return State(data, obs, zero, zero, metrics, info)

    def step_with(self, bank, state: State, action) -> State:
        cfg = self._config
        info = state.info
        rng, k_push = jax.random.split(info["rng"])
        clip, phase = info["clip"], info["phase"] + 1
        ref = frame(bank, clip, phase, self.dt)
        data = state.pipeline_state
        if cfg.randomize.push:
            data = data.replace(qvel=randomize.push(k_push, data.qvel, info["since_reset"], cfg.randomize, self.dt))
        data = self.pipeline_step(data, targets(cfg, action, ref["qpos"][C.QPOS_DOF :]))

        qpos, qvel = data.qpos, data.qvel
        kpos, _ = keypoints_from_bodies(self._kps, data.xpos, data.xquat)
        finite = jnp.all(jnp.isfinite(qpos)) & jnp.all(jnp.isfinite(qvel)) & jnp.all(jnp.isfinite(kpos))
        kp_err = keypoint_error(kpos, ref["kpos"])
        terminated = ~finite | (kp_err > cfg.max_keypoint_error) | fallen(cfg, qpos, ref["qpos"])
        time_out = (phase >= bank["length"][clip] - 1) & ~terminated
        ctx = {
            "qpos": qpos,
            "qvel": qvel,
            "kpos": kpos,
            "force": data.actuator_force,
            "action": action,
            "last_action": info["last_action"],
            "ref": ref,
            "terminated": terminated,
        }
        terms = {n: jnp.nan_to_num(getattr(self, f"_reward_{n}")(ctx)) for n in self._reward_names}
        reward = sum(getattr(cfg.reward.scales, n) * terms[n] for n in self._reward_names)
        reward = jnp.where(finite, reward, cfg.reward.scales.termination).astype(jnp.float32)

        obs = observe(
            qpos,
            qvel,
            kpos,
            action,
            frames_ahead(bank, clip, phase, cfg.future_frames, self.dt),
            cfg.observe_root_lin_vel,
        )
        if cfg.privileged_critic:
            obs = jnp.concatenate([obs, privileged(qpos, qvel, kpos, data.actuator_force, kp_err)])
        obs = jnp.where(finite, jnp.nan_to_num(obs), 0.0)
        new_info = {
            **info,
            "rng": rng,
            "phase": phase,
            "since_reset": info["since_reset"] + 1,
            "last_action": action,
            "time_out": time_out.astype(jnp.float32),
            "terminated": terminated.astype(jnp.float32),
            "keypoint_error": jnp.where(finite, kp_err, jnp.inf),
        }
        metrics = {f"reward/{n}": terms[n] for n in self._reward_names}
        metrics.update(keypoint_error=jnp.where(finite, kp_err, 0.0), reward_per_step=reward)
        done = (terminated | time_out).astype(jnp.float32)
        return state.replace(pipeline_state=data, obs=obs, reward=reward, done=done, metrics=metrics, info=new_info)

    # -------------------------------------------------------------- rewards (one env, scalars)

    def _reward_keypoint(self, ctx):
        d2 = jnp.sum((ctx["kpos"] - ctx["ref"]["kpos"]) ** 2, axis=-1)
        return jnp.exp(-jnp.mean(d2) / self._config.reward.keypoint_sigma)

    def _reward_joint(self, ctx):
        driven = jnp.asarray(C.DRIVEN_INDICES) + C.QPOS_DOF
        d2 = (ctx["qpos"][driven] - ctx["ref"]["qpos"][driven]) ** 2
        return jnp.exp(-jnp.mean(d2) / self._config.reward.joint_sigma)

    def _reward_joint_vel(self, ctx):
        driven = jnp.asarray(C.DRIVEN_INDICES)
        d2 = (ctx["qvel"][C.QVEL_DOF :][driven] - ctx["ref"]["dof_vel"][driven]) ** 2
        return jnp.exp(-jnp.mean(d2) / self._config.reward.joint_vel_sigma)

    def _reward_root_pos(self, ctx):
        d2 = jnp.sum((ctx["qpos"][:3] - ctx["ref"]["qpos"][:3]) ** 2)
        return jnp.exp(-d2 / self._config.reward.root_pos_sigma)

    def _reward_root_rot(self, ctx):
        ang = R.quat_angle(R.quat_normalize(ctx["qpos"][3:7]), R.quat_normalize(ctx["ref"]["qpos"][3:7]))
        return jnp.exp(-(ang**2) / self._config.reward.root_rot_sigma)

    def _reward_root_vel(self, ctx):
        d2 = jnp.sum((ctx["qvel"][:3] - ctx["ref"]["root_lin_vel"]) ** 2)
        return jnp.exp(-d2 / self._config.reward.root_vel_sigma)

    def _reward_feet_contact(self, ctx):
        return jnp.mean((_feet_contact(ctx["kpos"]) == _feet_contact(ctx["ref"]["kpos"])).astype(jnp.float32))

    def _reward_action_rate(self, ctx):
        return jnp.sum((ctx["action"] - ctx["last_action"]) ** 2)

    def _reward_torque(self, ctx):
        return jnp.sum(ctx["force"] ** 2)

    def _reward_termination(self, ctx):
        return ctx["terminated"].astype(jnp.float32)


# ----------------------------------------------------------------------------- training wrappers


class TrackingEpisodeWrapper(Wrapper):
    """Brax's EpisodeWrapper (step count, episode metrics), plus the clip's end as truncation:
    `truncation` is 1 when the episode ends by the step limit or the clip's end, not by a failure.

    `info["episode_totals"]` adds up, per env, the metrics of the episodes it has finished since the
    last reset (brax's EpisodeMetricsLogger's means, `_per_step` metrics divided by the length, and
    "episodes", their count): the trainer reads them between epochs, so the training curve needs no
    host callback in the training program (`tracker.train.episode_means`)."""

    def __init__(self, env, episode_length: int, action_repeat: int = 1):
        super().__init__(env)
        if action_repeat != 1:
            raise ValueError("the tracking env steps at the control rate; use action_repeat=1")
        self.episode_length = int(episode_length)

    def reset(self, rng) -> State:
        state = self.env.reset(rng)
        zeros = jnp.zeros(rng.shape[:-1])
        state.info["steps"] = zeros
        state.info["truncation"] = zeros
        state.info["episode_done"] = zeros
        state.info["episode_metrics"] = {"sum_reward": zeros, "length": zeros, **{k: zeros for k in state.metrics}}
        state.info["episode_totals"] = {"episodes": zeros, **{k: zeros for k in state.info["episode_metrics"]}}
        return state

    def step(self, state: State, action) -> State:
        prev_done = state.info["episode_done"]
        state = self.env.step(state, action)
        steps = state.info["steps"] + 1
        limit = steps >= self.episode_length
        terminated = state.info["terminated"]
        done = jnp.maximum(state.done, limit.astype(state.done.dtype))
        state.info["truncation"] = jnp.where(limit | (state.info["time_out"] > 0), 1.0 - terminated, 0.0)
        state.info["steps"] = steps
        em = dict(state.info["episode_metrics"])
        em["sum_reward"] = em["sum_reward"] * (1 - prev_done) + state.reward
        em["length"] = em["length"] * (1 - prev_done) + 1
        for k, v in state.metrics.items():
            em[k] = em[k] * (1 - prev_done) + v
        state.info["episode_metrics"] = em
        state.info["episode_done"] = done
        totals = dict(state.info["episode_totals"])
        totals["episodes"] = totals["episodes"] + done
        for k, v in em.items():
            totals[k] = totals[k] + done * (v / em["length"] if k.endswith("_per_step") else v)
        state.info["episode_totals"] = totals
        return state.replace(done=done)


class FullResetWrapper(Wrapper):
    """Auto-reset that really resets: every env that is done gets `reset` afresh (a new clip index
    and phase in `info`, new physics), with a key from its own `info["rng"]`. The episode wrapper's
    own keys (steps, episode metrics) carry on as in Brax's AutoResetWrapper.

    With `config.sampling.mode == "failure"` the fresh clips are drawn by recent failure rate
    (`SamplingConfig`); the per-clip counts sit in `info["clip_stats"]` (`tries`, `fails`: (n_clips,)
    per device, not per env), updated with every episode that ends.

    `self.env` is a TrackingEpisodeWrapper around a (domain-randomising) vmap wrapper; the fresh
    states come from the latter, so the episode bookkeeping is not reset with them."""

    def __init__(self, env):
        super().__init__(env)
        self._sampling = env.unwrapped.config.sampling
        if self._sampling.mode not in ("uniform", "failure"):
            raise ValueError(f"sampling.mode must be 'uniform' or 'failure', got {self._sampling.mode!r}")

    @property
    def adaptive(self) -> bool:
        return self._sampling.mode == "failure"

    def reset(self, rng) -> State:
        state = self.env.reset(rng)
        if self.adaptive:
            n_clips = self.env.unwrapped.clips.num_clips
            state.info["clip_stats"] = {"tries": jnp.zeros(n_clips), "fails": jnp.zeros(n_clips)}
        return state

    def step(self, state: State, action) -> State:
        if "steps" in state.info:
            state.info["steps"] = jnp.where(state.done > 0, 0.0, state.info["steps"])
        state = state.replace(done=jnp.zeros_like(state.done))
        info = dict(state.info)
        stats = info.pop("clip_stats", None)  # per device, not per env: kept out of the vmapped step
        state = self.env.step(state.replace(info=info), action)
        if self.adaptive:
            state.info["clip_stats"] = stats = self._count(stats, state)
        vmapped = self.env.env  # the vmap layer under the episode wrapper

        def fresh(state):
            keys = jax.vmap(lambda k: jax.random.fold_in(k, 1))(state.info["rng"])
            if self.adaptive:
                new = vmapped.reset(keys, draw_clips(stats, self._sampling, keys))
            else:
                new = vmapped.reset(keys)
            done = state.done > 0

            def where(a, b):
                return jnp.where(done.reshape(done.shape + (1,) * (a.ndim - 1)), a, b)

            info = dict(state.info)
            for k, v in new.info.items():
                info[k] = jax.tree.map(where, v, state.info[k])
            return state.replace(
                pipeline_state=jax.tree.map(where, new.pipeline_state, state.pipeline_state),
                obs=where(new.obs, state.obs),
                info=info,
            )

        return jax.lax.cond(jnp.any(state.done > 0), fresh, lambda s: s, state)

    def _count(self, stats, state):
        """The counts decayed one step, plus the episodes that ended this step on their clips."""
        n_clips = stats["tries"].shape[-1]
        clip, done = state.info["clip"], state.done
        fail = done * state.info["terminated"]
        decay = self._sampling.decay
        return {
            "tries": decay * stats["tries"] + jax.ops.segment_sum(done, clip, n_clips),
            "fails": decay * stats["fails"] + jax.ops.segment_sum(fail, clip, n_clips),
        }


def draw_clips(stats, cfg: SamplingConfig, keys):
    """Clip indices (B,), one per key, drawn by `SamplingConfig`'s failure weighting from
    `stats` (tries, fails: (n_clips,)). Inverse-CDF draws: one uniform per env, not one per clip."""
    rate = (stats["fails"] + 0.5 * cfg.prior) / (stats["tries"] + cfg.prior)
    n_clips = rate.shape[-1]
    p = (1.0 - cfg.uniform) * rate / jnp.sum(rate) + cfg.uniform / n_clips
    cdf = jnp.cumsum(p)
    u = jax.vmap(lambda k: jax.random.uniform(jax.random.fold_in(k, 2)))(keys) * cdf[-1]
    return jnp.minimum(jnp.searchsorted(cdf, u, side="right"), n_clips - 1).astype(jnp.int32)


class _VmapWrapper(VmapWrapper):
    """Brax's VmapWrapper whose reset can be told each env's clip."""

    def reset(self, rng, clip=None) -> State:
        if clip is None:
            return super().reset(rng)
        return jax.vmap(self.env.reset)(rng, clip)


class _DomainRandomizationVmapWrapper(DomainRandomizationVmapWrapper):
    """Brax's DomainRandomizationVmapWrapper (one model per env) whose reset can be told each env's clip."""

    def reset(self, rng, clip=None) -> State:
        if clip is None:
            return super().reset(rng)

        def reset(sys, rng, clip):
            with self.v_env_fn(sys) as v_env:
                return v_env.reset(rng, clip)

        return jax.vmap(reset, in_axes=[self._in_axes, 0, 0])(self._sys_v, rng, clip)


def wrap_for_training(env: TrackingEnv, episode_length: int = 1000, action_repeat: int = 1, randomization_fn=None):
    """Brax's `envs.training.wrap` with the real reset: pass as ppo.train(wrap_env_fn=...)."""
    if randomization_fn is None:
        inner = _VmapWrapper(env)
    else:
        inner = _DomainRandomizationVmapWrapper(env, randomization_fn)
    return FullResetWrapper(TrackingEpisodeWrapper(inner, episode_length, action_repeat))
