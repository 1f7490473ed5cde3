"""The trained tracker: Brax PPO networks, their parameters on disk, deterministic inference.

Brax's PPO returns params as `(normalizer, policy, value)`: a `RunningStatisticsState` (observation
mean / std and a UInt64 count) and two flax parameter dicts. On disk they are one checkpoint of
`jaxschur.core.ckpt` (safetensors keyed "normalizer/mean", "policy/params/hidden_0/kernel", ...,
plus `config.json` holding the `TrackerConfig` (config.py), observation and action sizes), readable
with numpy alone; `load_policy` rebuilds the networks from that config. Brax's own orbax checkpoints
are not used: they need the network factory to be code-identical to read back.

Curation and evaluation act with the mean action (`deterministic=True`: tanh of the Gaussian mean,
Brax's `mode`), training samples.

An asymmetric actor-critic (`TrackingConfig.privileged_critic`) keeps one flat observation: the
actor's part first, the critic's privileged extras after it (`jaxschur.envs.g1.tracking.observation_size`
counts both, `actor_observation_size` the first part). Both networks share Brax's normaliser over
the whole vector; the policy MLP reads the normalised first `actor_size` entries, the value MLP
all of them, so a deployed actor needs nothing the robot cannot measure.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from jaxschur.core.ckpt import load_checkpoint, save_checkpoint
from jaxschur.core.config import from_dict, to_dict

if TYPE_CHECKING:
    from jaxschur.tracker.config import NetworkConfig


def make_networks(obs_size: int, action_size: int, net: NetworkConfig, actor_size: int | None = None):
    """Brax `PPONetworks` for flat observations of `obs_size`; with `actor_size` < obs_size the
    policy reads only the first actor_size entries (an asymmetric critic, see the module docstring)."""
    from brax.training import types
    from brax.training.acme import running_statistics

    pre = running_statistics.normalize if net.normalize_observations else types.identity_observation_preprocessor
    return network_factory(net, actor_size)(obs_size, action_size, preprocess_observations_fn=pre)


def _asymmetric_networks(obs_size, action_size, preprocess_observations_fn, *, actor_size: int, net: NetworkConfig):
    """make_ppo_networks's networks (same MLPs, activation, init and tanh-normal head) with the
    policy on the first actor_size normalised entries and the value on all obs_size."""
    from brax.training import distribution, networks
    from brax.training.agents.ppo import networks as ppo_networks

    if not isinstance(obs_size, int):  # ppo.train passes the observation's shape, (O,)
        obs_size = int(obs_size[-1])
    if not 0 < actor_size <= obs_size:
        raise ValueError(f"actor_size {actor_size} must be in (0, obs_size {obs_size}]")
    dist = distribution.NormalTanhDistribution(event_size=action_size)

    def actor_pre(obs, params):
        return preprocess_observations_fn(obs, params)[..., :actor_size]

    act = jax.nn.silu  # make_ppo_networks's default (swish); make_*_network's own default is relu
    policy = networks.make_policy_network(
        dist.param_size,
        actor_size,
        preprocess_observations_fn=actor_pre,
        hidden_layer_sizes=tuple(net.policy_hidden),
        activation=act,
    )
    value = networks.make_value_network(
        obs_size,
        preprocess_observations_fn=preprocess_observations_fn,
        hidden_layer_sizes=tuple(net.value_hidden),
        activation=act,
    )
    return ppo_networks.PPONetworks(policy_network=policy, value_network=value, parametric_action_distribution=dist)


def network_factory(net: NetworkConfig, actor_size: int | None = None):
    """For `ppo.train(network_factory=...)`: (obs_size, action_size, preprocess_observations_fn) -> networks."""
    from brax.training.agents.ppo import networks as ppo_networks

    if actor_size is not None:
        return functools.partial(_asymmetric_networks, actor_size=int(actor_size), net=net)
    return functools.partial(
        ppo_networks.make_ppo_networks,
        policy_hidden_layer_sizes=tuple(net.policy_hidden),
        value_hidden_layer_sizes=tuple(net.value_hidden),
    )


def init_params(key, obs_size: int, action_size: int, net: NetworkConfig, actor_size: int | None = None):
    """Fresh (normalizer, policy, value) params, as Brax's PPO initialises them."""
    from brax.training.acme import running_statistics, specs

    nets = make_networks(obs_size, action_size, net, actor_size)
    k_pol, k_val = jax.random.split(key)
    norm = running_statistics.init_state(specs.Array((obs_size,), jnp.dtype("float32")), std_eps=net.obs_std_eps)
    return norm, nets.policy_network.init(k_pol), nets.value_network.init(k_val)


