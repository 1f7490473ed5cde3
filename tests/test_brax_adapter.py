"""The Brax adapter (jaxschur/tracker/brax_adapter.py): pinned to the Brax it was written against,
the private names it reads still there, hooks called where the adapter says, and Brax's module
and JAX as they were after a session."""

import re
import tomllib
import types
from pathlib import Path

import jax
import numpy as np
import pytest

from jaxschur.tracker import brax_adapter as A


def test_pinned_to_the_brax_it_was_written_against():
    import brax
    from brax.training.agents.ppo import train as ppo

    deps = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())["project"]["dependencies"]
    assert f"brax=={A.BRAX_VERSION}" in deps  # pyproject's pin is the adapter's version
    assert brax.__version__ == A.BRAX_VERSION, "a new brax: check every adaptation in brax_adapter.py, then bump"
    for name in A.PRIVATE_NAMES:
        assert callable(getattr(ppo, name, None)), name
    # what the hooks rely on: each training epoch begins and ends in _strip_weak_type, and the
    # training state is replicated with jax.device_put_replicated
    import inspect

    src = inspect.getsource(ppo.train)
    assert re.search(r"_strip_weak_type\(\(training_state, env_state\)\)", src)
    assert re.search(r"_strip_weak_type\(result\)", src)
    assert "jax.device_put_replicated(" in src


def test_epoch_hooks_are_called_and_removed():
    from brax.training.agents.ppo import train as ppo

    starts, ends = [], []
    real = ppo._strip_weak_type
    with A.ppo_session(start=starts.append, end=lambda ts, env_state: ends.append((ts, env_state))):
        ppo._strip_weak_type((np.float32(1), np.float32(2)))
        ppo._strip_weak_type((np.float32(3), np.float32(4), {}))
    assert starts == [1.0] and ends == [(3.0, 4.0)] and ppo._strip_weak_type is real
    # a start hook's training state replaces ppo's for that epoch
    with A.ppo_session(start=lambda ts: np.float32(9)):
        ts, env = ppo._strip_weak_type((np.float32(1), np.float32(2)))
    assert float(ts) == 9.0 and float(env) == 2.0
    with A.ppo_session():  # no hooks: brax's function untouched
        assert ppo._strip_weak_type is real
    with pytest.raises(A.StopTraining), A.ppo_session(end=lambda ts, env: (_ for _ in ()).throw(A.StopTraining())):
        ppo._strip_weak_type((1, 2, {}))
    assert ppo._strip_weak_type is real  # restored after a stop too


def test_device_put_replicated_replacement_and_unpmap():
    """The stand-in for jax.device_put_replicated (gone in JAX 0.11) gives what `unpmap` reads: one
    copy per device, stacked, each shard of leading size 1, equal to the original."""
    devices = jax.local_devices()
    value = {"w": np.arange(6.0, dtype=np.float32).reshape(2, 3), "n": np.float32(3.0)}
    out = A.device_put_replicated(value, devices)
    assert out["w"].shape == (len(devices), 2, 3) and out["n"].shape == (len(devices),)
    for leaf, ref in ((out["w"], value["w"]), (out["n"], value["n"])):
        shard = leaf.addressable_shards[0].data
        assert shard.shape[0] == 1
        np.testing.assert_array_equal(np.asarray(shard)[0], ref)
    back = A.unpmap(out)
    np.testing.assert_array_equal(back["w"], value["w"])
    assert back["n"].shape == () and float(back["n"]) == 3.0


def test_missing_device_put_replicated_is_given_to_brax_only(monkeypatch):
    """Where JAX lacks device_put_replicated, ppo's module sees a `jax` that has the replacement (and
    every other JAX name) for the session only; JAX itself is never changed."""
    module = types.SimpleNamespace(jax=jax)
    monkeypatch.setattr(A, "_has_device_put_replicated", lambda: False)
    with A._replicated_in(module):
        assert module.jax is not jax
        assert module.jax.device_put_replicated is A.device_put_replicated
        assert module.jax.numpy is jax.numpy and module.jax.pmap is jax.pmap
    assert module.jax is jax
    monkeypatch.setattr(A, "_has_device_put_replicated", lambda: True)
    with A._replicated_in(module):
        assert module.jax is jax  # a JAX that has it: Brax untouched
