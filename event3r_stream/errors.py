"""User-facing errors: one line that names the file, the place and the problem."""

from __future__ import annotations

from os import PathLike


class InputError(Exception):
    """Bad input from a user (a file, a flag, a packet): reported as one line, CLI exit code 2.

    The message reads ``SOURCE: WHERE: PROBLEM`` (``WHERE`` optional), for example
    ``events.txt: line 17: expected 4 numbers, got 3``.
    """

    def __init__(self, source: str | PathLike[str], problem: str, where: str | None = None):
        self.source = str(source)
        self.where = where
        self.problem = problem
        parts = [self.source] + ([where] if where else []) + [problem]
        super().__init__(": ".join(parts))


def first_line(exc: BaseException) -> str:
    """The first line of an exception's message (libraries' messages can be long), for InputError."""
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__
