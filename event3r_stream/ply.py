"""Point clouds as binary little-endian PLY: ``x y z`` float32 and ``confidence`` float32.

The one PLY codec of the project (run outputs, the zenoh listener, the fusion map export).
"""

from __future__ import annotations

import numpy as np

from .errors import InputError

VERTEX_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("confidence", "<f4")])
_PROPERTIES = [("x", "float"), ("y", "float"), ("z", "float"), ("confidence", "float")]


def encode_ply(points: np.ndarray, confidence: np.ndarray) -> bytes:
    """PLY bytes of ``points (N, 3)`` with per-point ``confidence (N,)``."""
    points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    confidence = np.asarray(confidence, dtype=np.float32).reshape(-1)
    if len(points) != len(confidence):
        raise ValueError(f"{len(points)} points but {len(confidence)} confidences")
    body = np.empty(len(points), VERTEX_DTYPE)
    body["x"], body["y"], body["z"] = points.T
    body["confidence"] = confidence
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(points)}"]
    header += [f"property {kind} {name}" for name, kind in _PROPERTIES] + ["end_header"]
    return ("\n".join(header) + "\n").encode("ascii") + body.tobytes()


def decode_ply(data: bytes, source: str = "ply") -> tuple[np.ndarray, np.ndarray]:
    """``(points (N,3) float32, confidence (N,) float32)`` from bytes written by :func:`encode_ply`."""
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise InputError(source, "not a PLY file (no 'ply' magic or no end_header)")
    lines = data[:end].decode("ascii", errors="replace").splitlines()
    if "format binary_little_endian 1.0" not in lines:
        raise InputError(source, "only binary little-endian PLY is supported")
    counts = [" ".join(line.split()[2:]) for line in lines if line.startswith("element vertex")]
    props = [tuple(line.split()[1:3][::-1]) for line in lines if line.startswith("property")]
    if len(counts) != 1 or props != _PROPERTIES:
        raise InputError(source, f"expected one vertex element with x y z confidence floats, got {props}")
    if not (counts[0].isascii() and counts[0].isdigit() and len(counts[0]) < 19):
        raise InputError(source, f"vertex count {counts[0][:20]!r} is not a number")
    expected = int(counts[0]) * VERTEX_DTYPE.itemsize
    body = data[end + len(b"end_header\n") :]
    if len(body) != expected:
        raise InputError(source, f"vertex data is {len(body)} bytes, expected {expected}")
    v = np.frombuffer(body, VERTEX_DTYPE)
    return np.column_stack([v["x"], v["y"], v["z"]]), v["confidence"].copy()
