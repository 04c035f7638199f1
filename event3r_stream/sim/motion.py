"""Smooth 6-DoF camera trajectories, continuous in time: ``T_wc(t)`` at any ``t``.

A :class:`Trajectory` is a clamped cubic B-spline of camera positions, a B-spline of look-at
targets (or a fixed base orientation), a B-spline of pan/tilt/roll angles about the camera's own
axes, a hand-held shake (sums of sinusoids, 1-12 Hz) and a time warp that makes the camera stop
smoothly (pauses). Camera frame: x right, y down, z forward (OpenCV); world z is up.

:func:`make_trajectory` draws one of :data:`MOTION_KINDS` inside a scene's camera box:
``handheld`` (free path, looking around, shake), ``orbit`` (arc around the look box centre),
``forward`` (along the box's long axis, looking ahead), ``slider`` (pure translation, fixed
orientation), ``rotation`` (pure rotation: pan and tilt from one point), ``shake`` (almost in
place, strong fast jitter).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import BSpline
from scipy.spatial.transform import Rotation

MOTION_KINDS = ("handheld", "orbit", "forward", "slider", "rotation", "shake")
UP = np.array([0.0, 0.0, 1.0])
_RAMP_S = 0.15  # seconds to stop and to restart around a pause
_WARP_STEPS = 20000


def _spline(ctrl: np.ndarray) -> BSpline:
    """Clamped uniform cubic B-spline over s in [0, 1] (passes through the end points)."""
    ctrl = np.asarray(ctrl, dtype=np.float64)
    if len(ctrl) < 4:  # pad by linear interpolation of the given points
        s = np.linspace(0, 1, len(ctrl))
        ctrl = np.stack([np.interp(np.linspace(0, 1, 4), s, ctrl[:, k]) for k in range(ctrl.shape[1])], axis=1)
    n = len(ctrl)
    knots = np.concatenate([np.zeros(4), np.linspace(0, 1, n - 2)[1:-1], np.ones(4)])
    return BSpline(knots, ctrl, 3, extrapolate=False)


def look_at(forward: np.ndarray) -> np.ndarray:
    """Rotations ``(N,3,3)`` (camera-to-world) looking along ``forward`` ``(N,3)`` with world z up."""
    z = forward / np.linalg.norm(forward, axis=-1, keepdims=True)
    x = np.cross(z, UP)
    x /= np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-9)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=-1)


@dataclass
class Trajectory:
    """Camera-to-world poses as a function of time ``t`` in seconds, ``0 <= t <= duration``."""

    duration: float
    positions: np.ndarray
    targets: np.ndarray | None = None
    base_rotation: np.ndarray = field(default_factory=lambda: look_at(np.array([[1.0, 0, 0]]))[0])
    angles: np.ndarray | None = None
    shake_pos: float = 0.0
    shake_rot: float = 0.0
    shake_seed: int = 0
    pauses: tuple[tuple[float, float], ...] = ()
    kind: str = "handheld"

    def __post_init__(self) -> None:
        self._pos = _spline(self.positions)
        self._tgt = None if self.targets is None else _spline(self.targets)
        self._ang = None if self.angles is None else _spline(self.angles)
        rng = np.random.default_rng(self.shake_seed)
        self._freq = rng.uniform(1.0, 12.0, (6, 4))
        self._phase = rng.uniform(0, 2 * np.pi, (6, 4))
        self._amp = 1.0 / np.sqrt(self._freq)
        self._amp /= np.sqrt((self._amp**2).sum(axis=1, keepdims=True) / 2)  # unit RMS per axis
        grid = np.linspace(0.0, self.duration, _WARP_STEPS + 1)
        speed = self._speed(grid)
        cum = np.concatenate([[0.0], np.cumsum((speed[1:] + speed[:-1]) / 2 * np.diff(grid))])
        self._warp_s_total = max(float(cum[-1]), 1e-12)  # seconds of full-speed motion
        self._warp_t, self._warp_s = grid, cum / self._warp_s_total

    def _speed(self, t: np.ndarray) -> np.ndarray:
        """1 while moving, 0 during pauses, raised-cosine ramps of ``_RAMP_S`` around them."""
        v = np.ones_like(t)
        for a, b in self.pauses:
            d = np.maximum(a - t, t - b).clip(min=0) / _RAMP_S  # 0 inside the pause
            v = np.minimum(v, np.where(d >= 1, 1.0, 0.5 - 0.5 * np.cos(np.pi * d.clip(0, 1))))
        return v

    def progress(self, t: np.ndarray) -> np.ndarray:
        """Fraction of the path covered at times ``t`` (stands still in pauses)."""
        return np.interp(np.clip(t, 0, self.duration), self._warp_t, self._warp_s)

    def _shake(self, t: np.ndarray) -> np.ndarray:
        waves = self._amp[None] * np.sin(2 * np.pi * self._freq[None] * t[:, None, None] + self._phase[None])
        return waves.sum(axis=2)  # (N, 6)

    def progress_rate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """First and second time derivatives of :meth:`progress` at ``t`` (per s, per s^2).

        Exact from the speed profile (``progress`` itself interpolates its integral on a grid), for
        the IMU's derivatives of the poses.
        """
        t = np.asarray(t, dtype=np.float64)
        total = self._warp_s_total
        h = 1e-5
        rate = self._speed(t) / total
        accel = (self._speed(t + h) - self._speed(t - h)) / (2 * h) / total
        return rate, accel

    def poses(self, t: np.ndarray | float) -> np.ndarray:
        """``(N, 4, 4)`` camera-to-world matrices at times ``t`` (seconds; clamped to the duration)."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        return self.poses_at(np.clip(self.progress(t), 0.0, 1.0), t)

    def poses_at(self, s: np.ndarray, t: np.ndarray, extrapolate: bool = False) -> np.ndarray:
        """``(N, 4, 4)`` poses at path fraction ``s`` and shake time ``t`` (seconds).

        :meth:`poses` is ``poses_at(progress(t), t)``; the two arguments apart let the IMU
        differentiate along the path and in time separately. ``extrapolate`` continues the
        splines' end pieces past ``s`` in ``[0, 1]`` (for derivatives at the ends).
        """
        s, t = np.asarray(s, dtype=np.float64), np.asarray(t, dtype=np.float64)
        pos = self._pos(s, extrapolate=extrapolate)
        if self._tgt is not None:
            base = look_at(self._tgt(s, extrapolate=extrapolate) - pos)
        else:
            base = np.broadcast_to(self.base_rotation, (len(t), 3, 3))
        angles = np.zeros((len(t), 3)) if self._ang is None else self._ang(s, extrapolate=extrapolate)
        if self.shake_pos or self.shake_rot:
            shake = self._shake(t)
            pos = pos + self.shake_pos * shake[:, :3]
            angles = angles + self.shake_rot * shake[:, 3:]
        # pan about camera y (down), tilt about camera x, roll about z
        local = Rotation.from_euler("YXZ", angles).as_matrix()
        out = np.zeros((len(t), 4, 4))
        out[:, :3, :3] = base @ local
        out[:, :3, 3] = pos
        out[:, 3, 3] = 1.0
        return out

    def tum(self, t: np.ndarray) -> np.ndarray:
        """``(N, 8)`` TUM rows ``t tx ty tz qx qy qz qw`` (camera-to-world)."""
        T = self.poses(t)
        q = Rotation.from_matrix(T[:, :3, :3]).as_quat()  # x y z w
        return np.concatenate([np.atleast_1d(t)[:, None], T[:, :3, 3], q], axis=1)


