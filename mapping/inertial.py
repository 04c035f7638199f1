"""Inertial measurements between keyframes: gtsam preintegration, the visual-inertial
initialisation, and the IMU terms of the keyframe bundle adjustment.

* **Preintegration** (:class:`Inertial`): gtsam's combined preintegration (velocity and bias
  states, bias random walk inside the factor) of the samples between two times, each sample held
  until the next (the first interval starts at the sample before ``t0``). The camera is gtsam's
  body and the IMU its sensor (``body_P_sensor = T_cam_imu``), so states are camera poses.
* **Initialisation** (:func:`initialise`, after Qin & Shen, VINS-Mono 2018): the gyroscope bias
  from the keyframes' visual rotations, then one linear least-squares solve for the keyframes'
  velocities, gravity and the visual map's metric scale, refined on the sphere ``|g| = 9.81``.
  The result is the similarity that makes the visual world metric and gravity-aligned. Where
  its scale's standard error is large, the odometry searches the scale about it with the tracks
  and the IMU in one adjustment (``Odometry._search_scale``, :func:`profile_minimum`): the linear
  solve takes the visual positions as exact, and their errors bias its scale low.
* **Windows between keyframes** (:func:`place_windows`): their PnP poses and IMU factors from
  each to the next, between two keyframes' solved states (:class:`NavPoint`).
* **Bundle terms** (:class:`InertialTerms`): ``CombinedImuFactor`` between consecutive keyframes
  (a bias random-walk factor and loose velocity priors where the IMU has a gap), priors on the
  velocity and bias of keyframes held fixed, read back after the solve.
"""

from __future__ import annotations

import bisect
import logging
from dataclasses import dataclass, field
from functools import partial
from typing import Callable

import gtsam
import numpy as np

from ..imu import GRAVITY, ImuCalibration, ImuNoise, ImuSamples
from .sim3 import so3_exp, so3_log

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class InertialConfig:
    """``[frontend.inertial]``: the IMU's use in the odometry."""

    enabled: bool = True  # use the recording's IMU when it has one
    noise: ImuNoise = field(default_factory=ImuNoise)
    noise_inflation: float = 2.0  # sigmas used = the noise model's times this (unmodelled errors)
    visual_pixel_sigma: float = 12.0  # a track observation's pixel sigma in the adjustments with the IMU: a
    # track's errors are correlated along it (drift), so hundreds counted as independent 1 px ones outweigh the IMU
    init_frames: int = 5  # poses of one map (keyframes, and tracked windows if init_frame_gap_s allows) before it is tried
    init_min_span_s: float = 0.45  # ... spanning at least this long
    init_frame_gap_s: float = 0.25  # ... at least this far apart (tracked windows' PnP poses are noisier than keyframes)
    init_max_frames: int = 40  # the initialisation looks at the last this many
    init_solve_gap_s: float = 0.2  # the scale and gravity are solved on frames at least this far apart (0: all)
    init_position_sigma: float = 0.01  # noise of the initialisation's position equations (m)
    init_velocity_sigma: float = 0.01  # ... of its velocity equations (m/s)
    gauge_tilt_sigma: float = 0.05  # the rotation prior (rad) of the one keyframe holding the whole map in the search, the start's
    # adjustment and the refinements: the IMU refines gravity's direction (yaw stays held)
    refine_keyframes: int = 10  # after it, the whole map is adjusted at each of this many keyframes
    max_gravity_error: float = 0.2  # the unconstrained gravity's norm within this share of 9.81
    max_scale_error: float = 0.1  # the linear solve's scale is taken where its standard error is under this share (else searched)
    search_scale_error: float = 0.1  # the scale search's (the whole map adjusted with the IMU) standard error in log must be under this
    search_from_error: float = 1.0  # ... which starts from the linear solve's scale when its standard error is under this share
    search_pixel_sigma: float = 3.0  # ... a track observation's pixel sigma in it
    search_step: float = 1.15  # ... its step (a factor on the scale)
    search_keyframes: int = 5  # ... made on maps of at least this many keyframes (fewer hold too little shape)
    search_landmarks: int = 300  # ... the landmarks in it (the longest tracks)
    search_iterations: int = 5  # ... Levenberg-Marquardt iterations at each scale (from a consistent map: few are needed)
    search_backoff_s: float = 0.1  # ... after a map's n-th search that could not tell, none for n times this (s)
    init_agreement: float = 0.05  # accepted once two tries in a row agree on the scale within this share
    final_start: bool = True  # at the stream's end, a world never made metric: one last try, no agreement asked
    final_scale_error: float = 0.25  # ... its scale search's standard error (in log) under this
    max_acc_bias: float = 1.5  # an accelerometer bias found larger (m/s^2): too little excitation yet
    max_gap_s: float = 0.05  # a longer stretch without samples breaks preintegration
    rest_gyro: float = 0.03  # at rest (a held window keeps its pose): mean gyro rate under this (rad/s)
    rest_acc_std: float = 0.2  # ... and the accelerometer's spread under this (m/s^2)
    bias_acc_sigma: float = 0.2  # prior sigma of the accelerometer bias at initialisation (m/s^2)
    bias_gyro_sigma: float = 0.05  # ... of the gyroscope bias (rad/s)
    fixed_velocity_sigma: float = 0.05  # velocity prior of a keyframe held fixed (m/s)
    fixed_bias_sigma: float = 0.02  # bias prior of a keyframe held fixed (m/s^2 and rad/s)
    loose_velocity_sigma: float = 10.0  # a velocity no IMU factor reaches (m/s)
    rotation_prior: bool = True  # the gyro's turn as a prior on PnP's rotation and, before the initialisation, the keyframes'
    rotation_rate_sigma: float = 0.02  # ... its sigma per second of the turn (rad/s: an unknown bias of that size)
    smooth_windows: bool = True  # without the initialisation, the end smooths the windows' positions with the IMU
    smooth_position_sigma: float = 0.01  # ... a visually placed window's position error there, in scene depths
    smooth_max_span_s: float = 10.0  # ... over stretches this long at most (one scale, gravity and bias each)
    smooth_min_windows: int = 10  # ... holding at least this many visually placed windows
    smooth_max_scale_error: float = 0.5  # ... whose scale's standard error is under this share
    smooth_held_tolerance: float = 0.5  # ... else solved at held scales, taken where their positions agree within
    # this share of the position sigma (a camera that does not accelerate; 0: never)
    fit_gyro_bias: bool = True  # before the initialisation, the gyro bias fitted to the bearings' rotations while a
    bias_fit_s: float = 2.0  # map waits for parallax (a prior of rotation_rate_sigma), over this many seconds of them,
    bias_fit_min_s: float = 0.5  # used once the wait has lasted this long (a translating camera starts its map sooner)


