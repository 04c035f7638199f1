"""The IMU stream of an AEDAT4 container (iniVation), decoded without the vendor's SDK.

faery decodes the events only. An AEDAT4 file is ``#!AER-DAT4.0\\r\\n``, an int32 header size,
an ``IOHE`` flatbuffer (file-wide compression, the data table's position, an XML info node
listing the streams), then packets: int32 stream id, int32 size, the payload compressed as the
header says (none, LZ4 or Zstd). The IMU stream's ``typeIdentifier`` is ``IMUS``; each payload is
a size-prefixed flatbuffer whose root table holds a vector of IMU tables: ``timestamp`` (int64
us, the events' time base), ``temperature``, accelerometer x y z (g), gyroscope x y z (deg/s),
magnetometer x y z. Converted the way dv-processing does (``IMU.getAccelerations``,
``getAngularVelocities``): acc times its gravity constant 9.81007, gyro in radians.
"""

from __future__ import annotations

import re
import struct
from pathlib import Path

import numpy as np

from ..errors import InputError, first_line
from ..imu import ImuSamples

MAGIC = b"#!AER-DAT4.0\r\n"
DV_GRAVITY = 9.81007  # m/s^2 per g in dv-processing (so the values equal its decoding)
_COMPRESSION = {0: "none", 1: "lz4", 2: "lz4", 3: "zstd", 4: "zstd"}


def read_imu(path: Path) -> ImuSamples | None:
    """All IMU samples of the first ``IMUS`` stream, or None when the file has no IMU stream."""
    data = path.read_bytes()
    try:
        compression, table_pos, info = _header(data)
    except (struct.error, IndexError, UnicodeDecodeError, ValueError) as exc:
        raise InputError(path, f"damaged AEDAT4 header ({exc})", "byte 14") from None
    stream = _imu_stream(info)
    if stream is None:
        return None
    pos = len(MAGIC) + 4 + struct.unpack_from("<i", data, len(MAGIC))[0]
    end = table_pos if 0 < table_pos <= len(data) else len(data)
    rows: list[np.ndarray] = []
    while pos + 8 <= end:
        sid, size = struct.unpack_from("<ii", data, pos)
        if size < 0 or pos + 8 + size > len(data):
            raise InputError(path, f"packet of {size} bytes runs past the end of the file", f"byte {pos}")
        if sid == stream:
            try:
                rows.append(_imu_rows(_decompress(data[pos + 8 : pos + 8 + size], compression)))
            except (struct.error, IndexError, ValueError, RuntimeError, OSError) as exc:
                raise InputError(path, f"damaged IMU packet ({exc})", f"byte {pos}") from None
        pos += 8 + size
    table = np.concatenate(rows) if rows else np.zeros((0, 8))
    n_before = np.cumsum([0] + [len(r) for r in rows])
    return ImuSamples.checked(
        table[:, 0].astype(np.int64), table[:, 2:5] * DV_GRAVITY, np.deg2rad(table[:, 5:8]), str(path),
        place=lambda i: f"IMU sample {i} (packet {int(np.searchsorted(n_before, i, side='right')) - 1})",
    )


def check_container(path: Path) -> None:
    """InputError unless ``path`` has a readable AEDAT4 header and every packet's stated size fits in
    the file (faery allocates what a packet states before reading it, and aborts the process on
    some damaged headers). Reads the header and 8 bytes per packet."""
    size = path.stat().st_size
    with open(path, "rb") as fh:
        head = fh.read(len(MAGIC) + 4)
        header_size = struct.unpack_from("<i", head, len(MAGIC))[0] if len(head) == len(MAGIC) + 4 else -1
        if not 8 <= header_size <= size - len(head):
            raise InputError(path, f"AEDAT4 header size {header_size} does not fit in the file", f"byte {len(MAGIC)}")
        data = head + fh.read(header_size)
        try:
            _, table_pos, _ = _header(data)
        except (struct.error, IndexError, UnicodeDecodeError, ValueError) as exc:
            raise InputError(path, f"damaged AEDAT4 header ({first_line(exc)})", f"byte {len(MAGIC)}") from None
        pos, end = len(data), table_pos if 0 < table_pos <= size else size
        while pos + 8 <= end:
            fh.seek(pos)
            _, packet = struct.unpack("<ii", fh.read(8))
            if packet < 0 or pos + 8 + packet > size:
                raise InputError(path, f"packet of {packet} bytes runs past the end of the file", f"byte {pos}")
            pos += 8 + packet


