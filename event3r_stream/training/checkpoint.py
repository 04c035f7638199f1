"""Writing checkpoints (the format is :mod:`event3r_stream.model.checkpoint`'s): atomic, hashed."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from ..io.files import atomic_path, write_bytes_atomic
from ..model.checkpoint import FORMAT, MANIFEST, file_sha256, load_checkpoint, sidecar


def save_checkpoint(path: str | Path, state: dict[str, Any]) -> str:
    """Write ``state`` (plain tensors and JSON-able values) and its ``.sha256``; returns the hash."""
    path = Path(path)
    with atomic_path(path) as tmp:
        torch.save({"format": FORMAT, **state}, tmp)
        digest = file_sha256(tmp)
    write_bytes_atomic(sidecar(path), f"{digest}  {path.name}\n".encode())
    return digest


def weights_only(data: dict[str, Any]) -> dict[str, Any]:
    """A checkpoint's weights, config, step, metrics and stage (no optimizer or training state)."""
    return {k: data[k] for k in ("model_config", "model", "step", "metrics", "stage") if k in data}


def record_in_manifest(dest: Path, digest: str, data: dict[str, Any], info: dict[str, Any] | None) -> None:
    """Add (or replace) ``dest``'s entry in the ``manifest.json`` beside it: hash, config, step,
    metrics and ``info``."""
    import json

    manifest_path = dest.parent / MANIFEST
    manifest = json.loads(manifest_path.read_text()) if manifest_path.is_file() else {}
    manifest[dest.name] = {"sha256": digest, "config": data["model_config"].get("name"),
                           "step": data.get("step"), "metrics": data.get("metrics", {}), **(info or {})}
    write_bytes_atomic(manifest_path, json.dumps(manifest, indent=1, sort_keys=True).encode())


def ship_checkpoint(src: str | Path, name: str = "tiny", folder: str | Path | None = None,
                    info: dict[str, Any] | None = None) -> Path:
    """Copy verified weights into the package's shipped checkpoints (``NAME.pt`` + manifest entry).

    ``folder`` defaults to the installed ``event3r_stream/checkpoints``; only the weights and
    config are kept (no optimizer state). ``info`` (JSON-able: recipe, data seed, validation
    figures) is recorded in the manifest entry.
    """
    from importlib import resources

    data = load_checkpoint(src)
    folder = Path(folder) if folder is not None else Path(str(resources.files("event3r_stream.checkpoints")))
    dest = folder / f"{name}.pt"
    with atomic_path(dest) as tmp:
        torch.save({"format": FORMAT, **weights_only(data)}, tmp)
        digest = file_sha256(tmp)
    record_in_manifest(dest, digest, data, info)
    return dest
