"""An optional viewer recording (rerun ``.rrd``): the camera path, the camera and the fused map.

Off by default; ``--viewer FILE.rrd`` records, and ``rerun FILE.rrd`` (the rerun viewer, ``pip
install rerun-sdk``) shows it, also while it is being written. rerun is imported only when used.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError

PATH_EVERY = 10  # re-log the whole camera path every this many poses


class RerunRecording:
    """Logs poses and map snapshots of one run to a ``.rrd`` file, on the ``stream`` timeline."""

    def __init__(self, path: str | Path, K: np.ndarray, size: tuple[int, int]):
        try:
            import rerun as rr
        except ImportError:
            raise InputError("--viewer", "needs the rerun SDK: pip install 'event3r-stream[viewer]'") from None
        self._rr = rr
        self._rec = rr.RecordingStream("event3r-stream")
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        self._rec.save(str(path))
        self._rec.log("world", rr.ViewCoordinates.RDF, static=True)  # camera convention: x right, y down, z forward
        self._rec.log("world/camera/image", rr.Pinhole(image_from_camera=np.asarray(K), width=size[0],
                                                        height=size[1]), static=True)
        self._positions: list[np.ndarray] = []

    def pose(self, t_s: float, T_wc: np.ndarray) -> None:
        """The camera at ``t_s`` (camera-to-world)."""
        rr, rec = self._rr, self._rec
        rec.set_time("stream", duration=float(t_s))
        rec.log("world/camera", rr.Transform3D(translation=T_wc[:3, 3], mat3x3=T_wc[:3, :3]))
        self._positions.append(np.asarray(T_wc[:3, 3], dtype=np.float32))
        if len(self._positions) % PATH_EVERY == 1:
            rec.log("world/path", rr.LineStrips3D([np.array(self._positions)], colors=[[255, 80, 40]]))

    def map(self, points: np.ndarray, conf: np.ndarray) -> None:
        """A snapshot of the fused map, coloured by confidence."""
        if not len(points):
            return
        c = np.log(np.maximum(conf, 1.0))
        c = (c - c.min()) / max(float(np.ptp(c)), 1e-9)
        colors = (np.stack([c, 0.3 + 0.4 * c, 1.0 - c], axis=1) * 255).astype(np.uint8)
        self._rec.log("world/map", self._rr.Points3D(points, colors=colors, radii=0.005))

    def close(self) -> None:
        """Log the final path and flush the file."""
        if self._positions:
            self._rec.log("world/path", self._rr.LineStrips3D([np.array(self._positions)], colors=[[255, 80, 40]]))
        self._rec.flush()
