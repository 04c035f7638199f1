"""A fast parser of event text lines ``t_seconds x y p`` (ECD / rpg ``events.txt``).

numpy's ``loadtxt`` (~1 M lines/s), pandas (~5 M) and faery's CSV decoder (~3 M) are far from
the 10 M events/s a long recording needs, so the bytes are parsed by one compiled loop
(numba). Timestamps are decimal seconds converted to integer microseconds exactly (rounded
half up at the seventh decimal), without going through a float. Separators are spaces, tabs
or commas; blank lines and ``#`` comments are skipped; anything else malformed stops the
parse with the line number.
"""

from __future__ import annotations

from typing import BinaryIO, Iterator

import numba
import numpy as np

from ..errors import InputError

BLOCK_BYTES = 1 << 24
MIN_LINE_BYTES = 8  # "0 0 0 0\n"
ERRORS = {
    1: "expected 4 numbers (t x y p)",
    2: "not a number",
    3: "polarity is not 0 or 1",
    4: "coordinate too large",
}


@numba.njit(cache=True, nogil=True)
def _parse(buf, t, x, y, p):  # pragma: no cover - compiled; tested through parse_block
    """Parse the lines of ``buf`` (which must end with a newline: it stops every inner loop).

    Returns (events, lines, error code, line of the error). Bytes are widened to int64 before
    comparing: comparisons on uint8 scalars compile to much slower code.
    """
    n = 0
    line = 0
    i = 0
    size = buf.shape[0]
    while i < size:
        c = np.int64(buf[i])
        while c == 32 or c == 9 or c == 13:
            i += 1
            c = np.int64(buf[i])
        if c == 10:
            line += 1
            i += 1
            continue
        if c == 35:  # '#': comment line
            while c != 10:
                i += 1
                c = np.int64(buf[i])
            continue
        sec = 0
        digits = 0
        while True:
            d = np.int64(buf[i]) - 48
            if d < 0 or d > 9:
                break
            sec = sec * 10 + d
            digits += 1
            i += 1
        if digits > 12:
            return n, line, 4, line
        frac = 0
        if buf[i] == 46:  # '.'
            scale = 100000
            i += 1
            while True:
                d = np.int64(buf[i]) - 48
                if d < 0 or d > 9:
                    break
                if scale >= 1:
                    frac += d * scale
                elif scale == 0 and d >= 5:  # seventh decimal: round half up
                    frac += 1
                scale = scale // 10 if scale >= 1 else -1
                digits += 1
                i += 1
        if digits == 0:
            return n, line, 2, line
        vx = 0
        vy = 0
        vp = 0
        for k in range(3):
            c = np.int64(buf[i])
            if not (c == 32 or c == 9 or c == 44):
                return n, line, (1 if c == 10 or c == 13 else 2), line
            while c == 32 or c == 9 or c == 44:
                i += 1
                c = np.int64(buf[i])
            v = 0
            nd = 0
            while True:
                d = np.int64(buf[i]) - 48
                if d < 0 or d > 9:
                    break
                v = v * 10 + d
                nd += 1
                i += 1
            if nd == 0:
                return n, line, (1 if c == 10 or c == 13 else 2), line
            if nd > 5 or v > 65535:
                return n, line, 4, line
            if k == 0:
                vx = v
            elif k == 1:
                vy = v
            else:
                vp = v
        c = np.int64(buf[i])
        while c == 32 or c == 9 or c == 13:
            i += 1
            c = np.int64(buf[i])
        if c != 10:
            return n, line, (1 if 48 <= c <= 57 or c == 44 else 2), line
        if vp > 1:
            return n, line, 3, line
        t[n] = sec * 1000000 + frac
        x[n] = vx
        y[n] = vy
        p[n] = 2 * vp - 1
        n += 1
        line += 1
        i += 1
    return n, line, 0, line


def parse_block(data: bytes, source: str, first_line: int = 1):
    """Parse a block of whole lines -> ``(x u16, y u16, t i64 us, p i8, lines)``."""
    if not data.endswith(b"\n"):
        data = bytes(data) + b"\n"
    buf = np.frombuffer(data, dtype=np.uint8)
    cap = len(buf) // MIN_LINE_BYTES + 1
    t = np.empty(cap, np.int64)
    x = np.empty(cap, np.uint16)
    y = np.empty(cap, np.uint16)
    p = np.empty(cap, np.int8)
    n, lines, err, err_line = _parse(buf, t, x, y, p)
    if err:
        raise InputError(source, ERRORS[err], f"line {first_line + err_line}")
    return x[:n], y[:n], t[:n], p[:n], lines


def iter_text_blocks(fh: BinaryIO, source: str, block_bytes: int = BLOCK_BYTES) -> Iterator[tuple]:
    """Stream a text event file as parsed blocks of whole lines (bounded memory)."""
    rest = b""
    line = 1
    while True:
        data = fh.read(block_bytes)
        if not data:
            break
        data = rest + data
        cut = data.rfind(b"\n") + 1
        if cut == 0:
            rest = data
            continue
        rest = data[cut:]
        x, y, t, p, lines = parse_block(data[:cut], source, line)
        line += lines
        yield x, y, t, p
    if rest.strip():
        x, y, t, p, _ = parse_block(rest, source, line)
        yield x, y, t, p


def looks_like_event_text(head: bytes) -> bool:
    """True if the first data line of ``head`` parses as ``t x y p``."""
    for raw in head.splitlines()[:20]:
        text = raw.strip()
        if not text or text.startswith(b"#"):
            continue
        try:
            parse_block(text + b"\n", "sniff")
        except InputError:
            return False
        return True
    return False
