"""The output files of a run (ARCHITECTURE.md "Files"): each written atomically, readable back.

``trajectory.tum`` (one TUM line per processed window), ``keyframes.h5`` (t, T_wc, K, depth,
conf), ``map.ply`` (x y z confidence), ``summary.json``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from ..errors import InputError, first_line
from ..ply import decode_ply, encode_ply
from ..poses import format_tum
from .files import atomic_path, write_bytes_atomic
from .h5_events import H5_ERRORS, open_h5
from .tum import read_tum

TRAJECTORY = "trajectory.tum"
KEYFRAMES = "keyframes.h5"
MAP = "map.ply"
SUMMARY = "summary.json"


@dataclass
class KeyframeArrays:
    """All keyframes of a run: ``t (K,)`` s, ``T_wc (K,4,4)``, ``K (3,3)``, ``depth``/``conf`` (K,H,W)."""

    t: np.ndarray
    T_wc: np.ndarray
    K: np.ndarray
    depth: np.ndarray
    conf: np.ndarray


def write_trajectory(path: str | Path, rows: np.ndarray) -> None:
    """``rows (N, 8)`` TUM rows as text."""
    write_bytes_atomic(path, format_tum(rows).encode())


def read_trajectory(path: str | Path) -> np.ndarray:
    """``(N, 8)`` rows of a TUM file."""
    return read_tum(Path(path))


def write_keyframes(path: str | Path, kf: KeyframeArrays) -> None:
    """keyframes.h5 with the contract's datasets."""
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            f.attrs["format"] = "event3r-stream/keyframes/1"
            f["t"] = np.asarray(kf.t, dtype=np.float64)
            f["T_wc"] = np.asarray(kf.T_wc, dtype=np.float64).reshape(-1, 4, 4)
            f["K"] = np.asarray(kf.K, dtype=np.float64)
            opts = dict(compression="gzip", compression_opts=1, shuffle=True)
            depth = np.asarray(kf.depth, dtype=np.float32)
            chunks = (1, *depth.shape[1:]) if len(depth) else None
            f.create_dataset("depth", data=depth, chunks=chunks, **(opts if chunks else {}))
            f.create_dataset("conf", data=np.asarray(kf.conf, dtype=np.float32), chunks=chunks,
                             **(opts if chunks else {}))


def read_keyframes(path: str | Path) -> KeyframeArrays:
    """Read back a keyframes.h5."""
    try:
        with open_h5(Path(path)) as f:
            return KeyframeArrays(*(f[k][()] for k in ("t", "T_wc", "K", "depth", "conf")))
    except KeyError as exc:
        raise InputError(path, f"missing dataset {exc}") from None
    except H5_ERRORS as exc:
        raise InputError(path, f"cannot read HDF5 ({first_line(exc)})") from None


def write_map(path: str | Path, points: np.ndarray, confidence: np.ndarray) -> None:
    """map.ply (binary little-endian x y z confidence)."""
    write_bytes_atomic(path, encode_ply(points, confidence))


def read_map(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """``(points, confidence)`` of a map.ply."""
    return decode_ply(Path(path).read_bytes(), str(path))


def write_summary(path: str | Path, summary: dict[str, Any]) -> None:
    """summary.json, pretty-printed."""
    write_bytes_atomic(path, (json.dumps(summary, indent=2, sort_keys=True) + "\n").encode())
