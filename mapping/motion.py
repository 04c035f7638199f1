"""Constant-velocity motion model (filterpy Kalman filter) that predicts, gates and detects loss.

State (12): position ``p`` (world), velocity ``v``, a rotation error ``dtheta`` and angular
velocity ``w`` (both world-frame rotation vectors). The orientation itself is a nominal rotation
``R`` kept beside the filter: the true orientation is ``exp(dtheta) @ R``; after every predict and
update the error is folded into ``R`` and reset to zero (an error-state filter), so the linear
Kalman filter never sees a rotation far from zero.

Measurements are camera-to-world poses ``T_wc`` (e.g. from the keyframe pose composed with a
pairwise relative pose). ``update`` first gates them by their squared Mahalanobis distance to the
prediction (chi-square, 6 dof); a rejected measurement leaves the state alone, and a run of
rejections (or too long without an accepted one) flags tracking loss, to be cleared by ``reset``
after relocalization.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter
from scipy.stats import chi2

from .sim3 import so3_exp, so3_log


@dataclass(frozen=True)
class MotionConfig:
    """Process noise, default measurement noise, gate and loss criteria."""

    accel_noise: float = 1.0  # m/s^2 (white-noise acceleration spectral density, sqrt)
    angular_accel_noise: float = 1.5  # rad/s^2
    position_sigma: float = 0.02  # m, default measurement noise
    rotation_sigma: float = 0.02  # rad
    initial_velocity_sigma: float = 2.0  # m/s
    initial_angular_velocity_sigma: float = 2.0  # rad/s
    gate_quantile: float = 0.999  # chi-square quantile (6 dof) of the gate
    max_rejections: int = 3  # consecutive rejected measurements -> tracking lost
    max_gap_s: float = 1.0  # seconds without an accepted measurement -> tracking lost


@dataclass(frozen=True)
class GateResult:
    """What ``MotionModel.update`` did with a measurement."""

    accepted: bool
    mahalanobis2: float
    lost: bool


def _cv_blocks(dt: float, q: float) -> tuple[np.ndarray, np.ndarray]:
    """Transition and process noise of a 3D constant-velocity block ``[x(3), xdot(3)]``."""
    F = np.eye(6)
    F[:3, 3:] = np.eye(3) * dt
    Q1 = q**2 * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
    return F, np.kron(Q1, np.eye(3))


class MotionModel:
    """Pose predictor and measurement gate over time (see the module docstring)."""

    def __init__(self, config: MotionConfig = MotionConfig()) -> None:
        self.config = config
        self._kf = KalmanFilter(dim_x=12, dim_z=6)
        H = np.zeros((6, 12))
        H[:3, :3] = np.eye(3)
        H[3:, 6:9] = np.eye(3)
        self._kf.H = H
        self._R = np.eye(3)
        self._t: float | None = None
        self._t_accepted: float | None = None
        self._rejections = 0
        self._gate = float(chi2.ppf(config.gate_quantile, 6))

    @property
    def initialized(self) -> bool:
        return self._t is not None

    @property
    def lost(self) -> bool:
        """Tracking lost: too many rejections in a row, or too long without a measurement."""
        if self._t is None:
            return False
        gap = self._t - (self._t_accepted if self._t_accepted is not None else self._t)
        return self._rejections >= self.config.max_rejections or gap > self.config.max_gap_s

    def reset(self, t: float, T_wc: np.ndarray, velocity: np.ndarray | None = None) -> None:
        """(Re)start at a known pose (the first frame, or after relocalization)."""
        c = self.config
        x = np.zeros(12)
        x[:3] = np.asarray(T_wc)[:3, 3]
        if velocity is not None:
            x[3:6] = velocity
        self._kf.x = x
        self._kf.P = np.diag([c.position_sigma**2] * 3 + [c.initial_velocity_sigma**2] * 3
                             + [c.rotation_sigma**2] * 3 + [c.initial_angular_velocity_sigma**2] * 3)
        self._R = np.asarray(T_wc, dtype=np.float64)[:3, :3].copy()
        self._t = self._t_accepted = float(t)
        self._rejections = 0

    def pose(self) -> np.ndarray:
        """The current estimate as a 4x4 ``T_wc``."""
        T = np.eye(4)
        T[:3, :3] = so3_exp(self._kf.x[6:9]) @ self._R
        T[:3, 3] = self._kf.x[:3]
        return T

    @property
    def velocity(self) -> np.ndarray:
        return self._kf.x[3:6].copy()

    def predict(self, t: float) -> np.ndarray:
        """Advance to time ``t`` (seconds) and return the predicted ``T_wc``."""
        if self._t is None:
            raise RuntimeError("MotionModel.predict before reset: give it a first pose")
        dt = float(t) - self._t
        if dt < 0:
            raise ValueError(f"MotionModel.predict: time went back from {self._t} to {t}")
        Fp, Qp = _cv_blocks(dt, self.config.accel_noise)
        Fr, Qr = _cv_blocks(dt, self.config.angular_accel_noise)
        F, Q = np.zeros((12, 12)), np.zeros((12, 12))
        F[:6, :6], F[6:, 6:] = Fp, Fr
        Q[:6, :6], Q[6:, 6:] = Qp, Qr
        self._kf.predict(F=F, Q=Q)
        self._fold_rotation()
        self._t = float(t)
        return self.pose()

    def _fold_rotation(self) -> None:
        self._R = so3_exp(self._kf.x[6:9]) @ self._R
        self._kf.x[6:9] = 0.0

    def _innovation(self, T_wc: np.ndarray, R_meas: np.ndarray) -> tuple[np.ndarray, float]:
        T = np.asarray(T_wc, dtype=np.float64)
        z = np.concatenate([T[:3, 3], so3_log(T[:3, :3] @ self._R.T)])
        y = z - self._kf.H @ self._kf.x
        S = self._kf.H @ self._kf.P @ self._kf.H.T + R_meas
        return z, float(y @ np.linalg.solve(S, y))

    def _measurement_cov(self, position_sigma: float | None, rotation_sigma: float | None) -> np.ndarray:
        ps = self.config.position_sigma if position_sigma is None else position_sigma
        rs = self.config.rotation_sigma if rotation_sigma is None else rotation_sigma
        return np.diag([ps**2] * 3 + [rs**2] * 3)

    def update(self, T_wc: np.ndarray, position_sigma: float | None = None,
               rotation_sigma: float | None = None) -> GateResult:
        """Gate the measured pose (at the time of the last ``predict``) and fuse it if it passes."""
        if self._t is None:
            raise RuntimeError("MotionModel.update before reset: give it a first pose")
        R_meas = self._measurement_cov(position_sigma, rotation_sigma)
        z, d2 = self._innovation(T_wc, R_meas)
        if d2 > self._gate:
            self._rejections += 1
            return GateResult(False, d2, self.lost)
        self._kf.update(z, R=R_meas)
        self._fold_rotation()
        self._rejections = 0
        self._t_accepted = self._t
        return GateResult(True, d2, self.lost)
