"""iniVation sources through dv-processing: a connected camera (DAVIS, DVXplorer) and a DV network
stream (``tcp://HOST:PORT``, what DV's "Output to network" module and ``dv.io.NetworkWriter`` serve).

Both dv-processing readers are polled (their ``getNextEventBatch`` does not block) by one thread
that queues event batches as :class:`~event3r_stream.events.Events` (bounded, the oldest dropped
and counted when full, as the zenoh subscriber does) and IMU batches as samples handed out by
:meth:`DvSource.until`. The source ends when the reader stops running (the camera unplugged, the
stream's server gone). dv-processing is optional (the ``camera`` extra) and imported on first use.
"""

from __future__ import annotations

import re
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..camera import Camera
from ..errors import InputError, first_line
from ..events import Events
from ..imu import ImuSamples
from .event_queue import EventQueue

POLL_S = 0.002
G = 9.81007  # m/s^2 per g, dv-processing's constant (its IMU.getAccelerations)


def _dv() -> Any:
    try:
        import dv_processing
    except ImportError:
        raise InputError("dv-processing", "camera and DV stream sources need the dv-processing package: "
                         "pip install 'event3r-stream[camera]'") from None
    return dv_processing


def parse_stream_url(url: str) -> tuple[str, int]:
    """``tcp://HOST:PORT`` -> ``(host, port)``."""
    m = re.fullmatch(r"tcp://([^:/\s]+):(\d{1,5})", url)
    if m is None or not 0 < int(m.group(2)) < 65536:
        raise InputError("--dv-stream", f"{url!r} is not tcp://HOST:PORT")
    return m.group(1), int(m.group(2))


def open_dv_stream(url: str) -> "DvSource":
    """Connect to a DV network stream of events (and IMU, when it carries it)."""
    host, port = parse_stream_url(url)
    try:
        reader = _dv().io.NetworkReader(host, port)
    except (RuntimeError, OSError, ValueError) as exc:
        raise InputError(url, f"cannot connect to the DV stream ({first_line(exc)})") from None
    if not reader.isEventStreamAvailable():
        raise InputError(url, "the DV stream carries no events")
    return DvSource(reader, url)


def open_camera(serial: str | None = None) -> "DvSource":
    """Open the connected iniVation camera with ``serial`` (the first one found when None)."""
    dv = _dv()
    found = list(dv.io.camera.discover())
    names = ", ".join(f"{d.cameraModel} {d.serialNumber}" for d in found)
    if not found:
        raise InputError("--camera", "no iniVation camera is connected (dv-processing finds none on USB)")
    if serial and serial not in [str(d.serialNumber) for d in found]:
        raise InputError("--camera", f"no camera with serial {serial} (connected: {names})")
    try:
        reader = dv.io.camera.open(serial) if serial else dv.io.camera.open()
    except Exception as exc:  # dv-processing raises RuntimeError, IndexError... from C++
        raise InputError("--camera", f"cannot open the camera {serial or names} ({first_line(exc)})") from None
    return DvSource(reader, f"camera {reader.getCameraName()}")


def dv_calibration(path: str | Path, camera_name: str, sensor_size: tuple[int, int]) -> Camera:
    """The camera of a DV calibration file (``calibration.xml`` of DV's calibration module, or its
    JSON), the entry named ``camera_name`` or else the only one."""
    dv = _dv()
    try:
        cals = dv.camera.CalibrationSet.LoadFromFile(str(path))
    except (RuntimeError, OSError, ValueError) as exc:
        raise InputError(path, f"not a DV calibration file ({first_line(exc)})") from None
    found = {str(c.name): c for c in cals.getCameraCalibrations().values()}
    cal = next((c for n, c in found.items() if camera_name.endswith(n) or n.endswith(camera_name)), None)
    if cal is None and len(found) == 1:
        cal = next(iter(found.values()))
    if cal is None:
        raise InputError(path, f"no calibration of {camera_name} (it has {', '.join(found) or 'none'})")
    w, h = (int(v) for v in cal.resolution)
    if (w, h) != tuple(sensor_size):
        raise InputError(path, f"calibration is for {w}x{h}, events come from {sensor_size[0]}x{sensor_size[1]}")
    fx, fy = cal.focalLength
    cx, cy = cal.principalPoint
    dist = list(cal.distortion)
    model = "equidistant" if "equidistant" in str(cal.distortionModel).lower() else "radtan"
    return Camera(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), w, h,
                  np.array((dist + [0.0] * 5)[:5]), model)


class DvSource(EventQueue):
    """Events (and IMU samples) of a dv-processing reader, polled on a thread.

    The interface of :class:`~event3r_stream.io.transport.EventSubscriber` (``key``, ``get``,
    iteration until the end, ``ended``, ``stats``, ``close``) plus :meth:`until` for the IMU.
    """

    def __init__(self, reader: Any, name: str, max_packets: int = 1024):
        self.reader = reader
        self.key = name
        self.camera_name = str(reader.getCameraName())
        w, h = reader.getEventResolution()
        self.sensor_size = (int(w), int(h))
        self.has_imu = bool(reader.isImuStreamAvailable())
        super().__init__(max_packets)
        self.received = self.events = self.malformed = self.imu_samples = 0
        self.last_error: str | None = None
        self._imu: list[ImuSamples] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._poll, name="dv-source", daemon=True)
        self._thread.start()

    def _poll(self) -> None:
        while not self._stop.is_set():
            batch = self.reader.getNextEventBatch()
            imu = self.reader.getNextImuBatch() if self.has_imu else None
            if batch is not None and batch.size():
                self._add_events(batch.numpy())
            if imu:
                self._add_imu(imu)
            if batch is None and not imu:
                if not self.reader.isRunning():
                    break
                time.sleep(POLL_S)
        self.ended.set()
        with self._cv:
            self._cv.notify_all()

    def _malformed(self, exc: InputError) -> None:
        """A batch the reader gave that is not valid: counted and its error kept, never raised."""
        with self._cv:
            self.malformed += 1
            self.last_error = str(exc)

    def _add_events(self, arr: np.ndarray) -> None:
        w, h = self.sensor_size
        try:
            ev = Events.from_arrays(arr["x"], arr["y"], arr["timestamp"], arr["polarity"], w, h, source=self.key)
        except InputError as exc:
            self._malformed(exc)
            return
        with self._cv:
            self.received += 1
            self.events += len(ev)
            self._put(ev)
            self._cv.notify_all()

    def _add_imu(self, batch: list) -> None:
        t = np.array([m.timestamp for m in batch], np.int64)
        acc = np.array([m.getAccelerations() for m in batch], np.float64).reshape(-1, 3)
        gyro = np.array([m.getAngularVelocities() for m in batch], np.float64).reshape(-1, 3)
        try:
            samples = ImuSamples.checked(t, acc, gyro, self.key)
        except InputError as exc:
            self._malformed(exc)
            return
        with self._cv:
            self._imu.append(samples)
            self.imu_samples += len(samples)

    def until(self, t_us: int) -> ImuSamples:
        """The IMU samples received with ``t < t_us`` not handed out before."""
        with self._cv:
            held = ImuSamples.concat(self._imu) if self._imu else ImuSamples.empty()
            out, rest = held[held.t < t_us], held[held.t >= t_us]
            self._imu = [rest] if len(rest) else []
        return out

    def stats(self) -> dict[str, int]:
        with self._cv:
            return dict(received=self.received, events=self.events, malformed=self.malformed, lost=0,
                        overflow=self.overflow, queued=len(self._queue), imu_samples=self.imu_samples)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
