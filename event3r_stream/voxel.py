"""Event voxel grids: the paper's temporal splat on a model-resolution pixel grid.

``E(x, y, n) = sum_k p_k max(0, 1 - |n - t*_k|)``, ``t*_k = (T-1)(t_k - t_0)/dt``, with ``t_0``
and ``dt`` the window's own bounds. Events are first rectified (the camera's undistortion
lookup table) and mapped onto the target grid by :class:`~event3r_stream.camera.GridFit`
(scale to cover, centre crop), then rounded to the nearest grid pixel; events that land off the
grid are dropped. The centre bin ``(T-1)/2`` is the reference time of the window.
"""

from __future__ import annotations

import numpy as np

from .camera import Camera
from .events import Events

NORMALIZATIONS = ("none", "nonzero")


class Voxelizer:
    """Turns event windows of one sensor into ``(T, H, W)`` float32 grids at a target resolution."""

    def __init__(
        self,
        camera: Camera,
        bins: int = 5,
        size: tuple[int, int] | None = None,
        normalize: str = "none",
    ):
        """``size`` is the target ``(width, height)`` (default: the sensor's own)."""
        if bins < 2:
            raise ValueError(f"need at least 2 time bins, got {bins}")
        if normalize not in NORMALIZATIONS:
            raise ValueError(f"normalize must be one of {NORMALIZATIONS}, got {normalize!r}")
        self.camera = camera
        self.bins = int(bins)
        self.width, self.height = size if size is not None else (camera.width, camera.height)
        self.normalize = normalize
        self.grid = camera.fit(self.width, self.height)
        self.grid_camera = camera.on_grid(self.grid)
        self.pixel_index = self._pixel_index()

    def _pixel_index(self) -> np.ndarray:
        """For every sensor pixel (row-major), its target cell ``y*W + x``, or -1 if off the grid."""
        cam = self.camera
        if cam.is_distorted:
            lut = cam.undistortion_lut.astype(np.float64)
            u, v = lut[..., 0], lut[..., 1]
        else:
            v, u = np.mgrid[0 : cam.height, 0 : cam.width].astype(np.float64)
        gu, gv = self.grid.apply(u, v)
        xi, yi = np.rint(gu).astype(np.int64), np.rint(gv).astype(np.int64)
        inside = (xi >= 0) & (xi < self.width) & (yi >= 0) & (yi < self.height) & np.isfinite(gu) & np.isfinite(gv)
        return np.where(inside, yi * self.width + xi, -1).astype(np.int64).ravel()

    def __call__(self, events: Events, t0_us: int, dt_us: int) -> np.ndarray:
        """The voxel grid of the events in the window ``[t0_us, t0_us + dt_us]``."""
        if (events.width, events.height) != (self.camera.width, self.camera.height):
            raise ValueError(
                f"events from a {events.width}x{events.height} sensor, voxelizer built for "
                f"{self.camera.width}x{self.camera.height}"
            )
        T, cells = self.bins, self.width * self.height
        cell = self.pixel_index[events.y.astype(np.int64) * self.camera.width + events.x]
        tstar = (events.t - t0_us) * ((T - 1) / dt_us)
        n0 = np.floor(tstar)
        frac = tstar - n0
        n0 = n0.astype(np.int64)
        p = events.p.astype(np.float64)
        grid = np.zeros(T * cells, dtype=np.float64)
        for offset, weight in ((0, 1.0 - frac), (1, frac)):
            n = n0 + offset
            ok = (cell >= 0) & (n >= 0) & (n < T)
            grid += np.bincount(n[ok] * cells + cell[ok], weights=p[ok] * weight[ok], minlength=T * cells)
        out = grid.astype(np.float32).reshape(T, self.height, self.width)
        return normalize_voxels(out) if self.normalize == "nonzero" else out


def normalize_voxels(grid: np.ndarray) -> np.ndarray:
    """Zero mean, unit standard deviation over the nonzero cells (E2VID style); zeros stay zero."""
    nz = grid != 0
    if nz.sum() < 2:
        return grid
    vals = grid[nz]
    std = vals.std()
    out = grid.copy()
    out[nz] = (vals - vals.mean()) / (std if std > 0 else 1.0)
    return out
