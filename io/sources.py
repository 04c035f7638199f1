"""Event sources for the pipeline: a recording replayed as fast as possible or at real-time speed.

(The zenoh event subscriber is :class:`event3r_stream.io.transport.EventSubscriber`.)
"""

from __future__ import annotations

import time
from typing import Iterator

from ..events import Events
from .recording import Recording

REALTIME_CHUNK_EVENTS = 20_000


def replay(
    rec: Recording,
    t_start: int | None = None,
    t_end: int | None = None,
    speed: float | None = None,
    max_events: int = 1 << 20,
) -> Iterator[Events]:
    """Chunks of ``rec`` in ``[t_start, t_end)`` (microseconds).

    With ``speed`` (1.0 = real time) each chunk is held back until the wall clock has caught up
    with its last event, so that the pipeline sees the stream as a live camera would deliver it;
    without, chunks come as fast as they are read (offline mode).
    """
    if not speed:
        yield from rec.chunks(t_start, t_end, max_events)
        return
    wall0 = t0 = None
    for chunk in rec.chunks(t_start, t_end, min(max_events, REALTIME_CHUNK_EVENTS)):
        if not len(chunk):
            continue
        if t0 is None:
            wall0, t0 = time.perf_counter(), int(chunk.t[0])
        due = wall0 + (int(chunk.t[-1]) - t0) * 1e-6 / speed
        delay = due - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        yield chunk
