"""The checkpoint file format and its verified loading (the write side is in ``training``).

A checkpoint is a ``torch.save``d dict of plain tensors and JSON-able values only, so that
``torch.load(weights_only=True)`` reads it::

    format        "event3r-stream/checkpoint-1"
    model_config  ModelConfig.to_dict()   (the config travels with the weights)
    model         state dict of Event3R
    step, metrics training step and last validation metrics
    train         (training state only) optimizer, MBM head, progress, train config

Its SHA-256 is recorded beside it (``FILE.sha256``, ``sha256sum`` format) by the trainer, or in
the manifest of shipped weights (``event3r_stream/checkpoints/manifest.json``: ``{"tiny.pt":
{"sha256": HEX, ...}}``); loading checks it. :func:`shipped_checkpoint` names the shipped file.
"""

from __future__ import annotations

import hashlib
import json
from importlib import resources
from pathlib import Path
from typing import Any

import torch

from ..errors import InputError

FORMAT = "event3r-stream/checkpoint-1"
MANIFEST = "manifest.json"


def file_sha256(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def sidecar(path: str | Path) -> Path:
    """Where the recorded hash of ``path`` lives."""
    path = Path(path)
    return path.with_name(path.name + ".sha256")


def recorded_sha256(path: str | Path) -> str | None:
    """The hash recorded for ``path``: its sidecar, else its entry in the shipped manifest."""
    side = sidecar(path)
    if side.is_file():
        return side.read_text().split()[0].strip().lower()
    shipped = resources.files("event3r_stream.checkpoints")
    manifest = shipped.joinpath(MANIFEST)
    if manifest.is_file() and Path(path).resolve().parent == Path(str(shipped)).resolve():
        entry = json.loads(manifest.read_text()).get(Path(path).name)
        return None if entry is None else str(entry["sha256"]).lower()
    return None


def shipped_checkpoint(name: str = "tiny") -> Path:
    """Path of the weights shipped in the package as ``event3r_stream/checkpoints/NAME.pt``."""
    path = Path(str(resources.files("event3r_stream.checkpoints").joinpath(f"{name}.pt")))
    if not path.is_file():
        raise InputError(path, "no shipped checkpoint of that name: train one (event3r-stream train) "
                               "and pass --checkpoint")
    return path


def load_checkpoint(path: str | Path, sha256: str | None = None, verify: bool = True) -> dict[str, Any]:
    """Read a checkpoint with ``weights_only=True`` after checking its SHA-256.

    ``sha256`` overrides the recorded hash; ``verify=False`` skips the check (only for files this
    process wrote itself).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "checkpoint not found")
    if verify:
        expected = (sha256 or recorded_sha256(path) or "").lower()
        if not expected:
            raise InputError(path, f"no recorded SHA-256 (expected {sidecar(path).name} beside it or a manifest entry)")
        actual = file_sha256(path)
        if actual != expected:
            raise InputError(path, f"SHA-256 mismatch: file has {actual}, recorded {expected}")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure is bad input
        raise InputError(path, f"not a loadable checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise InputError(path, f"not an event3r-stream checkpoint (format {FORMAT!r} expected)")
    for key in ("model_config", "model"):
        if key not in data:
            raise InputError(path, f"checkpoint has no {key!r}")
    return data
