"""Tests for jaxschur.core.ckpt: exact round trip, strict template loading, atomic writes, resume lookup."""

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxschur.core import ckpt, config, optim


@dataclasses.dataclass(frozen=True)
class _Model:
    width: int = 4
    levels: tuple[int, ...] = (8, 6, 5)


@dataclasses.dataclass(frozen=True)
class _Cfg:
    model: _Model = _Model()
    seed: int = 0


def _params():
    k1, k2 = jax.random.split(jax.random.key(0))
    return {
        "enc": {"conv0": {"w": jax.random.normal(k1, (3, 4)), "b": jnp.zeros(4)}},
        "blocks": [{"w": jax.random.normal(k2, (2, 2))}, {"w": jnp.arange(4.0).reshape(2, 2)}],
        "ids": jnp.arange(5, dtype=jnp.int32),
    }


def _assert_tree_equal(a, b):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        assert np.asarray(x).dtype == np.asarray(y).dtype
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_flatten_unflatten():
    flat = ckpt.flatten_pytree(_params())
    assert sorted(flat) == ["blocks/0/w", "blocks/1/w", "enc/conv0/b", "enc/conv0/w", "ids"]
    nested = ckpt.unflatten_pytree(flat)
    np.testing.assert_array_equal(nested["enc"]["conv0"]["w"], flat["enc/conv0/w"])
    assert set(nested["blocks"]) == {"0", "1"}
    with pytest.raises(ValueError, match="'/'"):
        ckpt.flatten_pytree({"a/b": jnp.zeros(1)})
    with pytest.raises(ValueError, match="leaf"):
        ckpt.unflatten_pytree({"a": 1, "a/b": 2})


def test_round_trip_exact(tmp_path):
    params = _params()
    cfg = config.apply_overrides(_Cfg(), ["model.width=7"])
    opt_state = optim.adamw_init(params)
    rng = jax.random.split(jax.random.key(42))[1]
    d = ckpt.save_checkpoint(
        str(tmp_path / "step_00000010"),
        params,
        config=cfg,
        step=10,
        rng=rng,
        opt_state=opt_state,
        extra_state={"data_pos": np.int64(1234), "epoch": 2},
    )
    assert sorted(os.listdir(d)) == ["config.json", "opt_state.safetensors", "params.safetensors"]
    loaded, meta = ckpt.load_checkpoint(d, like=params, opt_like=opt_state)
    _assert_tree_equal(loaded, params)
    _assert_tree_equal(meta["opt_state"], opt_state)
    assert meta["step"] == 10 and meta["extra"] == {"data_pos": 1234, "epoch": 2}
    assert config.from_dict(_Cfg, meta["config"]) == cfg
    # the restored key is a typed key that produces the same numbers
    assert jnp.issubdtype(meta["rng"].dtype, jax.dtypes.prng_key)
    np.testing.assert_array_equal(jax.random.normal(meta["rng"], (3,)), jax.random.normal(rng, (3,)))
    # without a template: nested dicts keyed by strings, same arrays
    raw, meta2 = ckpt.load_checkpoint(d)
    np.testing.assert_array_equal(raw["blocks"]["1"]["w"], params["blocks"][1]["w"])
    np.testing.assert_array_equal(meta2["opt_state"]["mu"]["enc"]["conv0"]["w"], 0.0)
    # the json is plain and readable by anyone
    with open(os.path.join(d, "config.json")) as f:
        assert json.load(f)["config"]["model"] == {"width": 7, "levels": [8, 6, 5]}


def test_raw_uint32_key_and_bfloat16(tmp_path):
    raw_key = jax.random.PRNGKey(3)
    params = {"w": jnp.asarray([[1.5, -2.0]], jnp.bfloat16), "s": jnp.float32(2.0)}
    ckpt.save_checkpoint(str(tmp_path), params, config={"name": "x"}, step=0, rng=raw_key)
    loaded, meta = ckpt.load_checkpoint(str(tmp_path), like=params)
    assert loaded["w"].dtype == jnp.bfloat16 and loaded["s"].shape == ()
    _assert_tree_equal(loaded, params)
    assert meta["rng"].dtype == jnp.uint32
    np.testing.assert_array_equal(meta["rng"], raw_key)
    assert meta["config"] == {"name": "x"} and meta["opt_state"] is None


