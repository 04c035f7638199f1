"""The ``event3r-stream`` command line: one subcommand per module in ``event3r_stream.commands``.

Each command module defines ``HELP`` (one line), ``add_arguments(parser)`` and ``run(args) -> int``.
Bad input (:class:`~event3r_stream.errors.InputError`) is printed as one line with exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
from types import ModuleType

from . import __version__, commands, interrupts
from .errors import InputError

EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130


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

    SIGTERM is treated like Ctrl-C, so that every command flushes its outputs before it exits.
    """
    argv = sys.argv[1:] if argv is None else argv
    chosen = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(chosen if chosen in command_names() else None)
    args = parser.parse_args(argv)
    try:
        with interrupts.handled():
            return int(args._run(args) or 0)
    except InputError as exc:
        print(f"event3r-stream {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print(f"event3r-stream {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
