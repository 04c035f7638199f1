"""A bounded queue of event batches that another thread fills: what a live source hands the run.

The filler appends under the queue's condition (:meth:`EventQueue._put`: the oldest batch is
dropped when full, counted in ``overflow``) and sets :attr:`ended` when its stream ends; the run
reads with :meth:`get` or iterates until the stream has ended and the queue is empty. Shared by
the zenoh event subscriber and the iniVation sources, so that both end the same way.
"""

from __future__ import annotations

import collections
import threading
from typing import Iterator

from ..events import Events


class EventQueue:
    """Base of the live event sources (see the module docstring)."""

    def __init__(self, max_batches: int):
        self.ended = threading.Event()
        self.overflow = 0
        self._max = max_batches
        self._queue: collections.deque[Events] = collections.deque()
        self._cv = threading.Condition()

    def _put(self, events: Events) -> None:
        """Append a batch; the caller holds ``self._cv`` (and notifies)."""
        if len(self._queue) >= self._max:
            self._queue.popleft()
            self.overflow += 1
        self._queue.append(events)

    def get(self, timeout: float | None = None) -> Events | None:
        """The next batch's events, or None if none arrives within ``timeout`` seconds (at once
        when the stream has ended and nothing is left)."""
        with self._cv:
            if not self._cv.wait_for(lambda: self._queue or self.ended.is_set(), timeout) or not self._queue:
                return None
            return self._queue.popleft()

    def __iter__(self) -> Iterator[Events]:
        """Batches until the stream has ended and the queue is empty."""
        while True:
            events = self.get(0.1)
            if events is not None:
                yield events
            elif self.ended.is_set():
                with self._cv:
                    if not self._queue:
                        return