def params_to_tree(params) -> dict:
    """(normalizer, policy, value) -> a plain dict pytree of arrays for `save_checkpoint`."""
    norm, pol, val = jax.device_get(params)
    return {
        "normalizer": {
            "mean": np.asarray(norm.mean, np.float32),
            "std": np.asarray(norm.std, np.float32),
            "summed_variance": np.asarray(norm.summed_variance, np.float32),
            "count_hi": np.asarray(norm.count.hi, np.uint32),
            "count_lo": np.asarray(norm.count.lo, np.uint32),
            "std_eps": np.asarray(norm.std_eps, np.float32),
        },
        "policy": jax.tree.map(np.asarray, dict(pol)),
        "value": jax.tree.map(np.asarray, dict(val)),
    }


def params_from_tree(tree: dict):
    """Inverse of `params_to_tree` (arrays as jnp)."""
    from brax.training import types
    from brax.training.acme import running_statistics

    n = tree["normalizer"]
    norm = running_statistics.RunningStatisticsState(
        count=types.UInt64(hi=np.uint32(n["count_hi"]), lo=np.uint32(n["count_lo"])),
        mean=jnp.asarray(n["mean"]),
        summed_variance=jnp.asarray(n["summed_variance"]),
        std=jnp.asarray(n["std"]),
        std_eps=float(n.get("std_eps", 0.0)),
    )
    return norm, jax.tree.map(jnp.asarray, tree["policy"]), jax.tree.map(jnp.asarray, tree["value"])


@dataclasses.dataclass(frozen=True, eq=False)
class TrackerPolicy:
    """A trained tracker: its full training config (env included) and (normalizer, policy, value)."""

    config: object  # jaxschur.tracker.config.TrackerConfig
    params: tuple
    obs_size: int
    action_size: int
    env_steps: int = 0
    meta: dict = dataclasses.field(default_factory=dict)  # checkpoint extras: train_seconds, chunk, history

    def __post_init__(self):
        try:
            width = int(self.params[1]["params"]["hidden_0"]["kernel"].shape[0])
        except (KeyError, TypeError, IndexError, AttributeError):  # not Brax MLP params: nothing to check
            return
        want = self.policy_obs_size
        if width != want:
            raise ValueError(
                f"the policy network reads {width} observations but its config gives {want} "
                "(init_params needs actor_size where env.privileged_critic is on)"
            )

    @property
    def actor_size(self) -> int | None:
        """Observations the policy network reads: None when it reads all obs_size (no privileged critic)."""
        from jaxschur.envs.g1.tracking import actor_share

        env = getattr(self.config, "env", None)
        return actor_share(env) if env is not None else None

    @property
    def policy_obs_size(self) -> int:
        """The policy network's input width: what a deployed policy is fed."""
        return self.actor_size or self.obs_size

    @functools.cached_property
    def networks(self):
        return make_networks(self.obs_size, self.action_size, self.config.network, self.actor_size)

    def act(self, params, obs):
        """Deterministic action (B, A) for observations (B, O), or for the actor's part alone (B,
        actor_size) where the critic is privileged (its extras are zero-filled: the policy never reads
        them); jittable, params traced."""
        from brax.training.agents.ppo import networks as ppo_networks

        n = self.actor_size
        if n is not None and obs.shape[-1] == n < self.obs_size:
            obs = jnp.concatenate([obs, jnp.zeros(obs.shape[:-1] + (self.obs_size - n,), obs.dtype)], axis=-1)
        policy = ppo_networks.make_inference_fn(self.networks)(params, deterministic=True)
        action, _ = policy(obs, jax.random.PRNGKey(0))
        return action


def save_policy(path, policy: TrackerPolicy) -> str:
    """Write the policy (a few MB) and its config; `load_policy` reads it back."""
    extra = {**policy.meta, "obs_size": policy.obs_size, "action_size": policy.action_size, "kind": "jaxschur-tracker"}
    return save_checkpoint(
        str(path), params_to_tree(policy.params), config=policy.config, step=policy.env_steps, extra_state=extra
    )


def load_policy(path) -> TrackerPolicy:
    from jaxschur.tracker.config import TrackerConfig  # the env's config: imports brax and MJX, so not at import time

    tree, meta = load_checkpoint(str(path))
    try:
        cfg = from_dict(TrackerConfig, meta["config"])
        extra = meta["extra"]
        sizes = int(extra["obs_size"]), int(extra["action_size"])
        params = params_from_tree(tree)
    except (KeyError, TypeError, ValueError) as e:  # ConfigError is a ValueError
        what = f"missing {e}" if isinstance(e, KeyError) else " ".join(str(e).split())
        raise ValueError(
            f"{path}: not a tracker policy ({type(e).__name__}: {what}); export it again with "
            "`python -m jaxschur tracker export`"
        ) from e
    return TrackerPolicy(cfg, params, *sizes, int(meta["step"]), dict(extra))


def config_dict(policy: TrackerPolicy) -> dict:
    return to_dict(policy.config)
