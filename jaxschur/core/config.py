"""Frozen-dataclass configs: command-line overrides, dict round trip, named presets.

Configs are frozen dataclasses (nanoGPT's `GPTConfig`); a top-level config holds sub-dataclasses as
sections. `apply_overrides(cfg, ["model.width=256", "--optim.lr=1e-3"])` parses each value by the
field's annotated type (resolved with `typing.get_type_hints`, so `from __future__ import annotations`
is fine) and rebuilds with `dataclasses.replace`. `to_dict`/`from_dict` round-trip through JSON
(tuples become lists and back). `get_preset` is big_vision's named-variant lookup with a clear error.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any, Literal, Sequence, TypeVar, Union

T = TypeVar("T")

_TRUE = {"true", "1", "yes", "y", "on"}
_FALSE = {"false", "0", "no", "n", "off"}
_NONE = {"none", "null"}


class ConfigError(ValueError):
    """Unknown section/field, unparsable value or unknown preset."""


def _hints(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _fields(cfg_or_cls) -> list[str]:
    return [f.name for f in dataclasses.fields(cfg_or_cls)]


def _is_union(tp) -> bool:
    return typing.get_origin(tp) in (Union, types.UnionType)


def _type_name(tp) -> str:
    return tp.__name__ if isinstance(tp, type) and not typing.get_args(tp) else str(tp).replace("typing.", "")


def _parse(text: str, tp, where: str):
    """Parse one command-line string as type tp; raise ConfigError naming `where` on failure."""

    def bad():
        return ConfigError(f"{where} expects {_type_name(tp)}, got {text!r}")

    s = text.strip()
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is Any:
        return s
    if _is_union(tp):
        if type(None) in args and s.lower() in _NONE:
            return None
        for arg in (a for a in args if a is not type(None)):
            try:
                return _parse(s, arg, where)
            except ConfigError:
                pass
        raise bad()
    if origin is Literal:
        for a in args:
            if str(a) == s:
                return a
        raise ConfigError(f"{where} expects one of {list(args)}, got {text!r}")
    if tp is bool:
        if s.lower() in _TRUE:
            return True
        if s.lower() in _FALSE:
            return False
        raise bad()
    if tp is int:
        try:
            return int(s)
        except ValueError:
            raise bad() from None
    if tp is float:
        try:
            return float(s)
        except ValueError:
            raise bad() from None
    if tp is str:
        return text
    if origin in (tuple, list):
        inner = s[1:-1] if s[:1] + s[-1:] in ("[]", "()") else s
        items = [p for p in (x.strip() for x in inner.split(",")) if p] if inner.strip() else []
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(items) != len(args):
                raise ConfigError(f"{where} expects {len(args)} values ({_type_name(tp)}), got {text!r}")
            return tuple(_parse(x, a, where) for x, a in zip(items, args))
        elem = args[0] if args else str
        vals = [_parse(x, elem, where) for x in items]
        return tuple(vals) if origin is tuple else vals
    raise ConfigError(f"{where}: cannot parse values of type {_type_name(tp)} from the command line")


def _set(cfg, path: list[str], depth: int, text: str):
    """Replace the field path[depth:] below cfg, whose own dotted name is path[:depth]."""
    name, here, parent = path[depth], ".".join(path[: depth + 1]), ".".join(path[:depth])
    if name not in _fields(cfg):
        owner = f"section {parent!r}" if parent else type(cfg).__name__
        raise ConfigError(f"unknown field {'.'.join(path)!r}: {owner} has fields {', '.join(_fields(cfg))}")
    current = getattr(cfg, name)
    if depth + 1 < len(path):
        if not dataclasses.is_dataclass(current):
            raise ConfigError(f"{here} is a field, not a section (in {'.'.join(path)!r})")
        return dataclasses.replace(cfg, **{name: _set(current, path, depth + 1, text)})
    if dataclasses.is_dataclass(current):
        raise ConfigError(
            f"{here} is a section; set one of its fields: {', '.join(f'{here}.{f}' for f in _fields(current))}"
        )
    return dataclasses.replace(cfg, **{name: _parse(text, _hints(type(cfg))[name], here)})


def apply_overrides(cfg: T, overrides: Sequence[str]) -> T:
    """Apply `section.field=value` (or `--section.field=value`, any nesting depth) strings in order."""
    for item in overrides:
        body = item[2:] if item.startswith("--") else item
        key, sep, value = body.partition("=")
        if not sep or not key:
            raise ConfigError(f"override {item!r} must look like section.field=value")
        cfg = _set(cfg, key.strip().split("."), 0, value)
    return cfg


def to_dict(cfg) -> dict[str, Any]:
    """Dataclass -> nested dict of JSON-ready values (tuples become lists)."""

    def conv(v):
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (list, tuple)):
            return [conv(x) for x in v]
        if isinstance(v, dict):
            return {k: conv(x) for k, x in v.items()}
        return v

    assert dataclasses.is_dataclass(cfg), type(cfg)
    return conv(cfg)


def _coerce(v, tp, where: str):
    """Convert a JSON value to annotated type tp (lists -> tuples, dicts -> dataclasses, int -> float)."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is Any:
        return v
    if _is_union(tp):
        if v is None and type(None) in args:
            return None
        for arg in (a for a in args if a is not type(None)):
            try:
                return _coerce(v, arg, where)
            except ConfigError:
                pass
        raise ConfigError(f"{where} expects {_type_name(tp)}, got {v!r}")
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        if not isinstance(v, dict):
            raise ConfigError(f"{where} expects a dict for {tp.__name__}, got {v!r}")
        return _from_dict(tp, v, where)
    if origin is Literal:
        if v not in args:
            raise ConfigError(f"{where} expects one of {list(args)}, got {v!r}")
        return v
    if tp is float and isinstance(v, (int, float)) and not isinstance(v, bool):
        return float(v)
    if tp in (int, bool, str):
        if type(v) is not tp:
            raise ConfigError(f"{where} expects {tp.__name__}, got {v!r}")
        return v
    if origin in (tuple, list):
        if not isinstance(v, (list, tuple)):
            raise ConfigError(f"{where} expects {_type_name(tp)}, got {v!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(v) != len(args):
                raise ConfigError(f"{where} expects {len(args)} values, got {v!r}")
            return tuple(_coerce(x, a, where) for x, a in zip(v, args))
        vals = [_coerce(x, args[0], where) if args else x for x in v]
        return tuple(vals) if origin is tuple else vals
    return v


def _from_dict(cls, d: dict, prefix: str):
    names = _fields(cls)
    unknown = sorted(set(d) - set(names))
    if unknown:
        where = f"section {prefix!r}" if prefix else cls.__name__
        raise ConfigError(f"unknown keys {unknown} for {where}; valid: {', '.join(names)}")
    hints = _hints(cls)
    kwargs = {k: _coerce(v, hints[k], f"{prefix}.{k}" if prefix else k) for k, v in d.items()}
    try:
        return cls(**kwargs)
    except TypeError as e:
        raise ConfigError(f"cannot build {cls.__name__}: {e}") from None


def from_dict(cls: type[T], d: dict) -> T:
    """Inverse of `to_dict`: keys missing from d take the dataclass defaults, unknown keys raise."""
    return _from_dict(cls, d, "")


def get_preset(presets: dict[str, T], name: str) -> T:
    """presets[name], or a ConfigError listing the available names."""
    if name not in presets:
        raise ConfigError(f"unknown preset {name!r}; available: {', '.join(presets)}")
    return presets[name]
