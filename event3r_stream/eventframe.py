"""Event frames for geometry: 8-bit images of one window, fit for corners and KLT tracking.

Each window becomes an ``(H, W)`` uint8 image at the sensor's resolution on the *undistorted*
pinhole grid (the sensor's own ``K``, no distortion: :attr:`EventFrames.camera`), so corners and
tracks come out in pinhole pixels and feed essential matrices, PnP or bundle adjustment directly.
Every event is splatted at its undistorted position (the camera's undistortion lookup table, or a
per-pixel ``rectify_map`` such as DSEC's), then the image is blurred (Gaussian, ``sigma``) and
mapped to 8 bits by a robust scale: the ``percentile``-th percentile of the nonzero pixels goes to
255 (saturating above), so a few hot pixels do not darken the rest of the image.

Kinds:

- ``"count"``: the number of events per pixel, both polarities (absolute counts).
- ``"time_surface"``: per pixel ``exp(-(t_end - t_last) / tau)`` of its latest event (any
  polarity), ``tau = dt`` by default (the best of dt/4, dt/2, dt): recent edges bright, their
  trail fading.
- ``"compensated"``: counts of events warped to the window's centre time
  ``t_ref = t0 + dt / 2`` with a rotation-only motion model (EVIO, Ultimate SLAM): the event's
  bearing ``b_k`` is moved to ``b_ref = exp([w]x (t_k - t_ref)) b_k`` for the body angular
  velocity ``w`` (rad/s, camera frame, ``R_wc(t) = R_wc(t_ref) exp([w]x (t - t_ref))``), what a
  gyro or the current motion estimate gives (:func:`angular_velocity`). Without ``w`` it is
  ``"count"``.

Measured choice (``bench/frame_tracking.py``, 10 simulated sequences: the validation set and
the demo, 2 s each; Shi-Tomasi corners on window i, pyramidal KLT 21x21 / 3 levels into window
i+1 and i+2 with a 1 px forward-backward check, scored against the true flow from the
ground-truth depth and poses; "compensated" given the ground-truth angular velocity over each
window): **motion-compensated frames, bilinear splat, blur sigma 0.5** track best, so they are
the default. Pooled over the sequences, per pair of windows:

======================================  =================  =================  ===============
frame (bilinear splat unless named)     tracks within 1 px  median error, px   within 1 px
                                        gap 1 / gap 2      gap 1 / gap 2      gap 1 / gap 2
======================================  =================  =================  ===============
compensated, sigma 0.5 (the default)    173 / 177          0.79 / 0.53        61% / 74%
compensated, sigma 0                    166 / 167          0.78 / 0.51        61% / 74%
compensated, sigma 0, nearest splat     153 / 153          0.81 / 0.55        59% / 73%
compensated, sigma 1                    150 / 157          0.85 / 0.60        57% / 71%
compensated, sigma 2                    89 / 100           1.10 / 0.82        46% / 59%
count, sigma 0.5 (the best count)       99 / 123           1.22 / 0.83        40% / 59%
time surface, tau = dt, sigma 1         90 / 119           1.37 / 0.97        36% / 52%
time surface, tau = dt/4, sigma 1       73 / 87            1.62 / 1.23        31% / 41%
======================================  =================  =================  ===============

So compensation gives 1.75x the good tracks of a count frame at gap 1 (1.4x at gap 2) and a
third less error; it wins on every sequence with rotation and equals the count frame where
there is none (val_street_slider, a slider). More blur than 0.5 px loses corners (sigma 2 halves
them); a bilinear splat beats nearest for warped events (for counts the two differ only on a
distorted lens); a time surface is the worst of the three. Without an angular velocity a
compensated frame is the count frame, the best fallback. Capping the events of a dense window
(every k-th of 1.1 M) lost good tracks, so every event is used. What is left is mostly
rotation that changes within the window (its rate varies 27-82% around the window's mean on
these sequences: gap-1 errors alternate in sign from pair to pair), which a constant-rate model
cannot follow.

Cost (``bench/eventframe.py``, one thread, 346x260, windows of 250-400 k events): about 1 ms
for a count frame, 1.3-1.7 ms for a time surface, 1.7-2.2 ms for a compensated frame (median;
p95 2.3 ms on val_hall_shake, 5.3 ms on val_corridor_fast, whose first windows hold 1.1 M events): compiled loops over the events (numba), a Gaussian
blur and a percentile of the nonzero pixels.
"""

