"""Readers, writers, sources and the zenoh transport (imported as ``event3r_stream.io``).

Depends only on the core types (:mod:`event3r_stream.events`, ``camera``, ``config``);
never on the model. ``open_recording`` comes from :mod:`.formats` (the table of formats),
imported on first use: a program that only needs the transport does not load every reader.
"""

from typing import Any

from .recording import GroundTruth, Recording

__all__ = ["GroundTruth", "Recording", "open_recording"]


def __getattr__(name: str) -> Any:
    if name == "open_recording":
        from .formats import open_recording

        return open_recording
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
