"""Shared machinery of the HDF5 event formats (project, DSEC, TUM-VIE, MVSEC).

Opening turns every HDF5 failure (not HDF5, truncated, missing dataset, unreadable chunk) into
an :class:`~event3r_stream.errors.InputError` naming the file and the dataset. Columnar files
(``events/{x,y,t,p}``) seek through a millisecond index when they have one (``ms_to_idx``) and
by bisection of ``t`` otherwise.

libhdf5 can loop forever on some damaged files (reading an attribute: HDFGroup/hdf5#1707,
h5py#2088), inside native code that no signal interrupts. So before the first open of a file
(content sniffing included) a forked child reads its whole structure, every group, dataset
header and attribute, under a time limit (:func:`probe`); a file it cannot finish is an
InputError, never a hang of the command.
"""

from __future__ import annotations

import os
import signal
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import h5py
import numpy as np

from ..errors import InputError, first_line
from .recording import IndexedRecording

try:  # Blosc / Zstd filters of DSEC; optional (the ``formats`` extra)
    import hdf5plugin  # noqa: F401

    HAVE_HDF5PLUGIN = True
except ImportError:  # pragma: no cover - depends on the environment
    HAVE_HDF5PLUGIN = False


H5_ERRORS = (OSError, KeyError, RuntimeError, ValueError, TypeError)
"""What h5py raises on a damaged file (it maps libhdf5's error classes onto these)."""
PROBE_SECONDS = 10.0
_probed: dict[tuple[str, int, int], bool] = {}


def probe(path: Path, limit_s: float | None = None) -> None:
    """Walk the file's structure in a forked child; InputError if libhdf5 does not finish in
    ``limit_s`` (default :data:`PROBE_SECONDS`; a damaged file). Other failures are left to the
    reader, which reports them. Done once per file version (path, size, modification time);
    skipped where fork is missing."""
    st = path.stat()
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    if key in _probed or not hasattr(os, "fork"):
        return
    pid = os.fork()
    if pid == 0:  # pragma: no cover - the child; coverage does not follow it
        try:
            with h5py.File(path, "r") as f:
                _walk(f)
        finally:
            os._exit(0)
    limit_s = PROBE_SECONDS if limit_s is None else limit_s
    deadline = time.monotonic() + limit_s
    while os.waitpid(pid, os.WNOHANG) == (0, 0):
        if time.monotonic() > deadline:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            raise InputError(path, f"libhdf5 did not finish reading the file's structure in {limit_s:g} s: "
                             "the file is damaged (libhdf5 loops forever on some, HDFGroup/hdf5#1707)")
        time.sleep(0.002)
    _probed[key] = True


def _walk(group: h5py.Group) -> None:
    """Every object header and attribute under ``group`` (what libhdf5 parses on first use)."""
    for value in group.attrs.values():
        del value
    for name in group:
        obj = group.get(name)
        if isinstance(obj, h5py.Group):
            _walk(obj)
        elif isinstance(obj, h5py.Dataset):
            _ = obj.shape, obj.dtype, obj.chunks, obj.compression
            for value in obj.attrs.values():
                del value


def open_h5(path: Path) -> h5py.File:
    """Open ``path`` read-only; a file that is not (or no longer) valid HDF5 is an InputError."""
    if path.is_file() and path.stat().st_size == 0:
        raise InputError(path, "the file is empty")
    try:
        if h5py.is_hdf5(path):
            probe(path)
        return h5py.File(path, "r")
    except H5_ERRORS as exc:
        raise InputError(path, f"cannot open as HDF5 ({first_line(exc)}); truncated or not an HDF5 file") from None


def is_h5_with(path: Path, *datasets: str) -> bool:
    """True if ``path`` is an HDF5 file holding all ``datasets`` (cheap content sniffing)."""
    if not path.is_file():
        return False
    try:
        if not h5py.is_hdf5(path):
            return False
        probe(path)
        with h5py.File(path, "r") as f:
            return all(d in f for d in datasets)
    except H5_ERRORS:
        return False