from __future__ import annotations

import threading

import cv2
import numba
import numpy as np

from .camera import Camera
from .events import Events

KINDS = ("count", "time_surface", "compensated")
SPLATS = ("bilinear", "nearest")
DEFAULT_KIND = "compensated"
DEFAULT_SIGMA = 0.5
DEFAULT_SPLAT = "bilinear"
DEFAULT_PERCENTILE = 99.0
_BLOCK = 16_384  # compensation works through the events in blocks of this many (scratch stays in L2)
_PERCENTILE_SAMPLES = 20_000  # the percentile is taken on a regular subsample of about this many pixels
_PAD = 2

# Images are accumulated into a buffer with a 2-pixel frame, (H + 5) x (W + 4) (one spare row):
# a footprint that reaches past the image writes into the frame, which is dropped, and warped
# events are clamped into the frame instead of being tested, so no kernel branches per corner.


@numba.njit(cache=True, nogil=True, error_model="numpy", fastmath=True)
def _histogram(x, y, sensor_w, hist):  # pragma: no cover - compiled
    """Events per sensor pixel: the only per-event work of a count frame."""
    for k in range(x.shape[0]):
        hist[np.int64(y[k]) * sensor_w + np.int64(x[k])] += np.float32(1.0)


@numba.njit(cache=True, nogil=True, error_model="numpy", fastmath=True)
def _resample(values, cell, wts, stride, out):  # pragma: no cover - compiled
    """Move each sensor pixel's value to its undistorted position: ``cell`` is the top-left cell
    of its 2x2 footprint in the framed buffer ``out`` (row ``stride``; -1: off the image) and
    ``wts`` the footprint's 4 weights (row-major)."""
    for pix in range(values.shape[0]):
        val = values[pix]
        c = cell[pix]
        if val == np.float32(0.0) or c < 0:
            continue
        out[c] += val * wts[pix, 0]
        out[c + 1] += val * wts[pix, 1]
        out[c + stride] += val * wts[pix, 2]
        out[c + stride + 1] += val * wts[pix, 3]


@numba.njit(cache=True, nogil=True, error_model="numpy", fastmath=True)
def _surface(x, y, t, t0, t_end, inv_tau, sensor_w, latest, values, seen):  # pragma: no cover - compiled
    """Per sensor pixel ``exp(-(t_end - t_last) / tau)`` of its latest event into ``values`` and 1
    into ``seen`` (both zeroed; ``latest`` scratch). Times are sorted: the last write wins."""
    for k in range(x.shape[0]):
        latest[np.int64(y[k]) * sensor_w + np.int64(x[k])] = t[k] - t0 + 1  # 0: no event
    for pix in range(latest.shape[0]):
        if latest[pix] > 0:
            values[pix] = np.exp(np.float32(latest[pix] - 1 - (t_end - t0)) * inv_tau)
            seen[pix] = np.float32(1.0)


@numba.njit(cache=True, nogil=True, error_model="numpy", fastmath=True)
def _divide(num, den):  # pragma: no cover - compiled
    """``num /= den`` where ``den > 0`` (the weighted average of a bilinear time surface)."""
    for c in range(num.shape[0]):
        if den[c] > np.float32(0.0):
            num[c] /= den[c]


