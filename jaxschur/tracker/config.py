"""The tracker's configuration: the env (`jaxschur.envs.g1.tracking.TrackingConfig`), Brax PPO's arguments and
the networks' sizes, as one frozen `TrackerConfig`.

Its own module because both sides read it: training (`train.py`, with the presets) and the saved
policy (`policy.py`'s `load_policy` rebuilds the networks and the env from the `TrackerConfig` in a
checkpoint's config.json), so the policy never imports training.
"""

from __future__ import annotations

import dataclasses

from jaxschur.envs.g1.tracking import TrackingConfig


@dataclasses.dataclass(frozen=True)
class NetworkConfig:
    policy_hidden: tuple[int, ...] = (512, 256, 128)
    value_hidden: tuple[int, ...] = (512, 256, 128)
    normalize_observations: bool = True
    # Brax divides by sqrt(var + obs_std_eps): without a floor, a feature that barely varies (a held
    # wrist, a reference's constant height) is divided by ~1e-6 and blows the policy up when it moves.
    obs_std_eps: float = 1e-4


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """Arguments of `brax.training.agents.ppo.train` (mujoco_playground's G1 settings by default)."""

    num_envs: int = 8192
    episode_length: int = 1000  # control steps; clips end earlier (truncation)
    unroll_length: int = 20
    batch_size: int = 256
    num_minibatches: int = 32
    num_updates_per_batch: int = 4
    learning_rate: float = 3e-4
    entropy_cost: float = 5e-3
    discounting: float = 0.97
    gae_lambda: float = 0.95
    clipping_epsilon: float = 0.2
    max_grad_norm: float = 1.0
    reward_scaling: float = 1.0
    max_devices: int | None = None  # None: all local devices (pmap)
    # Brax's training-episode metrics (episode/sum_reward, episode/reward/<term>, ...) come through a
    # host callback (every unroll's per-env metrics copied to the host), and XLA programs with host
    # callbacks are never written to JAX's persistent compilation cache: with them on, every chunk
    # compiles its training program afresh. Off, the same metrics come once per epoch from the
    # episode wrapper's on-device totals (TrackingEpisodeWrapper), with no callback.
    log_episode_metrics: bool = True
    num_eval_envs: int = 0  # > 0: Brax's deterministic evaluation after each epoch (eval/episode_reward ...)
    # Adam's moments and step count saved in every checkpoint and put back at the next chunk's first
    # epoch (ppo.train itself always starts from optimizer.init); False: a fresh Adam every chunk
    resume_optimizer: bool = True
    # "adaptive_kl": brax's KL-adaptive learning rate (rsl_rl's "adaptive" schedule): after
    # each minibatch the rate is divided by 1.5 while the policy's KL exceeds 2 desired_kl and multiplied
    # by 1.5 below desired_kl / 2, within [lr_min, lr_max]. The rate lives in the optimiser state, so it
    # carries over chunks with Adam's moments (resume_optimizer). "none": learning_rate throughout.
    learning_rate_schedule: str = "none"
    desired_kl: float = 0.01
    lr_min: float = 1e-5
    lr_max: float = 1e-2


@dataclasses.dataclass(frozen=True)
class TrackerConfig:
    env: TrackingConfig = dataclasses.field(default_factory=TrackingConfig)
    ppo: PPOConfig = dataclasses.field(default_factory=PPOConfig)
    network: NetworkConfig = dataclasses.field(default_factory=NetworkConfig)
    total_steps: int = 500_000_000
    chunk_steps: int = 30_000_000  # upper bound per chunk; chunk_seconds usually stops it first
    epochs_per_chunk: int = 8  # a checkpoint after each
    chunk_seconds: float = 540.0  # 9 minutes, compile included
    seed: int = 0
    max_clips: int | None = None  # training pool cap: the pool is an HLO constant of the training program
    keep_checkpoints: int = 2
    # JAX's persistent compilation cache, turned on by `train` unless one is set already: a later
    # chunk with the same program (and no host callbacks, see PPOConfig.log_episode_metrics) loads
    # its compiled training step instead of compiling it again. JAXSCHUR_JAX_CACHE overrides.
    compile_cache: str | None = "~/.cache/jaxschur/jax"