@contextmanager
def h5_guard(recording: IndexedRecording) -> Iterator[None]:
    """Around a reader's opening: any failure closes its files; h5py's errors become an InputError."""
    try:
        yield
    except H5_ERRORS as exc:
        recording.close()
        raise InputError(recording.path, f"cannot read ({first_line(exc)}); a damaged HDF5 file") from None
    except BaseException:
        recording.close()
        raise


def require(f: h5py.File, path: Path, *datasets: str) -> None:
    """Raise an InputError naming the first missing dataset."""
    for name in datasets:
        if name not in f:
            raise InputError(path, "missing dataset", f"/{name}")


def read_h5(path: Path, what: str, read):  # type: ignore[no-untyped-def]
    """Run ``read()`` and turn a damaged-file error into an InputError naming ``what``."""
    try:
        return read()
    except H5_ERRORS as exc:
        hint = "" if HAVE_HDF5PLUGIN or "filter" not in first_line(exc) else "; install hdf5plugin"
        raise InputError(path, f"cannot read ({first_line(exc)}){hint}", what) from None


class H5ColumnsRecording(IndexedRecording):
    """Events stored as four HDF5 datasets ``<group>/{x,y,t,p}`` (t integer microseconds).

    ``t_add`` is added to the stored ``t`` (DSEC's ``t_offset``); ``ms_to_idx[i]`` is the first
    event with stored ``t >= ms_base + 1000 i``.
    """

    def _open_columns(self, group: str, ms_index: str | None, t_add: int = 0, ms_base: int = 0) -> None:
        f = self._file
        require(f, self.path, *(f"{group}/{k}" for k in "xytp"))
        self._cols = [f[f"{group}/{k}"] for k in "xytp"]
        lengths = {len(d) for d in self._cols}
        if len(lengths) != 1:
            raise InputError(self.path, f"{group}/x, y, t, p have different lengths", f"/{group}")
        self._n = lengths.pop()
        self._t_add = int(t_add)
        self._ms_base = int(ms_base)
        self._ms = None
        if ms_index is not None and ms_index in f:
            ms = read_h5(self.path, f"/{ms_index}", lambda: f[ms_index][()]).astype(np.int64)
            if ms.ndim != 1 or (len(ms) and (ms.min() < 0 or ms.max() > self._n or np.any(np.diff(ms) < 0))):
                raise InputError(self.path, "index is not a non-decreasing list of event indices", f"/{ms_index}")
            self._ms = ms

    def _read(self, a: int, b: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        x, y, t, p = read_h5(self.path, f"events {a}..{b}", lambda: [d[a:b] for d in self._cols])
        if t.dtype.kind == "f":
            return x, y, t, p  # validation reports NaN; a float t is otherwise microseconds
        t = t.astype(np.int64, copy=False)
        if self._t_add:
            t = t + self._t_add
        return x, y, t, p

    def _t_at(self, i: int) -> int:
        return int(read_h5(self.path, f"/events/t[{i}]", lambda: self._cols[2][i])) + self._t_add

    def index_at(self, t_us: int | None, default: int) -> int:
        if t_us is None:
            return default
        if self._ms is None or not len(self._ms):
            return self._bisect(int(t_us), 0, self._n)
        ms = (int(t_us) - self._t_add - self._ms_base) // 1000
        if ms < 0:
            return 0
        lo = int(self._ms[min(ms, len(self._ms) - 1)])
        hi = int(self._ms[ms + 1]) if ms + 1 < len(self._ms) else self._n
        if lo >= hi:
            return lo
        t = read_h5(self.path, f"events {lo}..{hi}", lambda: self._cols[2][lo:hi]).astype(np.int64)
        return lo + int(np.searchsorted(t + self._t_add, t_us, side="left"))

    def close(self) -> None:
        f = getattr(self, "_file", None)
        if f is not None and f.id.valid:
            f.close()
