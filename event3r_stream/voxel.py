"""Event voxel grids: the paper's temporal splat on a model-resolution pixel grid.

``E(x, y, n) = sum_k p_k max(0, 1 - |n - t*_k|)``, ``t*_k = (T-1)(t_k - t_0)/dt``, with ``t_0``
and ``dt`` the window's own bounds. Events are first rectified (the camera's undistortion
lookup table, or a per-pixel rectification map such as DSEC's ``rectify_map``) and mapped
onto the target grid by :class:`~event3r_stream.camera.GridFit` (scale to cover, centre crop),
then rounded to the nearest grid pixel; events that land off the grid are dropped. The centre
bin ``(T-1)/2`` is the reference time of the window.

The CPU path is one compiled pass (numba) over the events into a pixel-major float32 grid,
so that both bins an event touches share a cache line; the torch path (any device, CUDA
included) computes the same grid with ``index_add_``.
"""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING

import numba
import numpy as np

from .camera import Camera
from .events import Events

if TYPE_CHECKING:
    import torch

NORMALIZATIONS = ("none", "nonzero")


@numba.njit(cache=True, nogil=True, error_model="numpy", fastmath=True)
def _splat(x, y, t, p, cell_of_pixel, identity, sensor_w, t0, scale, bins, out):  # pragma: no cover - compiled
    """Add every event to ``out`` (cells x bins, pixel-major) with the paper's bilinear time kernel.

    ``identity``: the cell of a pixel is its own index (no lookup: one random access less).
    The time is computed in float32 relative to ``t0`` (exact for windows up to 16 s).
    """
    last = bins - 1
    top, sc = np.float32(bins), np.float32(scale)
    for k in range(t.shape[0]):
        pix = np.int32(y[k]) * sensor_w + np.int32(x[k])
        c = pix if identity else cell_of_pixel[pix]
        ts = np.float32(t[k] - t0) * sc
        if c < 0 or ts < np.float32(-1.0) or ts >= top:
            continue
        n0 = np.int32(ts + np.float32(1.0)) - 1  # floor, as ts >= -1
        pk = np.float32(p[k])
        w = pk * (ts - np.float32(n0))  # weight of bin n0 + 1; bin n0 gets pk - w
        base = c * bins + n0
        if n0 >= 0:
            out[base] += pk - w
        if n0 < last:
            out[base + 1] += w


