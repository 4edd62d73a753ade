"""YAML mappings onto typed dataclasses, one field per key, with located errors.

Every configuration in opfor is a frozen dataclass whose defaults are the one place defaults
live; :func:`parse_dataclass` fills one from a :class:`~opfor.yamlio.YMap`, rejecting unknown
keys (with "did you mean"), wrong types and values outside a field's ``metadata`` bounds.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from typing import Any, TypeVar

from opfor.errors import Diagnostics, Location, did_you_mean
from opfor.yamlio import YMap, YSeq

T = TypeVar("T")


def field(default: Any, doc: str, *, min: float | None = None, max: float | None = None, **kw: Any) -> Any:
    """A dataclass field with a documentation line and optional inclusive bounds."""
    meta = {"doc": doc, "min": min, "max": max}
    if isinstance(default, list | dict):
        return dataclasses.field(default_factory=lambda: type(default)(default), metadata=meta, **kw)
    if dataclasses.is_dataclass(default):
        return dataclasses.field(default_factory=lambda: default, metadata=meta, **kw)
    return dataclasses.field(default=default, metadata=meta, **kw)


def _type_name(tp: Any) -> str:
    return {int: "an integer", float: "a number", bool: "true or false", str: "a string"}.get(tp, str(tp))


def _convert(value: Any, tp: Any, loc: Location, name: str, diags: Diagnostics) -> Any:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        return _convert(value, args[0], loc, name, diags)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, YMap):
            diags.error(loc, f"'{name}' must be a mapping of {tp.__name__} fields")
            return tp()
        return parse_dataclass(tp, value, diags, prefix=f"{name}.")
    if origin in (tuple, list):
        (item_tp, *_) = typing.get_args(tp) or (Any,)
        if not isinstance(value, YSeq):
            diags.error(loc, f"'{name}' must be a list")
            return tp() if origin is list else ()
        items = [_convert(v, item_tp, value.item_loc(i), f"{name}[{i}]", diags) for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if tp is float and isinstance(value, int | float) and not isinstance(value, bool):
        if not math.isfinite(value):
            diags.error(loc, f"'{name}' must be a finite number, got {value}")
            return None
        return float(value)
    if tp is Any or (
        isinstance(tp, type) and isinstance(value, tp) and not (tp is int and isinstance(value, bool))
    ):
        return value
    diags.error(loc, f"'{name}' must be {_type_name(tp)}, got {value!r}")
    return None


def parse_dataclass(cls: type[T], node: YMap, diags: Diagnostics, prefix: str = "") -> T:
    """Build ``cls`` from a YAML mapping; problems go to ``diags`` and defaults fill their place."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    values: dict[str, Any] = {}
    for key in node:
        if key not in fields:
            diags.error(
                node.key_loc(key),
                f"unknown key '{prefix}{key}'{did_you_mean(str(key), fields)}; "
                f"known keys: {', '.join(sorted(fields))}",
            )
            continue
        f = fields[key]
        value = _convert(node[key], hints[key], node.value_loc(key), prefix + key, diags)
        if value is None:
            continue
        lo, hi = f.metadata.get("min"), f.metadata.get("max")
        if isinstance(value, int | float) and not isinstance(value, bool):
            if lo is not None and value < lo:
                diags.error(node.value_loc(key), f"'{prefix}{key}' must be at least {lo}, got {value}")
                continue
            if hi is not None and value > hi:
                diags.error(node.value_loc(key), f"'{prefix}{key}' must be at most {hi}, got {value}")
                continue
        values[key] = value
    return cls(**values)


def out_of_bounds(obj: Any) -> list[tuple[str, str]]:
    """``(field, problem)`` for each number of a dataclass instance outside its field's bounds or
    not finite: the check :func:`parse_dataclass` makes, for values that came another way (options)."""
    problems = []
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if isinstance(value, bool) or not isinstance(value, int | float):
            continue
        lo, hi = f.metadata.get("min"), f.metadata.get("max")
        if not math.isfinite(value):
            problems.append((f.name, f"must be a finite number, got {value}"))
        elif lo is not None and value < lo:
            problems.append((f.name, f"must be at least {lo}, got {value}"))
        elif hi is not None and value > hi:
            problems.append((f.name, f"must be at most {hi}, got {value}"))
    return problems


def to_plain(obj: Any) -> Any:
    """A dataclass as nested dicts and lists, the inverse of :func:`parse_dataclass`."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple | list):
        return [to_plain(v) for v in obj]
    return obj


def describe_fields(cls: type, prefix: str = "") -> list[tuple[str, str, Any, str]]:
    """Rows ``(key, type, default, doc)`` for the YAML reference, nested dataclasses flattened."""
    rows = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        if dataclasses.is_dataclass(default):
            rows += describe_fields(type(default), prefix=f"{prefix}{f.name}.")
        else:
            rows.append(
                (
                    prefix + f.name,
                    getattr(hints[f.name], "__name__", str(hints[f.name])),
                    default,
                    f.metadata.get("doc", ""),
                )
            )
    return rows
