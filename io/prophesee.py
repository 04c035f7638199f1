"""Prophesee RAW files, EVT 2.0 and EVT 3.0, decoded in numpy blocks (bounded memory).

The decode follows Prophesee's format specification: EVT3 timestamps are ``TIME_HIGH << 12 |
TIME_LOW`` (a decreasing ``TIME_HIGH`` is a 24-bit wrap), EVT2 timestamps ``TIME_HIGH << 6 |
t_low``. Events before the first ``TIME_HIGH`` have no time base and are dropped. A
``TIME_LOW`` that steps back slightly (sensor readout order) is taken as written; unlike
expelliarmus, which counts every such step as a 4096 us wrap and so stretches time
(expelliarmus issue 19), and faery, which holds the largest ``TIME_LOW`` seen.

The sensor size comes from the header (``% geometry WxH`` or ``% format EVT3;width=..;height=..``)
or, for older headers, from the sensor generation named in ``% plugin_name``.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path
from typing import BinaryIO, Iterator

import numpy as np

from ..errors import InputError
from .recording import StreamedRecording, require_nonempty_file

BLOCK_BYTES = 1 << 23
FALLBACK_SIZE = (1280, 720)
_BITS12 = np.arange(12, dtype=np.uint16)
_GENERATIONS = (  # plugin or sensor name fragment -> sensor size
    (("gen31", "gen3", "sensor_generation 3"), (640, 480)),
    (("imx8", "genx320"), (320, 320)),
    (("gen41", "gen4", "imx636", "evk4", "sensor_generation 4"), (1280, 720)),
)


def read_header(fh: BinaryIO, path: Path) -> tuple[dict[str, str], int]:
    """The ``% key value`` header lines and the byte offset where the data starts."""
    header: dict[str, str] = {}
    offset = 0
    while True:
        fh.seek(offset)
        first = fh.read(1)
        if first != b"%":
            break
        line = fh.readline()
        offset += 1 + len(line)
        text = line.decode("ascii", errors="replace").strip()
        if text == "end":
            break
        key, _, value = text.partition(" ")
        header[key] = value.strip()
    fh.seek(offset)
    return header, offset


def evt_version(header: dict[str, str]) -> str | None:
    """``"evt2"``, ``"evt3"``, another label, or None when the header names none."""
    fmt = header.get("format", "").split(";")[0].strip().upper()
    if fmt:
        return {"EVT2": "evt2", "EVT3": "evt3"}.get(fmt, fmt.lower())
    version = header.get("evt")
    if version:
        return {"2.0": "evt2", "3.0": "evt3"}.get(version, f"evt {version}")
    return None


def sensor_size(header: dict[str, str], path: Path) -> tuple[int, int]:
    """The sensor size the header states or implies."""
    geometry = re.match(r"(\d+)\s*x\s*(\d+)", header.get("geometry", ""))
    if geometry:
        return _checked_size(geometry.group(1), geometry.group(2), "% geometry", path)
    fields = dict(kv.split("=", 1) for kv in header.get("format", "").split(";")[1:] if "=" in kv)
    if "width" in fields and "height" in fields:
        return _checked_size(fields["width"], fields["height"], "% format", path)
    names = " ".join(f"{k} {v}" for k, v in header.items()).lower()
    for fragments, size in _GENERATIONS:
        if any(f in names for f in fragments):
            return size
    warnings.warn(f"{path}: header states no sensor size; assuming {FALLBACK_SIZE[0]}x{FALLBACK_SIZE[1]}",
                  stacklevel=3)
    return FALLBACK_SIZE


def _checked_size(width: str, height: str, line: str, path: Path) -> tuple[int, int]:
    """The header's stated size as numbers between 1 and 65535."""
    w, h = width.strip(), height.strip()
    if not (w.isdigit() and h.isdigit() and len(w) <= 5 and len(h) <= 5 and 0 < int(w) <= 65535 and 0 < int(h) <= 65535):
        raise InputError(path, f"header states the sensor size {w[:20]!r} x {h[:20]!r}, expected numbers from 1 "
                         "to 65535", f"header line {line}")
    return int(w), int(h)


class PropheseeRawRecording(StreamedRecording):
    """A Prophesee ``.raw`` file in EVT 2.0 or EVT 3.0."""

    format = "prophesee-raw"
    suffixes = (".raw",)

    def __init__(self, path: str | Path):
        super().__init__(path)
        require_nonempty_file(self.path)
        with open(self.path, "rb") as fh:
            self.header, self._data_offset = read_header(fh, self.path)
        self.version = evt_version(self.header)
        if self.version not in ("evt2", "evt3"):
            raise InputError(self.path, f"unsupported or missing event format in the header ({self.version!r}); "
                             "EVT 2.0 and EVT 3.0 are supported")
        self._size = sensor_size(self.header, self.path)
        if self.path.stat().st_size <= self._data_offset:
            raise InputError(self.path, "the file holds a header but no events")

    @classmethod
    def sniff(cls, path: Path) -> bool:
        if not path.is_file():
            return False
        with open(path, "rb") as fh:
            head = fh.read(4096)
        return head.startswith(b"% ") and (b"% evt " in head or b"% format EVT" in head)

    @property
    def sensor_size(self) -> tuple[int, int]:
        return self._size

    def _blocks(self) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
        decoder = Evt3Decoder() if self.version == "evt3" else Evt2Decoder()
        word = decoder.word_bytes
        with open(self.path, "rb") as fh:
            fh.seek(self._data_offset)
            rest = b""
            while True:
                data = fh.read(BLOCK_BYTES)
                if not data:
                    break
                data = rest + data
                cut = len(data) - len(data) % word
                rest = data[cut:]
                yield decoder.decode(np.frombuffer(data[:cut], dtype=decoder.dtype))