def bias_vector(b: gtsam.imuBias.ConstantBias) -> np.ndarray:
    """``[acc (3), gyro (3)]``."""
    return np.concatenate([b.accelerometer(), b.gyroscope()])


def make_bias(v: np.ndarray) -> gtsam.imuBias.ConstantBias:
    v = np.asarray(v, dtype=np.float64)
    return gtsam.imuBias.ConstantBias(v[:3], v[3:])


class Inertial:
    """A buffer of IMU samples (the events' time base) and their preintegration between times."""

    def __init__(self, calibration: ImuCalibration = ImuCalibration(), config: InertialConfig = InertialConfig(),
                 keep_s: float = 60.0):
        self.calibration = calibration
        self.config = config
        self.keep_us = int(keep_s * 1e6)
        self._parts: list[ImuSamples] = []
        self._samples = ImuSamples.empty()
        n = config.noise
        k = config.noise_inflation
        p = gtsam.PreintegrationCombinedParams.MakeSharedU(GRAVITY)
        p.setAccelerometerCovariance(np.eye(3) * (k * n.accelerometer_noise_density) ** 2)
        p.setGyroscopeCovariance(np.eye(3) * (k * n.gyroscope_noise_density) ** 2)
        p.setIntegrationCovariance(np.eye(3) * 1e-8)
        p.setBiasAccCovariance(np.eye(3) * (k * n.accelerometer_random_walk) ** 2)
        p.setBiasOmegaCovariance(np.eye(3) * (k * n.gyroscope_random_walk) ** 2)
        p.setBodyPSensor(gtsam.Pose3(calibration.T_cam_imu))
        self.params = p

    # --- samples ---------------------------------------------------------------------------

    def add(self, samples: ImuSamples) -> None:
        """Append samples (camera time is ``t + time_offset_us``); older ones beyond ``keep_s`` go."""
        if len(samples):
            self._parts.append(samples.shifted(self.calibration.time_offset_us))

    @property
    def samples(self) -> ImuSamples:
        if self._parts:
            self._samples = ImuSamples.concat([self._samples, *self._parts])
            self._parts = []
            if len(self._samples) and self._samples.t[-1] - self._samples.t[0] > self.keep_us:
                self._samples = self._samples.window(int(self._samples.t[-1]) - self.keep_us, int(self._samples.t[-1]) + 1)
        return self._samples

    def __len__(self) -> int:
        return len(self.samples)

    def covers(self, t0_s: float, t1_s: float) -> bool:
        """True when samples reach from ``t0_s`` to ``t1_s`` with no gap over ``max_gap_s``."""
        s = self.samples
        t0, t1 = int(round(t0_s * 1e6)), int(round(t1_s * 1e6))
        if not len(s) or s.t[0] > t0 + self.config.max_gap_s * 1e6 or s.t[-1] < t1 - self.config.max_gap_s * 1e6:
            return False
        i0 = max(int(np.searchsorted(s.t, t0, side="right")) - 1, 0)
        i1 = int(np.searchsorted(s.t, t1, side="left"))
        t = s.t[i0:i1]  # from the sample held at t0, unclipped: a span inside a gap is not covered
        edges = np.concatenate([[min(t0, t[0]) if len(t) else t0], t, [t1]])
        return bool(np.diff(edges).max() <= self.config.max_gap_s * 1e6)

    def stationary(self, t0_s: float, t1_s: float, gyro_bias: np.ndarray) -> bool:
        """True when the samples of ``[t0, t1]`` say the sensor is at rest: the gyro (less its
        bias) near zero and the accelerometer steady (a pause: no events, and no motion)."""
        s = self.samples.window(int(round(t0_s * 1e6)), int(round(t1_s * 1e6)))
        if len(s) < 5:
            return False
        c = self.config
        rate = np.linalg.norm(s.gyro.mean(axis=0) - gyro_bias)
        return bool(rate < c.rest_gyro and s.acc.std(axis=0).max() < c.rest_acc_std)

    # --- preintegration --------------------------------------------------------------------

    def preintegrate(self, t0_s: float, t1_s: float, bias: np.ndarray | None = None
                     ) -> gtsam.PreintegratedCombinedMeasurements:
        """The samples between ``t0_s`` and ``t1_s`` preintegrated about ``bias`` ([acc, gyro])."""
        pim = gtsam.PreintegratedCombinedMeasurements(self.params, make_bias(np.zeros(6) if bias is None else bias))
        for acc, gyro, dt in self.held(t0_s, t1_s):
            pim.integrateMeasurement(acc, gyro, dt)
        return pim

    def rotation(self, t0_s: float, t1_s: float, gyro_bias: np.ndarray | None = None) -> np.ndarray:
        """``R_01`` of the camera from the gyroscope alone (camera at ``t1`` in the frame at ``t0``)."""
        bg = np.zeros(3) if gyro_bias is None else np.asarray(gyro_bias)
        _, gyro, dt = self.held_arrays(t0_s, t1_s)
        R_ci = self.calibration.T_cam_imu[:3, :3]
        if not len(dt):
            return np.eye(3)
        return R_ci @ _ordered_product((gyro - bg) * dt[:, None]) @ R_ci.T

    def rotation_sigma(self, t0_s: float, t1_s: float) -> float:
        """The per-axis sigma (rad) of :meth:`rotation` over ``[t0, t1]``: the gyro's white noise
        (inflated) and a bias error of ``rotation_rate_sigma``."""
        c, dt = self.config, max(t1_s - t0_s, 0.0)
        white = c.noise_inflation * c.noise.gyroscope_noise_density
        return float(np.sqrt(white ** 2 * dt + (c.rotation_rate_sigma * dt) ** 2))

    def held(self, t0_s: float, t1_s: float) -> list[tuple[np.ndarray, np.ndarray, float]]:
        """``(acc, gyro, dt)`` of each sample held over its share of ``[t0, t1]``."""
        return list(zip(*self.held_arrays(t0_s, t1_s)))

    def held_arrays(self, t0_s: float, t1_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`held` as arrays: acc (N,3), gyro (N,3), dt (N,) in seconds."""
        s = self.samples
        t0, t1 = int(round(t0_s * 1e6)), int(round(t1_s * 1e6))
        if t1 <= t0 or not len(s):
            return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0)
        i0 = max(int(np.searchsorted(s.t, t0, side="right")) - 1, 0)
        i1 = int(np.searchsorted(s.t, t1, side="left"))
        idx = np.arange(i0, max(i1, i0 + 1))
        start = np.maximum(s.t[idx], t0)
        end = np.minimum(np.append(s.t[idx[1:]], t1), t1)
        dt = (end - start) * 1e-6
        keep = dt > 0
        return s.acc[idx][keep], s.gyro[idx][keep], dt[keep]


def _ordered_product(rotvecs: np.ndarray) -> np.ndarray:
    """``Exp(w_0) Exp(w_1) ... Exp(w_n)`` of rotation vectors (N, 3): one batched ``so3_exp``,
    then the ordered product pairwise (log2 N batched matrix products)."""
    M = so3_exp(rotvecs).reshape(-1, 3, 3)
    while len(M) > 1:
        even = len(M) - len(M) % 2
        M = np.concatenate([M[0:even:2] @ M[1:even:2], M[even:]])
    return M[0]


# --- initialisation -------------------------------------------------------------------------


@dataclass(frozen=True)
class Initialisation:
    """The visual-inertial initialisation's result: the world similarity ``x -> scale * R x``
    that makes the visual world metric and gravity-aligned, and the keyframes' states in it."""

    R: np.ndarray  # (3,3): visual world -> gravity-aligned world (z up)
    scale: float  # metres per visual unit
    velocities: dict[int, np.ndarray]  # keyframe -> velocity in the aligned world (m/s)
    bias: np.ndarray  # [acc, gyro]
    gravity_error: float  # | |g| estimated freely / 9.81 - 1 |
    scale_sigma: float  # the scale's standard error over the scale (the stated noise, inflated by the fit's residual)
    method: str = "linear"  # what found the scale: "linear" (this solve) or "search" (the odometry's, with the tracks)


def gyro_bias(inertial: Inertial, times: list[float], R_wc: list[np.ndarray], iterations: int = 4) -> np.ndarray:
    """The gyroscope bias that best explains the keyframes' visual rotations (:class:`GyroBiasFit`
    on each consecutive pair)."""
    fit = GyroBiasFit(inertial)
    for t0, t1, Ri, Rj in zip(times[:-1], times[1:], R_wc[:-1], R_wc[1:]):
        fit.add(t0, t1, Ri.T @ Rj)
    return fit.solve(iterations)


class GyroBiasFit:
    """The gyroscope bias from visual rotations between pairs of times: Gauss-Newton on each
    pair's gyro-only rotation, linearised in the bias once (numeric Jacobian about zero, as
    VINS-Mono does with the preintegration's), so each pair is integrated four times, when added.
    ``prior_sigma`` (rad/s): a zero-mean prior on the bias, each pair's rotation held at
    ``sigma`` (rad)."""

    def __init__(self, inertial: Inertial, prior_sigma: float = np.inf):
        self.inertial = inertial
        self.prior_sigma = prior_sigma
        self._pairs: list[tuple[float, np.ndarray, np.ndarray, np.ndarray, float]] = []  # (t1, R0, J, visual, sigma)

    def add(self, t0: float, t1: float, R_01: np.ndarray, sigma: float = 1.0) -> None:
        """A visual rotation ``R_01`` (the camera at ``t1`` in its frame at ``t0``)."""
        h = 1e-4
        R0 = self.inertial.rotation(t0, t1)
        J = np.stack([so3_log(R0.T @ self.inertial.rotation(t0, t1, d)) / h for d in np.eye(3) * h], axis=1)
        self._pairs.append((t1, R0, J, np.asarray(R_01), sigma))

    def forget_before(self, t: float) -> None:
        """Drop the pairs that end before ``t``."""
        self._pairs = [p for p in self._pairs if p[0] >= t]

    def solve(self, iterations: int = 4) -> np.ndarray:
        """The bias (3,) in the IMU frame (zero without pairs)."""
        if not self._pairs:
            return np.zeros(3)
        w = np.repeat([1.0 / s for *_, s in self._pairs], 3)
        A = -np.concatenate([J for _, _, J, _, _ in self._pairs]) * w[:, None]  # d r / d bg to first order
        if np.isfinite(self.prior_sigma):
            A = np.vstack([A, np.eye(3) / self.prior_sigma])
        bg = np.zeros(3)
        for _ in range(iterations):
            r = np.concatenate([so3_log((R @ so3_exp(J @ bg)).T @ V) for _, R, J, V, _ in self._pairs]) * w
            if np.isfinite(self.prior_sigma):
                r = np.concatenate([r, bg / self.prior_sigma])
            step = np.linalg.lstsq(A, -r, rcond=None)[0]
            bg = bg + step
            if np.linalg.norm(step) < 1e-6:
                break
        return bg


def tangent_basis(g: np.ndarray) -> np.ndarray:
    a = g / np.linalg.norm(g)
    tmp = np.array([1.0, 0, 0]) if abs(a[0]) < 0.9 else np.array([0, 0, 1.0])
    b1 = np.cross(a, tmp)
    b1 /= np.linalg.norm(b1)
    return np.stack([b1, np.cross(a, b1)], axis=1)


def _solve(pims: list, centres: list[np.ndarray], R_wc: list[np.ndarray], g_fixed: np.ndarray | None,
           basis: np.ndarray | None, acc_jacobians: list[tuple[np.ndarray, np.ndarray]] | None = None,
           acc_prior: tuple[np.ndarray, float] | None = None, sigmas: tuple[float, float] = (1.0, 1.0)) -> np.ndarray:
    """Weighted linear least squares for ``[v_0..v_n, g or dg (3 or 2), s]`` and, with
    ``acc_jacobians`` (the preintegrated position and velocity's derivatives in the accelerometer
    bias), a correction of that bias (3) last, held towards zero by ``acc_prior`` (the current
    bias, its prior sigma). ``sigmas``: of the position and velocity equations (see
    :func:`initialise`). Returns the solution and the scale's standard error."""
    n = len(centres)
    ng = 3 if g_fixed is None else 2
    nb = 0 if acc_jacobians is None else 3
    rows, rhs = [], []
    for i, pim in enumerate(pims):
        dt = pim.deltaTij()
        R = R_wc[i]
        A = np.zeros((6, 3 * n + ng + 1 + nb))
        s_col = 3 * n + ng
        b = np.zeros(6)
        # s (c_j - c_i) - v_i dt - 1/2 g dt^2 = R_i dp
        A[:3, 3 * i:3 * i + 3] = -dt * np.eye(3)
        A[:3, s_col] = centres[i + 1] - centres[i]
        b[:3] = R @ pim.deltaPij()
        # v_j - v_i - g dt = R_i dv
        A[3:, 3 * i:3 * i + 3] = -np.eye(3)
        A[3:, 3 * (i + 1):3 * (i + 1) + 3] = np.eye(3)
        b[3:] = R @ pim.deltaVij()
        G = np.vstack([-0.5 * dt * dt * np.eye(3), -dt * np.eye(3)])
        if g_fixed is None:
            A[:, 3 * n:3 * n + 3] = G
        else:
            A[:, 3 * n:3 * n + 2] = G @ basis
            b -= G @ g_fixed
        if acc_jacobians is not None:
            Jp, Jv = acc_jacobians[i]
            A[:3, s_col + 1:] = -R @ Jp
            A[3:, s_col + 1:] = -R @ Jv
        w = np.repeat([1.0 / sigmas[0], 1.0 / sigmas[1]], 3)[:, None]
        rows.append(A * w)
        rhs.append(b * w[:, 0])
    if acc_prior is not None and nb:
        ba, sigma = acc_prior
        P = np.zeros((3, rows[0].shape[1]))
        P[:, -3:] = np.eye(3) / sigma
        rows.append(P)
        rhs.append(-np.asarray(ba) / sigma)
    A, b = np.vstack(rows), np.concatenate(rhs)
    scale = np.maximum(np.linalg.norm(A, axis=0), 1e-12)
    x = np.linalg.lstsq(A / scale, b, rcond=None)[0] / scale
    # the scale's standard error, the stated sigmas inflated by the fit's own residual
    dof = max(A.shape[0] - A.shape[1], 1)
    chi2 = float(np.sum((A @ x - b) ** 2)) / dof
    cov = np.linalg.pinv((A / scale).T @ (A / scale)) / np.outer(scale, scale)
    return x, float(np.sqrt(max(chi2, 1.0) * max(cov[3 * n + ng, 3 * n + ng], 0.0)))


def gravity_alignment(g: np.ndarray) -> np.ndarray:
    """The smallest rotation taking the direction of ``g`` to ``(0, 0, -1)``."""
    a = g / np.linalg.norm(g)
    down = np.array([0.0, 0.0, -1.0])
    axis = np.cross(a, down)
    s, c = np.linalg.norm(axis), float(a @ down)
    if s < 1e-9:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    return so3_exp(axis / s * np.arctan2(s, c))


def initialise(inertial: Inertial, ids: list[int], times: list[float], T_wc: list[np.ndarray]
               ) -> Initialisation | None:
    """Gyroscope bias, gravity, metric scale and velocities from keyframes of one visual map.

    ``T_wc``: the keyframes' camera-to-world poses in the visual world (arbitrary scale and
    orientation). With the camera as body, preintegration gives between keyframes ``i`` and ``j``::

        s c_j = s c_i + v_i dt + g dt^2 / 2 + R_i dp_ij
        v_j   = v_i + g dt + R_i dv_ij

    linear in the velocities, gravity and scale ``s``. Returns None when the IMU does not cover
    the keyframes, the scale is not positive, or the free gravity's norm is off by more than
    ``max_gravity_error`` (too little excitation or a wrong visual map).
    """
    c = inertial.config
    if len(ids) < 3 or not all(inertial.covers(t0, t1) for t0, t1 in zip(times[:-1], times[1:])):
        return None
    all_times = list(times)
    keep = _spaced(times, c.init_solve_gap_s)
    if len(keep) < 3:
        return None
    times, T_wc = [times[i] for i in keep], [T_wc[i] for i in keep]
    R_wc = [np.asarray(T)[:3, :3] for T in T_wc]
    centres = [np.asarray(T)[:3, 3] for T in T_wc]
    bg = gyro_bias(inertial, times, R_wc)
    pims = [inertial.preintegrate(t0, t1, np.concatenate([np.zeros(3), bg])) for t0, t1 in zip(times[:-1], times[1:])]
    n = len(times)
    x, _ = _solve(pims, centres, R_wc, None, None, sigmas=(c.init_position_sigma, c.init_velocity_sigma))
    g, s = x[3 * n:3 * n + 3], x[3 * n + 3]
    gravity_error = abs(float(np.linalg.norm(g)) / GRAVITY - 1.0)
    if not (s > 0 and np.isfinite(s)) or gravity_error > c.max_gravity_error:
        return None
    # on |g| = 9.81, with the accelerometer bias (numeric derivatives of the preintegration):
    # a bias of 0.05 m/s^2 against a hand-held camera's 0.5 m/s^2 would cost 5% of the scale
    ba = np.zeros(3)
    for it in range(3):
        bias = np.concatenate([ba, bg])
        if it:  # about the bias found (the first pass reuses the zero-bias preintegration)
            pims = [inertial.preintegrate(t0, t1, bias) for t0, t1 in zip(times[:-1], times[1:])]
        jac = [acc_jacobian(pim, bias) for pim in pims]
        g0 = GRAVITY * g / np.linalg.norm(g)
        B = tangent_basis(g0)
        x, s_sigma = _solve(pims, centres, R_wc, g0, B, jac, (ba, c.bias_acc_sigma),
                            (c.init_position_sigma, c.init_velocity_sigma))
        g, s, ba = g0 + B @ x[3 * n:3 * n + 2], x[3 * n + 2], ba + x[3 * n + 3:]
    g = GRAVITY * g / np.linalg.norm(g)
    log.debug("visual-inertial initialisation over %.2f s: scale %.4g +- %.2g, accelerometer bias %s",
              times[-1] - times[0], s, s_sigma, np.round(ba, 3))
    if not (s > 0 and np.isfinite(s)) or np.linalg.norm(ba) > c.max_acc_bias:
        return None  # too little excitation yet: the bias takes what the motion should explain
    R = gravity_alignment(g)
    bias = np.concatenate([ba, bg])
    velocities = {}
    for i, k in enumerate(ids):  # each frame's from the solved frame at or before it, carried by the IMU
        j = bisect.bisect_right(keep, i) - 1
        v = x[3 * j:3 * j + 3]
        if keep[j] != i:
            pim = inertial.preintegrate(times[j], all_times[i], bias)
            v = v + g * pim.deltaTij() + R_wc[j] @ pim.deltaVij()
        velocities[k] = R @ v
    return Initialisation(R, float(s), velocities, bias, gravity_error, float(s_sigma / s))


def profile_minimum(cost: Callable[[float], float], x0: float, step: float, max_evals: int = 7
                    ) -> tuple[float, float] | None:
    """The minimum of a one-dimensional ``cost`` (half a chi-square, as gtsam's graph error) near
    ``x0`` and its standard error: evaluated at ``x0`` and a ``step`` either side, walked downhill
    until the lowest value has a neighbour on each side, then the vertex and curvature of the
    parabola through the three (``sigma = 1 / sqrt(f'')``). None when the lowest is not bracketed
    within ``max_evals`` evaluations or the three are not convex."""
    f = {i: cost(x0 + i * step) for i in (-1, 0, 1)}
    while len(f) < max_evals:
        i = min(f, key=f.get)
        if min(f) < i < max(f):
            break
        i = i - 1 if i == min(f) else i + 1
        f[i] = cost(x0 + i * step)
    i = min(f, key=f.get)
    if not min(f) < i < max(f):
        return None
    lo, mid, hi = f[i - 1], f[i], f[i + 1]
    second = lo - 2.0 * mid + hi
    if not (np.isfinite(second) and second > 0):
        return None
    return x0 + step * (i - 0.5 * (hi - lo) / second), float(step / np.sqrt(second))


def _spaced(times: list[float], gap: float) -> list[int]:
    """Indices of ``times`` at least ``gap`` apart, from the first: the frames the initialisation
    solves on. Positions with errors enter the scale's equations as regressors, so frames close
    together (small displacements) bias the scale towards zero (regression dilution)."""
    keep = [0]
    for i in range(1, len(times)):
        if times[i] - times[keep[-1]] >= gap - 1e-9:
            keep.append(i)
    return keep


def acc_jacobian(pim: gtsam.PreintegratedCombinedMeasurements, bias: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """d(delta p)/d(b_a) and d(delta v)/d(b_a) of the preintegration (3x3 each): gtsam's
    prediction from the identity state differentiated in the bias, its tangent (in the predicted
    body frame) turned back by delta R."""
    H1, H2 = np.zeros((9, 9), order="F"), np.zeros((9, 6), order="F")
    pim.predict(gtsam.NavState(), make_bias(bias), H1, H2)
    R = pim.deltaRij().matrix()
    return R @ H2[3:6, 0:3], R @ H2[6:9, 0:3]


# --- bundle adjustment terms ----------------------------------------------------------------


def V(kf: int) -> int:
    return gtsam.symbol("v", kf)


def B(kf: int) -> int:
    return gtsam.symbol("b", kf)


@dataclass
class InertialTerms:
    """The IMU part of one bundle adjustment over keyframes ``ids`` (sorted, consecutive in time):
    their times, current velocity and bias estimates, and which are held fixed."""

    inertial: Inertial
    ids: list[int]
    times: dict[int, float]
    velocity: dict[int, np.ndarray]
    bias: dict[int, np.ndarray]
    fixed: set[int]
    first_bias_sigma: tuple[float, float] | None = None  # a prior on the first keyframe's bias (initialisation)
    preintegrated: dict[tuple[int, int], gtsam.PreintegratedCombinedMeasurements] | None = None
    # (a, b) -> the pair's preintegration, shared by terms with the same times and biases (the scale search's)

    def add_to(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, X) -> None:
        """Velocity and bias variables, IMU factors between consecutive keyframes, priors."""
        c = self.inertial.config
        for k in self.ids:
            values.insert(V(k), np.asarray(self.velocity[k], dtype=np.float64))
            values.insert(B(k), make_bias(self.bias[k]))
            if k in self.fixed:
                graph.add(gtsam.PriorFactorVector(V(k), np.asarray(self.velocity[k], dtype=np.float64),
                                                  gtsam.noiseModel.Isotropic.Sigma(3, c.fixed_velocity_sigma)))
                graph.add(gtsam.PriorFactorConstantBias(B(k), make_bias(self.bias[k]),
                                                        gtsam.noiseModel.Isotropic.Sigma(6, c.fixed_bias_sigma)))
        if self.first_bias_sigma is not None:
            sa, sg = self.first_bias_sigma
            graph.add(gtsam.PriorFactorConstantBias(B(self.ids[0]), make_bias(self.bias[self.ids[0]]),
                                                    gtsam.noiseModel.Diagonal.Sigmas(np.array([sa] * 3 + [sg] * 3))))
        for a, b in zip(self.ids[:-1], self.ids[1:]):
            t0, t1 = self.times[a], self.times[b]
            if self.inertial.covers(t0, t1):
                pim = None if self.preintegrated is None else self.preintegrated.get((a, b))
                if pim is None:
                    pim = self.inertial.preintegrate(t0, t1, self.bias[a])
                    if self.preintegrated is not None:
                        self.preintegrated[(a, b)] = pim
                graph.add(gtsam.CombinedImuFactor(X(a), V(a), X(b), V(b), B(a), B(b), pim))
            else:  # a gap in the IMU: the bias walks, the velocity is free
                n = c.noise
                dt = max(t1 - t0, 1e-3)
                sig = np.array([n.accelerometer_random_walk] * 3 + [n.gyroscope_random_walk] * 3) * np.sqrt(dt) * 10
                graph.add(gtsam.BetweenFactorConstantBias(B(a), B(b), gtsam.imuBias.ConstantBias(),
                                                          gtsam.noiseModel.Diagonal.Sigmas(sig)))
                graph.add(gtsam.PriorFactorVector(V(b), np.asarray(self.velocity[b], dtype=np.float64),
                                                  gtsam.noiseModel.Isotropic.Sigma(3, c.loose_velocity_sigma)))

    def read(self, result: gtsam.Values) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray]]:
        """The solved velocities and biases (fixed keyframes keep theirs)."""
        vel = {k: (self.velocity[k] if k in self.fixed else np.asarray(result.atVector(V(k)))) for k in self.ids}
        bias = {k: (self.bias[k] if k in self.fixed else bias_vector(result.atConstantBias(B(k)))) for k in self.ids}
        return vel, bias


