"""Pose files as TUM rows ``t tx ty tz qx qy qz qw`` (t in seconds, camera-to-world).

Ground truth of every format is converted to this one layout (``GroundTruth.poses``);
matrix conversions are in :mod:`event3r_stream.poses`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError


def read_tum(path: Path, t_scale: float = 1.0, columns: int = 8) -> np.ndarray:
    """Read a whitespace-separated pose file (``#`` comments) into TUM rows.

    ``t_scale`` converts the file's time unit to seconds (TUM-VIE's mocap is in microseconds:
    1e-6). Lines with the wrong count of numbers are an InputError with the line number.
    """
    rows = []
    with open(path, "r", encoding="utf-8", errors="replace") as fh:
        for lineno, line in enumerate(fh, 1):
            text = line.split("#", 1)[0].strip()
            if not text:
                continue
            parts = text.replace(",", " ").split()
            if len(parts) != columns:
                raise InputError(path, f"expected {columns} numbers, got {len(parts)}", f"line {lineno}")
            try:
                values = [float(v) for v in parts]
            except ValueError:
                raise InputError(path, f"not a number in {text[:60]!r}", f"line {lineno}") from None
            if not all(np.isfinite(values)):
                raise InputError(path, "not a finite number", f"line {lineno}")
            rows.append(values)
    out = np.array(rows, dtype=np.float64).reshape(-1, columns)
    out[:, 0] *= t_scale
    if len(out) and np.any(np.linalg.norm(out[:, 4:8], axis=1) < 1e-9):
        raise InputError(path, "a quaternion is zero")
    return out