def _latest(where: np.ndarray, values: np.ndarray, initial: int, at: np.ndarray) -> np.ndarray:
    """For each position in ``at``, the last of ``values`` (set at sorted positions ``where``)
    at or before it, or ``initial`` when there is none."""
    table = np.empty(len(values) + 1, dtype=np.int64)
    table[0] = initial
    table[1:] = values
    return table[np.searchsorted(where, at, side="right")]


class Evt3Decoder:
    """EVT 3.0: 16-bit words; state (time base, row, vector base) carries across blocks.

    Work is done on the positions of each word kind (``searchsorted`` finds the latest time,
    row and vector base before every event word), not on every word of the block.
    """

    word_bytes = 2
    dtype = np.dtype("<u2")

    def __init__(self) -> None:
        self.time_high = -1  # with wraps, in units of 4096 us; -1 until the first TIME_HIGH
        self.time_high_raw = 0
        self.time_low = 0
        self.y = 0
        self.next_x = 0  # where the next vector word starts
        self.pol = 0

    def decode(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        kind = w >> 12
        data = w & 0xFFF
        at = {k: np.flatnonzero(kind == k) for k in (0x0, 0x3, 0x6, 0x8)}
        ev_pos = np.flatnonzero((kind == 0x2) | (kind == 0x4) | (kind == 0x5))
        # time base: TIME_HIGH with 24-bit wraps, then TIME_LOW
        th_raw = data[at[0x8]].astype(np.int64)
        wraps = np.cumsum(np.diff(th_raw, prepend=self.time_high_raw) < 0)
        base = self.time_high - self.time_high_raw if self.time_high >= 0 else 0
        th_full = th_raw + base + 4096 * wraps
        th = _latest(at[0x8], th_full, self.time_high, ev_pos)
        tl_vals = data[at[0x6]].astype(np.int64)
        y_vals = (data[at[0x0]] & 0x7FF).astype(np.int64)
        # vector words: each starts where the previous one of its row segment ended
        k = kind[ev_pos]
        dv = data[ev_pos].astype(np.int64)
        is_vec = k != 0x2
        vec_pos = ev_pos[is_vec]
        step = np.where(k[is_vec] == 0x4, 12, 8)
        steps_before = np.concatenate([[0], np.cumsum(step)])  # vector pixels consumed before each
        b3 = data[at[0x3]].astype(np.int64)
        anchor_vals = (b3 & 0x7FF) - steps_before[np.searchsorted(vec_pos, at[0x3])]
        anchor = _latest(at[0x3], anchor_vals, self.next_x, vec_pos)
        mask = np.where(is_vec, np.where(k == 0x5, dv & 0xFF, dv), 1)
        bx = dv & 0x7FF
        bx[is_vec] = anchor + steps_before[:-1]
        bp = dv >> 11
        bp[is_vec] = _latest(at[0x3], b3 >> 11, self.pol, vec_pos)
        t = (th << 12) | _latest(at[0x6], tl_vals, self.time_low, ev_pos)
        y = _latest(at[0x0], y_vals, self.y, ev_pos)
        # carry the state to the next block
        if len(th_raw):
            self.time_high, self.time_high_raw = int(th_full[-1]), int(th_raw[-1])
        if len(tl_vals):
            self.time_low = int(tl_vals[-1])
        if len(y_vals):
            self.y = int(y_vals[-1])
        if len(b3):
            self.next_x, self.pol = int(anchor_vals[-1]), int(b3[-1] >> 11)
        self.next_x += int(steps_before[-1])
        keep = th >= 0  # no time base before the first TIME_HIGH
        rows, bits = np.nonzero((mask[keep, None].astype(np.uint16) >> _BITS12) & 1)
        return bx[keep][rows] + bits, y[keep][rows], t[keep][rows], bp[keep][rows]


class Evt2Decoder:
    """EVT 2.0: 32-bit words ``CD_OFF/CD_ON [27:22] t low, [21:11] x, [10:0] y``, ``TIME_HIGH``."""

    word_bytes = 4
    dtype = np.dtype("<u4")

    def __init__(self) -> None:
        self.time_high = -1
        self.time_high_raw = 0

    def decode(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        kind = w >> 28
        is_th = kind == 0x8
        th_raw = (w[is_th] & 0x0FFFFFFF).astype(np.int64)
        wraps = np.cumsum(np.diff(th_raw, prepend=self.time_high_raw) < 0)
        base = self.time_high - self.time_high_raw if self.time_high >= 0 else 0
        th_full = th_raw + base + (1 << 28) * wraps
        if len(th_raw):
            self.time_high_raw = int(th_raw[-1])
        ev = np.flatnonzero((kind == 0x0) | (kind == 0x1))
        th = _latest(np.flatnonzero(is_th), th_full, self.time_high, ev)
        if len(th_raw):
            self.time_high = int(th_full[-1])
        keep = th >= 0  # no time base before the first TIME_HIGH
        e = w[ev[keep]]
        t = (th[keep] << 6) | ((e >> 22) & 0x3F).astype(np.int64)
        return (e >> 11) & 0x7FF, e & 0x7FF, t, (e >> 28).astype(np.int8)
