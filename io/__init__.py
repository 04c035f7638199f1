"""Readers, writers, sources and the zenoh transport (imported as ``event3r_stream.io``).

Depends only on the core types (:mod:`event3r_stream.events`, ``camera``, ``config``);
never on the model.
"""

from .recording import GroundTruth, Recording, open_recording, register_format

__all__ = ["GroundTruth", "Recording", "open_recording", "register_format"]
