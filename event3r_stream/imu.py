"""IMU samples, the camera-IMU calibration and the IMU noise model: the core inertial types.

Every reader that finds an IMU stream converts it to :class:`ImuSamples`: ``t`` in microseconds in
the events' time base, the accelerometer's specific force in m/s^2 and the gyroscope's angular
rate in rad/s, both in the IMU frame. World convention (the simulator's, and the output of a
gravity-aligned reconstruction): world z up, gravity ``(0, 0, -GRAVITY)``; at rest the
accelerometer reads ``+GRAVITY`` along the world's up axis.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable, Iterable, Sequence

import numpy as np

from .errors import InputError

GRAVITY = 9.81
GRAVITY_W = np.array([0.0, 0.0, -GRAVITY])  # gravity in the world frame (z up)

# An accelerometer whose median |acc| lies in this band reports g, not m/s^2 (at rest 1 g, and
# a hand-held or vehicle IMU averages near 1 g; in m/s^2 the median is near 9.81).
_G_UNITS_BAND = (0.5, 2.0)


def _sample(i: int) -> str:
    return f"sample {i}"


@dataclass(frozen=True, eq=False)
class ImuSamples:
    """Time-sorted IMU samples: ``t`` int64 (N,) us, ``acc`` float64 (N,3) m/s^2, ``gyro`` float64 (N,3) rad/s."""

    t: np.ndarray
    acc: np.ndarray
    gyro: np.ndarray

    @classmethod
    def checked(
        cls,
        t: np.ndarray | Sequence[float],
        acc: np.ndarray | Sequence[Sequence[float]],
        gyro: np.ndarray | Sequence[Sequence[float]],
        source: str,
        place: Callable[[int], str] = _sample,
    ) -> "ImuSamples":
        """Validate raw columns and convert them; bad input raises a one-line :class:`InputError`.

        ``source`` names the file (or packet) and ``place(i)`` the place of sample ``i`` in it
        (``"sample i"`` by default; a text reader passes ``lambda i: f"line {i + 1}"``). Checked:
        shapes (3 columns each), finite values, strictly increasing ``t``, an accelerometer
        in g instead of m/s^2 (by its median norm), and accelerometer and gyroscope swapped
        (gravity's norm in the gyroscope).
        """
        t = np.asarray(t)
        acc, gyro = np.asarray(acc), np.asarray(gyro)
        n = len(t)
        if t.ndim != 1:
            raise InputError(source, f"IMU timestamps have shape {t.shape}, expected (N,)")
        for name, a in (("accelerometer", acc), ("gyroscope", gyro)):
            if a.ndim != 2 or a.shape[1] != 3:
                cols = a.shape[1] if a.ndim == 2 else a.ndim
                raise InputError(source, f"the {name} has {cols} columns, expected 3 (x y z)")
            if len(a) != n:
                raise InputError(source, f"{len(a)} {name} rows for {n} IMU timestamps")
        for name, a in (("t", t), ("accelerometer", acc), ("gyroscope", gyro)):
            if a.dtype.kind not in "iuf":
                raise InputError(source, f"IMU {name} is not numeric (dtype {a.dtype})")
            if a.dtype.kind == "f":
                bad = ~np.isfinite(a.reshape(n, -1)).all(axis=1)
                if bad.any():
                    raise InputError(source, f"IMU {name} is not finite (NaN or inf)", place(int(np.argmax(bad))))
        t = t.astype(np.int64)
        if n > 1:
            back = np.diff(t) <= 0
            if back.any():
                i = int(np.argmax(back)) + 1
                what = "repeated" if t[i] == t[i - 1] else "not increasing"
                raise InputError(source, f"IMU timestamp t={t[i]} us {what} (previous t={t[i - 1]} us)", place(i))
        acc, gyro = acc.astype(np.float64), gyro.astype(np.float64)
        if n:
            median = float(np.median(np.linalg.norm(acc, axis=1)))
            spin = float(np.median(np.linalg.norm(gyro, axis=1)))
            lo, hi = _G_UNITS_BAND
            span = f"{place(0)} to {place(n - 1)}"
            if lo <= median <= hi:
                raise InputError(
                    source,
                    f"the accelerometer reads in g, not m/s^2 (median |acc| = {median:.2f}, "
                    f"expected about {GRAVITY}); multiply it by {GRAVITY}", span)
            if median < lo and 0.7 * GRAVITY < spin < 1.3 * GRAVITY:
                raise InputError(
                    source,
                    f"the accelerometer and gyroscope columns look swapped (median |acc| = {median:.2f}, "
                    f"|gyro| = {spin:.2f}: gravity is in the gyroscope)", span)
        return cls(t, acc, gyro)

    @classmethod
    def empty(cls) -> "ImuSamples":
        """No samples."""
        return cls(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)))

    @classmethod
    def concat(cls, parts: Iterable["ImuSamples"]) -> "ImuSamples":
        """Join time-ordered parts into one (no parts: :meth:`empty`)."""
        parts = [p for p in parts if len(p)]
        if not parts:
            return cls.empty()
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in ("t", "acc", "gyro")))

    def __len__(self) -> int:
        return len(self.t)

    def __getitem__(self, index: slice | np.ndarray) -> "ImuSamples":
        return ImuSamples(self.t[index], self.acc[index], self.gyro[index])

    def window(self, t0_us: int, t1_us: int) -> "ImuSamples":
        """Samples with ``t0_us <= t < t1_us`` (views, no copy)."""
        i0, i1 = np.searchsorted(self.t, [t0_us, t1_us], side="left")
        return self[int(i0):int(i1)]

    def shifted(self, offset_us: int) -> "ImuSamples":
        """The same samples with ``offset_us`` added to every timestamp."""
        return ImuSamples(self.t + np.int64(offset_us), self.acc, self.gyro)

    @property
    def span_us(self) -> int:
        """Last minus first timestamp (0 for fewer than two samples)."""
        return int(self.t[-1] - self.t[0]) if len(self) > 1 else 0

    @property
    def rate_hz(self) -> float:
        """Mean sample rate (0 for fewer than two samples)."""
        return (len(self) - 1) / (self.span_us * 1e-6) if self.span_us else 0.0


@dataclass(frozen=True, eq=False)
class ImuCalibration:
    """Camera-IMU calibration: ``T_cam_imu`` maps IMU-frame points to the camera frame;
    ``time_offset_us`` is added to IMU stamps to put them in the events' time base.

    Default (no calibration in the file, no flags): identity and 0.
    """

    T_cam_imu: np.ndarray = field(default_factory=lambda: np.eye(4))
    time_offset_us: int = 0

    def __post_init__(self) -> None:
        T = np.asarray(self.T_cam_imu, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"T_cam_imu has shape {T.shape}, expected (4, 4)")
        object.__setattr__(self, "T_cam_imu", T)
        object.__setattr__(self, "time_offset_us", int(self.time_offset_us))

    @property
    def is_default(self) -> bool:
        """True for identity and a zero offset."""
        return self.time_offset_us == 0 and bool(np.array_equal(self.T_cam_imu, np.eye(4)))


@dataclass(frozen=True)
class ImuNoise:
    """Kalibr's IMU noise model (continuous-time densities) and the sample rate.

    Per sample at ``dt = 1 / rate_hz`` the white noise has sigma ``density / sqrt(dt)`` and the
    bias takes a random-walk step of sigma ``random_walk * sqrt(dt)``.

    Defaults: a MEMS IMU of the DAVIS class. They are Kalibr's figures for the ADIS16448 of
    EuRoC (2.0e-3, 1.7e-4, 3.0e-3, 2.0e-5), the best-known published calibration of a MEMS IMU,
    and the same order as the MPU-6150 of the DAVIS 240C/346 (datasheet white noise 3.9e-3
    m/s^2/sqrt(Hz) and 8.7e-5 rad/s/sqrt(Hz)); a real DAVIS is sampled at 1 kHz.
    """

    accelerometer_noise_density: float = 2.0e-3  # m/s^2/sqrt(Hz)
    gyroscope_noise_density: float = 1.7e-4  # rad/s/sqrt(Hz)
    accelerometer_random_walk: float = 3.0e-3  # m/s^3/sqrt(Hz)
    gyroscope_random_walk: float = 2.0e-5  # rad/s^2/sqrt(Hz)
    rate_hz: float = 1000.0

    def scaled(self, factor: float) -> "ImuNoise":
        """All four densities times ``factor`` (same rate)."""
        return replace(
            self,
            accelerometer_noise_density=self.accelerometer_noise_density * factor,
            gyroscope_noise_density=self.gyroscope_noise_density * factor,
            accelerometer_random_walk=self.accelerometer_random_walk * factor,
            gyroscope_random_walk=self.gyroscope_random_walk * factor,
        )
