"""Tests for jaxschur.core.config: typed overrides, clear errors, dict round trip, presets.

`from __future__ import annotations` is on here on purpose: field annotations are strings and must be
resolved with typing.get_type_hints.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Literal, Optional

import pytest

from jaxschur.core.config import ConfigError, apply_overrides, from_dict, get_preset, to_dict


@dataclasses.dataclass(frozen=True)
class Model:
    width: int = 64
    dropout: float = 0.1
    use_bias: bool = False
    name: str = "tiny"
    levels: tuple[int, ...] = (8, 5, 5)
    scales: tuple[float, float] = (1.0, 2.0)
    max_len: Optional[int] = None
    act: Literal["gelu", "silu"] = "gelu"
    tags: list[str] = dataclasses.field(default_factory=list)


@dataclasses.dataclass(frozen=True)
class Inner:
    depth: int = 2


@dataclasses.dataclass(frozen=True)
class Outer:
    inner: Inner = Inner()
    lr: float | None = 1e-3


@dataclasses.dataclass(frozen=True)
class Train:
    model: Model = Model()
    nested: Outer = Outer()
    seed: int = 0


def test_each_type_parses():
    base = Train()
    cfg = apply_overrides(
        base,
        [
            "--model.width=128",
            "model.dropout=0.25",
            "model.use_bias=yes",
            "model.name=big one",
            "model.levels=8,6,5",
            "model.scales=[0.5, 3]",
            "model.max_len=512",
            "model.act=silu",
            "model.tags=a,b",
            "seed=7",
            "nested.inner.depth=5",
            "nested.lr=none",
        ],
    )
    m = cfg.model
    assert (m.width, m.dropout, m.use_bias, m.name) == (128, 0.25, True, "big one")
    assert m.levels == (8, 6, 5) and isinstance(m.levels, tuple)
    assert m.scales == (0.5, 3.0) and all(isinstance(s, float) for s in m.scales)
    assert m.max_len == 512 and m.act == "silu" and m.tags == ["a", "b"]
    assert cfg.seed == 7 and cfg.nested.inner.depth == 5 and cfg.nested.lr is None
    assert base == Train()  # frozen original untouched
    assert apply_overrides(base, ["model.levels=[4,4]"]).model.levels == (4, 4)
    assert apply_overrides(base, ["model.max_len=None"]).model.max_len is None
    for text, value in [("true", True), ("1", True), ("no", False), ("0", False), ("False", False)]:
        assert apply_overrides(base, [f"model.use_bias={text}"]).model.use_bias is value
    assert apply_overrides(base, ["model.width=1", "model.width=2"]).model.width == 2  # later wins


def test_unknown_names_list_valid_ones():
    with pytest.raises(ConfigError) as e:
        apply_overrides(Train(), ["modle.width=3"])
    assert "'modle.width'" in str(e.value) and "model, nested, seed" in str(e.value)
    with pytest.raises(ConfigError) as e:
        apply_overrides(Train(), ["model.widht=3"])
    assert "'model.widht'" in str(e.value) and "width" in str(e.value) and "dropout" in str(e.value)
    with pytest.raises(ConfigError, match="model is a section"):
        apply_overrides(Train(), ["model=3"])
    with pytest.raises(ConfigError, match="seed is a field, not a section"):
        apply_overrides(Train(), ["seed.x=3"])
    with pytest.raises(ConfigError, match="section.field=value"):
        apply_overrides(Train(), ["model.width"])


def test_bad_values_are_named():
    cases = [
        ("model.width=abc", "model.width expects int, got 'abc'"),
        ("model.width=1.5", "model.width expects int, got '1.5'"),
        ("model.dropout=x", "model.dropout expects float, got 'x'"),
        ("model.use_bias=maybe", "model.use_bias expects bool, got 'maybe'"),
        ("model.levels=8,x", "model.levels expects int, got 'x'"),
        ("model.scales=1,2,3", "model.scales expects 2 values"),
        ("model.max_len=lots", "model.max_len expects"),
        ("model.act=relu", "model.act expects one of ['gelu', 'silu'], got 'relu'"),
    ]
    for override, message in cases:
        with pytest.raises(ConfigError) as e:
            apply_overrides(Train(), [override])
        assert message in str(e.value), (override, str(e.value))
        assert isinstance(e.value, ValueError)


def test_dict_round_trip_through_json():
    cfg = apply_overrides(Train(), ["model.levels=3,3", "nested.lr=none", "model.tags=x"])
    d = json.loads(json.dumps(to_dict(cfg)))
    assert d["model"]["levels"] == [3, 3]
    back = from_dict(Train, d)
    assert back == cfg and isinstance(back.model.levels, tuple) and isinstance(back.nested.inner, Inner)
    assert from_dict(Train, {"model": {"width": 3}}) == Train(model=Model(width=3))  # defaults fill in
    assert from_dict(Model, {"dropout": 1}).dropout == 1.0
    with pytest.raises(ConfigError, match=r"unknown keys \['colour'\].*'model'"):
        from_dict(Train, {"model": {"colour": 1}})
    with pytest.raises(ConfigError, match="model.width expects int"):
        from_dict(Train, {"model": {"width": "wide"}})


def test_get_preset():
    presets = {"mu": Model(width=8), "44M": Model(width=512)}
    assert get_preset(presets, "mu").width == 8
    with pytest.raises(ConfigError, match="unknown preset 'huge'; available: mu, 44M"):
        get_preset(presets, "huge")