class Voxelizer:
    """Turns event windows of one sensor into ``(T, H, W)`` float32 grids at a target resolution."""

    def __init__(
        self,
        camera: Camera,
        bins: int = 5,
        size: tuple[int, int] | None = None,
        normalize: str = "none",
        rectify_map: np.ndarray | None = None,
    ):
        """``size`` is the target ``(width, height)`` (default: the sensor's own).

        ``rectify_map`` ``(H, W, 2)``: the rectified ``(u, v)`` of every sensor pixel in the
        image of ``camera`` (then an undistorted camera), used instead of ``camera``'s own
        undistortion (DSEC's ``rectify_map.h5``: ``Recording.rectify_map``).
        """
        if bins < 2:
            raise ValueError(f"need at least 2 time bins, got {bins}")
        if normalize not in NORMALIZATIONS:
            raise ValueError(f"normalize must be one of {NORMALIZATIONS}, got {normalize!r}")
        if rectify_map is not None and rectify_map.shape != (camera.height, camera.width, 2):
            raise ValueError(f"rectify_map has shape {rectify_map.shape}, expected {(camera.height, camera.width, 2)}")
        self.camera = camera
        self.bins = int(bins)
        self.width, self.height = size if size is not None else (camera.width, camera.height)
        self.normalize = normalize
        self.grid = camera.fit(self.width, self.height)
        self.grid_camera = camera.on_grid(self.grid)
        self.pixel_index = self._pixel_index(rectify_map)
        self._cell32 = self.pixel_index.astype(np.int32)
        self._identity = bool(np.array_equal(self.pixel_index, np.arange(self.pixel_index.size)))
        self._scratch = threading.local()
        self._torch_index: dict[str, "torch.Tensor"] = {}

    def _pixel_index(self, rectify_map: np.ndarray | None) -> np.ndarray:
        """For every sensor pixel (row-major), its target cell ``y*W + x``, or -1 if off the grid."""
        cam = self.camera
        if rectify_map is not None:
            lut = np.asarray(rectify_map, dtype=np.float64)
            u, v = lut[..., 0], lut[..., 1]
        elif cam.is_distorted:
            lut = cam.undistortion_lut.astype(np.float64)
            u, v = lut[..., 0], lut[..., 1]
        else:
            v, u = np.mgrid[0 : cam.height, 0 : cam.width].astype(np.float64)
        gu, gv = self.grid.apply(u, v)
        with np.errstate(invalid="ignore"):
            xi, yi = np.rint(gu), np.rint(gv)
            inside = np.isfinite(gu) & np.isfinite(gv) & (xi >= 0) & (xi < self.width) & (yi >= 0) & (yi < self.height)
        cell = np.where(inside, yi * self.width + xi, -1)
        return np.nan_to_num(cell, nan=-1).astype(np.int64).ravel()

    def _check(self, events: Events, dt_us: int) -> None:
        if (events.width, events.height) != (self.camera.width, self.camera.height):
            raise ValueError(
                f"events from a {events.width}x{events.height} sensor, voxelizer built for "
                f"{self.camera.width}x{self.camera.height}"
            )
        if dt_us <= 0:
            raise ValueError(f"window length must be positive, got {dt_us} us")

    def __call__(self, events: Events, t0_us: int, dt_us: int) -> np.ndarray:
        """The voxel grid of the events in the window ``[t0_us, t0_us + dt_us]``."""
        self._check(events, dt_us)
        T, cells = self.bins, self.width * self.height
        acc = getattr(self._scratch, "acc", None)
        if acc is None:
            acc = self._scratch.acc = np.empty(cells * T, dtype=np.float32)
        acc.fill(0.0)
        _splat(events.x, events.y, events.t, events.p, self._cell32, self._identity, self.camera.width,
               int(t0_us), (T - 1) / dt_us, T, acc)
        out = np.ascontiguousarray(acc.reshape(self.height, self.width, T).transpose(2, 0, 1))
        return normalize_voxels(out) if self.normalize == "nonzero" else out

    def torch(self, events: Events, t0_us: int, dt_us: int, device: "torch.device | str" = "cpu") -> "torch.Tensor":
        """The same grid as :meth:`__call__`, computed with torch on ``device`` (CUDA included)."""
        import torch

        self._check(events, dt_us)
        device = torch.device(device)
        T, cells = self.bins, self.width * self.height
        key = str(device)
        if key not in self._torch_index:
            self._torch_index[key] = torch.from_numpy(self.pixel_index).to(device)
        x = torch.from_numpy(events.x.astype(np.int64)).to(device)
        y = torch.from_numpy(events.y.astype(np.int64)).to(device)
        cell = self._torch_index[key][y * self.camera.width + x]
        ts = torch.from_numpy(events.t - int(t0_us)).to(device).to(torch.float64) * ((T - 1) / dt_us)
        p = torch.from_numpy(events.p).to(device).to(torch.float32)
        n0 = torch.floor(ts)
        w = p * (ts - n0).to(torch.float32)
        n0 = n0.to(torch.int64)
        grid = torch.zeros(T * cells, dtype=torch.float32, device=device)
        for n, weight in ((n0, p - w), (n0 + 1, w)):
            ok = (cell >= 0) & (n >= 0) & (n < T)
            grid.index_add_(0, n[ok] * cells + cell[ok], weight[ok])
        grid = grid.view(T, self.height, self.width)
        return normalize_voxels_torch(grid) if self.normalize == "nonzero" else grid


def normalize_voxels(grid: np.ndarray) -> np.ndarray:
    """Zero mean, unit standard deviation over the nonzero cells (E2VID style); zeros stay zero."""
    nz = grid != 0
    if nz.sum() < 2:
        return grid
    vals = grid[nz].astype(np.float64)
    std = vals.std()
    out = grid.copy()
    out[nz] = (vals - vals.mean()) / (std if std > 0 else 1.0)
    return out


def normalize_voxels_torch(grid: "torch.Tensor") -> "torch.Tensor":
    """:func:`normalize_voxels` for a tensor."""
    nz = grid != 0
    if int(nz.sum()) < 2:
        return grid
    vals = grid[nz].double()
    std = vals.std(unbiased=False)
    out = grid.clone()
    out[nz] = ((vals - vals.mean()) / (std if std > 0 else 1.0)).to(grid.dtype)
    return out


def reference_voxels(events: Events, t0_us: int, dt_us: int, bins: int, cell_of_pixel: np.ndarray,
                     width: int, height: int) -> np.ndarray:
    """The formula written out (float64, one bin at a time): what tests and benchmarks compare to.

    ``cell_of_pixel`` maps each sensor pixel (row-major) to a target cell or -1
    (:attr:`Voxelizer.pixel_index`).
    """
    cell = cell_of_pixel[events.y.astype(np.int64) * events.width + events.x]
    tstar = (bins - 1) * (events.t - t0_us).astype(np.float64) / dt_us
    p = events.p.astype(np.float64)
    out = np.zeros((bins, width * height))
    keep = cell >= 0
    for n in range(bins):
        np.add.at(out[n], cell[keep], (p * np.maximum(0.0, 1.0 - np.abs(n - tstar)))[keep])
    return out.reshape(bins, height, width)
