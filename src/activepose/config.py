"""Settings from a TOML file: frozen config dataclasses filled from tables, checked before any work starts.

A config file states only what differs from the defaults; its tables mirror the dataclass tree::

    # pipeline.toml, for ``activepose estimate --config pipeline.toml``
    detector_threshold = 0.3

    [scene.rescue]
    fit_ratio = 0.9

An unknown key or a value of the wrong type raises :class:`ConfigError` naming the key and the file.
TOML has no null: the string ``"none"`` sets an optional field to ``None``.

>>> cfg = load_config(PipelineConfig, "pipeline.toml")      # doctest: +SKIP
>>> cfg = from_dict(PipelineConfig, {"threads": 2}, source="--set")  # doctest: +SKIP
>>> to_dict(cfg)                                            # doctest: +SKIP
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

from activepose.errors import InputError

__all__ = ["ConfigError", "from_dict", "load_config", "to_dict"]

C = TypeVar("C")


class ConfigError(InputError):
    """A config file or table that does not fit its dataclass (unknown key, wrong type, bad value)."""


_RULES = {
    "positive": (lambda v: v > 0, "a number > 0"),
    "non-negative": (lambda v: v >= 0, "a number ≥ 0"),
    "fraction": (lambda v: 0 <= v <= 1, "a number in [0, 1]"),
    "count": (lambda v: isinstance(v, int) and v >= 1, "an integer ≥ 1"),
    "index": (lambda v: isinstance(v, int) and v >= 0, "an integer ≥ 0"),
    "angle": (lambda v: 0 <= v <= 180, "an angle in [0, 180] degrees"),
}


def check_fields(obj, **rules: str) -> None:
    """InputError naming ``Class.field`` unless each named field of the dataclass ``obj`` is a finite number that
    meets its rule (``positive``, ``non-negative``, ``fraction``, ``count``, ``index``, ``angle``). ``None``
    passes (the optional settings); a tuple is checked entry by entry. Called from ``__post_init__``."""
    cls = type(obj).__name__
    for name, rule in rules.items():
        value = getattr(obj, name)
        test, want = _RULES[rule]
        for v in value if isinstance(value, tuple) else (value,):
            if v is None:
                continue
            ok = (isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) and test(v))
            if not ok:
                raise InputError(f"{cls}.{name} must be {want}, got {value!r}")


def load_config(cls: type[C], path: str | Path, base: C | None = None) -> C:
    """``cls`` (a dataclass) from the TOML file ``path``, over ``base`` (default: ``cls()``)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: cannot read the config file ({e})") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML ({e})") from None
    return from_dict(cls, data, source=str(path), base=base)


def from_dict(cls: type[C], data: Mapping[str, Any], source: str = "config", base: C | None = None) -> C:
    """``cls`` from nested ``data`` (as TOML gives it), each key overriding ``base`` (default: ``cls()``).

    Errors name ``source`` and the dotted key."""
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls!r} is not a dataclass")
    return _build(cls, data, source, "", base if base is not None else cls())


def to_dict(obj: Any) -> dict[str, Any]:
    """A config dataclass as nested plain values (``None`` as ``"none"``, tuples as lists): TOML-writable and
    read back by :func:`from_dict` to an equal config."""
    out = {}
    for f in dataclasses.fields(obj):
        out[f.name] = _plain(getattr(obj, f.name))
    return out


def _plain(v):
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return to_dict(v)
    if v is None:
        return "none"
    if isinstance(v, tuple | list):
        return [_plain(x) for x in v]
    return v


def _build(cls, data, source: str, prefix: str, base):
    if not isinstance(data, Mapping):
        raise ConfigError(f"{source}: '{prefix.rstrip('.') or '(top)'}' must be a table, got {_kind(data)}")
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    hints = typing.get_type_hints(cls)
    changes = {}
    for key, value in data.items():
        name = prefix + key
        if key not in fields:
            close = ", ".join(sorted(fields))
            raise ConfigError(f"{source}: unknown key '{name}' (keys of {cls.__name__}: {close})")
        current = getattr(base, key)
        changes[key] = _convert(hints[key], value, source, name, current)
    try:
        return dataclasses.replace(base, **changes)
    except (ValueError, TypeError) as e:
        raise ConfigError(f"{source}: {e}") from None


def _convert(tp, value, source: str, name: str, current):
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if isinstance(value, str) and value.lower() == "none" and type(None) in args:
            return None
        errors = []
        for arm in (a for a in args if a is not type(None)):
            try:
                return _convert(arm, value, source, name, current if _fits(arm, current) else None)
            except ConfigError as e:
                errors.append(e)
        if len(errors) == 1:
            raise errors[0]
        raise ConfigError(f"{source}: '{name}' must be {_describe(tp)}, got {_kind(value)}")
    if dataclasses.is_dataclass(tp):
        return _build(tp, value, source, name + ".", current if isinstance(current, tp) else tp())
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{source}: '{name}' must be one of {', '.join(map(repr, args))}, got {value!r}")
        return value
    if origin is tuple:
        if not isinstance(value, list):
            raise ConfigError(f"{source}: '{name}' must be a list ({_describe(tp)}), got {_kind(value)}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, source, f"{name}[{i}]", None) for i, v in enumerate(value))
        if args and len(args) != len(value):
            raise ConfigError(f"{source}: '{name}' must have {len(args)} entries, got {len(value)}")
        pairs = enumerate(zip(args, value, strict=True))
        return tuple(_convert(a, v, source, f"{name}[{i}]", None) for i, (a, v) in pairs)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{source}: '{name}' must be true or false, got {_kind(value)}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{source}: '{name}' must be an integer, got {_kind(value)}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{source}: '{name}' must be a number, got {_kind(value)}")
        if not math.isfinite(value):
            raise ConfigError(f"{source}: '{name}' must be finite, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{source}: '{name}' must be a string, got {_kind(value)}")
        return value
    raise ConfigError(f"{source}: '{name}' ({_describe(tp)}) cannot be set from a config file")


def _fits(tp, value) -> bool:
    return dataclasses.is_dataclass(tp) and isinstance(value, tp)


def _describe(tp) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _kind(value) -> str:
    return f"{type(value).__name__} {value!r}" if not isinstance(value, Mapping) else "a table"
