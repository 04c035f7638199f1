"""event3r-stream: streaming 3D reconstruction from event cameras around the Event3R model."""

__version__ = "0.1.0"
