"""ECD / rpg event folders: ``events.txt`` (or ``events.zip``), ``calib.txt``, ``groundtruth.txt``.

``events.txt``: one event a line, ``t_seconds x y p(0/1)``. ``calib.txt``: ``fx fy cx cy k1 k2
p1 p2 k3`` (radtan). ``groundtruth.txt``: TUM rows. ``imu.txt``: ``t_seconds ax ay az gx gy gz``
(m/s^2, rad/s; no camera-IMU extrinsic or offset in the format: identity and 0 unless given).
The sensor is the DAVIS240C (240x180)
unless ``images/`` holds a PNG of another size. The path may be the folder, its
``events.txt`` / ``events.zip``, or any text file of such lines.
"""

from __future__ import annotations

import struct
import zipfile
from pathlib import Path
from typing import Iterator

import numpy as np

from ..camera import Camera
from ..errors import InputError, first_line
from ..imu import ImuSamples
from .imu_text import read_imu_text
from .recording import GroundTruth, StreamedRecording, require_nonempty_file
from .files import ZIP_ERRORS
from .text_events import iter_text_blocks, looks_like_event_text
from .tum import read_tum

SENSOR = (240, 180)
EVENT_FILES = ("events.txt", "events.zip")


class EcdRecording(StreamedRecording):
    """A folder of the Event Camera Dataset layout (or a bare ``events.txt``)."""

    format = "ecd"
    suffixes = (".txt", ".zip")

    def __init__(self, path: str | Path):
        super().__init__(path)
        self.events_file = find_events_file(self.path)
        require_nonempty_file(self.events_file)
        folder = self.events_file.parent
        self._size = image_size(folder / "images") or SENSOR
        calib = folder / "calib.txt"
        if calib.is_file():
            self.camera = read_calib(calib, *self._size)
        gt = folder / "groundtruth.txt"
        if gt.is_file():
            self.groundtruth = GroundTruth(poses=read_tum(gt))
        self._imu_file = folder / "imu.txt"
        self._imu: ImuSamples | None = None

    def imu_raw(self) -> ImuSamples | None:
        if self._imu is None and self._imu_file.is_file():
            self._imu = read_imu_text(self._imu_file, t_scale_us=1e6, gyro_first=False)
        return self._imu

    @classmethod
    def sniff(cls, path: Path) -> bool:
        try:
            events = find_events_file(path)
        except InputError:
            return False
        if events.suffix == ".zip":
            return zipfile.is_zipfile(events)
        with open(events, "rb") as fh:
            return looks_like_event_text(fh.read(4096))

    @property
    def sensor_size(self) -> tuple[int, int]:
        return self._size

    def _blocks(self) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
        if self.events_file.suffix == ".zip":
            try:
                with zipfile.ZipFile(self.events_file) as zf:
                    names = [n for n in zf.namelist() if n.endswith(".txt")]
                    if not names:
                        raise InputError(self.events_file, "the archive holds no .txt file")
                    member = next((n for n in names if Path(n).name == "events.txt"), names[0])
                    with zf.open(member) as fh:
                        yield from iter_text_blocks(fh, f"{self.events_file}:{member}")
            except ZIP_ERRORS as exc:
                raise InputError(self.events_file, f"damaged zip archive ({first_line(exc)})") from None
        else:
            with open(self.events_file, "rb") as fh:
                yield from iter_text_blocks(fh, str(self.events_file))


def find_events_file(path: Path) -> Path:
    """The event text (or zip) of a folder, or ``path`` itself when it is a file."""
    if path.is_dir():
        for name in EVENT_FILES:
            if (path / name).is_file():
                return path / name
        raise InputError(path, "folder holds neither events.txt nor events.zip")
    if path.suffix.lower() in (".txt", ".zip"):
        return path
    raise InputError(path, "not an event text file")


def read_calib(path: Path, width: int, height: int) -> Camera:
    """``fx fy cx cy k1 k2 p1 p2 k3`` (radtan) on the first line."""
    text = path.read_text(errors="replace").split()
    try:
        v = [float(s) for s in text]
    except ValueError:
        raise InputError(path, "not a number", "line 1") from None
    if len(v) not in (4, 8, 9):
        raise InputError(path, f"expected fx fy cx cy [k1 k2 p1 p2 [k3]], got {len(v)} numbers", "line 1")
    fx, fy, cx, cy = v[:4]
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    return Camera(K, width, height, np.array(v[4:] + [0.0] * (9 - len(v))), "radtan")


def image_size(folder: Path) -> tuple[int, int] | None:
    """Width and height of the first PNG in ``folder`` (from its header), if any."""
    if not folder.is_dir():
        return None
    first = next(iter(sorted(folder.glob("*.png"))), None)
    if first is None:
        return None
    with open(first, "rb") as fh:
        head = fh.read(24)
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n":
        return None
    w, h = struct.unpack(">II", head[16:24])
    return int(w), int(h)
