"""Trajectory rows: camera-to-world 4x4 poses <-> TUM rows ``t tx ty tz qx qy qz qw``."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def tum_rows(times_s: np.ndarray, T_wc: np.ndarray) -> np.ndarray:
    """``(N, 8)`` TUM rows (quaternion x y z w, as TUM files, scipy and ROS) from ``(N, 4, 4)`` poses."""
    T_wc = np.asarray(T_wc, dtype=np.float64).reshape(-1, 4, 4)
    t = np.asarray(times_s, dtype=np.float64).reshape(-1)
    if len(t) != len(T_wc):
        raise ValueError(f"tum_rows: {len(t)} times for {len(T_wc)} poses")
    q = Rotation.from_matrix(T_wc[:, :3, :3]).as_quat() if len(T_wc) else np.zeros((0, 4))
    return np.column_stack([t, T_wc[:, :3, 3], q])


def poses_from_tum(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(times (N,), T_wc (N, 4, 4))`` from ``(N, 8)`` TUM rows."""
    rows = np.asarray(rows, dtype=np.float64).reshape(-1, 8)
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    if len(rows):
        T[:, :3, :3] = Rotation.from_quat(rows[:, 4:8]).as_matrix()
    T[:, :3, 3] = rows[:, 1:4]
    return rows[:, 0].copy(), T
