"""The camera-IMU calibration from command-line flags, over what the file carries.

``--imu-time-offset-us N`` (added to IMU stamps) and ``--imu-extrinsic FILE`` (``T_cam_imu``:
16 numbers, a 4x4 matrix row by row, in a text file; or a Kalibr ``camchain-imucam`` YAML, whose
``cam0`` gives ``T_cam_imu`` and ``timeshift_cam_imu``). A flag replaces the file's value; without
either, the recording keeps its own (identity and 0 for formats without one).
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..imu import ImuCalibration
from .recording import Recording


def add_imu_arguments(p: argparse.ArgumentParser) -> None:
    """The two IMU calibration flags."""
    p.add_argument("--imu-time-offset-us", type=int, metavar="US",
                   help="add US microseconds to the IMU's stamps (default: the file's offset, else 0)")
    p.add_argument("--imu-extrinsic", type=Path, metavar="FILE",
                   help="T_cam_imu (IMU to camera): a text file of 16 numbers (4x4, row by row) or a Kalibr "
                        "camchain-imucam YAML (default: the file's, else identity)")


def apply_imu_options(rec: Recording, args: argparse.Namespace) -> Recording:
    """Set ``rec.imu_calibration`` from the flags in ``args`` (absent flags change nothing)."""
    cal = rec.imu_calibration
    extrinsic = getattr(args, "imu_extrinsic", None)
    if extrinsic is not None:
        cal = read_extrinsic(extrinsic)
    offset = getattr(args, "imu_time_offset_us", None)
    if offset is not None:
        cal = replace(cal, time_offset_us=offset)
    rec.imu_calibration = cal
    return rec


def read_extrinsic(path: Path) -> ImuCalibration:
    """``T_cam_imu`` (and, from a Kalibr YAML, the time offset) from ``path``."""
    if not path.is_file():
        raise InputError(path, "no such file")
    text = path.read_text(errors="replace")
    if path.suffix.lower() in (".yaml", ".yml"):
        return _kalibr(path, text)
    try:
        values = np.array([float(v) for v in text.replace(",", " ").split()])
    except ValueError:
        raise InputError(path, "expected 16 numbers (T_cam_imu, 4x4 row by row), found text") from None
    if values.size != 16 or not np.isfinite(values).all():
        raise InputError(path, f"expected 16 finite numbers (T_cam_imu, 4x4 row by row), got {values.size}")
    return ImuCalibration(_rigid(path, values.reshape(4, 4)))


def _kalibr(path: Path, text: str) -> ImuCalibration:
    """Kalibr's camchain: ``cam0.T_cam_imu`` and ``timeshift_cam_imu`` (s; t_imu = t_cam + shift)."""
    import yaml

    try:
        cam = yaml.safe_load(text)["cam0"]
        T = np.array(cam["T_cam_imu"], dtype=np.float64)
        shift = float(cam.get("timeshift_cam_imu", 0.0))
    except (KeyError, TypeError, ValueError, yaml.YAMLError) as exc:
        raise InputError(path, f"not a Kalibr camchain with cam0/T_cam_imu ({exc})") from None
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise InputError(path, f"T_cam_imu has shape {T.shape} or is not finite, expected 4x4", "cam0/T_cam_imu")
    return ImuCalibration(_rigid(path, T), -int(round(shift * 1e6)))


def _rigid(path: Path, T: np.ndarray) -> np.ndarray:
    R = T[:3, :3]
    rotation = np.allclose(R @ R.T, np.eye(3), atol=1e-4) and np.linalg.det(R) > 0
    if not rotation or not np.allclose(T[3], [0, 0, 0, 1]):
        raise InputError(path, "T_cam_imu is not a rigid transform (rotation not orthonormal or last row not 0 0 0 1)")
    return T