@numba.njit(cache=True, nogil=True, error_model="numpy", fastmath=True)
def _rotate_project(gx, gy, tb, t_ref, rate, kx, ky, kz, fx, fy, cx, cy, rnd, width, height,
                    cell, fu, fv):  # pragma: no cover - compiled
    """Events at bearings ``(gx, gy, 1)`` and times ``tb`` -> framed cells and fractions (see
    :func:`_compensated`); branch-free, so that it vectorizes."""
    one, zero, pad = np.float32(1.0), np.float32(0.0), np.float32(2.0)
    c3, c5, c7 = np.float32(1 / 6), np.float32(1 / 120), np.float32(1 / 5040)
    c2, c4, c6, c8 = np.float32(1 / 2), np.float32(1 / 24), np.float32(1 / 720), np.float32(1 / 40320)
    # clamp into the frame: a splat's far corner stays inside the (height + 5) x (width + 4) buffer
    lo, hu, hv = np.float32(-2.0), np.float32(width + 0.99), np.float32(height + 0.99)
    stride = np.int32(width + 4)
    for k in range(tb.shape[0]):
        px, py = gx[k], gy[k]
        th = np.float32(tb[k] - t_ref) * rate
        t2 = th * th
        sn = th * (one - t2 * (c3 - t2 * (c5 - t2 * c7)))
        cs = t2 * (c2 - t2 * (c4 - t2 * (c6 - t2 * c8)))  # 1 - cos
        ax, ay, az = ky - kz * py, kz * px - kx, kx * py - ky * px  # k x b
        bx, by, bz = ky * az - kz * ay, kz * ax - kx * az, kx * ay - ky * ax  # k x (k x b)
        qx = px + sn * ax + cs * bx
        qy = py + sn * ay + cs * by
        qz = one + sn * az + cs * bz
        iz = one / max(qz, np.float32(1e-3))
        u = min(max(fx * qx * iz + cx, lo), hu) + pad + rnd
        v = min(max(fy * qy * iz + cy, lo), hv) + pad + rnd
        ok = (qz > np.float32(1e-3)) & (px > np.float32(-1e8))
        u = u if ok else zero  # behind the camera or unmapped: into the frame
        iu, iv = np.int32(u), np.int32(v)
        cell[k] = iv * stride + iu
        fu[k] = u - np.float32(iu)
        fv[k] = v - np.float32(iv)


@numba.njit(cache=True, nogil=True, error_model="numpy", fastmath=True)
def _compensated(x, y, t, t_ref, sensor_w, bearing, identity, axis, rate, fx, fy, cx, cy, bilinear, width, height,
                 gx, gy, cell, fu, fv, out):  # pragma: no cover - compiled
    """Rotate each event's bearing ``b = (bx, by, 1)`` by ``exp([w]x s)``, ``s = t_k - t_ref``
    (``w = rate * axis``, ``rate`` in rad/us), project it with the pinhole ``fx fy cx cy`` and add
    a count there (framed buffer ``out``). Rodrigues per event,
    ``b' = b + sin(th) (k x b) + (1 - cos(th)) k x (k x b)``, with sin and cos as polynomials
    (error < 3e-6 up to 1 rad), so that the arithmetic vectorizes; the gather of the bearings,
    the arithmetic and the scatter into the image are loops of their own over blocks of
    ``gx.shape[0]`` events (fused, they ran 3x slower). ``identity``: the sensor is undistorted,
    bearings are computed rather than gathered."""
    one = np.float32(1.0)
    kx, ky, kz = np.float32(axis[0]), np.float32(axis[1]), np.float32(axis[2])
    stride = width + 4
    rnd = np.float32(0.0) if bilinear else np.float32(0.5)
    ifx, ify = one / fx, one / fy
    n, block = x.shape[0], gx.shape[0]
    for a in range(0, n, block):
        m = min(block, n - a)
        xb, yb = x[a : a + m], y[a : a + m]
        if identity:
            for k in range(m):
                gx[k] = (np.float32(xb[k]) - cx) * ifx
                gy[k] = (np.float32(yb[k]) - cy) * ify
        else:
            for k in range(m):  # gather: the bearing of each event's sensor pixel
                pix = np.int64(yb[k]) * sensor_w + np.int64(xb[k])
                gx[k] = bearing[pix, 0]
                gy[k] = bearing[pix, 1]
        _rotate_project(gx[:m], gy[:m], t[a : a + m], t_ref, rate, kx, ky, kz, fx, fy, cx, cy, rnd, width, height,
                        cell, fu, fv)
        if bilinear:
            for k in range(m):  # scatter
                c0, au, av = cell[k], fu[k], fv[k]
                bu, bv = one - au, one - av
                out[c0] += bu * bv
                out[c0 + 1] += au * bv
                out[c0 + stride] += bu * av
                out[c0 + stride + 1] += au * av
        else:
            for k in range(m):
                out[cell[k]] += one


def angular_velocity(R_a: np.ndarray, R_b: np.ndarray, dt_s: float) -> np.ndarray:
    """The constant body angular velocity (rad/s, camera frame) that turns the camera-to-world
    rotation ``R_a`` into ``R_b`` in ``dt_s`` seconds: ``log(R_a^T R_b) / dt_s`` (the convention
    ``"compensated"`` frames take)."""
    from scipy.spatial.transform import Rotation

    rel = np.asarray(R_a, dtype=np.float64).T @ np.asarray(R_b, dtype=np.float64)
    return Rotation.from_matrix(rel).as_rotvec() / float(dt_s)


