"""Typed dataclass configs: conversion to and from plain dicts (JSON), with helpful errors."""

from __future__ import annotations

import dataclasses
import difflib
import json
import typing
from typing import Any, TypeVar

C = TypeVar("C")


def to_dict(config: Any) -> dict[str, Any]:
    return dataclasses.asdict(config)


def from_dict(cls: type[C], data: dict[str, Any], where: str = "") -> C:
    """Build dataclass ``cls`` from ``data``; nested dataclasses and tuples are rebuilt.

    An unknown key raises a KeyError that lists the close matches among the valid keys.
    """
    if not isinstance(data, dict):
        raise TypeError(f"config {where or cls.__name__}: expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    kwargs = {}
    for key, value in data.items():
        path = f"{where}.{key}" if where else key
        if key not in fields:
            close = difflib.get_close_matches(key, list(fields), n=3, cutoff=0.5)
            hint = f"; did you mean {', '.join(map(repr, close))}?" if close else ""
            raise KeyError(f"unknown config key {path!r} for {cls.__name__}{hint} (valid: {', '.join(fields)})")
        kwargs[key] = _coerce(hints[key], value, path)
    try:
        return cls(**kwargs)
    except ValueError as e:  # a nested config's check: say where it sits
        raise ValueError(f"{where}: {e}" if where else str(e)) from None


def _coerce(hint: Any, value: Any, path: str) -> Any:
    if dataclasses.is_dataclass(hint) and isinstance(value, dict):
        return from_dict(hint, value, path)
    origin = typing.get_origin(hint)
    if origin is tuple and isinstance(value, (list, tuple)):
        return tuple(value)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        for arg in typing.get_args(hint):
            if dataclasses.is_dataclass(arg) and isinstance(value, dict):
                return from_dict(arg, value, path)
            if typing.get_origin(arg) is tuple and isinstance(value, (list, tuple)):
                return tuple(value)
    return value


@dataclasses.dataclass(frozen=True)
class Range:
    """The values a number may take: ``Range(1)`` is >= 1, ``Range(0, open_low=True)`` is > 0,
    ``Range(0, 1, open_high=True)`` is in [0, 1). None for a bound: unbounded on that side."""

    low: float | None = None
    high: float | None = None
    open_low: bool = False
    open_high: bool = False

    def __contains__(self, x: float) -> bool:
        if self.low is not None and (x <= self.low if self.open_low else x < self.low):
            return False
        return self.high is None or (x < self.high if self.open_high else x <= self.high)

    def __str__(self) -> str:
        if self.high is None:
            return f"{'>' if self.open_low else '>='} {self.low:g}"
        if self.low is None:
            return f"{'<' if self.open_high else '<='} {self.high:g}"
        return f"in {'(' if self.open_low else '['}{self.low:g}, {self.high:g}{')' if self.open_high else ']'}"


def validate(config: Any) -> None:
    """Check the type of every field of a dataclass config against its annotation (an int where an int is
    declared, and so on; an integral float such as 2e3 becomes an int), and each number listed in the class's
    ``LIMITS`` (name -> Range) against its range; raises a ValueError naming the field, the value and what is
    allowed; and each value listed in ``CHOICES`` (name -> allowed values). The configs call it from
    ``__post_init__``, so that a bad value is refused when the config is
    made, before any data is read or folder written."""
    cls = type(config)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(config):
        if f.name in hints:
            setattr(config, f.name, _typed(hints[f.name], getattr(config, f.name), f"{cls.__name__}.{f.name}"))
    for name, choices in getattr(cls, "CHOICES", {}).items():
        check_choice(name, getattr(config, name), choices)
    for name, allowed in getattr(cls, "LIMITS", {}).items():
        value = getattr(config, name)
        if value is not None and value not in allowed:
            raise ValueError(f"{name} must be {allowed}, got {value!r}")


def _typed(hint: Any, value: Any, path: str) -> Any:
    """``value`` as the type ``hint`` declares (int, float, bool, str, their Optional and tuple forms), or a
    ValueError that names the field; other annotations pass unchecked."""
    name = path.rsplit(".", 1)[-1]
    args = typing.get_args(hint)
    if typing.get_origin(hint) in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        if value is None and type(None) in args:
            return None
        rest = [a for a in args if a is not type(None)]
        return _typed(rest[0], value, path) if len(rest) == 1 else value
    if hint is bool:
        if not isinstance(value, bool):
            raise ValueError(f"{name} must be true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, float) and value.is_integer():
            return int(value)
        if not isinstance(value, int) or isinstance(value, bool):
            raise ValueError(f"{name} must be an integer, got {value!r}")
        return value
    if hint is float:
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            raise ValueError(f"{name} must be a number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ValueError(f"{name} must be a string, got {value!r}")
        return value
    if typing.get_origin(hint) is tuple and args and isinstance(value, (tuple, list)):
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_typed(args[0], v, path) for v in value)
        if len(args) != len(value):
            raise ValueError(f"{name} must hold {len(args)} values, got {value!r}")
        return tuple(_typed(a, v, path) for a, v in zip(args, value))
    return value


def read_json(path: Any) -> Any:
    """The JSON held by a file; a file that does not parse gets a ValueError naming it and the place."""
    from pathlib import Path

    path = Path(path)
    try:
        return json.loads(path.read_text())
    except UnicodeDecodeError:
        raise ValueError(f"{path} is not a JSON text file") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not valid JSON: {e.msg} at line {e.lineno}, column {e.colno}") from None


def check_choice(name: str, value: Any, choices: tuple) -> None:
    """Refuse a config value outside its choices, naming them."""
    if value not in choices:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, choices))}, got {value!r}")


def replace(config: C, **overrides: Any) -> C:
    """dataclasses.replace with the same unknown-key error as ``from_dict``."""
    merged = {**{f.name: getattr(config, f.name) for f in dataclasses.fields(config) if f.init}}
    for key in overrides:
        if key not in merged:
            from_dict(type(config), {key: None})  # raises the helpful KeyError
    return dataclasses.replace(config, **overrides)


def set_dotted(d: dict, key: str, value: Any) -> None:
    """d["a"]["b"] = value for key "a.b", creating the inner dicts."""
    *parents, leaf = key.split(".")
    for p in parents:
        d = d.setdefault(p, {})
    d[leaf] = value


def parse_value(raw: str) -> Any:
    """A value typed on the command line: JSON where it parses (numbers, true, null, lists, objects),
    the text itself otherwise (``cuda``, ``simple``)."""
    try:
        return json.loads(raw)
    except json.JSONDecodeError:
        return raw


def parse_assignments(pairs: list[str], flag: str = "--set") -> dict[str, Any]:
    """``KEY=VALUE`` pairs (dotted keys for nested configs) -> a nested dict of parsed values."""
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, raw = pair.partition("=")
        if not sep or not key:
            raise ValueError(f"{flag} expects KEY=VALUE, got {pair!r}")
        set_dotted(out, key, parse_value(raw))
    return out


def parse_sweep(specs: list[str]) -> dict[str, list[Any]]:
    """``KEY=V1,V2,...`` specs (``--sweep``) -> {key: [values]}, each value parsed as ``parse_value`` does."""
    out: dict[str, list[Any]] = {}
    for spec in specs:
        key, sep, raw = spec.partition("=")
        if not sep or not key or not raw:
            raise ValueError(f"--sweep expects KEY=V1,V2,..., got {spec!r}")
        out[key] = [parse_value(v) for v in raw.split(",")]
    return out
