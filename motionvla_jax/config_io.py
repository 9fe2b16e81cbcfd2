"""Frozen config dataclasses from JSON-like data: the one decoder every saved or hand-written config goes through.

JSON has no tuples and no types, so a config written with ``dataclasses.asdict`` comes back as nested dicts and
lists. ``from_dict(cls, data)`` rebuilds ``cls`` field by field from its type hints: a dict in a dataclass-typed
field (or a union with one) becomes that dataclass, lists become tuples, and unknown keys are an error naming their
dotted path. Two unions choose their member from a sibling field: ``motion_config`` by ``motion_method``, and a
``MotionLabeler``'s ``config`` by its ``method`` (the configs validate dicts themselves).
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Any


class ConfigDecodeError(ValueError):
    """JSON data that does not fit the config type; the message names the field by its dotted path."""


def from_dict(cls, data: Any, *, source: str = "config"):
    """``cls`` built from JSON-like ``data``; errors name ``source`` and the dotted field path."""
    try:
        return _build(cls, data, "")
    except ConfigDecodeError as err:
        raise ConfigDecodeError(f"{source}: {err}") from None
    except (TypeError, ValueError) as err:
        raise ConfigDecodeError(f"{source}: {err}") from None


def _build(cls, data: Any, prefix: str):
    if not isinstance(data, dict):
        raise ConfigDecodeError(f"{prefix or 'config'}: expected an object, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigDecodeError(f"{prefix or 'config'}: unknown field(s) {unknown}")
    values = {}
    for name, raw in data.items():
        path = f"{prefix}.{name}" if prefix else name
        if name == "motion_config" and isinstance(raw, dict):
            values[name] = _build(_motion_config(data.get("motion_method")), raw, path)
            continue
        target = _dataclass_in(hints[name])
        if target is not None and isinstance(raw, dict) and name != "config":
            values[name] = _build(target, raw, path)
        else:
            values[name] = _tuples(raw)
    return cls(**values)


def _motion_config(method: str | None):
    from motionvla_jax import motion

    return motion.FixedConfig if method == "fixed" else motion.AdaptiveConfig


def _tuples(value: Any) -> Any:
    if isinstance(value, list):
        return tuple(_tuples(v) for v in value)
    return value


def _dataclass_in(hint: Any):
    if dataclasses.is_dataclass(hint):
        return hint
    for arg in typing.get_args(hint):
        if dataclasses.is_dataclass(arg):
            return arg
    return None
