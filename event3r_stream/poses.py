"""Pose conversions: camera-to-world 4x4 ``T_wc`` <-> TUM rows ``t tx ty tz qx qy qz qw``."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp


def tum_rows(t_s: np.ndarray, T_wc: np.ndarray) -> np.ndarray:
    """``(N, 8)`` TUM rows from times ``(N,)`` in seconds and poses ``(N, 4, 4)``."""
    T_wc = np.asarray(T_wc, dtype=np.float64).reshape(-1, 4, 4)
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    if len(t) != len(T_wc):
        raise ValueError(f"tum_rows: {len(t)} times for {len(T_wc)} poses")
    q = Rotation.from_matrix(T_wc[:, :3, :3]).as_quat() if len(T_wc) else np.zeros((0, 4))  # x y z w
    return np.column_stack([t, T_wc[:, :3, 3], q])


def matrices(rows: np.ndarray) -> np.ndarray:
    """``(N, 4, 4)`` camera-to-world poses from ``(N, 8)`` TUM rows."""
    rows = np.asarray(rows, dtype=np.float64).reshape(-1, 8)
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    if len(rows):
        T[:, :3, :3] = Rotation.from_quat(rows[:, 4:8]).as_matrix()
    T[:, :3, 3] = rows[:, 1:4]
    return T


def format_tum(rows: np.ndarray) -> str:
    """TUM text: one ``t tx ty tz qx qy qz qw`` line per row (microsecond-exact times)."""
    return "".join(
        f"{r[0]:.6f} {r[1]:.9g} {r[2]:.9g} {r[3]:.9g} {r[4]:.9g} {r[5]:.9g} {r[6]:.9g} {r[7]:.9g}\n"
        for r in np.asarray(rows).reshape(-1, 8)
    )


def interpolate(rows: np.ndarray, t_s: np.ndarray) -> np.ndarray:
    """Poses ``(N, 4, 4)`` at times ``t_s`` from TUM rows: linear in position, slerp in rotation
    (times outside the rows are clamped to the first or last pose)."""
    rows = np.asarray(rows, dtype=np.float64).reshape(-1, 8)
    t = np.clip(np.atleast_1d(np.asarray(t_s, dtype=np.float64)), rows[0, 0], rows[-1, 0])
    T = np.tile(np.eye(4), (len(t), 1, 1))
    for k in range(3):
        T[:, k, 3] = np.interp(t, rows[:, 0], rows[:, 1 + k])
    if len(rows) == 1:
        T[:, :3, :3] = Rotation.from_quat(rows[0, 4:8]).as_matrix()
    else:
        T[:, :3, :3] = Slerp(rows[:, 0], Rotation.from_quat(rows[:, 4:8]))(t).as_matrix()
    return T
