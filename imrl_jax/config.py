"""Config dataclasses to and from plain dicts, with clear errors for unknown keys and wrong types, and the checks
of their values that every config runs on construction (`check_range`, `check_choice`, ...)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import types
import typing
from typing import Any, TypeVar

import jax
import numpy as np

T = TypeVar("T")


# ----------------------------------------------------------------------------------------------- value checks
# Every config dataclass checks its fields on construction with these, so that an impossible value raises before
# anything is compiled or computed. Messages name the class and field, the value and the rule, e.g.
# "QLearningConfig.lr must be a finite number >= 0, got nan"; `from_dict` and `with_overrides` give the full
# dotted path of a nested field ("DevelopmentConfig.qlearning.gamma ...").


class ConfigTypeError(TypeError, ValueError):
    """A config value of the wrong type: a TypeError that `except ValueError` catches too, as it catches every other
    impossible config value."""


def _concrete_leaf(value: Any):
    """A pytree leaf's value as a numpy array when it is a concrete number (an int or float, a numpy scalar or
    array, a concrete jax array), else None. jax rebuilds a `flax.struct.dataclass` with other leaves too: tracers
    inside jit, vmap and scan, `jax.ShapeDtypeStruct`s in eval_shape, `object()` sentinels, None, and bools (the
    batched-or-not trees of custom_vmap and shard_map); those are not the config's values and pass unchecked."""
    if isinstance(value, bool | np.bool_) or value is None or isinstance(value, jax.core.Tracer):
        return None
    if isinstance(value, int | float | np.number):
        return np.asarray(value)
    if isinstance(value, np.ndarray | jax.Array):
        arr = np.asarray(value)
        return arr if arr.dtype.kind in "iuf" else None
    return None


def _numbers(cls_name: str, field: str, value: Any, rule: str, integer: bool, leaf: bool):
    """`value` as a float64 numpy array for the checks; None for a leaf that is not a concrete number (skipped);
    raises ConfigTypeError for a value of the wrong type."""
    if isinstance(value, str | bytes):
        raise ConfigTypeError(f"{cls_name}.{field} must be {rule}, got {value!r}")
    if leaf:
        arr = _concrete_leaf(value)
        if arr is None:
            return None
        if integer and arr.dtype.kind == "f":
            raise ConfigTypeError(f"{cls_name}.{field} must be {rule}, got {value!r}")
        return arr.astype(np.float64)
    if isinstance(value, bool) or not isinstance(value, int | float) or (integer and not isinstance(value, int)):
        raise ConfigTypeError(f"{cls_name}.{field} must be {rule}, got {value!r} ({type(value).__name__})")
    return np.asarray(value, dtype=np.float64)


def _rule(lo, hi, lo_open, hi_open, integer, allow_none, finite) -> str:
    kind = "an integer" if integer else "a finite number" if finite else "a number"
    if lo is not None and hi is not None:
        text = f"{kind} in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
    elif lo is not None:
        text = f"{kind} {'>' if lo_open else '>='} {lo:g}"
    elif hi is not None:
        text = f"{kind} {'<' if hi_open else '<='} {hi:g}"
    else:
        text = kind
    return f"None or {text}" if allow_none else text


def check_range(cls_name: str, field: str, value: Any, *, lo: float | None = None, hi: float | None = None,
                lo_open: bool = False, hi_open: bool = False, integer: bool = False, allow_none: bool = False,
                finite: bool = True, leaf: bool = False) -> None:
    """Raise unless `value` is a number (an int with `integer`) within the bounds: ValueError for a value out of
    range or not finite (NaN is refused always), ConfigTypeError for a bool, a string or another type.

    leaf: the field is a pytree leaf of a `flax.struct.dataclass`, whose `__post_init__` also runs when jax rebuilds
    the dataclass with tracers or placeholders (inside jit and vmap, eval_shape): those pass unchecked, and numpy or
    concrete jax arrays are checked element by element. Without `leaf` only Python numbers are accepted (ints for
    `integer`), what a config file or a `--set` override gives.
    """
    if allow_none and value is None:
        return
    if leaf and isinstance(value, list | tuple):  # a pytree node: check its leaves
        for i, v in enumerate(value):
            check_range(cls_name, f"{field}[{i}]", v, lo=lo, hi=hi, lo_open=lo_open, hi_open=hi_open,
                        integer=integer, finite=finite, leaf=True)
        return
    rule = _rule(lo, hi, lo_open, hi_open, integer, allow_none, finite)
    arr = _numbers(cls_name, field, value, rule, integer, leaf)
    if arr is None:
        return
    ok = ~np.isnan(arr)
    if finite:
        ok &= np.isfinite(arr)
    if lo is not None:
        ok &= (arr > lo) if lo_open else (arr >= lo)
    if hi is not None:
        ok &= (arr < hi) if hi_open else (arr <= hi)
    if not np.all(ok):
        raise ValueError(f"{cls_name}.{field} must be {rule}, got {value!r}")


