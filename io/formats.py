"""The table of event formats and format detection: the one place a new reader is added.

This module imports every reader and owns the table; no reader imports it back
(:mod:`~event3r_stream.io.recording` holds the interface only), so io/ has no import cycle.
Content sniffing tries the formats in table order, then file-name suffixes in the same order.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import InputError
from .dsec import DsecRecording
from .ecd import EcdRecording
from .mvsec import MvsecRecording
from .numpy_files import NumpyRecording
from .project_h5 import ProjectH5Recording
from .prophesee import PropheseeRawRecording
from .recording import Recording, sorted_copy
from .rosbag import RosbagRecording
from .tumvie import TumVieRecording
from .vendor import Aedat4Recording, DatRecording, EsRecording

FORMATS: tuple[type[Recording], ...] = (
    ProjectH5Recording, MvsecRecording, DsecRecording, TumVieRecording, EcdRecording,
    PropheseeRawRecording, Aedat4Recording, EsRecording, DatRecording, RosbagRecording, NumpyRecording,
)


def formats() -> dict[str, type[Recording]]:
    """Known formats by name, in detection order."""
    return {cls.format: cls for cls in FORMATS}


def open_recording(path: str | Path, format: str | None = None, *, sort: bool = False,
                   **options: str | None) -> Recording:
    """Open ``path`` with the named format, or the one its content (then its name) shows.

    ``sort=True`` accepts unsorted timestamps: the recording is read whole, sorted in memory
    (with a warning if it was unsorted) and returned as a :class:`MemoryRecording`.
    ``options`` go to formats that take them (``Recording.options``; ROS bags: ``events_topic``,
    ``imu_topic``, ``camera_info_topic``, ``pose_topic``); None values are dropped, and an option
    the format does not take is an InputError.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(path, "no such file or folder")
    cls = _pick_format(path, format)
    given = {k: v for k, v in options.items() if v is not None}
    for name in given:
        if name not in cls.options:
            raise InputError(path, f"the {cls.format} format takes no {name} option ({name.replace('_', '-')} "
                                   "applies to " + ", ".join(c.format for c in FORMATS if name in c.options) + ")")
    recording = cls(path, **given)
    return sorted_copy(recording) if sort else recording


def _pick_format(path: Path, format: str | None) -> type[Recording]:
    known = formats()
    if format is not None:
        if format not in known:
            raise InputError(path, f"unknown format {format!r} (known: {', '.join(sorted(known))})")
        return known[format]
    for cls in FORMATS:
        if cls.sniff(path):
            return cls
    for cls in FORMATS:
        if any(path.name.lower().endswith(s) for s in cls.suffixes):
            return cls
    raise InputError(path, f"unknown event format (known: {', '.join(sorted(known))})")
