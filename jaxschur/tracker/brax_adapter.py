"""Every adaptation of Brax's PPO (`brax.training.agents.ppo.train`) the tracker needs, in one place.

Written against brax `BRAX_VERSION` (pyproject.toml pins it; tests/test_brax_adapter.py checks both
that pin and the private names used below, so a Brax upgrade fails there first, not mid-run).
What Brax does not offer, and how we get it:

  - **Per-epoch hooks on every process** (`ppo_session(start=, end=)`): `ppo.train` has
    `policy_params_fn`, but it runs on process 0 only and without the env state. Each epoch begins
    with `_strip_weak_type((training_state, env_state))` and ends with
    `_strip_weak_type((training_state, env_state, metrics))` on every process, so that module
    function is wrapped for the session, and restored after it.
  - **Restoring the optimiser state**: `restore_params` restores only the normaliser, policy and
    value, and `TrainingState.optimizer_state` is always freshly `init`ed; `with_optimizer_state`
    builds the replacement training state the start hook hands back for the first epoch.
  - **Stopping early**: there is no stop callback; a hook raises `StopTraining`, which
    `ppo_session` lets through to the caller (ppo.train's return values are then not available:
    the caller keeps what the hooks saw).
  - **`jax.device_put_replicated`**, which ppo.train calls and JAX 0.11 removed: where it is gone,
    ppo's module (not JAX) sees a `jax` that has the documented replacement, for the session only.
  - **One compile of the training epoch**: JAX 0.9's default pmap (`jax_pmap_shmap_merge`) compiles
    ppo's pmapped epoch twice (the first call's outputs come back with other shardings than its
    inputs had); the session turns the flag off where it exists, and back after.
  - `unpmap`: one device's copy of a pmapped (replicated) tree, as ppo's private `_unpmap` reads it.
"""

from __future__ import annotations

import contextlib
import logging
import types
import warnings
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

log = logging.getLogger(__name__)

BRAX_VERSION = "0.14.2"
PRIVATE_NAMES = ("_strip_weak_type",)  # what ppo_session reads from brax.training.agents.ppo.train


class StopTraining(Exception):
    """Raised by a hook to end ppo.train after the current epoch (ppo_session lets it through)."""


def unpmap(tree):
    """One device's copy of a replicated (pmapped) tree: each leaf's first local shard, its leading
    device axis dropped."""
    return jax.tree.map(lambda x: x.addressable_shards[0].data.squeeze(0), tree)


def device_put_replicated(value, devices):
    """`jax.device_put_replicated` as JAX's pmap migration guide replaces it: stack one copy per
    device and shard the stack's leading axis over them (each shard (1, ...), as pmap's outputs)."""
    devices = list(devices)
    mesh = jax.sharding.Mesh(np.array(devices), ("i",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("i"))
    return jax.tree.map(lambda a: jax.device_put(jnp.stack([jnp.asarray(a)] * len(devices)), sharding), value)


def with_optimizer_state(ts, leaves: list[np.ndarray] | None):
    """ppo's (replicated) training state with its optimizer_state's leaves set to `leaves`, each on
    the devices and sharding of the leaf it replaces; None where there is nothing to restore or the
    saved state does not fit this optimiser (another network or optimiser: a warning, a fresh Adam)."""
    if leaves is None:
        return None
    old, treedef = jax.tree.flatten(ts.optimizer_state)
    fits = len(old) == len(leaves) and all(tuple(o.shape[1:]) == tuple(n.shape) for o, n in zip(old, leaves))
    if not fits:
        log.warning(
            "the checkpoint's optimiser state (%d arrays) does not fit this optimiser (%d); Adam starts afresh",
            len(leaves),
            len(old),
        )
        return None
    new = [
        jax.device_put(np.ascontiguousarray(np.broadcast_to(n.astype(o.dtype), o.shape)), o.sharding)
        for o, n in zip(old, leaves)
    ]
    return ts.replace(optimizer_state=jax.tree.unflatten(treedef, new))


def _has_device_put_replicated() -> bool:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # 0.9: still there, deprecated
        return hasattr(jax, "device_put_replicated")


class _JaxWithReplicated(types.ModuleType):
    """`jax` as ppo's module sees it where JAX lacks device_put_replicated: every attribute is JAX's,
    plus the replacement."""

    device_put_replicated = staticmethod(device_put_replicated)

    def __getattr__(self, name):
        return getattr(jax, name)


@contextlib.contextmanager
def _replicated_in(module):
    if _has_device_put_replicated():
        yield
        return
    real = module.jax
    module.jax = _JaxWithReplicated("jax")
    try:
        yield
    finally:
        module.jax = real


@contextlib.contextmanager
def _one_compile():
    name = "jax_pmap_shmap_merge"
    if name not in getattr(jax.config, "values", {}):
        yield
        return
    old = jax.config.values[name]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # "deprecated in JAX v0.9.0"
        jax.config.update(name, False)
    try:
        yield
    finally:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            jax.config.update(name, old)


@contextlib.contextmanager
def _epoch_hooks(ppo, start: Callable | None, end: Callable | None):
    if start is None and end is None:
        yield
        return
    real = getattr(ppo, "_strip_weak_type", None)
    if real is None:
        raise RuntimeError(
            f"brax's ppo.train has no _strip_weak_type (written against brax {BRAX_VERSION}): the "
            "tracker's per-epoch hooks need another place in this brax version"
        )

    def strip(tree):
        out = real(tree)
        if isinstance(out, tuple) and len(out) == 2 and start is not None:
            ts = start(out[0])
            if ts is not None:  # start may hand back a replacement training state
                out = (ts, out[1])
        if isinstance(out, tuple) and len(out) == 3 and end is not None:
            end(out[0], out[1])
        return out

    ppo._strip_weak_type = strip
    try:
        yield
    finally:
        ppo._strip_weak_type = real


@contextlib.contextmanager
def ppo_session(start: Callable | None = None, end: Callable | None = None):
    """The context every `ppo.train` call of ours runs in (module docstring): start(training_state)
    at each training epoch's start on every process (a training state it returns replaces ppo's
    for that epoch), end(training_state, env_state) at each one's end (before ppo's progress_fn and
    policy_params_fn see it). Brax's module is as it was once the session ends."""
    from brax.training.agents.ppo import train as ppo

    with _replicated_in(ppo), _one_compile(), _epoch_hooks(ppo, start, end):
        yield