def _header(data: bytes) -> tuple[str, int, str]:
    if not data.startswith(MAGIC):
        raise ValueError("not an AEDAT4 file")
    size = struct.unpack_from("<i", data, len(MAGIC))[0]
    buf = data[len(MAGIC) + 4 : len(MAGIC) + 4 + size]
    if len(buf) != size or size < 8:
        raise ValueError(f"header of {size} bytes is truncated")
    root = _root(buf, 0)  # the IOHeader is not size-prefixed, the packets are
    compression = _field(buf, root, 0, "<i", 0)
    table_pos = _field(buf, root, 1, "<q", -1)
    vec = _vector(buf, root, 2, 1)
    info = buf[vec[0] : vec[0] + vec[1]].decode("utf-8") if vec else ""
    if compression not in _COMPRESSION:
        raise ValueError(f"unknown compression {compression}")
    return _COMPRESSION[compression], table_pos, info


def _imu_stream(info: str) -> int | None:
    """The id of the first stream whose typeIdentifier is IMUS, from the XML info node."""
    for m in re.finditer(r'<node name="(\d+)" path="[^"]*/outInfo/\d+/">(.*?)</node>', info, re.S):
        if re.search(r'key="typeIdentifier"[^>]*>IMUS<', m.group(2)):
            return int(m.group(1))
    return None


def _decompress(payload: bytes, compression: str) -> bytes:
    if compression == "none":
        return payload
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(payload)
    try:
        from compression import zstd  # type: ignore[import-not-found]  # Python 3.14+
    except ImportError:
        from backports import zstd  # type: ignore[no-redef]
    return zstd.decompress(payload)


def _imu_rows(buf: bytes) -> np.ndarray:
    """``(K, 8)`` float64 rows ``t temperature ax ay az gx gy gz`` of one IMU packet."""
    root = _root(buf, 4)
    vec = _vector(buf, root, 0, 4)
    if vec is None:
        return np.zeros((0, 8))
    start, n = vec
    out = np.empty((n, 8))
    for k in range(n):
        at = start + 4 * k
        table = at + struct.unpack_from("<I", buf, at)[0]
        out[k, 0] = _field(buf, table, 0, "<q", 0)
        for j in range(1, 8):
            out[k, j] = _field(buf, table, j, "<f", 0.0)
    return out


# Minimal flatbuffer access: a table starts with an soffset to its vtable, whose u16 entries
# (after the vtable's and the table's sizes) are the fields' offsets in the table, 0 = absent.

def _root(buf: bytes, prefix: int) -> int:
    return prefix + struct.unpack_from("<I", buf, prefix)[0]


def _slot(buf: bytes, table: int, index: int) -> int:
    vtable = table - struct.unpack_from("<i", buf, table)[0]
    vsize = struct.unpack_from("<H", buf, vtable)[0]
    entry = 4 + 2 * index
    return struct.unpack_from("<H", buf, vtable + entry)[0] if entry < vsize else 0


def _field(buf: bytes, table: int, index: int, fmt: str, default):  # type: ignore[no-untyped-def]
    off = _slot(buf, table, index)
    return struct.unpack_from(fmt, buf, table + off)[0] if off else default


def _vector(buf: bytes, table: int, index: int, item_size: int) -> tuple[int, int] | None:
    """Start and length of a vector field (None when absent)."""
    off = _slot(buf, table, index)
    if not off:
        return None
    at = table + off
    vec = at + struct.unpack_from("<I", buf, at)[0]
    n = struct.unpack_from("<I", buf, vec)[0]
    if vec + 4 + item_size * n > len(buf):
        raise ValueError(f"vector of {n} elements runs past its buffer")
    return vec + 4, n
