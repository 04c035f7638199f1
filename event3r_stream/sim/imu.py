"""A simulated IMU on a camera trajectory: specific force and body rates, plus Kalibr's noise.

The IMU frame is the camera frame (``T_cam_imu`` identity). With ``R_wc`` the camera-to-world
rotation, ``a_w`` the camera's acceleration in the world and ``g_w = (0, 0, -GRAVITY)``:

    acc  = R_wc^T (a_w - g_w) + b_a + n_a        gyro = omega_body + b_g + n_g

``omega_body`` is the angular rate in the camera frame (``R_wc^T dR_wc/dt = [omega_body]x``). The
derivatives come from central differences of :meth:`Trajectory.poses_at` at a 0.1 ms step,
taken along the path and in the shake's time separately (the chain rule through the pauses'
time warp, whose derivatives are exact), so they are accurate to about 1e-6 relative.

Noise (:class:`~event3r_stream.imu.ImuNoise`, per sample at ``dt = 1/rate_hz``): white noise of
sigma ``density / sqrt(dt)``; the bias starts at a constant drawn per axis with sigma
``ACC_BIAS_SIGMA`` / ``GYRO_BIAS_SIGMA`` and then random-walks by ``random_walk * sqrt(dt)`` per
sample.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from ..imu import GRAVITY_W, ImuNoise, ImuSamples
from .motion import Trajectory

# Turn-on bias of a consumer MEMS IMU after factory calibration: about 10 mg and 0.5 deg/s.
ACC_BIAS_SIGMA = 0.1  # m/s^2, per axis
GYRO_BIAS_SIGMA = 0.01  # rad/s, per axis
_STEP_S = 1e-4  # finite-difference step
_BLOCK = 20000  # samples differentiated at once (bounded memory)


def imu_times_us(t0: float, t1: float, rate_hz: float) -> np.ndarray:
    """Sample stamps (int64 us) from ``t0`` to ``t1`` seconds (both included when on the grid)."""
    n = int(np.floor((t1 - t0) * rate_hz + 1e-9)) + 1
    return int(round(t0 * 1e6)) + np.round(np.arange(n) * (1e6 / rate_hz)).astype(np.int64)


def true_motion(trajectory: Trajectory, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free ``(specific force (N,3) m/s^2, body rate (N,3) rad/s)`` at ``t`` seconds."""
    t = np.asarray(t, dtype=np.float64)
    s = trajectory.progress(t)
    ds, dds = trajectory.progress_rate(t)
    h = _STEP_S

    def at(k: float, along: float = 1.0) -> np.ndarray:
        # the pose a step k*h along the direction (ds, 1) of (path fraction, time)
        return trajectory.poses_at(s + k * h * ds * along, t + k * h * along, extrapolate=True)

    here, ahead, behind = at(0), at(1), at(-1)
    p0, p1, pm = here[:, :3, 3], ahead[:, :3, 3], behind[:, :3, 3]
    # d2/dt2 p(s(t), t) = the second derivative along (ds, 1) + dp/ds * d2s/dt2
    delta = 1e-6
    dp_ds = (trajectory.poses_at(s + delta, t, extrapolate=True)[:, :3, 3]
             - trajectory.poses_at(s - delta, t, extrapolate=True)[:, :3, 3]) / (2 * delta)
    a_w = (p1 - 2 * p0 + pm) / h**2 + dp_ds * dds[:, None]
    R = here[:, :3, :3]
    force = np.einsum("nji,nj->ni", R, a_w - GRAVITY_W)
    rel = np.einsum("nji,njk->nik", behind[:, :3, :3], ahead[:, :3, :3])  # R(t-h)^T R(t+h)
    rate_b = Rotation.from_matrix(rel).as_rotvec() / (2 * h)
    # rel is the rotation over 2h expressed in the frame at t-h; bring it to the frame at t
    half = Rotation.from_matrix(np.einsum("nji,njk->nik", here[:, :3, :3], behind[:, :3, :3]))
    return force, half.apply(rate_b)


def simulate_imu(trajectory: Trajectory, noise: ImuNoise, seed: int, t0: float = 0.0,
                 t1: float | None = None, acc_bias_sigma: float = ACC_BIAS_SIGMA,
                 gyro_bias_sigma: float = GYRO_BIAS_SIGMA) -> tuple[ImuSamples, np.ndarray]:
    """IMU samples at ``noise.rate_hz`` from ``t0`` to ``t1`` seconds (default: the duration).

    Returns the samples (``t`` in us, the events' time base) and the true biases per sample
    ``(N, 6)`` ``[acc, gyro]``. Deterministic for ``seed`` (its own random stream: the events
    drawn from the same seed do not change).
    """
    t1 = trajectory.duration if t1 is None else t1
    t_us = imu_times_us(t0, t1, noise.rate_hz)
    n = len(t_us)
    parts = [true_motion(trajectory, t_us[a:a + _BLOCK] * 1e-6) for a in range(0, n, _BLOCK)]
    force = np.concatenate([p[0] for p in parts]) if parts else np.zeros((0, 3))
    rate = np.concatenate([p[1] for p in parts]) if parts else np.zeros((0, 3))
    rng = np.random.default_rng([seed, 0x1A1])
    dt = 1.0 / noise.rate_hz
    b0 = rng.normal(0.0, 1.0, 6) * np.repeat([acc_bias_sigma, gyro_bias_sigma], 3)
    walk = rng.normal(0.0, 1.0, (n, 6)) * np.repeat(
        [noise.accelerometer_random_walk, noise.gyroscope_random_walk], 3) * np.sqrt(dt)
    walk[0] = 0.0
    bias = b0 + np.cumsum(walk, axis=0)
    white = rng.normal(0.0, 1.0, (n, 6)) * np.repeat(
        [noise.accelerometer_noise_density, noise.gyroscope_noise_density], 3) / np.sqrt(dt)
    samples = ImuSamples(t_us, force + bias[:, :3] + white[:, :3], rate + bias[:, 3:] + white[:, 3:])
    return samples, bias
