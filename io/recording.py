"""The reader interface every event format implements, and format detection.

A :class:`Recording` streams :class:`~event3r_stream.events.Events` chunks in bounded memory,
seeks to a time range, and exposes the calibration and ground truth its format carries.
Formats register themselves with :func:`register_format`; :func:`open_recording` picks one by
content first and by name second.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, ClassVar, Iterator

import numpy as np

from ..camera import Camera
from ..errors import InputError
from ..events import Events

DEFAULT_CHUNK_EVENTS = 1 << 20


@dataclass
class GroundTruth:
    """Ground truth a recording carries; fields are None where the format has none.

    ``poses``: ``(N, 8)`` TUM rows ``t tx ty tz qx qy qz qw`` (t in seconds, camera-to-world).
    ``depth_t``: ``(M,)`` seconds; ``load_depth(i)`` reads depth map ``i`` ``(H, W)`` float32
    (metres, 0 or NaN where unknown) so that a long sequence is never loaded whole.
    """

    poses: np.ndarray | None = None
    depth_t: np.ndarray | None = None
    load_depth: Callable[[int], np.ndarray] | None = None

    @property
    def kinds(self) -> list[str]:
        """Names of what exists: ``poses``, ``depth``."""
        out = []
        if self.poses is not None and len(self.poses):
            out.append("poses")
        if self.depth_t is not None and len(self.depth_t) and self.load_depth is not None:
            out.append("depth")
        return out


class Recording(abc.ABC):
    """An event recording opened for streaming reads."""

    format: ClassVar[str]
    suffixes: ClassVar[tuple[str, ...]] = ()

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.camera: Camera | None = None
        self.groundtruth = GroundTruth()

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

    def __enter__(self) -> "Recording":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


_FORMATS: list[type[Recording]] = []


def register_format(cls: type[Recording]) -> type[Recording]:
    """Class decorator: make a format known to :func:`open_recording`."""
    _FORMATS.append(cls)
    return cls


def formats() -> dict[str, type[Recording]]:
    """Known formats by name."""
    _load_builtin_formats()
    return {cls.format: cls for cls in _FORMATS}


def open_recording(path: str | Path, format: str | None = None) -> Recording:
    """Open ``path`` with the named format, or the one its content (then its name) shows."""
    path = Path(path)
    if not path.exists():
        raise InputError(path, "no such file or folder")
    known = formats()
    if format is not None:
        if format not in known:
            raise InputError(path, f"unknown format {format!r} (known: {', '.join(sorted(known))})")
        return known[format](path)
    for cls in known.values():
        if cls.sniff(path):
            return cls(path)
    for cls in known.values():
        if any(path.name.lower().endswith(s) for s in cls.suffixes):
            return cls(path)
    raise InputError(path, f"unknown event format (known: {', '.join(sorted(known))})")


def _load_builtin_formats() -> None:
    """Import the modules that register the built-in formats."""
    from . import project_h5  # noqa: F401
