"""The trained tracker: Brax PPO networks, their parameters on disk, deterministic inference.

Brax's PPO returns params as `(normalizer, policy, value)`: a `RunningStatisticsState` (observation
mean / std and a UInt64 count) and two flax parameter dicts. On disk they are one checkpoint of
`jaxschur.core.ckpt` (safetensors keyed "normalizer/mean", "policy/params/hidden_0/kernel", ...,
plus `config.json` holding the `TrackerConfig`, observation and action sizes), readable with numpy
alone; `load_policy` rebuilds the networks from that config. Brax's own orbax checkpoints are not
used: they need the network factory to be code-identical to read back.

Curation and evaluation act with the mean action (`deterministic=True`: tanh of the Gaussian mean,
Brax's `mode`), training samples.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxschur.core.ckpt import load_checkpoint, save_checkpoint
from jaxschur.core.config import from_dict, to_dict


@dataclasses.dataclass(frozen=True)
class NetworkConfig:
    policy_hidden: tuple[int, ...] = (512, 256, 128)
    value_hidden: tuple[int, ...] = (512, 256, 128)
    normalize_observations: bool = True
    # Brax divides by sqrt(var + obs_std_eps): without a floor, a feature that barely varies (a held
    # wrist, a reference's constant height) is divided by ~1e-6 and blows the policy up when it moves.
    obs_std_eps: float = 1e-4


def make_networks(obs_size: int, action_size: int, net: NetworkConfig):
    """Brax `PPONetworks` for flat observations of `obs_size`."""
    from brax.training.acme import running_statistics
    from brax.training.agents.ppo import networks as ppo_networks
    from brax.training import types

    pre = running_statistics.normalize if net.normalize_observations else types.identity_observation_preprocessor
    return ppo_networks.make_ppo_networks(
        obs_size, action_size, preprocess_observations_fn=pre,
        policy_hidden_layer_sizes=tuple(net.policy_hidden), value_hidden_layer_sizes=tuple(net.value_hidden),
    )  # fmt: skip


def network_factory(net: NetworkConfig):
    """For `ppo.train(network_factory=...)`: (obs_size, action_size, preprocess_observations_fn) -> networks."""
    from brax.training.agents.ppo import networks as ppo_networks

    return functools.partial(ppo_networks.make_ppo_networks, policy_hidden_layer_sizes=tuple(net.policy_hidden),
                             value_hidden_layer_sizes=tuple(net.value_hidden))  # fmt: skip


def init_params(key, obs_size: int, action_size: int, net: NetworkConfig):
    """Fresh (normalizer, policy, value) params, as Brax's PPO initialises them."""
    from brax.training.acme import running_statistics
    from brax.training.acme import specs

    nets = make_networks(obs_size, action_size, net)
    k_pol, k_val = jax.random.split(key)
    norm = running_statistics.init_state(specs.Array((obs_size,), jnp.dtype("float32")), std_eps=net.obs_std_eps)
    return norm, nets.policy_network.init(k_pol), nets.value_network.init(k_val)


def params_to_tree(params) -> dict:
    """(normalizer, policy, value) -> a plain dict pytree of arrays for `save_checkpoint`."""
    norm, pol, val = jax.device_get(params)
    return {
        "normalizer": {
            "mean": np.asarray(norm.mean, np.float32), "std": np.asarray(norm.std, np.float32),
            "summed_variance": np.asarray(norm.summed_variance, np.float32),
            "count_hi": np.asarray(norm.count.hi, np.uint32), "count_lo": np.asarray(norm.count.lo, np.uint32),
            "std_eps": np.asarray(norm.std_eps, np.float32),
        },
        "policy": jax.tree.map(np.asarray, dict(pol)), "value": jax.tree.map(np.asarray, dict(val)),
    }  # fmt: skip


def params_from_tree(tree: dict):
    """Inverse of `params_to_tree` (arrays as jnp)."""
    from brax.training import types
    from brax.training.acme import running_statistics

    n = tree["normalizer"]
    norm = running_statistics.RunningStatisticsState(
        count=types.UInt64(hi=np.uint32(n["count_hi"]), lo=np.uint32(n["count_lo"])),
        mean=jnp.asarray(n["mean"]), summed_variance=jnp.asarray(n["summed_variance"]), std=jnp.asarray(n["std"]),
        std_eps=float(n.get("std_eps", 0.0)),
    )  # fmt: skip
    return norm, jax.tree.map(jnp.asarray, tree["policy"]), jax.tree.map(jnp.asarray, tree["value"])


@dataclasses.dataclass(frozen=True, eq=False)
class TrackerPolicy:
    """A trained tracker: its full training config (env included) and (normalizer, policy, value)."""

    config: object  # jaxschur.tracker.train.TrackerConfig
    params: tuple
    obs_size: int
    action_size: int
    env_steps: int = 0
    meta: dict = dataclasses.field(default_factory=dict)  # checkpoint extras: train_seconds, chunk, history

    @functools.cached_property
    def networks(self):
        return make_networks(self.obs_size, self.action_size, self.config.network)

    def act(self, params, obs):
        """Deterministic action (B, A) for observations (B, O); jittable, params traced."""
        from brax.training.agents.ppo import networks as ppo_networks

        policy = ppo_networks.make_inference_fn(self.networks)(params, deterministic=True)
        action, _ = policy(obs, jax.random.PRNGKey(0))
        return action


def save_policy(path, policy: TrackerPolicy) -> str:
    """Write the policy (a few MB) and its config; `load_policy` reads it back."""
    extra = {**policy.meta, "obs_size": policy.obs_size, "action_size": policy.action_size, "kind": "jaxschur-tracker"}
    return save_checkpoint(str(path), params_to_tree(policy.params), config=policy.config,
                           step=policy.env_steps, extra_state=extra)  # fmt: skip


def load_policy(path) -> TrackerPolicy:
    from jaxschur.tracker.train import TrackerConfig

    tree, meta = load_checkpoint(str(path))
    try:
        cfg = from_dict(TrackerConfig, meta["config"])
        extra = meta["extra"]
        sizes = int(extra["obs_size"]), int(extra["action_size"])
        params = params_from_tree(tree)
    except (KeyError, TypeError, ValueError) as e:  # ConfigError is a ValueError
        what = f"missing {e}" if isinstance(e, KeyError) else " ".join(str(e).split())
        raise ValueError(f"{path}: not a tracker policy ({type(e).__name__}: {what}); export it again with "
                         "`python -m jaxschur tracker export`") from e  # fmt: skip
    return TrackerPolicy(cfg, params, *sizes, int(meta["step"]), dict(extra))


def config_dict(policy: TrackerPolicy) -> dict:
    return to_dict(policy.config)
