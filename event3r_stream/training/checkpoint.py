"""Writing checkpoints (the format is :mod:`event3r_stream.model.checkpoint`'s): atomic, hashed."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from ..io.files import atomic_path, write_bytes_atomic
from ..model.checkpoint import FORMAT, file_sha256, sidecar


def save_checkpoint(path: str | Path, state: dict[str, Any]) -> str:
    """Write ``state`` (plain tensors and JSON-able values) and its ``.sha256``; returns the hash."""
    path = Path(path)
    with atomic_path(path) as tmp:
        torch.save({"format": FORMAT, **state}, tmp)
        digest = file_sha256(tmp)
    write_bytes_atomic(sidecar(path), f"{digest}  {path.name}\n".encode())
    return digest
