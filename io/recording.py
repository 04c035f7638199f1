"""The reader interface every event format implements, and format detection.

A :class:`Recording` streams :class:`~event3r_stream.events.Events` chunks in bounded memory,
seeks to a time range, and exposes the calibration and ground truth its format carries.
The table of formats and :func:`~event3r_stream.io.formats.open_recording` live in
:mod:`~event3r_stream.io.formats`, which imports the readers (none of them imports it back).
"""

from __future__ import annotations

import abc
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, ClassVar, Iterator

import numpy as np

from ..camera import Camera
from ..errors import InputError
from ..events import Events
from ..imu import ImuCalibration, ImuSamples

DEFAULT_CHUNK_EVENTS = 1 << 20


@dataclass
class GroundTruth:
    """Ground truth a recording carries; fields are None where the format has none.

    ``poses``: ``(N, 8)`` TUM rows ``t tx ty tz qx qy qz qw`` (t in seconds, camera-to-world).
    ``depth_t``: ``(M,)`` seconds; ``load_depth(i)`` reads depth map ``i`` ``(H, W)`` float32
    (metres, 0 or NaN where unknown) so that a long sequence is never loaded whole.
    ``imu_bias``: ``(N, 6)`` true IMU biases ``[acc m/s^2, gyro rad/s]`` per IMU sample (simulator).
    """

    poses: np.ndarray | None = None
    depth_t: np.ndarray | None = None
    load_depth: Callable[[int], np.ndarray] | None = None
    imu_bias: np.ndarray | None = None

    @property
    def kinds(self) -> list[str]:
        """Names of what exists: ``poses``, ``depth``, ``imu_bias``."""
        out = []
        if self.poses is not None and len(self.poses):
            out.append("poses")
        if self.depth_t is not None and len(self.depth_t) and self.load_depth is not None:
            out.append("depth")
        if self.imu_bias is not None and len(self.imu_bias):
            out.append("imu_bias")
        return out


class Recording(abc.ABC):
    """An event recording opened for streaming reads.

    ``camera`` is None when the format carries no calibration. ``rectify_map`` is an optional
    ``(H, W, 2)`` float32 table of the rectified ``(u, v)`` of every sensor pixel (DSEC ships
    one) that replaces the camera's own undistortion in :class:`~event3r_stream.voxel.Voxelizer`.
    ``check_order`` is cleared by ``open_recording`` when the caller asked for sorting.
    ``imu_calibration`` is the camera-IMU extrinsic and time offset (identity and 0 unless the
    format or the user gives them); formats with an IMU stream override :meth:`imu_raw`.
    """

    format: ClassVar[str]
    suffixes: ClassVar[tuple[str, ...]] = ()
    options: ClassVar[tuple[str, ...]] = ()  # keyword options the constructor takes (ROS bags: topics)

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.camera: Camera | None = None
        self.groundtruth = GroundTruth()
        self.rectify_map: np.ndarray | None = None
        self.camera_guessed = False  # True when ``camera`` is a placeholder written by ``convert``
        self.check_order = True
        self.imu_calibration = ImuCalibration()

    def imu(self) -> ImuSamples | None:
        """The IMU samples in the events' time base (the calibration's time offset added), or None."""
        raw = self.imu_raw()
        return None if raw is None else raw.shifted(self.imu_calibration.time_offset_us)

    def imu_raw(self) -> ImuSamples | None:
        """The IMU samples with the stamps the file stores (None: the format or file has no IMU)."""
        return None

    @classmethod
    @abc.abstractmethod
    def sniff(cls, path: Path) -> bool:
        """True if ``path`` holds this format (look at content; cheap)."""

    @property
    @abc.abstractmethod
    def sensor_size(self) -> tuple[int, int]:
        """``(width, height)``."""

    @abc.abstractmethod
    def time_range(self) -> tuple[int, int]:
        """Microsecond timestamps of the first and last event."""

    @abc.abstractmethod
    def chunks(
        self, t_start: int | None = None, t_end: int | None = None, max_events: int = DEFAULT_CHUNK_EVENTS
    ) -> Iterator[Events]:
        """Events with ``t_start <= t < t_end`` in time order, at most ``max_events`` per chunk."""

    def event_count(self) -> int:
        """Number of events (formats without an index count by streaming)."""
        return sum(len(c) for c in self.chunks())

    def close(self) -> None:
        """Release file handles."""

    def _events(self, x: np.ndarray, y: np.ndarray, t: np.ndarray, p: np.ndarray, offset: int) -> Events:
        """Validate one block of decoded columns (``t`` in microseconds); errors name the event."""
        w, h = self.sensor_size
        return Events.from_arrays(x, y, t, p, w, h, source=str(self.path), offset=offset,
                                  check_order=self.check_order)

    def _no_events(self) -> InputError:
        return InputError(self.path, "the recording holds no events")

    def __enter__(self) -> "Recording":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def require_nonempty_file(path: Path) -> None:
    """InputError unless ``path`` is a file with content."""
    if not path.is_file():
        raise InputError(path, "not a file")
    if path.stat().st_size == 0:
        raise InputError(path, "the file is empty")


