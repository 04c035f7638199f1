"""IMU samples from a text file of one sample a line (ECD ``imu.txt``, TUM-VIE ``imu_data.txt``).

Numbers separated by spaces, tabs or commas; ``#`` comments and blank lines are skipped. The
column layout is the format's: a timestamp, then accelerometer and gyroscope in the order the
format gives them, then optional extra columns (temperature). Errors name the line.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..imu import ImuSamples

_SPLIT = re.compile(r"[,\s]+")


def read_imu_text(path: Path, *, t_scale_us: float, gyro_first: bool, extra_columns: int = 0) -> ImuSamples:
    """Parse ``t a a a g g g`` (or ``t g g g a a a`` with ``gyro_first``) lines of ``path``.

    ``t_scale_us`` converts the file's time unit to microseconds (1e6 for seconds, 1 for us);
    up to ``extra_columns`` more numbers per line are allowed and ignored.
    """
    rows: list[list[float]] = []
    lines: list[int] = []
    try:
        text = path.read_text(errors="replace")
    except OSError as exc:
        raise InputError(path, f"cannot read ({exc.strerror})") from None
    for number, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        fields = _SPLIT.split(line)
        if not 7 <= len(fields) <= 7 + extra_columns:
            expected = "7" if not extra_columns else f"7 to {7 + extra_columns}"
            raise InputError(path, f"expected {expected} numbers (t, 3 accelerometer, 3 gyroscope), got {len(fields)}",
                             f"line {number}")
        try:
            rows.append([float(v) for v in fields[:7]])
        except ValueError:
            raise InputError(path, f"not a number in {line[:60]!r}", f"line {number}") from None
        lines.append(number)
    if not rows:
        raise InputError(path, "the file holds no IMU samples")
    table = np.array(rows)
    t = table[:, 0] * t_scale_us
    if np.isfinite(t).all():
        t = np.rint(t)
    first, second = table[:, 1:4], table[:, 4:7]
    acc, gyro = (second, first) if gyro_first else (first, second)
    return ImuSamples.checked(t, acc, gyro, str(path), place=lambda i: f"line {lines[i]}")