def _walk(rng, lo, hi, n: int, step: float, start: np.ndarray | None = None) -> np.ndarray:
    """A random walk of ``n`` points with steps of about ``step``, reflected into ``[lo, hi]``."""
    p = rng.uniform(lo, hi) if start is None else start
    pts = [p]
    direction = rng.normal(size=3)
    for _ in range(n - 1):
        direction = direction / np.linalg.norm(direction) + 0.8 * rng.normal(size=3)
        direction[2] *= 0.4  # people move mostly horizontally
        q = pts[-1] + step * direction / np.linalg.norm(direction)
        span = np.maximum(hi - lo, 1e-9)
        q = lo + np.abs(((q - lo) + span) % (2 * span) - span)  # reflect at the walls
        pts.append(np.clip(q, lo, hi))
    return np.array(pts)


def make_trajectory(
    kind: str,
    rng: np.random.Generator,
    camera_box: tuple[np.ndarray, np.ndarray],
    look_box: tuple[np.ndarray, np.ndarray],
    duration: float,
    speed: float = 1.0,
    shake: float = 0.0,
    pauses: int = 0,
) -> Trajectory:
    """A random trajectory of ``kind`` in ``camera_box`` looking into ``look_box``.

    ``speed`` scales translation (about ``0.25 * speed`` camera-box diagonals per second) and
    rotation (about ``20 * speed`` degrees per second); ``shake`` scales the hand-held jitter
    (1 = about 3 mm and 0.3 degrees RMS); ``pauses`` stops of 0.2-0.6 s are spread over the run.
    """
    if kind not in MOTION_KINDS:
        raise ValueError(f"unknown motion kind {kind!r} (expected one of {MOTION_KINDS})")
    lo, hi = (np.asarray(a, dtype=np.float64) for a in camera_box)
    llo, lhi = (np.asarray(a, dtype=np.float64) for a in look_box)
    diag = float(np.linalg.norm(hi - lo))
    path = 0.25 * speed * diag * duration
    rot_rate = np.radians(20.0) * speed
    centre = (llo + lhi) / 2
    common = dict(duration=duration, shake_pos=0.003 * shake, shake_rot=np.radians(0.3) * shake,
                  shake_seed=int(rng.integers(2**31)), pauses=_pauses(rng, duration, pauses), kind=kind)
    n_ctrl = max(4, int(np.ceil(duration * 1.5)) + 2)

    def angles(n: int, scale: float) -> np.ndarray:
        return rng.normal(0, scale, (n, 3)) * [1.0, 0.6, 0.3]

    if kind == "handheld":
        pos = _walk(rng, lo, hi, n_ctrl, path / (n_ctrl - 1))
        tgt = _walk(rng, llo, lhi, n_ctrl, max(rot_rate * duration / (n_ctrl - 1), 0.05) * 3.0)
        tgt[:, 2] = np.clip(tgt[:, 2], pos[:, 2] - 1.5, pos[:, 2] + 1.0)
        return Trajectory(positions=pos, targets=_far(pos, tgt), angles=angles(n_ctrl, 0.05 * speed), **common)
    if kind == "orbit":
        radius = 0.45 * min(hi[0] - lo[0], hi[1] - lo[1])
        c = (lo + hi) / 2
        sweep = rng.choice([-1, 1]) * min(path / max(radius, 1e-3), 3 * rot_rate * duration, 2 * np.pi)
        a0 = rng.uniform(0, 2 * np.pi)
        a = a0 + sweep * np.linspace(0, 1, n_ctrl)
        pos = np.stack([c[0] + radius * np.cos(a), c[1] + radius * np.sin(a),
                        np.full(n_ctrl, c[2]) + rng.uniform(-0.2, 0.2, n_ctrl) * (hi[2] - lo[2])], axis=1)
        pos = np.clip(pos, lo, hi)
        tgt = centre + rng.normal(0, 0.05, (n_ctrl, 3)) * (lhi - llo)
        tgt[:, 2] = np.clip(tgt[:, 2], pos[:, 2] - 1.5, pos[:, 2] + 0.5)
        return Trajectory(positions=pos, targets=_far(pos, tgt), **common)
    if kind == "forward":
        axis = int(np.argmax((hi - lo)[:2]))
        sign = rng.choice([-1, 1])
        start = (lo + hi) / 2
        start[axis] = lo[axis] if sign > 0 else hi[axis]
        length = min(path, hi[axis] - lo[axis])
        s = np.linspace(0, 1, n_ctrl)
        pos = np.repeat(start[None], n_ctrl, axis=0)
        pos[:, axis] += sign * length * s
        lateral = 1 - axis
        pos[:, lateral] += rng.uniform(-0.5, 0.5, n_ctrl) * (hi[lateral] - lo[lateral]) * 0.5
        pos = np.clip(pos, lo, hi)
        ahead = np.zeros(3)
        ahead[axis] = sign * 4.0
        tgt = pos + ahead + rng.normal(0, 0.6, (n_ctrl, 3)) * [1, 1, 0.3]
        return Trajectory(positions=pos, targets=tgt, angles=angles(n_ctrl, 0.03 * speed), **common)
    if kind == "slider":
        a, b = rng.uniform(lo, hi), rng.uniform(lo, hi)
        d = b - a
        d[2] *= 0.2
        d = d / max(np.linalg.norm(d), 1e-9) * min(path, diag * 0.8)
        a = np.clip((lo + hi) / 2 - d / 2, lo, hi)
        pos = np.linspace(a, np.clip(a + d, lo, hi), 4)
        sideways = np.cross(UP, d)
        view = sideways * rng.choice([-1, 1]) + rng.normal(0, 0.3, 3) * np.linalg.norm(sideways)
        view[2] = -abs(view[2]) * 0.3
        common.update(shake_pos=0.0, shake_rot=0.0)
        return Trajectory(positions=pos, base_rotation=look_at(view[None])[0], **common)
    if kind == "rotation":
        p = rng.uniform(lo, hi)
        pos = np.repeat(p[None], 4, axis=0)
        view = centre - p
        view[2] *= 0.3
        total = rot_rate * duration
        yaw = np.linspace(0, total, n_ctrl) * rng.choice([-1, 1]) + rng.normal(0, 0.1 * total / n_ctrl + 1e-3, n_ctrl)
        pitch = rng.uniform(-0.25, 0.25, n_ctrl) * min(1.0, speed)
        roll = rng.normal(0, 0.05, n_ctrl)
        ang = np.stack([yaw, pitch, roll], axis=1)
        common.update(shake_pos=0.0)
        return Trajectory(positions=pos, base_rotation=look_at(view[None])[0], angles=ang, **common)
    p = rng.uniform(lo, hi)  # shake: nearly in place, strong jitter
    pos = _walk(rng, lo, hi, 4, 0.02 * diag, start=p)
    tgt = np.repeat((centre + rng.normal(0, 0.1, 3) * (lhi - llo))[None], 4, axis=0)
    common.update(shake_pos=0.003 * max(shake, 4.0), shake_rot=np.radians(0.3) * max(shake, 4.0))
    return Trajectory(positions=pos, targets=tgt, **common)


def _far(pos: np.ndarray, tgt: np.ndarray, min_dist: float = 1.0) -> np.ndarray:
    """Look-at targets pushed to at least ``min_dist`` from the camera (no spinning on the spot)."""
    d = tgt - pos
    n = np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    return pos + d * np.maximum(1.0, min_dist / n)


def _pauses(rng: np.random.Generator, duration: float, count: int) -> tuple[tuple[float, float], ...]:
    out = []
    for i in range(count):
        centre = duration * (i + 0.5 + rng.uniform(-0.2, 0.2)) / count
        half = rng.uniform(0.1, 0.3)
        out.append((max(0.0, centre - half), min(duration, centre + half)))
    return tuple(out)