class EventFrames:
    """Turns event windows of one sensor into ``(H, W)`` uint8 frames on its undistorted grid."""

    def __init__(
        self,
        camera: Camera,
        kind: str = DEFAULT_KIND,
        sigma: float = DEFAULT_SIGMA,
        splat: str = DEFAULT_SPLAT,
        percentile: float = DEFAULT_PERCENTILE,
        tau_us: float | None = None,
        rectify_map: np.ndarray | None = None,
    ):
        """``sigma``: Gaussian blur in pixels (0: none); ``splat``: ``"bilinear"`` (each event
        shared by the 4 pixels around its undistorted position) or ``"nearest"``; ``percentile``:
        of the nonzero pixels, mapped to 255; ``tau_us``: the time-surface decay (default: the
        window's length). ``rectify_map`` ``(H, W, 2)``: the rectified ``(u, v)`` of every sensor pixel
        in the image of ``camera`` (then an undistorted camera), used instead of ``camera``'s own
        undistortion, as :class:`~event3r_stream.voxel.Voxelizer` takes it."""
        if kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
        if splat not in SPLATS:
            raise ValueError(f"splat must be one of {SPLATS}, got {splat!r}")
        if sigma < 0 or not 0 < percentile <= 100:
            raise ValueError(f"need sigma >= 0 and 0 < percentile <= 100, got {sigma}, {percentile}")
        if rectify_map is not None and rectify_map.shape != (camera.height, camera.width, 2):
            raise ValueError(f"rectify_map has shape {rectify_map.shape}, expected {(camera.height, camera.width, 2)}")
        self.sensor = camera
        self.kind, self.sigma, self.splat, self.percentile = kind, float(sigma), splat, float(percentile)
        self.tau_us = None if tau_us is None else float(tau_us)
        self.width, self.height = W, H = camera.width, camera.height
        self.camera = Camera(camera.K.copy(), W, H)  # the frame's pinhole camera
        if rectify_map is not None:
            lut = np.asarray(rectify_map, dtype=np.float64)
        elif camera.is_distorted:
            lut = camera.undistortion_lut.astype(np.float64)
        else:
            v, u = np.mgrid[0:H, 0:W].astype(np.float64)
            lut = np.stack([u, v], axis=-1)
        u, v = lut[..., 0].ravel(), lut[..., 1].ravel()
        ok = np.isfinite(u) & np.isfinite(v)
        u, v = np.where(ok, u, -1e9), np.where(ok, v, -1e9)
        self._cell, self._wts = _footprints(u, v, W, H, splat == "bilinear")
        self._identity = rectify_map is None and not camera.is_distorted
        bearing = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy], axis=-1)
        bearing[~ok] = -1e9  # the sentinel of an unmapped pixel
        self._bearing = np.ascontiguousarray(bearing, dtype=np.float32)
        self._scratch = threading.local()

    def _buffers(self) -> dict[str, np.ndarray]:
        s = self._scratch
        if getattr(s, "b", None) is None:
            n, framed = self.width * self.height, (self.width + 4) * (self.height + 5)
            s.b = {"acc": np.empty(framed, np.float32), "den": np.empty(framed, np.float32),
                   "val": np.empty(n, np.float32), "seen": np.empty(n, np.float32), "latest": np.empty(n, np.int64),
                   **{k: np.empty(_BLOCK, np.float32) for k in ("gx", "gy", "fu", "fv")},
                   "cell": np.empty(_BLOCK, np.int32)}
        return s.b

    def accumulate(self, events: Events, t0_us: int, dt_us: int,
                   angular_velocity: np.ndarray | None = None) -> np.ndarray:
        """The ``(H, W)`` float32 image before blur and normalization (counts or surface values;
        a view of a per-thread buffer that the next call overwrites)."""
        if (events.width, events.height) != (self.sensor.width, self.sensor.height):
            raise ValueError(f"events from a {events.width}x{events.height} sensor, frames built for "
                             f"{self.sensor.width}x{self.sensor.height}")
        if dt_us <= 0:
            raise ValueError(f"window length must be positive, got {dt_us} us")
        b = self._buffers()
        W, H, sw, stride = self.width, self.height, self.sensor.width, self.width + 4
        acc = b["acc"]
        acc.fill(0.0)
        w = None
        if self.kind == "compensated" and angular_velocity is not None:
            w = np.asarray(angular_velocity, dtype=np.float64).reshape(3)
            if not np.all(np.isfinite(w)):
                raise ValueError(f"angular velocity must be finite, got {w.tolist()}")
            if not np.any(w != 0):
                w = None
        if len(events) == 0:
            pass
        elif self.kind == "time_surface":
            val, seen, den = b["val"], b["seen"], b["den"]
            val.fill(0.0), seen.fill(0.0), den.fill(0.0), b["latest"].fill(0)
            tau = self.tau_us if self.tau_us is not None else dt_us
            _surface(events.x, events.y, events.t, int(events.t[0]), int(t0_us) + int(dt_us),
                     np.float32(1.0 / tau), sw, b["latest"], val, seen)
            _resample(val, self._cell, self._wts, stride, acc)
            _resample(seen, self._cell, self._wts, stride, den)
            _divide(acc, den)
        elif w is not None:
            cam, speed = self.camera, float(np.linalg.norm(w))
            _compensated(events.x, events.y, events.t, int(round(t0_us + dt_us / 2)), sw, self._bearing,
                         self._identity,
                         w / speed, np.float32(speed * 1e-6), np.float32(cam.fx), np.float32(cam.fy),
                         np.float32(cam.cx), np.float32(cam.cy), self.splat == "bilinear", W, H,
                         b["gx"], b["gy"], b["cell"], b["fu"], b["fv"], acc)
        else:
            val = b["val"]
            val.fill(0.0)
            _histogram(events.x, events.y, sw, val)
            _resample(val, self._cell, self._wts, stride, acc)
        return acc.reshape(H + 5, W + 4)[_PAD : H + _PAD, _PAD : W + _PAD]

    def __call__(self, events: Events, t0_us: int, dt_us: int,
                 angular_velocity: np.ndarray | None = None) -> np.ndarray:
        """The uint8 frame of the events of ``[t0_us, t0_us + dt_us)``; ``angular_velocity``
        (rad/s, camera frame) is used by ``"compensated"`` frames only. All zeros when empty."""
        img = np.ascontiguousarray(self.accumulate(events, t0_us, dt_us, angular_velocity))
        if self.sigma > 0:
            img = cv2.GaussianBlur(img, (0, 0), self.sigma, borderType=cv2.BORDER_CONSTANT)
        return to_uint8(img, self.percentile)

    frames = __call__


