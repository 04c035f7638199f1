"""The core event type: four parallel arrays (x, y, t, p) and the sensor size.

Every reader converts its format to :class:`Events`; every consumer (windowing, voxelization,
the simulator, the transport) takes it. ``t`` is in microseconds, sorted; ``p`` is +1/-1.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

from .errors import InputError

X_DTYPE = np.uint16
T_DTYPE = np.int64
P_DTYPE = np.int8


@dataclass(frozen=True, eq=False)
class Events:
    """A time-sorted chunk of events from one sensor of ``width`` x ``height`` pixels."""

    x: np.ndarray
    y: np.ndarray
    t: np.ndarray
    p: np.ndarray
    width: int
    height: int

    @classmethod
    def from_arrays(
        cls,
        x: np.ndarray | Sequence[float],
        y: np.ndarray | Sequence[float],
        t: np.ndarray | Sequence[float],
        p: np.ndarray | Sequence[float],
        width: int,
        height: int,
        *,
        source: str = "events",
        sort: bool = False,
        offset: int = 0,
        check_order: bool = True,
    ) -> "Events":
        """Convert and validate raw arrays (any numeric dtype; polarity 0/1, bool or -1/+1).

        ``source`` names the input in error messages and ``offset`` is the index of the first
        event within it. Unsorted timestamps are an error unless ``sort`` is set (then they are
        sorted stably and a warning is issued); ``check_order=False`` leaves them as they are
        (for a caller that sorts the whole recording afterwards).
        """
        arrays = [np.asarray(a) for a in (x, y, t, p)]
        n = len(arrays[0])
        for name, a in zip("xytp", arrays):
            if a.ndim != 1 or len(a) != n:
                raise InputError(source, f"field {name} has shape {a.shape}, expected ({n},)")
        if width <= 0 or height <= 0 or width > 65535 or height > 65535:
            raise InputError(source, f"sensor size {width}x{height} is not valid")
        for name, a in zip("xytp", arrays):
            if a.dtype.kind == "f":
                bad = ~np.isfinite(a)
                if bad.any():
                    raise InputError(source, f"{name} is not finite (NaN or inf)", _at(bad, offset))
        ax, ay, at, ap = arrays
        for name, a, limit in (("x", ax, width), ("y", ay, height)):
            if n and ((a.dtype.kind != "u" and a.min() < 0) or a.max() >= limit):
                i = int(np.argmax((a < 0) | (a >= limit)))
                raise InputError(
                    source, f"{name}={a[i]} outside the {width}x{height} sensor", f"event {i + offset}"
                )
        p_out = _polarity(ap, source, offset)
        t_out = at.astype(T_DTYPE, copy=False)
        x_out = ax.astype(X_DTYPE, copy=False)
        y_out = ay.astype(X_DTYPE, copy=False)
        if n > 1 and (check_order or sort):
            back = t_out[1:] < t_out[:-1]
            if back.any():
                if not sort:
                    i = int(np.argmax(back)) + 1
                    raise InputError(
                        source,
                        f"timestamps are not sorted (t={t_out[i]} us after t={t_out[i - 1]} us); "
                        "pass sort=True (CLI: --sort) to sort them",
                        f"event {i + offset}",
                    )
                warnings.warn(f"{source}: timestamps were not sorted; sorted them", stacklevel=2)
                return cls(x_out, y_out, t_out, p_out, int(width), int(height)).sorted()
        return cls(x_out, y_out, t_out, p_out, int(width), int(height))

    @classmethod
    def empty(cls, width: int, height: int) -> "Events":
        """No events from a ``width`` x ``height`` sensor."""
        z = np.zeros(0, X_DTYPE)
        return cls(z, z.copy(), np.zeros(0, T_DTYPE), np.zeros(0, P_DTYPE), width, height)

    @classmethod
    def concatenate(cls, parts: Iterable["Events"]) -> "Events":
        """Join time-ordered chunks of the same sensor into one."""
        parts = list(parts)
        if not parts:
            raise ValueError("concatenate needs at least one chunk")
        w, h = parts[0].width, parts[0].height
        if any((e.width, e.height) != (w, h) for e in parts):
            raise ValueError("cannot concatenate events of different sensor sizes")
        return cls(*(np.concatenate([getattr(e, f) for e in parts]) for f in "xytp"), w, h)

    def __len__(self) -> int:
        return len(self.t)

    @property
    def sensor_size(self) -> tuple[int, int]:
        """``(width, height)`` of the sensor."""
        return self.width, self.height

    def slice_time(self, t_start: int | None, t_end: int | None) -> "Events":
        """Events with ``t_start <= t < t_end`` (microseconds; None is unbounded); views, no copy."""
        i0 = 0 if t_start is None else int(np.searchsorted(self.t, t_start, side="left"))
        i1 = len(self) if t_end is None else int(np.searchsorted(self.t, t_end, side="left"))
        return self[i0:i1]

    def sorted(self) -> "Events":
        """The same events in stable time order."""
        order = np.argsort(self.t, kind="stable")
        return self[order]

    @property
    def duration_us(self) -> int:
        """Last minus first timestamp (0 for fewer than two events)."""
        return int(self.t[-1] - self.t[0]) if len(self) > 1 else 0

    def __getitem__(self, index: slice | np.ndarray) -> "Events":
        return Events(self.x[index], self.y[index], self.t[index], self.p[index], self.width, self.height)


def _at(bad: np.ndarray, offset: int) -> str:
    return f"event {int(np.argmax(bad)) + offset}"


def _polarity(p: np.ndarray, source: str, offset: int) -> np.ndarray:
    """Map bool, {0,1} or {-1,+1} polarity to int8 -1/+1; anything else is an error."""
    if p.dtype == np.bool_:
        return np.where(p, 1, -1).astype(P_DTYPE)
    if len(p) == 0:
        return p.astype(P_DTYPE)
    lo, hi = p.min(), p.max()
    if p.dtype == P_DTYPE and lo >= -1 and hi <= 1 and np.count_nonzero(p) == len(p):
        return p  # already -1/+1 (the common case: a reader's own int8 output)
    if lo >= 0 and hi <= 1 and p.dtype.kind in "iu":
        return p.astype(P_DTYPE) * P_DTYPE(2) - P_DTYPE(1)
    bad = (p != 0) & (p != 1) & (p != -1)
    if bad.any():
        i = int(np.argmax(bad))
        raise InputError(source, f"polarity {p[i]} is not 0/1 or -1/+1", f"event {i + offset}")
    return np.where(p > 0, 1, -1).astype(P_DTYPE)
