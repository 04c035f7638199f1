"""TUM-VIE event files (``*-events_left.h5`` / ``*-events_right.h5``) with the mocap text.

``events/{x,y,t,p}`` at 1280x720, t in microseconds, optional ``ms_to_idx``. Ground truth:
``mocap_data.txt`` beside the file (``t_us tx ty tz qx qy qz qw``: poses of the mocap rigid
body as recorded; TUM-VIE's body-to-camera extrinsics are not applied). Calibration: Basalt's
``camera-calibration*.json`` beside the file, event cameras at indices 2 (left) and 3 (right),
Kannala-Brandt (``kb4``) -> the equidistant model. IMU: ``imu_data.txt`` beside the file
(``t_us gx gy gz ax ay az [temperature]``: rad/s, m/s^2, the events' clock); the same JSON's
``T_imu_cam`` of the event camera (inverted to ``T_cam_imu``) and ``cam_time_offset_ns`` (Basalt:
camera time + offset = IMU time, so the IMU's offset is its negative).
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
from scipy.spatial.transform import Rotation

from ..camera import Camera
from ..errors import InputError
from ..imu import ImuCalibration, ImuSamples
from .h5_events import H5_ERRORS, H5ColumnsRecording, h5_guard, is_h5_with, open_h5
from .imu_text import read_imu_text
from .project_h5 import FORMAT as PROJECT_FORMAT
from .recording import GroundTruth
from .tum import read_tum

SENSOR = (1280, 720)


class TumVieRecording(H5ColumnsRecording):
    """One TUM-VIE event camera."""

    format = "tum-vie"
    suffixes = ("events_left.h5", "events_right.h5")

    def __init__(self, path: str | Path):
        super().__init__(path)
        self._file = open_h5(self.path)
        with h5_guard(self):
            self._open_columns("events", "ms_to_idx")
            self.camera = load_calibration(self.path)
            mocap = self.path.with_name("mocap_data.txt")
            if mocap.is_file():
                self.groundtruth = GroundTruth(poses=read_tum(mocap, t_scale=1e-6))
            self.imu_calibration = load_imu_calibration(self.path)
        self._imu: ImuSamples | None = None

    def imu_raw(self) -> ImuSamples | None:
        imu_file = self.path.with_name("imu_data.txt")
        if self._imu is None and imu_file.is_file():
            self._imu = read_imu_text(imu_file, t_scale_us=1.0, gyro_first=True, extra_columns=1)
        return self._imu

    @classmethod
    def sniff(cls, path: Path) -> bool:
        if not is_h5_with(path, "events/x", "events/y", "events/t", "events/p"):
            return False
        try:
            with h5py.File(path, "r") as f:
                return "t_offset" not in f and f.attrs.get("format") != PROJECT_FORMAT
        except H5_ERRORS:
            return False

    @property
    def sensor_size(self) -> tuple[int, int]:
        return (self.camera.width, self.camera.height) if self.camera is not None else SENSOR


def load_imu_calibration(events_path: Path) -> ImuCalibration:
    """The event camera's ``T_cam_imu`` and time offset from the Basalt JSON (default without one)."""
    found = sorted(events_path.parent.glob("camera-calibration*.json"))
    if not found:
        return ImuCalibration()
    index = 3 if "right" in events_path.name else 2
    try:
        value = json.loads(found[0].read_text())["value0"]
        offset_us = -int(round(float(value.get("cam_time_offset_ns", 0)) / 1000))
        if "T_imu_cam" not in value:
            return ImuCalibration(time_offset_us=offset_us)
        pose = value["T_imu_cam"][index]
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat([pose[k] for k in ("qx", "qy", "qz", "qw")]).as_matrix()
        T[:3, 3] = [pose[k] for k in ("px", "py", "pz")]
        return ImuCalibration(np.linalg.inv(T), offset_us)
    except (KeyError, IndexError, TypeError, ValueError) as exc:
        raise InputError(found[0], f"not a TUM-VIE camera-IMU calibration ({exc!r})", "/value0/T_imu_cam") from None


def load_calibration(events_path: Path) -> Camera | None:
    """The event camera from a Basalt ``camera-calibration*.json`` beside ``events_path``."""
    found = sorted(events_path.parent.glob("camera-calibration*.json"))
    if not found:
        return None
    index = 3 if "right" in events_path.name else 2
    try:
        value = json.loads(found[0].read_text())["value0"]
        cam = value["intrinsics"][index]
        k = cam["intrinsics"]
        w, h = (int(v) for v in value["resolution"][index])
        K = np.array([[k["fx"], 0, k["cx"]], [0, k["fy"], k["cy"]], [0, 0, 1.0]], dtype=np.float64)
        if cam.get("camera_type") == "kb4":
            return Camera(K, w, h, np.array([k["k1"], k["k2"], k["k3"], k["k4"], 0.0]), "equidistant")
        return Camera(K, w, h)
    except (KeyError, IndexError, TypeError, ValueError) as exc:
        raise InputError(found[0], f"not a TUM-VIE camera calibration ({exc!r})") from None