def test_mismatch_names_offending_keys(tmp_path):
    params = _params()
    d = ckpt.save_checkpoint(str(tmp_path), params, config={}, step=1)
    missing = dict(params, extra_head={"w": jnp.zeros((2,))})
    with pytest.raises(ckpt.CheckpointMismatchError, match="missing keys.*'extra_head/w'"):
        ckpt.load_checkpoint(d, like=missing)
    unexpected = {k: v for k, v in params.items() if k != "ids"}
    with pytest.raises(ckpt.CheckpointMismatchError, match="unexpected keys.*'ids'"):
        ckpt.load_checkpoint(d, like=unexpected)
    wrong = jax.tree.map(lambda x: x, params)
    wrong["enc"]["conv0"]["w"] = jnp.zeros((3, 5))
    with pytest.raises(ckpt.CheckpointMismatchError) as e:
        ckpt.load_checkpoint(d, like=wrong)
    assert "shape mismatch at 'enc/conv0/w': file (3,4) vs expected (3,5)" in str(e.value)
    assert isinstance(e.value, ValueError)
    wrong_dtype = dict(params, ids=jnp.arange(5, dtype=jnp.float32))
    with pytest.raises(ckpt.CheckpointMismatchError, match="dtype mismatch at 'ids'"):
        ckpt.load_checkpoint(d, like=wrong_dtype)
    # a ShapeDtypeStruct template works without allocating arrays
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), params)
    _assert_tree_equal(ckpt.load_checkpoint(d, like=abstract)[0], params)


def test_atomic_writes_and_latest(tmp_path, monkeypatch):
    root = str(tmp_path)
    params = {"w": jnp.ones((2, 2))}
    for step in (5, 20):
        ckpt.save_checkpoint(ckpt.step_dir(root, step), params, config={}, step=step)
    for dirpath, _, files in os.walk(root):
        assert not [f for f in files if f.endswith(".tmp")], files
    assert ckpt.latest_checkpoint(root) == os.path.join(root, "step_00000020")

    # a crash while writing the arrays leaves no temp file and no config.json -> not complete
    def boom(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(ckpt, "save_file", boom)
    with pytest.raises(OSError, match="disk full"):
        ckpt.save_checkpoint(ckpt.step_dir(root, 30), params, config={}, step=30)
    with pytest.raises(OSError, match="disk full"):  # overwriting a complete one marks it incomplete first
        ckpt.save_checkpoint(ckpt.step_dir(root, 20), params, config={}, step=20)
    monkeypatch.undo()
    for dirpath, _, files in os.walk(root):
        assert not [f for f in files if f.endswith(".tmp")], files
    assert ckpt.latest_checkpoint(root) == os.path.join(root, "step_00000005")
    with pytest.raises(FileNotFoundError, match="config.json"):
        ckpt.load_checkpoint(ckpt.step_dir(root, 30))
    assert ckpt.latest_checkpoint(str(tmp_path / "nothing")) is None


def test_pruning_keeps_the_highest_steps_past_eight_digits(tmp_path):
    # step_dir pads to 8 digits: step_114360320 sorts before step_98631680 as a string. The tracker
    # once pruned by name there and deleted every new checkpoint past 1e8 env steps.
    root = str(tmp_path)
    steps = (96_665_600, 98_631_680, 114_360_320, 126_156_800)
    for step in steps:
        ckpt.save_checkpoint(ckpt.step_dir(root, step), {"w": jnp.ones(2)}, config={}, step=step)
    os.makedirs(os.path.join(root, "step_5"))  # unpadded and incomplete: still counted, by its number
    assert ckpt.checkpoint_steps(root) == [5, *steps]
    gone = ckpt.prune_checkpoints(root, keep=2)
    assert sorted(gone) == sorted(os.path.join(root, n) for n in ("step_5", "step_96665600", "step_98631680"))
    assert ckpt.checkpoint_steps(root) == [114_360_320, 126_156_800]
    assert ckpt.latest_checkpoint(root) == ckpt.step_dir(root, 126_156_800)
    assert ckpt.prune_checkpoints(root, keep=2) == [] and ckpt.checkpoint_steps(str(tmp_path / "none")) == []
