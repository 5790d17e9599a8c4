"""Frozen-dataclass configs from TOML with typed `section.field=value` overrides."""

from __future__ import annotations

import dataclasses
import tomllib
import typing
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")


class ConfigError(ValueError):
    """A config file or override that cannot be used; the message names the field and the fix."""


def _coerce(where: str, value: Any, tp: Any) -> Any:
    origin = typing.get_origin(tp)
    if origin is tuple:
        if isinstance(value, str):
            value = [v.strip() for v in value.split(",") if v.strip()]
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        (item,) = {a for a in typing.get_args(tp) if a is not Ellipsis}
        if dataclasses.is_dataclass(item):
            return tuple(from_dict(item, v, f"{where}[{k}]") for k, v in enumerate(value))
        return tuple(_coerce(where, v, item) for v in value)
    if tp is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if isinstance(value, str) and tp in (int, float, bool):
        try:
            return {"true": True, "false": False}[value.lower()] if tp is bool else tp(value)
        except (ValueError, KeyError):
            raise ConfigError(f"{where}: {value!r} is not a {tp.__name__}") from None
    if not isinstance(value, tp) or (tp is not bool and isinstance(value, bool)):
        raise ConfigError(f"{where}: expected {tp.__name__}, got {type(value).__name__} {value!r}")
    return value


def from_dict(cls: type[T], doc: dict, where: str) -> T:
    """Build a (nested) frozen dataclass from a dict, checking names and types."""
    if not isinstance(doc, dict):
        raise ConfigError(f"{where}: expected a table")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(doc) - names
    if unknown:
        raise ConfigError(f"{where}: unknown field(s) {sorted(unknown)}; known: {sorted(names)}")
    kw = {}
    for k, v in doc.items():
        tp = hints[k]
        if dataclasses.is_dataclass(tp):
            kw[k] = from_dict(tp, v, f"{where}.{k}")
        else:
            kw[k] = _coerce(f"{where}.{k}", v, tp)
    return cls(**kw)


def parse_overrides(items: list[str] | None) -> dict:
    """`a.b=v` strings into a nested dict of strings (types are checked by from_dict)."""
    out: dict = {}
    for it in items or []:
        if "=" not in it:
            raise ConfigError(f"override {it!r}: write it as section.field=value")
        path, val = it.split("=", 1)
        node = out
        keys = path.strip().split(".")
        for k in keys[:-1]:
            node = node.setdefault(k, {})
        node[keys[-1]] = val.strip()
    return out


def merge(base: dict, over: dict) -> dict:
    """Recursive dict merge, `over` wins."""
    out = dict(base)
    for k, v in over.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load(cls: type[T], path: str | Path | None, overrides: list[str] | None = None) -> T:
    """Load a config dataclass from a TOML file (or defaults) plus overrides."""
    doc: dict = {}
    where = "defaults"
    if path is not None:
        where = str(path)
        try:
            doc = tomllib.loads(Path(path).read_text())
        except FileNotFoundError:
            raise ConfigError(f"{path}: no such config file") from None
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{path}: not valid TOML ({e})") from None
    return from_dict(cls, merge(doc, parse_overrides(overrides)), where)
