"""TOML configuration: named configs shipped in ``configs/<kind>/`` or a user's file.

``load_config("model", "tiny")`` reads ``configs/model/tiny.toml``; a path to an existing file
is read as it is. A config may name a parent with ``extends = "NAME"`` (same kind); its tables
are merged over the parent's.
"""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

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
