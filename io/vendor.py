"""Camera vendor containers decoded by faery: AEDAT4 (iniVation), DAT (Prophesee), ``.es``.

faery (Rust, numpy-only, LGPL) streams each file packet by packet as structured arrays
``t (u64 us), x, y, on``. AEDAT4 uses the first event stream of the container (its IMU stream
is decoded by :mod:`.aedat4`); ``.es`` files start at t0 = 0. Prophesee ``.raw`` (EVT2/EVT3)
has its own decoder in ``prophesee.py``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterator

import numpy as np

from ..errors import InputError, first_line
from ..imu import ImuSamples
from .aedat4 import check_container, read_imu
from .recording import StreamedRecording, require_nonempty_file

MAGIC = {"aedat": b"#!AER-DAT4.0\r\n", "es": b"Event Stream"}


def _faery():  # imported lazily: an optional dependency (the ``formats`` extra)
    try:
        import faery
    except ImportError:  # pragma: no cover - depends on the environment
        raise InputError("faery", "this format needs the faery package: pip install 'event3r-stream[formats]'") from None
    return faery


class FaeryRecording(StreamedRecording):
    """A file faery decodes; ``file_type`` is faery's name of the format."""

    file_type: str

    def __init__(self, path: str | Path):
        super().__init__(path)
        require_nonempty_file(self.path)
        try:
            self._decoder = _faery().events_stream_from_file(self.path, file_type=self.file_type)
            self._size = tuple(int(v) for v in self._decoder.dimensions())
        except InputError:
            raise
        except BaseException as exc:  # faery raises plain Exception / RuntimeError, or panics
            if not _decoder_failure(exc):
                raise
            raise InputError(self.path, f"cannot decode as {self.format} ({first_line(exc)})") from None

    @property
    def sensor_size(self) -> tuple[int, int]:
        return self._size  # type: ignore[return-value]

    def _blocks(self) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
        try:
            for packet in self._decoder:
                yield packet["x"], packet["y"], packet["t"].astype(np.int64), packet["on"]
        except BaseException as exc:
            if not _decoder_failure(exc):
                raise
            raise InputError(self.path, f"cannot decode as {self.format} ({first_line(exc)})") from None


class Aedat4Recording(FaeryRecording):
    """AEDAT4: events through faery, the IMU stream (when the file has one) by :mod:`.aedat4`."""

    format = "aedat4"
    file_type = "aedat"
    suffixes = (".aedat4", ".aedat")
    _imu: ImuSamples | None = None

    def __init__(self, path: str | Path):
        require_nonempty_file(Path(path))
        check_container(Path(path))  # faery trusts packet sizes and aborts the process on some headers
        super().__init__(path)

    def imu_raw(self) -> ImuSamples | None:
        if self._imu is None:
            self._imu = read_imu(self.path)
        return self._imu

    @classmethod
    def sniff(cls, path: Path) -> bool:
        return _starts_with(path, MAGIC["aedat"])


class EsRecording(FaeryRecording):
    format = "es"
    file_type = "es"
    suffixes = (".es",)

    @classmethod
    def sniff(cls, path: Path) -> bool:
        return _starts_with(path, MAGIC["es"])


class DatRecording(FaeryRecording):
    """Prophesee DAT (CD events, version 2)."""

    format = "prophesee-dat"
    file_type = "dat"
    suffixes = (".dat",)

    @classmethod
    def sniff(cls, path: Path) -> bool:
        if not path.is_file():
            return False
        with open(path, "rb") as fh:
            head = fh.read(512)
        return head.startswith(b"% ") and b"Data file containing" in head


def _decoder_failure(exc: BaseException) -> bool:
    """An error of faery on a damaged file: an Exception, or the PanicException (a BaseException)
    pyo3 raises when faery's Rust code panics (seen on fuzzed AEDAT4: a slice out of range)."""
    return isinstance(exc, Exception) or type(exc).__name__ == "PanicException"


def _starts_with(path: Path, magic: bytes) -> bool:
    if not path.is_file():
        return False
    with open(path, "rb") as fh:
        return fh.read(len(magic)) == magic
