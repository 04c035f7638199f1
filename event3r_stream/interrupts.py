"""Ctrl-C and SIGTERM for long commands: a KeyboardInterrupt, and a flag that loops check.

Python runs a signal handler between two bytecodes of the main thread, wherever that is; inside a
weakref callback or a ``__del__`` the KeyboardInterrupt it raises is printed and dropped
("Exception ignored in ...") and the command would run on to the end as if nothing came. So the
handler also sets a flag, and long loops call :func:`check` at safe points. A command that must
not be interrupted at an arbitrary point (one holding a lock a callback thread also takes) asks
for the flag alone and polls :func:`wait`.
"""

from __future__ import annotations

import signal
import threading
from contextlib import contextmanager
from typing import Iterator

_requested = threading.Event()
_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def _set_and_raise(*_: object) -> None:
    _requested.set()
    raise KeyboardInterrupt


def _set(*_: object) -> None:
    _requested.set()


def check() -> None:
    """Raise KeyboardInterrupt if Ctrl-C or SIGTERM came (also when the first one was dropped)."""
    if _requested.is_set():
        raise KeyboardInterrupt


def wait(timeout: float) -> bool:
    """Sleep up to ``timeout`` seconds; True (at once) when Ctrl-C or SIGTERM came."""
    return _requested.wait(timeout)


@contextmanager
def handled(raise_interrupt: bool = True) -> Iterator[None]:
    """While the block runs, SIGINT and SIGTERM set the flag and (by default) raise
    KeyboardInterrupt; the previous handlers come back after it. Main thread only: elsewhere
    (commands run in-process by a test thread) the block runs with the handlers as they are."""
    _requested.clear()
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    handler = _set_and_raise if raise_interrupt else _set
    previous = [signal.signal(s, handler) for s in _SIGNALS]
    try:
        yield
    finally:
        for s, h in zip(_SIGNALS, previous):
            signal.signal(s, h)
