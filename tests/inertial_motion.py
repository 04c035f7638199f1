"""An analytic camera motion and its exact IMU readings, for the inertial tests.

The camera (= IMU) moves on ``p(t) = (r cos wt, r sin wt, h sin 2t)`` while its orientation turns
about the world z axis at the rate ``w`` and rocks about its own x axis (``a sin 3t``): position,
velocity, acceleration, orientation and angular rate are all closed-form, so the specific force
and gyro readings are exact.
"""

from __future__ import annotations

import numpy as np

from event3r_stream.imu import GRAVITY_W, ImuNoise, ImuSamples
from event3r_stream.mapping.sim3 import so3_exp

R_W, W, H, ROCK = 1.5, 0.6, 0.3, 0.2
BASE = np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])  # camera looking along world x, z up


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def pose(t: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = _rz(W * t) @ BASE @ so3_exp(np.array([ROCK * np.sin(3 * t), 0, 0]))
    T[:3, 3] = [R_W * np.cos(W * t), R_W * np.sin(W * t), H * np.sin(2 * t)]
    return T


def velocity(t: float) -> np.ndarray:
    return np.array([-R_W * W * np.sin(W * t), R_W * W * np.cos(W * t), 2 * H * np.cos(2 * t)])


def _acc_w(t: float) -> np.ndarray:
    return np.array([-R_W * W * W * np.cos(W * t), -R_W * W * W * np.sin(W * t), -4 * H * np.sin(2 * t)])


def _gyro(t: float) -> np.ndarray:
    """Body angular rate: R = Rz(wt) BASE Rx(a sin 3t) -> w_b = Rx^T BASE^T (0,0,w) + (3a cos 3t, 0, 0)."""
    Rx = so3_exp(np.array([ROCK * np.sin(3 * t), 0, 0]))
    return Rx.T @ BASE.T @ np.array([0, 0, W]) + np.array([3 * ROCK * np.cos(3 * t), 0, 0])


def imu(duration: float, rate_hz: float = 1000.0, bias: np.ndarray | None = None,
        noise: ImuNoise | None = None, seed: int = 0) -> ImuSamples:
    """Readings from t = 0 to ``duration``: exact, plus a constant ``bias`` [acc, gyro] and the
    white noise of ``noise``'s densities."""
    t = np.arange(0.0, duration, 1.0 / rate_hz)
    b = np.zeros(6) if bias is None else np.asarray(bias)
    acc = np.stack([pose(s)[:3, :3].T @ (_acc_w(s) - GRAVITY_W) for s in t]) + b[:3]
    gyro = np.stack([_gyro(s) for s in t]) + b[3:]
    if noise is not None:
        rng = np.random.default_rng(seed)
        acc += rng.normal(size=acc.shape) * noise.accelerometer_noise_density * np.sqrt(rate_hz)
        gyro += rng.normal(size=gyro.shape) * noise.gyroscope_noise_density * np.sqrt(rate_hz)
    return ImuSamples(np.round(t * 1e6).astype(np.int64), acc, gyro)


def wall(n: int = 6000, seed: int = 0) -> np.ndarray:
    """Points on a cylinder around the circle (radius 4-6 m, 1.5 m below to 2.5 m above): the
    camera, looking outwards, always sees them."""
    rng = np.random.default_rng(seed)
    ang, rad, h = rng.uniform(0, 2 * np.pi, n), rng.uniform(4, 6, n), rng.uniform(-1.5, 2.5, n)
    return np.stack([rad * np.cos(ang), rad * np.sin(ang), h], 1)
