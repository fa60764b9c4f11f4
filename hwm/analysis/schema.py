"""Decoded JSON checked against a dataclass's annotations: every family's results schema reads its
files with `check_record` (presence, JSON type, no unknown names; a one-line ValueError naming the
field otherwise)."""
from __future__ import annotations

import functools
import types
import typing
from dataclasses import fields, is_dataclass
from typing import Any


# -- checking decoded JSON against the dataclasses' annotations ------------------------------
@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def check_record(cls: type, value: Any, where: str = "") -> Any:
    """`value` (parsed JSON) as the dataclass `cls`, field by field: presence, JSON type, no unknown
    names; ValueError (one line naming the field) otherwise. The results schemas of every family use it."""
    return _record(cls, value, where)


def _record(cls: type, value: Any, where: str) -> Any:
    prefix = f"{where}: " if where else ""
    if not isinstance(value, dict):
        raise ValueError(f"{prefix}expected an object, got {_json_type(value)}")
    names = [f.name for f in fields(cls)]
    unknown = [k for k in value if k not in names]
    if unknown:
        raise ValueError(f"{prefix}unknown field {unknown[0]!r}")
    missing = [n for n in names if n not in value]
    if missing:
        raise ValueError(f"{prefix}missing field {missing[0]!r}")
    hints = _hints(cls)
    return cls(**{n: _parse(value[n], hints[n], f"{where}.{n}" if where else n) for n in names})


def _parse(value: Any, hint: Any, where: str) -> Any:
    """``value`` as ``hint`` types it (JSON lists become tuples where the hint says tuple)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return _parse(value, inner, where)
    if is_dataclass(hint):
        return _record(hint, value, where)
    if origin is list and isinstance(value, list):
        return [_parse(v, args[0], f"{where}[{i}]") for i, v in enumerate(value)]
    if origin is tuple and isinstance(value, list) and len(value) == len(args):
        return tuple(_parse(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if origin is dict and isinstance(value, dict):
        return {k: _parse(v, args[1], f"{where}.{k}") for k, v in value.items()}
    if hint in (int, float, str, bool) and _is_json(value, hint):
        return value
    raise ValueError(f"{where}: expected {_hint_name(hint)}, got {_json_type(value)}")


def _is_json(value: Any, hint: type) -> bool:
    if hint is bool or isinstance(value, bool):
        return hint is bool and isinstance(value, bool)
    if hint is float:  # JSON does not tell 2 from 2.0
        return isinstance(value, (int, float))
    return isinstance(value, hint)


def _hint_name(hint: Any) -> str:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is tuple:
        return "[" + ", ".join(_hint_name(a) for a in args) + "]"
    return {list: "a list", dict: "an object"}.get(origin) or getattr(hint, "__name__", str(hint))


def _json_type(value: Any) -> str:
    names = {bool: "a boolean", int: "a number", float: "a number", str: "a string", list: "a list", dict: "an object"}
    return "null" if value is None else names.get(type(value), type(value).__name__)