def check_finite(cls_name: str, field: str, value: Any, *, leaf: bool = False) -> None:
    """Raise unless `value` is a finite number (see `check_range`)."""
    check_range(cls_name, field, value, leaf=leaf)


def check_int(cls_name: str, field: str, value: Any, lo: int = 1, *, leaf: bool = False) -> None:
    """Raise unless `value` is an integer >= lo (see `check_range`)."""
    check_range(cls_name, field, value, lo=lo, integer=True, leaf=leaf)


def check_ints(cls_name: str, field: str, values: Any, lo: int = 1, *, length: int | None = None,
               leaf: bool = False) -> None:
    """Raise unless `values` is a non-empty tuple (or list) of integers >= lo, of `length` entries if given."""
    if not isinstance(values, tuple | list) or not values:
        raise ConfigTypeError(f"{cls_name}.{field} must be a non-empty tuple of integers >= {lo}, got {values!r}")
    if length is not None and len(values) != length:
        raise ValueError(f"{cls_name}.{field} must hold {length} integers >= {lo}, got {values!r}")
    for i, v in enumerate(values):
        check_range(cls_name, f"{field}[{i}]", v, lo=lo, integer=True, leaf=leaf)


def check_bool(cls_name: str, field: str, value: Any, *, leaf: bool = False) -> None:
    """Raise ConfigTypeError unless `value` is True or False; with `leaf`, a bool array or a value that is not a
    concrete number or string passes too (see `_concrete_leaf`)."""
    if isinstance(value, bool) or (leaf and not isinstance(value, str | bytes) and _concrete_leaf(value) is None):
        return
    raise ConfigTypeError(f"{cls_name}.{field} must be True or False, got {value!r}")


def check_choice(cls_name: str, field: str, value: Any, choices) -> None:
    """Raise ValueError unless `value` is one of `choices`."""
    if isinstance(value, str | int | float | type(None)) and value in tuple(choices):
        return
    raise ValueError(f"{cls_name}.{field} must be one of {tuple(choices)}, got {value!r}")


def check_nested(cls_name: str, config: Any, classes: dict[str, type]) -> None:
    """Raise ConfigTypeError unless each field of `config` named in `classes` holds an instance of its class."""
    for f, cls in classes.items():
        if not isinstance(getattr(config, f), cls):
            raise ConfigTypeError(f"{cls_name}.{f} must be a {cls.__name__}, got {type(getattr(config, f)).__name__}")


def _nested_error(err: Exception, outer: str, field: str, inner: str) -> Exception:
    """`err` of the nested config `inner` (the value of `outer.field`) with the full dotted path in its message."""
    msg = str(err)
    if msg.startswith(f"{inner}."):
        msg = f"{outer}.{field}." + msg[len(inner) + 1:]
    else:
        msg = f"{outer}.{field}: {msg}"
    try:
        return type(err)(msg)
    except TypeError:  # an exception type with other arguments
        return (TypeError if isinstance(err, TypeError) else ValueError)(msg)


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
        try:
            return from_dict(annotation, value)
        except (TypeError, ValueError) as e:
            raise _nested_error(e, cls_name, name, annotation.__name__) from None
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


def _default(f: dataclasses.Field) -> Any:
    """A dataclass field's default value (`default_factory()` for a factory); MISSING where it has none."""
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def added_at_default(config: Any, f: dataclasses.Field) -> bool:
    """Whether field `f` of `config` is marked `metadata={"added": True}` and holds the value that runs written
    before it existed had: `metadata["legacy"]` where given (a default changed since), else its default (a nested
    config made by its default factory included)."""
    if not f.metadata.get("added"):
        return False
    default = f.metadata["legacy"] if "legacy" in f.metadata else _default(f)
    value = getattr(config, f.name)
    if isinstance(default, tuple) and isinstance(value, list | tuple):
        value = tuple(value)
    return default is not dataclasses.MISSING and value == default


def identity_dict(config: Any) -> dict[str, Any]:
    """`to_dict` without the fields marked `metadata={"added": True}` that hold their default value: a field added
    after results were first written then leaves their hashes and checkpoint signatures as they were."""
    out = {}
    for f in dataclasses.fields(config):
        v = getattr(config, f.name)
        if added_at_default(config, f):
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