class IndexedRecording(Recording):
    """A format whose events are arrays addressable by index (HDF5 datasets, memory maps).

    Subclasses set ``_n`` and implement :meth:`_read` and :meth:`_t_at`; seeking bisects the
    timestamps (or uses a millisecond index where the format has one, via :meth:`index_at`).
    """

    _n: int = 0

    @abc.abstractmethod
    def _read(self, a: int, b: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Columns ``x, y, t (us), p`` of events ``a..b-1``."""

    @abc.abstractmethod
    def _t_at(self, i: int) -> int:
        """Timestamp (us) of event ``i``."""

    def event_count(self) -> int:
        return self._n

    def time_range(self) -> tuple[int, int]:
        if self._n == 0:
            raise self._no_events()
        return self._t_at(0), self._t_at(self._n - 1)

    def index_at(self, t_us: int | None, default: int) -> int:
        """Index of the first event with ``t >= t_us`` (``default`` when ``t_us`` is None)."""
        if t_us is None:
            return default
        return self._bisect(int(t_us), 0, self._n)

    def _bisect(self, t_us: int, lo: int, hi: int) -> int:
        while lo < hi:
            mid = (lo + hi) // 2
            if self._t_at(mid) < t_us:
                lo = mid + 1
            else:
                hi = mid
        return lo

    def chunks(
        self, t_start: int | None = None, t_end: int | None = None, max_events: int = DEFAULT_CHUNK_EVENTS
    ) -> Iterator[Events]:
        i0, i1 = self.index_at(t_start, 0), self.index_at(t_end, self._n)
        order = OrderCheck(self)
        for a in range(i0, i1, max_events):
            b = min(a + max_events, i1)
            yield order(self._events(*self._read(a, b), offset=a), a)


class StreamedRecording(Recording):
    """A format decoded front to back (vendor containers, text): seeking skips what is before.

    Subclasses implement :meth:`_blocks`, yielding validated-ready column blocks in file order;
    this class checks order across blocks, cuts the time range, and merges small packets into
    chunks of up to ``max_events``. The time range and count come from one full pass, cached.
    """

    _summary: tuple[int, int, int] | None = None

    @abc.abstractmethod
    def _blocks(self) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
        """Decoded columns ``x, y, t (us), p`` in file order, in blocks of bounded size."""

    def chunks(
        self, t_start: int | None = None, t_end: int | None = None, max_events: int = DEFAULT_CHUNK_EVENTS
    ) -> Iterator[Events]:
        order = OrderCheck(self)
        pending: list[Events] = []
        held = 0
        offset = 0
        for cols in self._blocks():
            ev = order(self._events(*cols, offset=offset), offset)
            offset += len(ev)
            if not len(ev) or (t_start is not None and ev.t[-1] < t_start):
                continue
            done = t_end is not None and ev.t[-1] >= t_end
            ev = ev.slice_time(t_start, t_end)
            pending.append(ev)
            held += len(ev)
            while held >= max_events:
                out = Events.concatenate(pending)
                yield out[:max_events]
                rest = out[max_events:]
                pending, held = ([rest], len(rest)) if len(rest) else ([], 0)
            if done:
                break
        if held:
            yield Events.concatenate(pending)

    def _scan(self) -> tuple[int, int, int]:
        if self._summary is None:
            n, first, last = 0, None, None
            for ev in self.chunks():
                first = int(ev.t[0]) if first is None else first
                last = int(ev.t[-1])
                n += len(ev)
            self._summary = (n, first if first is not None else -1, last if last is not None else -1)
        return self._summary

    def event_count(self) -> int:
        return self._scan()[0]

    def time_range(self) -> tuple[int, int]:
        n, first, last = self._scan()
        if n == 0:
            raise self._no_events()
        return first, last


class OrderCheck:
    """Callable that checks each chunk starts no earlier than the previous one ended."""

    def __init__(self, recording: Recording):
        self.recording = recording
        self.last: int | None = None

    def __call__(self, events: Events, offset: int) -> Events:
        if len(events):
            if self.recording.check_order and self.last is not None and int(events.t[0]) < self.last:
                raise InputError(
                    self.recording.path,
                    f"timestamps are not sorted (t={int(events.t[0])} us after t={self.last} us); "
                    "pass sort=True (CLI: --sort) to sort them",
                    f"event {offset}",
                )
            self.last = int(events.t[-1])
        return events


class MemoryRecording(Recording):
    """Events held in memory (a sorted copy of another recording, tests, small simulations)."""

    format = "memory"

    def __init__(self, events: Events, path: str | Path = "<memory>", camera: Camera | None = None,
                 groundtruth: GroundTruth | None = None, rectify_map: np.ndarray | None = None,
                 imu: ImuSamples | None = None, imu_calibration: ImuCalibration | None = None):
        """``imu``: samples with their raw stamps (``imu_calibration``'s offset is added on read)."""
        super().__init__(path)
        self.events = events
        self.camera = camera
        self.groundtruth = groundtruth or GroundTruth()
        self.rectify_map = rectify_map
        self._imu = imu
        self.imu_calibration = imu_calibration or ImuCalibration()

    def imu_raw(self) -> ImuSamples | None:
        return self._imu

    @classmethod
    def sniff(cls, path: Path) -> bool:
        return False

    @property
    def sensor_size(self) -> tuple[int, int]:
        return self.events.sensor_size

    def event_count(self) -> int:
        return len(self.events)

    def time_range(self) -> tuple[int, int]:
        if not len(self.events):
            raise self._no_events()
        return int(self.events.t[0]), int(self.events.t[-1])

    def chunks(
        self, t_start: int | None = None, t_end: int | None = None, max_events: int = DEFAULT_CHUNK_EVENTS
    ) -> Iterator[Events]:
        ev = self.events.slice_time(t_start, t_end)
        for a in range(0, len(ev), max_events):
            yield ev[a : a + max_events]


def sorted_copy(recording: Recording) -> MemoryRecording:
    """Read a whole recording without order checks and sort it (warns when it was unsorted)."""
    recording.check_order = False
    parts = list(recording.chunks())
    w, h = recording.sensor_size
    events = Events.concatenate(parts) if parts else Events.empty(w, h)
    if len(events) > 1 and bool(np.any(events.t[1:] < events.t[:-1])):
        warnings.warn(f"{recording.path}: timestamps were not sorted; sorted them in memory", stacklevel=2)
        events = events.sorted()
    out = MemoryRecording(events, recording.path, recording.camera, recording.groundtruth, recording.rectify_map,
                          recording.imu_raw(), recording.imu_calibration)
    recording.close()
    return out
