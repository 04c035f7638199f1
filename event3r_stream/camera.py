"""Camera model: pinhole ``K`` with radtan or equidistant distortion, undistortion, grid fitting.

Pixel convention: integer coordinates are pixel centres (OpenCV). ``dist`` always holds five
numbers: radtan ``k1 k2 p1 p2 k3`` (OpenCV/ECD order) or equidistant ``k1 k2 k3 k4 0``
(Kannala-Brandt, OpenCV fisheye).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from .errors import InputError

MODELS = ("radtan", "equidistant")
_NEWTON_ITERS = 20


@dataclass(frozen=True, eq=False)
class Camera:
    """An intrinsically calibrated sensor of ``width`` x ``height`` pixels."""

    K: np.ndarray
    width: int
    height: int
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    model: str = "radtan"

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64)
        dist = np.zeros(5) if self.dist is None else np.asarray(self.dist, dtype=np.float64).ravel()
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise InputError("camera", f"K must be a finite 3x3 matrix with positive focals, got {K.tolist()}")
        if dist.size < 5:
            dist = np.concatenate([dist, np.zeros(5 - dist.size)])
        if dist.size != 5 or not np.all(np.isfinite(dist)):
            raise InputError("camera", f"distortion must be 5 finite numbers, got {dist.tolist()}")
        if self.model not in MODELS:
            raise InputError("camera", f"unknown distortion model {self.model!r} (expected one of {MODELS})")
        if self.width <= 0 or self.height <= 0:
            raise InputError("camera", f"resolution {self.width}x{self.height} is not valid")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    @classmethod
    def pinhole(cls, fx: float, fy: float, cx: float, cy: float, width: int, height: int) -> "Camera":
        """An undistorted pinhole camera."""
        return cls(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), width, height)

    @classmethod
    def default_for(cls, width: int, height: int, hfov_deg: float = 60.0) -> "Camera":
        """A pinhole guess for recordings that carry no calibration: centred, ``hfov_deg`` wide."""
        f = 0.5 * width / np.tan(np.radians(hfov_deg) / 2)
        return cls.pinhole(f, f, (width - 1) / 2, (height - 1) / 2, width, height)

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def is_distorted(self) -> bool:
        return bool(np.any(self.dist != 0))

    # --- normalized-plane distortion -------------------------------------------------------

    def distort_normalized(self, xy: np.ndarray) -> np.ndarray:
        """Ideal normalized coordinates ``(N,2)`` -> distorted normalized coordinates."""
        xy = np.asarray(xy, dtype=np.float64)
        x, y = xy[..., 0], xy[..., 1]
        if self.model == "radtan":
            k1, k2, p1, p2, k3 = self.dist
            r2 = x * x + y * y
            radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
            xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
            yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
            return np.stack([xd, yd], axis=-1)
        r = np.hypot(x, y)
        theta = np.arctan(r)
        scale = np.where(r > 1e-12, _theta_d(theta, self.dist[:4]) / np.maximum(r, 1e-12), 1.0)
        return xy * scale[..., None]

    def undistort_normalized(self, xy_d: np.ndarray) -> np.ndarray:
        """Distorted normalized coordinates -> ideal ones (Newton's method, vectorized)."""
        xy_d = np.asarray(xy_d, dtype=np.float64)
        if not self.is_distorted:
            return xy_d.copy()
        if self.model == "equidistant":
            return self._undistort_equidistant(xy_d)
        return self._undistort_radtan(xy_d)

    def _undistort_radtan(self, xy_d: np.ndarray) -> np.ndarray:
        k1, k2, p1, p2, k3 = self.dist
        x, y = xy_d[..., 0].copy(), xy_d[..., 1].copy()
        for _ in range(_NEWTON_ITERS):
            r2 = x * x + y * y
            radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
            dradial = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d radial / d r2
            fx = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - xy_d[..., 0]
            fy = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - xy_d[..., 1]
            j11 = radial + 2 * x * x * dradial + 2 * p1 * y + 6 * p2 * x
            j12 = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y
            j21 = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y
            j22 = radial + 2 * y * y * dradial + 6 * p1 * y + 2 * p2 * x
            det = j11 * j22 - j12 * j21
            det = np.where(np.abs(det) < 1e-12, 1e-12, det)
            x = x - (j22 * fx - j12 * fy) / det
            y = y - (j11 * fy - j21 * fx) / det
        return np.stack([x, y], axis=-1)

    def _undistort_equidistant(self, xy_d: np.ndarray) -> np.ndarray:
        k = self.dist[:4]
        rd = np.hypot(xy_d[..., 0], xy_d[..., 1])
        theta = rd.copy()
        for _ in range(_NEWTON_ITERS):
            t2 = theta * theta
            f = _theta_d(theta, k) - rd
            df = 1 + t2 * (3 * k[0] + t2 * (5 * k[1] + t2 * (7 * k[2] + t2 * 9 * k[3])))
            theta = theta - f / np.where(np.abs(df) < 1e-12, 1e-12, df)
        scale = np.where(rd > 1e-12, np.tan(theta) / np.maximum(rd, 1e-12), 1.0)
        return xy_d * scale[..., None]

    # --- pixels --------------------------------------------------------------------------

    def project(self, points: np.ndarray) -> np.ndarray:
        """Camera-frame 3D points ``(N,3)`` (z > 0) -> distorted pixel coordinates ``(N,2)``."""
        points = np.asarray(points, dtype=np.float64)
        xy = points[..., :2] / points[..., 2:3]
        return self._to_pixels(self.distort_normalized(xy))

    def undistort_pixels(self, uv: np.ndarray) -> np.ndarray:
        """Distorted pixel coordinates -> pixel coordinates of the ideal pinhole with the same K."""
        xy_d = self._to_normalized(np.asarray(uv, dtype=np.float64))
        return self._to_pixels(self.undistort_normalized(xy_d))

    @cached_property
    def undistortion_lut(self) -> np.ndarray:
        """``(H, W, 2)`` float32: the undistorted ``(u, v)`` of every sensor pixel (computed once)."""
        v, u = np.mgrid[0 : self.height, 0 : self.width].astype(np.float64)
        return self.undistort_pixels(np.stack([u, v], axis=-1)).astype(np.float32)

    def distort_pixels(self, uv: np.ndarray) -> np.ndarray:
        """Pixel coordinates of the ideal pinhole (same K) -> raw sensor pixel coordinates."""
        return self._to_pixels(self.distort_normalized(self._to_normalized(np.asarray(uv, dtype=np.float64))))

    def sample_raw(self, image: np.ndarray, grid: "GridFit") -> np.ndarray:
        """A raw-sensor image (e.g. ground-truth depth rendered through the lens) resampled onto
        an undistorted grid fitted by :meth:`fit` (nearest pixel, so depth edges stay sharp;
        NaN where the grid sees outside the sensor)."""
        vg, ug = np.mgrid[0 : grid.height, 0 : grid.width].astype(np.float64)
        raw = self.distort_pixels(np.stack(grid.inverse(ug, vg), axis=-1))
        ui, vi = np.rint(raw[..., 0]), np.rint(raw[..., 1])
        ok = (ui >= 0) & (ui < self.width) & (vi >= 0) & (vi < self.height)
        out = np.full((grid.height, grid.width), np.nan, dtype=np.float32)
        out[ok] = np.asarray(image)[vi[ok].astype(np.int64), ui[ok].astype(np.int64)]
        return out

    def _to_normalized(self, uv: np.ndarray) -> np.ndarray:
        return np.stack([(uv[..., 0] - self.cx) / self.fx, (uv[..., 1] - self.cy) / self.fy], axis=-1)

    def _to_pixels(self, xy: np.ndarray) -> np.ndarray:
        return np.stack([xy[..., 0] * self.fx + self.cx, xy[..., 1] * self.fy + self.cy], axis=-1)

    # --- model grid ------------------------------------------------------------------------

    def fit(self, width: int, height: int) -> "GridFit":
        """How the undistorted sensor image maps onto a ``width`` x ``height`` grid."""
        return GridFit.cover(self.width, self.height, width, height)

    def on_grid(self, grid: "GridFit") -> "Camera":
        """The undistorted pinhole camera of a grid fitted by :meth:`fit`."""
        s = grid.scale
        return Camera.pinhole(
            self.fx * s,
            self.fy * s,
            (self.cx + 0.5) * s - grid.offset_x - 0.5,
            (self.cy + 0.5) * s - grid.offset_y - 0.5,
            grid.width,
            grid.height,
        )


@dataclass(frozen=True)
class GridFit:
    """Scale-to-cover then centre-crop: the sensor aspect is kept and no grid pixel is padding.

    A source pixel ``u`` (pixel centres at integers) lands at ``(u + 0.5) * scale - offset_x - 0.5``.
    Cropping (rather than padding) keeps every model input pixel observed; for 346x260 onto
    128x96 it drops less than one source row.
    """

    scale: float
    offset_x: float
    offset_y: float
    width: int
    height: int

    @classmethod
    def cover(cls, src_w: int, src_h: int, width: int, height: int) -> "GridFit":
        s = max(width / src_w, height / src_h)
        return cls(s, (src_w * s - width) / 2, (src_h * s - height) / 2, int(width), int(height))

    def apply(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Source pixel coordinates -> grid pixel coordinates (continuous)."""
        return (u + 0.5) * self.scale - self.offset_x - 0.5, (v + 0.5) * self.scale - self.offset_y - 0.5

    def inverse(self, ug: np.ndarray, vg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Grid pixel coordinates -> source pixel coordinates (the inverse of :meth:`apply`)."""
        return (ug + 0.5 + self.offset_x) / self.scale - 0.5, (vg + 0.5 + self.offset_y) / self.scale - 0.5


def _theta_d(theta: np.ndarray, k: np.ndarray) -> np.ndarray:
    t2 = theta * theta
    return theta * (1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))
