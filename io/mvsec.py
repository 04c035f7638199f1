"""MVSEC (``*_data.hdf5`` with a sibling ``*_gt.hdf5``).

Events are ``davis/left/events`` ``(N, 4)`` float64 rows ``[x, y, t_seconds, p(+-1)]`` of the
DAVIS346 (346x260). Ground truth, when ``*_gt.hdf5`` sits beside the data file:
``davis/left/pose`` ``(N, 4, 4)`` camera-to-world with ``pose_ts``, and depth maps
``depth_image_raw`` (on the raw sensor grid, preferred: events are raw too) or
``depth_image_rect``, each with ``_ts``. IMU: ``davis/left/imu`` ``(N, 6)`` rows ``[ax ay az gx gy
gz]`` (m/s^2, rad/s: the ROS ``sensor_msgs/Imu`` order) with ``davis/left/imu_ts`` (seconds, the
events' clock). MVSEC ships its calibration (camera and camera-IMU) as separate YAML files, so
``camera`` is None here and the IMU calibration is identity and 0 unless given.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from ..imu import ImuSamples
from .h5_events import h5_guard, is_h5_with, open_h5, read_h5, require
from .recording import GroundTruth, IndexedRecording
from ..poses import tum_rows

EVENTS = "davis/left/events"
IMU = "davis/left/imu"
SENSOR = (346, 260)


class MvsecRecording(IndexedRecording):
    """The left DAVIS of an MVSEC sequence."""

    format = "mvsec"
    suffixes = ("_data.hdf5",)
    _imu: ImuSamples | None = None

    def __init__(self, path: str | Path):
        super().__init__(path)
        self._file = open_h5(self.path)
        with h5_guard(self):
            require(self._file, self.path, EVENTS)
            self._ev = self._file[EVENTS]
            if self._ev.ndim != 2 or self._ev.shape[1] != 4:
                raise InputError(self.path, f"shape {self._ev.shape}, expected (N, 4)", f"/{EVENTS}")
            self._n = len(self._ev)
            gt_path = gt_sibling(self.path)
            if gt_path.is_file():
                self._gt_file = open_h5(gt_path)
                self.groundtruth = read_h5(gt_path, "/davis/left", lambda: self._groundtruth(gt_path))

    @classmethod
    def sniff(cls, path: Path) -> bool:
        return is_h5_with(path, EVENTS)

    @property
    def sensor_size(self) -> tuple[int, int]:
        return SENSOR

    def _read(self, a: int, b: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        rows = read_h5(self.path, f"events {a}..{b}", lambda: self._ev[a:b])
        t = rows[:, 2]
        if not np.all(np.isfinite(t)):
            return rows[:, 0], rows[:, 1], t, rows[:, 3]  # validation names the NaN
        return rows[:, 0], rows[:, 1], np.rint(t * 1e6).astype(np.int64), rows[:, 3]

    def _t_at(self, i: int) -> int:
        t = float(read_h5(self.path, f"/{EVENTS}[{i}]", lambda: self._ev[i, 2]))
        if not np.isfinite(t):
            raise InputError(self.path, "t is not finite (NaN or inf)", f"event {i}")
        return int(round(t * 1e6))

    def _groundtruth(self, gt_path: Path) -> GroundTruth:
        g = self._gt_file["davis/left"] if "davis/left" in self._gt_file else None
        gt = GroundTruth()
        if g is None:
            return gt
        if "pose" in g and "pose_ts" in g:
            gt.poses = tum_rows(g["pose_ts"][()], g["pose"][()])
        for name in ("depth_image_raw", "depth_image_rect"):
            if name in g and f"{name}_ts" in g:
                depth = g[name]
                gt.depth_t = g[f"{name}_ts"][()].astype(np.float64)
                gt.load_depth = lambda i, d=depth, n=name: read_h5(
                    gt_path, f"/davis/left/{n}[{i}]", lambda: d[i].astype(np.float32))
                break
        return gt

    def imu_raw(self) -> ImuSamples | None:
        f = self._file
        if self._imu is None and IMU in f:
            require(f, self.path, IMU + "_ts")
            rows, ts = read_h5(self.path, f"/{IMU}", lambda: (f[IMU][()], f[IMU + "_ts"][()]))
            if rows.ndim != 2 or rows.shape[1] != 6:
                raise InputError(self.path, f"shape {rows.shape}, expected (N, 6) rows ax ay az gx gy gz", f"/{IMU}")
            t = ts * 1e6
            self._imu = ImuSamples.checked(np.rint(t) if np.isfinite(t).all() else t, rows[:, :3], rows[:, 3:],
                                           str(self.path), place=lambda i: f"/{IMU} row {i}")
        return self._imu

    def close(self) -> None:
        for f in (getattr(self, "_file", None), getattr(self, "_gt_file", None)):
            if f is not None and f.id.valid:
                f.close()


def gt_sibling(path: Path) -> Path:
    """``outdoor_day1_data.hdf5`` -> ``outdoor_day1_gt.hdf5``."""
    name = path.name
    stem = name[: -len("_data.hdf5")] if name.endswith("_data.hdf5") else path.stem
    return path.with_name(f"{stem}_gt.hdf5")
