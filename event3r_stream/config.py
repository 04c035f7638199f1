"""TOML configuration: named configs shipped in ``configs/<kind>/`` or a user's file.

``load_config("model", "tiny")`` reads ``configs/model/tiny.toml``; a path to an existing file
is read as it is. A config may name a parent with ``extends = "NAME"`` (same kind); its tables
are merged over the parent's. :func:`build` turns a table into its settings dataclass, checking
every key and value on the way, so that a typo or a wrong type is an error, never a setting
silently left at its default.
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from importlib import resources
from pathlib import Path
from typing import Any, TypeVar

from .errors import InputError

KINDS = ("model", "pipeline", "train")


def available(kind: str) -> list[str]:
    """Names of the shipped configs of ``kind``."""
    folder = resources.files("event3r_stream.configs").joinpath(kind)
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def load_config(kind: str, name_or_path: str | Path) -> dict[str, Any]:
    """The merged config ``name_or_path`` of ``kind`` as a nested dict."""
    if kind not in KINDS:
        raise ValueError(f"unknown config kind {kind!r}")
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise InputError(path, "config file not found")
        text, source = path.read_text(), str(path)
    else:
        res = resources.files("event3r_stream.configs").joinpath(kind, f"{name_or_path}.toml")
        if not res.is_file():
            raise InputError(
                str(name_or_path), f"no {kind} config of that name (shipped: {', '.join(available(kind))})"
            )
        text, source = res.read_text(), f"configs/{kind}/{name_or_path}.toml"
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(source, f"invalid TOML: {exc}") from None
    parent = data.pop("extends", None)
    if parent is not None:
        data = merge(load_config(kind, parent), data)
    return data


def merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    """``base`` with ``override``'s values put over it, tables merged recursively."""
    out = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge(out[key], value)
        else:
            out[key] = value
    return out


T = TypeVar("T")


def build(cls: type[T], table: dict[str, Any], where: str, exclude: tuple[str, ...] = ()) -> T:
    """The frozen dataclass ``cls`` from TOML ``table`` (the config's ``[where]``): missing keys
    keep their defaults, a nested dataclass field takes a sub-table, lists become tuples.
    Raises ValueError naming ``[where]`` and the key for an unknown key (``exclude``: fields that
    other tables set) or a value of the wrong type (an integer is a float; a boolean is not a
    number)."""
    _table(table, where)
    hints = typing.get_type_hints(cls)
    check_keys(table, {f.name for f in dataclasses.fields(cls) if f.init} - set(exclude), where)
    return cls(**{k: _value(hints[k], v, where, k) for k, v in table.items()})


def subtable(cfg: dict[str, Any], name: str) -> dict[str, Any]:
    """``cfg[name]`` (empty when missing); ValueError when it is not a table."""
    out = cfg.get(name, {})
    _table(out, name)
    return out


def check_table(table: dict[str, Any], reference: dict[str, Any], where: str) -> None:
    """A table read as a plain dict: its keys are ``reference``'s (the shipped config's), each
    value of the type of the reference's. Raises ValueError as :func:`build` does."""
    _table(table, where)
    check_keys(table, set(reference), where)
    for key, value in table.items():
        _value(type(reference[key]), value, where, key)


def _table(table: Any, where: str) -> None:
    if not isinstance(table, dict):
        raise ValueError(f"[{where}] must be a table, got {_kind(table)}")


def check_keys(table: dict[str, Any], known: set[str], where: str) -> None:
    """ValueError naming ``[where]``'s keys that are not in ``known``, and the known ones."""
    unknown = sorted(set(table) - known)
    if unknown:
        raise ValueError(f"[{where}]: unknown key(s) {', '.join(unknown)} (known: {', '.join(sorted(known))})")


def _value(hint: Any, value: Any, where: str, key: str) -> Any:
    """``value`` as a field typed ``hint`` takes it, or ValueError."""
    if dataclasses.is_dataclass(hint):
        return build(hint, value, f"{where}.{key}")
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        for arm in typing.get_args(hint):
            try:
                return _value(arm, value, where, key)
            except ValueError:
                continue
    elif origin is tuple or hint is tuple:
        if isinstance(value, (list, tuple)):
            return tuple(value)
    elif hint is bool:
        if isinstance(value, bool):
            return value
    elif hint is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif hint is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
    elif hint is str:
        if isinstance(value, str):
            return value
    elif hint is type(None):
        if value is None:
            return value
    else:
        return value  # Any, or a type TOML cannot spell: taken as it is
    raise ValueError(f"[{where}] {key}: expected {_name(hint)}, got {_kind(value)} {value!r}")


def _name(hint: Any) -> str:
    return getattr(hint, "__name__", None) or str(hint).replace("typing.", "")


def _kind(value: Any) -> str:
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string", list: "a list",
            dict: "a table"}.get(type(value), type(value).__name__)
