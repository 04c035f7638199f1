"""numpy event files: ``.npy`` structured arrays and ``.npz`` archives with fields t, x, y, p.

``t`` is microseconds when it is an integer field and seconds when it is a float field; ``p`` is
0/1, -1/+1 or bool (a field named ``on``, faery's name, is accepted too). ``.npy`` files and
uncompressed ``.npz`` members are memory-mapped, so a large file streams; compressed ``.npz``
members are loaded whole. The sensor size is read from ``width``/``height`` (or
``sensor_size``) in an ``.npz``; otherwise it is the largest coordinate plus one (one pass).
"""

from __future__ import annotations

import math
import struct
import tokenize
import zipfile
from pathlib import Path
from typing import BinaryIO

import numpy as np

from ..errors import InputError, first_line
from .files import ZIP_ERRORS
from .recording import IndexedRecording, require_nonempty_file

_SCAN = 1 << 22
NUMPY_ERRORS = ZIP_ERRORS + (SyntaxError, tokenize.TokenError, TypeError, OverflowError)
"""numpy's header parser on a damaged file raises these besides ValueError (it tokenizes the header)."""


class NumpyRecording(IndexedRecording):
    """Events from ``.npy`` (structured) or ``.npz`` (one array per field)."""

    format = "numpy"
    suffixes = (".npy", ".npz")

    def __init__(self, path: str | Path):
        super().__init__(path)
        require_nonempty_file(self.path)
        try:
            cols, size = _open_npz(self.path) if zipfile.is_zipfile(self.path) else _open_npy(self.path)
        except InputError:
            raise
        except NUMPY_ERRORS as exc:
            raise InputError(self.path, f"cannot read as numpy ({first_line(exc)})") from None
        self._cols = cols
        lengths = {len(c) for c in cols.values()}
        if len(lengths) != 1 or any(c.ndim != 1 for c in cols.values()):
            raise InputError(self.path, "fields t, x, y, p must be 1-D and of equal length")
        self._n = lengths.pop()
        self._seconds = cols["t"].dtype.kind == "f"
        self._size = size if size is not None else self._infer_size()

    @classmethod
    def sniff(cls, path: Path) -> bool:
        if not path.is_file():
            return False
        with open(path, "rb") as fh:
            head = fh.read(6)
        return head == b"\x93NUMPY" or (head[:4] == b"PK\x03\x04" and path.suffix.lower() == ".npz")

    @property
    def sensor_size(self) -> tuple[int, int]:
        return self._size

    def _read(self, a: int, b: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        c = self._cols
        t = c["t"][a:b]
        if self._seconds and np.all(np.isfinite(t)):
            t = np.rint(t * 1e6).astype(np.int64)
        return c["x"][a:b], c["y"][a:b], t, c["p"][a:b]

    def _t_at(self, i: int) -> int:
        t = self._cols["t"][i]
        if not self._seconds:
            return int(t)
        if not np.isfinite(t):
            raise InputError(self.path, "t is not finite (NaN or inf)", f"event {i}")
        return int(round(float(t) * 1e6))

    def _infer_size(self) -> tuple[int, int]:
        if self._n == 0:
            raise InputError(self.path, "the file holds no events (and so no sensor size)")
        w = h = 0
        for a in range(0, self._n, _SCAN):
            x, y = self._cols["x"][a : a + _SCAN], self._cols["y"][a : a + _SCAN]
            for name, col in (("x", x), ("y", y)):
                if col.dtype.kind == "f" and not np.all(np.isfinite(col)):
                    raise InputError(self.path, f"{name} is not finite (NaN or inf)",
                                     f"event {a + int(np.argmax(~np.isfinite(col)))}")
            w, h = max(w, int(x.max()) + 1), max(h, int(y.max()) + 1)
        if not (0 < w <= 65536 and 0 < h <= 65536) or max(w, h) == 65536:
            raise InputError(self.path, f"coordinates up to x={w - 1}, y={h - 1} imply no valid sensor size "
                             "(at most 65535x65535); give width and height in an .npz")
        return w, h


def _fields(found: dict[str, np.ndarray], path: Path) -> dict[str, np.ndarray]:
    if "p" not in found and "on" in found:
        found["p"] = found["on"]
    missing = [k for k in "txyp" if k not in found]
    if missing:
        raise InputError(path, f"missing field(s) {', '.join(missing)} (expected t, x, y, p)")
    for k in "txyp":
        if found[k].dtype.kind not in "biuf":
            raise InputError(path, f"field {k} has type {found[k].dtype}, expected numbers")
    return {k: found[k] for k in "txyp"}


def _open_npy(path: Path) -> tuple[dict[str, np.ndarray], None]:
    arr = np.load(path, mmap_mode="r", allow_pickle=False)
    if arr.dtype.names is None:
        raise InputError(path, f"a plain {arr.dtype} array of shape {arr.shape}; expected a structured "
                         "array with fields t, x, y, p")
    return _fields({name: arr[name] for name in arr.dtype.names}, path), None


def _open_npz(path: Path) -> tuple[dict[str, np.ndarray], tuple[int, int] | None]:
    with zipfile.ZipFile(path) as zf:
        names = {Path(n).stem: n for n in zf.namelist() if n.endswith(".npy")}
        arrays = {k: _member(path, zf, n) for k, n in names.items()}
    size = None
    if "width" in arrays and "height" in arrays:
        size = int(arrays["width"]), int(arrays["height"])
    elif "sensor_size" in arrays:
        size = tuple(int(v) for v in np.asarray(arrays["sensor_size"]).ravel()[:2])  # type: ignore[assignment]
    return _fields(arrays, path), size


def _member(path: Path, zf: zipfile.ZipFile, name: str) -> np.ndarray:
    """An ``.npz`` member, memory-mapped when it is stored uncompressed."""
    info = zf.getinfo(name)
    if info.compress_type != zipfile.ZIP_STORED or info.file_size < 4096:
        with zf.open(name) as fh:
            shape, _, dtype = _array_header(fh)
            claimed = math.prod(shape) * dtype.itemsize
            if claimed > info.file_size:  # read_array would allocate the claim before reading
                raise InputError(path, f"member {name} claims {claimed} bytes of data, it holds {info.file_size}")
        with zf.open(name) as fh:
            return np.lib.format.read_array(fh, allow_pickle=False)
    with open(path, "rb") as fh:
        fh.seek(info.header_offset)
        local = fh.read(30)
        name_len, extra_len = struct.unpack("<HH", local[26:30])
        fh.seek(info.header_offset + 30 + name_len + extra_len)
        shape, fortran, dtype = _array_header(fh)
        offset = fh.tell()
    if dtype.hasobject:
        raise InputError(path, f"member {name} holds Python objects", name)
    return np.memmap(path, dtype=dtype, mode="r", offset=offset, shape=shape, order="F" if fortran else "C")


def _array_header(fh: BinaryIO) -> tuple[tuple[int, ...], bool, np.dtype]:
    """Shape, Fortran order and dtype from an ``.npy`` header at the stream's position."""
    version = np.lib.format.read_magic(fh)
    reader = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
    return reader(fh)