@dataclass(frozen=True)
class NavPoint:
    """A keyframe's solved state: time, camera pose, world velocity, bias ``[acc, gyro]``."""

    t_s: float
    T_wc: np.ndarray
    velocity: np.ndarray
    bias: np.ndarray


def place_windows(inertial: Inertial, start: NavPoint, end: NavPoint | None,
                  windows: list[tuple[float, np.ndarray, np.ndarray]]) -> list[np.ndarray]:
    """The poses of ``windows`` (``(t, T_wc, information)``: each one's PnP pose and its (6, 6)
    information in ``Pose3``'s tangent) between two keyframes' states (``end`` None: after the
    last), with IMU factors from each to the next: between keyframes the IMU measures the motion
    more finely than PnP does window by window. The keyframes' states are held (their priors'
    sigmas: ``fixed_velocity_sigma``, ``fixed_bias_sigma``). Returns the windows' ``T_wc``, or
    their PnP poses where the IMU does not cover the span or the solve fails."""
    if not windows:
        return []
    stops = [start.t_s] + [t for t, _, _ in windows] + ([end.t_s] if end is not None else [])
    if not inertial.covers(stops[0], stops[-1]):
        return [T for _, T, _ in windows]
    ids = list(range(len(stops)))
    X = partial(gtsam.symbol, "x")
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    held = gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)
    velocity, poses, preintegrated = {0: start.velocity}, {0: start.T_wc}, {}
    for i, t in enumerate(stops[1:], 1):  # starting guesses: the IMU carried on from the keyframe, on the
        preintegrated[i - 1, i] = pim = inertial.preintegrate(stops[i - 1], t, start.bias)  # factors' integrals
        nav = pim.predict(gtsam.NavState(gtsam.Pose3(poses[i - 1]), velocity[i - 1]), make_bias(start.bias))
        velocity[i], poses[i] = np.asarray(nav.velocity()), nav.pose().matrix()
    for i, (_, T, info) in enumerate(windows, 1):
        values.insert(X(i), gtsam.Pose3(poses[i]))
        graph.add(gtsam.PriorFactorPose3(X(i), gtsam.Pose3(T), gtsam.noiseModel.Gaussian.Information(info)))
    fixed = set()
    for i, point in ((0, start), (len(stops) - 1, end)):
        if point is not None:
            values.insert(X(i), gtsam.Pose3(point.T_wc))
            graph.add(gtsam.PriorFactorPose3(X(i), gtsam.Pose3(point.T_wc), held))
            velocity[i] = point.velocity
            fixed.add(i)
    terms = InertialTerms(inertial, ids, dict(zip(ids, stops)), velocity,
                          {i: (end.bias if end is not None and i == ids[-1] else start.bias) for i in ids}, fixed,
                          preintegrated=preintegrated)
    terms.add_to(graph, values, X)
    try:
        result = gtsam.LevenbergMarquardtOptimizer(graph, values, gtsam.LevenbergMarquardtParams()).optimize()
    except RuntimeError:
        return [T for _, T, _ in windows]
    return [result.atPose3(X(i)).matrix() for i in range(1, len(windows) + 1)]
