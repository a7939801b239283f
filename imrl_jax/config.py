"""Config dataclasses to and from plain dicts, with clear errors for unknown keys and wrong types."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import types
import typing
from typing import Any, TypeVar

T = TypeVar("T")


def to_dict(config: Any) -> dict[str, Any]:
    """A JSON-ready dict of a (possibly nested) config dataclass."""
    out = {}
    for f in dataclasses.fields(config):
        v = getattr(config, f.name)
        if dataclasses.is_dataclass(v):
            v = to_dict(v)
        elif isinstance(v, tuple):
            v = list(v)
        out[f.name] = v
    return out


def _coerce(name: str, value: Any, annotation: Any, cls_name: str) -> Any:
    origin = typing.get_origin(annotation)
    if dataclasses.is_dataclass(annotation) and isinstance(value, dict):
        return from_dict(annotation, value)
    if annotation is float and isinstance(value, int | float) and not isinstance(value, bool):
        return float(value)
    if annotation is int and isinstance(value, int) and not isinstance(value, bool):
        return value
    if annotation is int and isinstance(value, float) and value.is_integer():
        return int(value)
    if annotation is bool and isinstance(value, bool):
        return value
    if annotation is str and isinstance(value, str):
        return value
    if origin is tuple and isinstance(value, list | tuple):
        args = typing.get_args(annotation)
        inner = args[0] if args else Any
        return tuple(_coerce(name, v, inner, cls_name) if inner is not Any else v for v in value)
    if origin in (typing.Union, types.UnionType):
        for arg in typing.get_args(annotation):
            if arg is type(None) and value is None:
                return None
            try:
                return _coerce(name, value, arg, cls_name)
            except TypeError:
                continue
    if annotation is Any:
        return value
    if origin is typing.Literal:
        if value in typing.get_args(annotation):
            return value
        raise ValueError(f"{cls_name}.{name} must be one of {typing.get_args(annotation)}, got {value!r}")
    raise TypeError(f"{cls_name}.{name} expects {annotation}, got {value!r} ({type(value).__name__})")


def from_dict(cls: type[T], data: dict[str, Any]) -> T:
    """Build `cls` from a dict; unknown keys and values of the wrong type raise an error naming them."""
    if not isinstance(data, dict):
        raise TypeError(f"{cls.__name__} config must be a mapping, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ValueError(f"unknown {cls.__name__} key(s): {unknown}; valid keys: {sorted(fields)}")
    hints = typing.get_type_hints(cls)
    kwargs = {k: _coerce(k, v, hints[k], cls.__name__) for k, v in data.items()}
    return cls(**kwargs)


def identity_dict(config: Any) -> dict[str, Any]:
    """`to_dict` without the fields marked `metadata={"added": True}` that hold their default value: a field added
    after results were first written then leaves their hashes and checkpoint signatures as they were."""
    out = {}
    for f in dataclasses.fields(config):
        v = getattr(config, f.name)
        if f.metadata.get("added") and f.default is not dataclasses.MISSING and v == f.default:
            continue
        out[f.name] = identity_dict(v) if dataclasses.is_dataclass(v) else list(v) if isinstance(v, tuple) else v
    return out


def config_hash(config: Any, length: int = 10) -> str:
    """A short stable hash of a config's values (the name of its results folder); see `identity_dict`."""
    blob = json.dumps(identity_dict(config), sort_keys=True, default=str).encode()
    return hashlib.sha1(blob).hexdigest()[:length]


def with_overrides(config: T, pairs: list[str] | tuple[str, ...]) -> T:
    """`config` with dotted KEY=VALUE overrides applied, e.g. ["options.init_value=0", "motivation=novelty"].
    VALUE is read as JSON (numbers, true/false, lists, quoted strings) and otherwise taken as a plain string.
    Unknown keys and values of the wrong type raise an error naming them (as `from_dict`)."""
    data = to_dict(config)
    for pair in pairs:
        key, sep, raw = pair.partition("=")
        if not sep or not key:
            raise ValueError(f"override {pair!r} must look like KEY=VALUE (KEY dotted for nested configs)")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        d = data
        parts = key.split(".")
        for p in parts[:-1]:
            if not isinstance(d.get(p), dict):
                raise ValueError(f"override {pair!r}: {p!r} is not a nested config of {type(config).__name__}")
            d = d[p]
        if parts[-1] not in d:
            raise ValueError(f"override {pair!r}: unknown key {parts[-1]!r}; valid keys here: {sorted(d)}")
        d[parts[-1]] = value
    return from_dict(type(config), data)
