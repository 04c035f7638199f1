"""Ctrl-C and SIGTERM for long commands: a KeyboardInterrupt, a flag that loops check, and a hard
exit on the second signal.

The first SIGINT or SIGTERM sets a flag, records which signal it was (the command then exits with
:func:`exit_code`: 130 for SIGINT, 143 for SIGTERM, as shells expect) and, by default, raises
KeyboardInterrupt so that the command winds down: it writes its outputs and sends its final
status. A second signal while it winds down exits at once (one line on stderr, ``os._exit``),
except inside a :func:`deferred` block (the final write of the outputs, the final status): there
the exit waits for the end of the block, so that the files are the ones of one flush.

Python runs a signal handler between two bytecodes of the main thread, wherever that is; inside a
weakref callback or a ``__del__`` the KeyboardInterrupt it raises would be printed and dropped
("Exception ignored in ...") and the command would run on to the end as if nothing came. So the
flag is set as well and long loops call :func:`check` at safe points, and while :func:`handled`
is active such dropped KeyboardInterrupts are not printed. A command that must not be interrupted
at an arbitrary point (one holding a lock a callback thread also takes) asks for the flag alone
and polls :func:`wait`.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Iterator

_requested = threading.Event()
_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@dataclass
class _State:
    name: str = "event3r-stream"  # how the hard exit's line names the command
    raise_interrupt: bool = True
    depth: int = 0  # nested handled() blocks
    signum: int | None = None  # the first signal that came
    last: int | None = None  # the latest one
    count: int = 0
    deferring: int = 0  # nested deferred() blocks
    pending: bool = False  # a signal came inside a deferred() block
    quiet: bool = False  # the hard exit prints nothing (the command has said its last line)


_state = _State()


def _on_signal(signum: int, _frame: Any = None) -> None:
    s = _state
    s.count += 1
    s.last = signum
    if s.count == 1:
        s.signum = signum
        _requested.set()
    if s.deferring:
        s.pending = True
        return
    if s.count > 1:
        _exit_now(signum)
    if s.raise_interrupt:
        raise KeyboardInterrupt


def _exit_now(signum: int) -> None:
    """Exit at once with 128 + ``signum``: no cleanup, no traceback, one line on stderr."""
    if not _state.quiet:
        again = " again" if _state.count > 1 else ""
        _flush()
        os.write(2, f"{_state.name}: interrupted{again}, exiting at once\n".encode())
    exit_now(128 + signum)


def _flush() -> None:
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except Exception:  # noqa: BLE001 - a write in progress (reentrant call): lose the buffer
            pass


def exit_now(code: int) -> None:
    """End the process with ``code`` now: stdout and stderr flushed, no interpreter shutdown."""
    _flush()
    os._exit(code)


def _exit_on_signal(signum: int, _frame: Any = None) -> None:
    _state.count += 1
    _exit_now(signum)


def check() -> None:
    """Raise KeyboardInterrupt if Ctrl-C or SIGTERM came (also when the first one was dropped)."""
    if _requested.is_set():
        raise KeyboardInterrupt


def requested() -> bool:
    """True once Ctrl-C or SIGTERM came."""
    return _requested.is_set()


def wait(timeout: float) -> bool:
    """Sleep up to ``timeout`` seconds; True (at once) when Ctrl-C or SIGTERM came."""
    return _requested.wait(timeout)


def exit_code() -> int:
    """The exit status of an interrupted command: 128 + the first signal (130 SIGINT, 143 SIGTERM;
    130 when no signal was recorded: a KeyboardInterrupt from elsewhere)."""
    return 128 + int(_state.signum or signal.SIGINT)


def signal_name() -> str | None:
    """``"SIGINT"`` or ``"SIGTERM"``: the first signal that came (None: none)."""
    return None if _state.signum is None else signal.Signals(_state.signum).name


@contextmanager
def handled(raise_interrupt: bool = True, name: str | None = None, then_exit: bool = False) -> Iterator[None]:
    """While the block runs, SIGINT and SIGTERM set the flag and (by default) raise
    KeyboardInterrupt, a second one exits at once; the previous handlers come back after it, or
    with ``then_exit`` (the program ends after the block: the interpreter's shutdown, threads
    joining, extension modules tearing down) handlers that exit at once (128 + the signal, one
    line on stderr unless :func:`said_last_line`), with no moment between the two where a signal
    would give a traceback. ``name`` names the command in the hard exit's line. Blocks nest (the inner one may
    ask for the flag alone); the outermost starts with the flag clear. Main thread only: elsewhere
    (commands run in-process by a test thread) the block runs with the handlers as they are."""
    s = _state
    if threading.current_thread() is not threading.main_thread():
        if s.depth == 0:
            _requested.clear()
        yield
        return
    saved = (s.raise_interrupt, s.name)
    hook = sys.unraisablehook
    if s.depth == 0:
        _requested.clear()
        s.signum = s.last = None
        s.count, s.deferring, s.pending, s.quiet = 0, 0, False, False
        sys.unraisablehook = _quiet_interrupts(hook)
    s.raise_interrupt = raise_interrupt
    s.name = name or s.name
    s.depth += 1
    previous = [signal.signal(sig, _on_signal) for sig in _SIGNALS]
    try:
        yield
    finally:
        for sig, h in zip(_SIGNALS, previous):
            signal.signal(sig, _exit_on_signal if then_exit else h)
        s.depth -= 1
        s.raise_interrupt = saved[0]
        if not then_exit:
            s.name = saved[1]
        sys.unraisablehook = hook


def _quiet_interrupts(previous: Any) -> Any:
    def hook(unraisable: Any) -> None:
        # a KeyboardInterrupt raised inside a __del__ or a weakref callback: the flag has it
        if not isinstance(unraisable.exc_value, KeyboardInterrupt):
            previous(unraisable)

    return hook


@contextmanager
def deferred() -> Iterator[None]:
    """A block that a signal does not cut: one that comes inside it acts at its end (the first
    raises KeyboardInterrupt if :func:`handled` asks for it, a later one exits at once)."""
    s = _state
    if threading.current_thread() is not threading.main_thread() or s.depth == 0:
        yield
        return
    s.deferring += 1
    try:
        yield
    finally:
        s.deferring -= 1
        if s.deferring == 0 and s.pending:
            s.pending = False
            if s.count > 1:
                _exit_now(int(s.last))
            if s.raise_interrupt:
                raise KeyboardInterrupt


def said_last_line() -> None:
    """The command has printed its last line (interrupted, an error): a hard exit adds none."""
    _state.quiet = True

