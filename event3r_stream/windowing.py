"""Fixed-duration event windows, produced lazily from a stream of chunks.

Window ``k`` covers ``[origin + k*stride, origin + k*stride + dt)`` (microseconds, half-open);
``origin`` is the first event's time unless given. ``stride < dt`` overlaps windows,
``stride > dt`` leaves gaps. A window is emitted once an event at or after its end has arrived
(or the stream ended past it), so a window that straddles chunks holds exactly the events of
its interval. Windows with fewer than ``min_events`` events are skipped and counted; so are
trailing windows the stream ends inside (unless ``partial=True``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable, Iterator

from .events import Events

DEFAULT_DT_US = 50_000


@dataclass(frozen=True, eq=False)
class EventWindow:
    """The events of one window and its bounds; ``index`` counts from the origin (skips included)."""

    events: Events
    t0_us: int
    dt_us: int
    index: int

    @property
    def t_ref_us(self) -> float:
        """The centre-bin reference time: ``t* = (T-1)/2`` falls at ``t0 + dt/2`` for any T."""
        return self.t0_us + self.dt_us / 2

    @property
    def t_ref_s(self) -> float:
        """:attr:`t_ref_us` in seconds (the time stamped on every output of the window)."""
        return self.t_ref_us * 1e-6

    @property
    def t_end_us(self) -> int:
        return self.t0_us + self.dt_us


@dataclass
class WindowStats:
    """What the windower produced and skipped."""

    windows: int = 0
    empty: int = 0
    sparse: int = 0
    partial: int = 0
    events_seen: int = 0

    @property
    def skipped(self) -> int:
        return self.empty + self.sparse + self.partial


@dataclass
class Windower:
    """Cuts chunks into windows of ``dt_us`` every ``stride_us`` (default: ``dt_us``)."""

    dt_us: int = DEFAULT_DT_US
    stride_us: int | None = None
    min_events: int = 1
    origin_us: int | None = None
    partial: bool = False
    stats: WindowStats = field(default_factory=WindowStats)

    def __post_init__(self) -> None:
        self.stride_us = self.dt_us if self.stride_us is None else self.stride_us
        if self.dt_us <= 0 or self.stride_us <= 0:
            raise ValueError(f"window length and stride must be positive, got {self.dt_us}, {self.stride_us}")
        if self.min_events < 0:
            raise ValueError(f"min_events must be >= 0, got {self.min_events}")

    def start(self, k: int) -> int:
        """Start time (us) of window ``k`` (once the origin is known)."""
        return int(self.origin_us) + k * int(self.stride_us)  # type: ignore[arg-type]

    def windows(self, chunks: Iterable[Events], t_end_us: int | None = None) -> Iterator[EventWindow]:
        """Windows over time-ordered ``chunks``. ``t_end_us`` (exclusive) is where the stream ends
        (default: just after its last event); windows reaching past it count as partial."""
        buf: Events | None = None
        k = 0
        last_t = -1
        for chunk in chunks:
            if not len(chunk):
                continue
            self.stats.events_seen += len(chunk)
            last_t = int(chunk.t[-1])
            if self.origin_us is None:
                self.origin_us = int(chunk.t[0])
            buf = chunk if buf is None else Events.concatenate([buf, chunk])
            buf = buf.slice_time(self.start(k), None)
            while self.start(k) + self.dt_us <= last_t:  # complete: a later event has arrived
                k = self._skip_empty(buf, k)
                if self.start(k) + self.dt_us > last_t:
                    break
                yield from self._emit(buf, k)
                k += 1
                buf = buf.slice_time(self.start(k), None)
        if buf is None:
            return
        end = last_t + 1 if t_end_us is None else int(t_end_us)
        while self.start(k) <= last_t:
            if self.start(k) + self.dt_us > end and not self.partial:
                self.stats.partial += 1
            else:
                yield from self._emit(buf, k)
            k += 1
            buf = buf.slice_time(self.start(k), None)

    def _skip_empty(self, buf: Events, k: int) -> int:
        """Jump over a run of empty windows in one step (a long pause costs no loop)."""
        if not len(buf) or int(buf.t[0]) < self.start(k) + self.dt_us:
            return k
        after = int(buf.t[0]) - self.start(k) - self.dt_us  # >= 0
        jump = after // int(self.stride_us) + 1  # type: ignore[arg-type]
        self.stats.empty += jump
        return k + jump

    def _emit(self, buf: Events, k: int) -> Iterator[EventWindow]:
        w0 = self.start(k)
        ev = buf.slice_time(w0, w0 + self.dt_us)
        if len(ev) == 0:
            self.stats.empty += 1
        elif len(ev) < self.min_events:
            self.stats.sparse += 1
        else:
            self.stats.windows += 1
            yield EventWindow(ev, w0, self.dt_us, k)
