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
    return cls(**kwargs)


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