def _footprints(u: np.ndarray, v: np.ndarray, W: int, H: int, bilinear: bool) -> tuple[np.ndarray, np.ndarray]:
    """Per sensor pixel at ``(u, v)``: the framed buffer's top-left footprint cell (-1 when no
    part lands on the image) and its 4 weights (bilinear, or 1 at the nearest pixel)."""
    stride = W + 4
    if bilinear:
        fu, fv = np.floor(u), np.floor(v)
        au, av = u - fu, v - fv
        ok = (fu >= -1) & (fu <= W - 1) & (fv >= -1) & (fv <= H - 1)
        wts = np.stack([(1 - au) * (1 - av), au * (1 - av), (1 - au) * av, au * av], axis=-1)
    else:
        fu, fv = np.floor(u + 0.5), np.floor(v + 0.5)
        ok = (fu >= 0) & (fu <= W - 1) & (fv >= 0) & (fv <= H - 1)
        wts = np.zeros((u.size, 4))
        wts[:, 0] = 1.0
    cell = np.where(ok, (fv + _PAD) * stride + (fu + _PAD), -1)
    return cell.astype(np.int32), np.ascontiguousarray(wts, dtype=np.float32)


def to_uint8(img: np.ndarray, percentile: float = DEFAULT_PERCENTILE) -> np.ndarray:
    """Nonnegative float image -> uint8: the ``percentile``-th percentile of the nonzero pixels
    (taken on a regular subsample of about 20 k pixels, for speed) maps to 255, above saturates."""
    step = max(1, int(np.sqrt(img.size / _PERCENTILE_SAMPLES)))
    sub = img[::step, ::step] if img.ndim == 2 else img.reshape(-1)
    nz = sub[sub > 0]
    if nz.size == 0:
        nz = img[img > 0]  # a sparse frame the subsample missed
        if nz.size == 0:
            return np.zeros(img.shape, np.uint8)
    k = min(nz.size - 1, int(round(percentile / 100 * (nz.size - 1))))
    scale = float(np.partition(nz, k)[k])
    return cv2.convertScaleAbs(img, alpha=255.0 / scale)
