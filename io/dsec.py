"""DSEC event files (``events.h5``, Blosc-compressed, through hdf5plugin) with ``rectify_map.h5``.

``events/{x,y,t,p}`` (t in microseconds relative to the ``t_offset`` dataset), ``ms_to_idx``
(``t[ms_to_idx[ms]] >= 1000 ms`` on the stored, relative t). A sibling ``rectify_map.h5``
``rectify_map (480, 640, 2)`` (indexed ``[y, x]``) gives the rectified ``(u, v)`` of each pixel:
it is exposed as :attr:`Recording.rectify_map` for the voxelizer. When DSEC's
``cam_to_cam.yaml`` is found (beside the file or in ``calibration/`` up to two folders up) the
camera is the rectified ``camRect0`` (left) / ``camRect3`` (right) with a rectify map, else the
distorted ``cam0`` / ``cam3``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..camera import Camera
from ..errors import InputError, first_line
from .h5_events import H5ColumnsRecording, h5_guard, is_h5_with, open_h5, read_h5

SENSOR = (640, 480)


class DsecRecording(H5ColumnsRecording):
    """One DSEC event camera (left or right)."""

    format = "dsec"
    suffixes = ("events.h5",)

    def __init__(self, path: str | Path):
        super().__init__(path)
        self._file = open_h5(self.path)
        with h5_guard(self):
            f = self._file
            t_offset = int(read_h5(self.path, "/t_offset", lambda: f["t_offset"][()])) if "t_offset" in f else 0
            self._open_columns("events", "ms_to_idx", t_add=t_offset)
            self.rectify_map = load_rectify_map(self.path.with_name("rectify_map.h5"))
            self.camera = load_calibration(self.path, rectified=self.rectify_map is not None)

    @classmethod
    def sniff(cls, path: Path) -> bool:
        return is_h5_with(path, "events/x", "events/y", "events/t", "events/p", "t_offset")

    @property
    def sensor_size(self) -> tuple[int, int]:
        return SENSOR


def load_rectify_map(path: Path) -> np.ndarray | None:
    """``(480, 640, 2)`` float32 rectified coordinates, or None when the file is absent."""
    if not path.is_file():
        return None
    with open_h5(path) as f:
        if "rectify_map" not in f:
            raise InputError(path, "missing dataset", "/rectify_map")
        lut = read_h5(path, "/rectify_map", lambda: f["rectify_map"][()]).astype(np.float32)
    if lut.shape != (SENSOR[1], SENSOR[0], 2):
        raise InputError(path, f"shape {lut.shape}, expected {(SENSOR[1], SENSOR[0], 2)}", "/rectify_map")
    return lut


def load_calibration(events_path: Path, rectified: bool) -> Camera | None:
    """The camera from DSEC's ``cam_to_cam.yaml`` if one is found near ``events_path``."""
    folder = events_path.parent
    candidates = [d / name for d in (folder, folder.parent, folder.parent.parent)
                  for name in ("cam_to_cam.yaml", "calibration/cam_to_cam.yaml")]
    found = next((c for c in candidates if c.is_file()), None)
    if found is None:
        return None
    try:
        import yaml
    except ImportError:  # pragma: no cover - PyYAML comes with evo (the eval extra)
        return None
    try:
        intrinsics = yaml.safe_load(found.read_text())["intrinsics"]
        index = 3 if "right" in events_path.parts[-3:-1] else 0
        cam = intrinsics[f"camRect{index}" if rectified else f"cam{index}"]
        fx, fy, cx, cy = (float(v) for v in cam["camera_matrix"])
        w, h = (int(v) for v in cam.get("resolution", SENSOR))
        dist = [] if rectified else [float(v) for v in cam.get("distortion_coeffs", [])]
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        model = "equidistant" if cam.get("distortion_model") == "equidistant" else "radtan"
        return Camera(K, w, h, np.array(dist + [0.0] * (5 - len(dist))), model)
    except (KeyError, TypeError, ValueError, AttributeError, yaml.YAMLError) as exc:
        raise InputError(found, f"not a DSEC camera calibration ({first_line(exc)})") from None
