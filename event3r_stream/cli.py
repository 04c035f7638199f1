"""The ``event3r-stream`` command line: one subcommand per module in ``event3r_stream.commands``.

Each command module defines ``HELP`` (one line), ``add_arguments(parser)`` and ``run(args) -> int``.
Bad input (:class:`~event3r_stream.errors.InputError`) is printed as one line with exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import sys
from types import ModuleType

from . import __version__, commands, interrupts
from .errors import InputError

EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130  # SIGINT; SIGTERM gives 143 (interrupts.exit_code)


def command_names() -> list[str]:
    """Subcommand names (module names with ``_`` as ``-``), in order, without importing them."""
    infos = sorted(pkgutil.iter_modules(commands.__path__), key=lambda i: i.name)
    return [i.name.replace("_", "-") for i in infos if not i.name.startswith("_")]


def command_modules(names: list[str] | None = None) -> dict[str, ModuleType]:
    """Subcommand name -> its module (all of them, or only ``names``)."""
    return {name: importlib.import_module(f"{commands.__name__}.{name.replace('-', '_')}")
            for name in (command_names() if names is None else names)}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser of every subcommand, or of ``only`` (then only its module is imported: a
    command starts without loading what the others need)."""
    parser = argparse.ArgumentParser(
        prog="event3r-stream", description="Streaming 3D reconstruction from event cameras (Event3R)."
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, module in command_modules(None if only is None else [only]).items():
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script; returns the process exit code.

    SIGTERM is treated like Ctrl-C, so that every command flushes its outputs before it exits; an
    interrupted command prints one line and exits with 128 + the signal (130 for SIGINT, 143 for
    SIGTERM), a second signal while it winds down exits at once (:mod:`event3r_stream.interrupts`).
    Called as the program (``argv`` None), a signal after the command returned also exits at once.
    """
    as_program = argv is None
    argv = sys.argv[1:] if argv is None else argv
    chosen = next((a for a in argv if not a.startswith("-")), None)
    chosen = chosen if chosen in command_names() else None
    name = f"event3r-stream {chosen}" if chosen else "event3r-stream"
    # from the start (the command's imports take a while) to the end: run as the program, a
    # signal after the command returned (interpreter shutdown) exits at once, without traceback
    with interrupts.handled(name=name, then_exit=as_program):
        code = _run(chosen, argv, name)
    if as_program and interrupts.requested():
        # the command has written and closed everything; the interpreter's shutdown would only
        # risk an abort ("terminate called without an active exception": a C++ library's static
        # destructors while a worker thread, torch in the runner's encoder, is still inside it)
        interrupts.exit_now(code)
    return code


def _run(chosen: str | None, argv: list[str], name: str) -> int:
    try:
        with interrupts.deferred():  # a KeyboardInterrupt in an extension's init is an ImportError
            args = build_parser(chosen).parse_args(argv)
        return int(args._run(args) or 0)
    except InputError as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        interrupts.said_last_line()
        return EXIT_BAD_INPUT
    except Exception:
        if not interrupts.requested():
            raise
        # an error while the command wound down (a library that turned the KeyboardInterrupt into
        # its own error): the signal is the cause
        return _interrupted(name)
    except KeyboardInterrupt:
        return _interrupted(name)


def _interrupted(name: str) -> int:
    # a second signal waits for the line to be out, then exits quietly: blocking signals in this
    # thread alone did not hold them (another thread took one, and its handler ran between the
    # line's text and its newline); one write has no such gap
    with interrupts.deferred():
        sys.stderr.flush()
        os.write(2, f"{name}: interrupted\n".encode())
        interrupts.said_last_line()
    return interrupts.exit_code()


if __name__ == "__main__":
    sys.exit(main())
