"""Monocular odometry over keyframes from feature tracks: the geometric front end's core.

Input per window: the live tracks (ids and undistorted pixel positions, ``mapping.tracks``) at
the window's centre time. Output: the window's camera-to-world pose, what it was based on, and
whether the window became a keyframe. No trained weight is involved.

* **Initialisation.** Against a reference frame, the rotation that best maps its bearings onto
  the current ones is fitted first. While the tracks' parallax left after that rotation stays
  under ``init_parallax_px`` (median, pixels) the motion is (close to) a pure rotation: the
  window gets a rotation and no translation (``ROTATION``), fitted against the world rays of
  every track seen so far (landmarks at infinity), so that it does not drift as the reference
  moves on (when too few of its tracks remain). Once there is parallax, a 5-point RANSAC
  essential matrix (from the reference, else from one of the last ``init_candidates`` windows:
  on a fast camera the reference may keep too few tracks by the time the parallax comes) gives
  the relative pose (or the homography, where it has over
  ``homography_share`` of the two models' scores, as ORB-SLAM selects them, and its
  decomposition is not ambiguous: a scene that is mostly one plane) and the inliers are
  triangulated; the map's scale is set so that the reference's median landmark depth is
  ``depth_scale``.
* **Tracking.** PnP-RANSAC of the tracked landmarks from the constant-velocity prediction, then
  Levenberg-Marquardt on the inliers; outlier tracks are reported for the tracker to drop.
* **Keyframes** by parallax since the last keyframe (rotation-compensated) and by the share of
  the landmarks it held that are still tracked. A keyframe triangulates the tracks seen by an
  earlier keyframe of the window at enough angle, and those born since (no keyframe saw them)
  from the window where each was first tracked, then runs a local bundle adjustment
  (``mapping.bundle``) over the last ``window`` keyframes. When that leaves the previous
  keyframe's median depth more than ``max_scale_jump`` times off, the triangulation and the
  adjustment are undone (new landmarks that agree with a bad pose, outnumbering the old ones,
  had rescaled the map; counted in ``rejected_bundles``).
* **Windows placed again** (``replace_windows``): a tracked window was placed on landmarks that
  later adjustments refined, and its keyframe with them. Once the local adjustment has left its
  keyframe behind (and at the stream's end), it is placed again by PnP on its inliers'
  landmarks as they are then, and with the IMU once the keyframes have its states: between two
  keyframes the IMU measures the motion more finely than PnP does window by window
  (:meth:`replace_windows`: the step's ``replaced``).
* **Failures are counted, never raised**: a window with too few tracks keeps the last pose
  (``HELD``: pauses with no events, textureless views); PnP that fails, or gives a pose that
  moved more than ``max_speed_depths`` scene depths a second, re-initialises from the
  predicted pose with the old scale (``LOST``), and while the new map waits for parallax its
  windows move on at the velocity of the last keyframes (for ``max_carry_s`` at most: the camera
  did not stop because tracking did).
* **Relocalisation.** Until the new map starts, each window of a lost map may be placed in an
  earlier one instead (:meth:`relocalise`, on the matches that ``mapping.places`` finds by
  appearance): PnP-RANSAC on the matched keyframes' landmarks. The matched tracks then take
  those landmarks' ids, so the keyframe made there and the next ones see the old landmarks, and
  the bundle adjustment holds the matched keyframe fixed among them: the map goes on in the old
  world, at its scale (counted in ``relocalised``). A map that started anyway (nothing matched
  where tracking was lost) is young for its first ``window`` keyframes: when two of them are
  placed alike in an earlier map (:meth:`merge`), the whole young map is moved into that
  world by the similarity found (the step's ``merged``; counted in ``merged``), as ORB-SLAM's
  Atlas merges maps.
* **With an IMU** (``mapping.inertial``): once a map spans ``init_min_span_s``, the
  visual-inertial initialisation finds gravity, the metric scale, the velocities and the gyro
  bias (the linear solve; where it cannot tell the scale, the scale at which the whole map's
  bundle adjustment with the IMU costs least: :meth:`_search_scale`), taken once two tries in a
  row agree, and the whole
  odometry world is mapped once by that similarity (the step's ``aligned``). Where it never
  came, the stream's end tries once more on the last map with a looser gate and no later try to
  agree with (:meth:`final_inertial`): the world is made metric, and the windows' positions are
  smoothed with the IMU in that unit (``mapping.smoothing``);
  from then on the local bundle adjustment holds IMU factors between consecutive keyframes (the
  scale needs no anchor, and a reset map stays tied to the old one through them), tracking is
  predicted by the IMU, and held windows are carried by it. Before that the gyroscope turns held
  windows and the prediction. Throughout, the gyro's turn since the last window is a prior on
  PnP's rotation (``mapping.resection``) and is fused with the bearings' rotation while a map
  waits for parallax, and before the initialisation its turn between keyframes is a term of the
  bundle adjustment (``rotation_prior``): tracks a pixel or two off trade rotation for
  translation, the gyro does not.

Poses are ``T_wc`` 4x4 in the odometry's world: the first reference frame's camera is the
origin (or ``origin`` if given), in the units fixed at initialisation (metres, z up, after the
visual-inertial initialisation). Each keyframe keeps the unit it was made in (``unit``: world
units per own unit), so that what was measured in it (its landmarks' depth, relative poses) is
stated in its own unit: :meth:`relative_sim`, :meth:`keyframe_landmarks`.
"""

from __future__ import annotations

import bisect
import itertools
from dataclasses import dataclass, field, replace
from typing import Callable, Iterable

import cv2
import numpy as np

import gtsam

from .bundle import BundleConfig, Observations, adjust, bundle_adjust, reprojection_errors
from .inertial import (GyroBiasFit, Inertial, Initialisation, InertialTerms, NavPoint, initialise, make_bias,
                       place_windows, profile_minimum)
from .places import PlaceMatch, PlacesConfig
from .resection import fuse_rotation, pose_information, refine_pose, translation_given_rotation
from .sim3 import Sim3, so3_log

# What a window's geometric pose is based on.
INIT, ROTATION, TRACKED, KEYFRAME, HELD, LOST = "init", "rotation", "tracked", "keyframe", "held", "lost"
RELOCALISED = "relocalised"  # counted beside KEYFRAME: a lost map's window placed in an earlier map
MERGED = "merged"  # counted beside KEYFRAME: a young map recognised as an earlier one and moved into it


@dataclass(frozen=True)
class OdometryConfig:
    """Settings of :class:`Odometry` (``[frontend]`` of the pipeline config)."""

    min_tracks: int = 15  # fewer live tracks: the window keeps the last pose (HELD)
    init_parallax_px: float = 1.5  # median parallax left by the best rotation to try initialising
    init_min_inliers: int = 40
    rotation_only_sigma_deg: float = 0.5  # the bearings' rotation before a map starts, fused with the gyro's: at least
    # this sigma (a translation that a rotation-only model absorbs: an orbit about the scene looks like a small turn)
    init_candidates: int = 3  # recent windows besides the reference to try the two-view initialisation from
    depth_scale: float = 1.0  # the reference's median landmark depth at initialisation (world units)
    ransac_px: float = 1.0  # essential-matrix RANSAC threshold (pixels)
    homography_share: float = 0.45  # initialise from the homography when its score share is over this (ORB-SLAM3)
    pnp_px: float = 2.0  # PnP RANSAC threshold (pixels)
    min_pnp_inliers: int = 12
    keyframe_parallax_px: float = 8.0  # rotation-compensated median parallax since the last keyframe
    keyframe_tracked: float = 0.5  # new keyframe when fewer of its landmarks are still tracked
    max_keyframe_gap_s: float = 1.0
    restart_pull: float = 0.5  # a new map after LOST: the last depth pulled this share (in log) to depth_scale
    max_carry_s: float = 1.0  # after LOST, the last velocity carries the position this long while re-initialising
    min_angle_deg: float = 1.0  # triangulation angle of a new landmark
    gyro_init_angle_deg: float = 0.7  # a map started under the gyro's rotation: its inliers' median triangulation angle
    first_seen_angle_deg: float = 2.0  # ... from where its track began (an unrefined PnP pose: noisier)
    max_reprojection_px: float = 3.0  # landmark observations worse than this after BA are removed
    window: int = 6  # keyframes in the local bundle adjustment
    max_scale_jump: float = 2.0  # a new keyframe's adjustment that scales the map by more is undone
    max_speed_depths: float = 20.0  # a PnP pose that moved faster (keyframe median depths per second) is LOST
    final_keyframes: int = 100  # the stream's end: one bundle adjustment over the map's last this many (0: none)
    replace_windows: bool = True  # tracked windows placed again on the adjusted landmarks once the local bundle
    # adjustment has left their keyframe behind (and at the stream's end): :meth:`Odometry.replace_windows`
    bundle: BundleConfig = field(default_factory=BundleConfig)


@dataclass(frozen=True)
class _Frame:
    """A window's tracks and pose, kept while the odometry waits to initialise from it."""

    t_s: float
    T_wc: np.ndarray
    ids: np.ndarray
    uv: np.ndarray


@dataclass(frozen=True)
class _Placed:
    """A tracked window kept to be placed again on the adjusted landmarks (:meth:`Odometry.replace_windows`)."""

    t_s: float
    keyframe: int
    S_kc: Sim3  # its pose as tracked, in the keyframe's frame and unit
    ids: np.ndarray  # its PnP inliers' track ids
    uv: np.ndarray


@dataclass(frozen=True)
class OdometryResult:
    """One window's outcome."""

    T_wc: np.ndarray
    status: str  # INIT, ROTATION, TRACKED, KEYFRAME, HELD or LOST
    keyframe: int  # the keyframe it was measured against (or became); -1 before the first
    inliers: int  # tracks that support the pose
    outliers: np.ndarray  # track ids found wrong (for the tracker to drop)
    new_keyframe: int | None = None
    moved: tuple[int, ...] = ()  # keyframes whose pose the bundle adjustment changed
    aligned: Sim3 | None = None  # the similarity the visual-inertial initialisation applied to the world
    renamed: tuple[np.ndarray, np.ndarray] | None = None  # relocalised: (track ids, the landmark ids they now carry)
    merged: tuple[Sim3, tuple[int, ...]] | None = None  # a young map moved into an earlier one: (G, its keyframes)
    replaced: tuple[tuple[float, int, np.ndarray], ...] = ()  # earlier windows placed again: (t, keyframe, T_wc)


@dataclass
class OdoKeyframe:
    """A keyframe of the odometry: its pose and the tracks it saw."""

    id: int
    t_s: float
    T_wc: np.ndarray
    ids: np.ndarray  # track ids seen (int64)
    uv: np.ndarray  # their undistorted pixels (N, 2)
    landmarks_seen: int = 0  # landmarks it saw once made (triangulated and adjusted)
    unit: float = 1.0  # world units per the keyframe's own unit (changes when the world is made metric)
    velocity: np.ndarray | None = None  # with an IMU: world velocity (m/s) and bias [acc, gyro]
    bias: np.ndarray | None = None
    relocalised_from: int | None = None  # the earlier keyframe it was relocalised against


@dataclass(frozen=True)
class _Snapshot:
    """The map before a new keyframe's triangulation and bundle adjustment."""

    keyframe: int  # the keyframe before the new one
    depth: float  # its median landmark depth
    states: dict[int, tuple]  # the window's keyframes: pose, velocity and bias (the last two with an IMU)
    landmarks: dict[int, np.ndarray]


def _bearings(uv: np.ndarray, K: np.ndarray) -> np.ndarray:
    xy = (np.asarray(uv, np.float64) - [K[0, 2], K[1, 2]]) / [K[0, 0], K[1, 1]]
    f = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
    return f / np.linalg.norm(f, axis=1, keepdims=True)


def _project(Xc: np.ndarray, K: np.ndarray) -> np.ndarray:
    z = np.where(Xc[:, 2] > 1e-9, Xc[:, 2], 1e-9)
    return Xc[:, :2] / z[:, None] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]


def rotation_between(f_a: np.ndarray, f_b: np.ndarray, iterations: int = 3, threshold: float = 0.005
                     ) -> tuple[np.ndarray, np.ndarray]:
    """``R_ba`` with ``f_b ~ R_ba f_a`` for unit bearings (Kabsch, re-fitted on the inliers).

    Returns the rotation and the inlier mask (angle residual under ``threshold`` radians)."""
    keep = np.ones(len(f_a), bool)
    R = np.eye(3)
    for _ in range(iterations):
        if keep.sum() < 3:
            break
        U, _, Vt = np.linalg.svd(f_b[keep].T @ f_a[keep])
        R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
        res = np.linalg.norm(f_a @ R.T - f_b, axis=1)
        keep = res < max(threshold, 3 * np.median(res))
    res = np.linalg.norm(f_a @ R.T - f_b, axis=1)
    return R, res < threshold


def triangulate(T_wa: np.ndarray, T_wb: np.ndarray, f_a: np.ndarray, f_b: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """World points from bearings in two cameras (midpoint of the closest approach) and the angle
    (radians) between the two rays at each point."""
    ca, cb = T_wa[:3, 3], T_wb[:3, 3]
    da, db = f_a @ T_wa[:3, :3].T, f_b @ T_wb[:3, :3].T
    w0 = ca - cb
    a, b, c = (da * da).sum(1), (da * db).sum(1), (db * db).sum(1)
    d, e = da @ w0, db @ w0
    den = np.where(np.abs(a * c - b * b) > 1e-12, a * c - b * b, 1e-12)
    sa, sb = (b * e - c * d) / den, (a * e - b * d) / den
    X = 0.5 * ((ca + sa[:, None] * da) + (cb + sb[:, None] * db))
    cos = np.clip((da * db).sum(1) / np.sqrt(a * c), -1.0, 1.0)
    return X, np.arccos(cos)


def _in_camera(T_wc: np.ndarray, X: np.ndarray) -> np.ndarray:
    return (X - T_wc[:3, 3]) @ T_wc[:3, :3]


def _homography_share(H: np.ndarray, E: np.ndarray, K: np.ndarray, p0: np.ndarray, p1: np.ndarray,
                      sigma_px: float = 1.0) -> float:
    """ORB-SLAM's model score ``S_H / (S_H + S_F)``: each model scores, over both images, the
    chi-square margin of every correspondence it explains (the homography by transfer error,
    the fundamental matrix ``K^-T E K^-1`` by distance to the epipolar line)."""
    th_h, th_f = 5.991, 3.841  # chi-square, 2 and 1 degrees of freedom at 95%
    x0, x1 = np.c_[p0, np.ones(len(p0))], np.c_[p1, np.ones(len(p1))]

    def transfer(M: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        q = a @ M.T
        return np.sum((q[:, :2] / q[:, 2:3] - b[:, :2]) ** 2, axis=1) / sigma_px ** 2

    def epipolar(M: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        line = a @ M.T
        return (np.sum(line * b, axis=1) ** 2 / np.sum(line[:, :2] ** 2, axis=1)) / sigma_px ** 2

    def score(chi2: np.ndarray, th: float) -> float:
        return float(np.sum(np.where(chi2 < th, th_h - chi2, 0.0)))

    Ki = np.linalg.inv(K)
    F = Ki.T @ E @ Ki
    s_h = score(transfer(H, x0, x1), th_h) + score(transfer(np.linalg.inv(H), x1, x0), th_h)
    s_f = score(epipolar(F, x0, x1), th_f) + score(epipolar(F.T, x1, x0), th_f)
    return s_h / max(s_h + s_f, 1e-12)


def _moved(T_ref: np.ndarray, R_10: np.ndarray, t_10: np.ndarray) -> np.ndarray:
    """``T_wc`` of a camera at ``(R_10, t_10)`` from the reference camera ``T_ref`` (points map
    ``X_1 = R_10 X_0 + t_10``)."""
    T_10 = np.eye(4)
    T_10[:3, :3], T_10[:3, 3] = R_10, t_10
    return T_ref @ _inverse(T_10)


def _inverse(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


class Odometry:
    """Keyframe-based monocular odometry (see the module docstring)."""

    def __init__(self, K: np.ndarray, config: OdometryConfig = OdometryConfig(), origin: np.ndarray | None = None,
                 inertial: Inertial | None = None):
        self.K = np.asarray(K, dtype=np.float64)
        self.config = config
        self.inertial = inertial
        self.vi: dict | None = None  # the visual-inertial initialisation's figures, once made
        self._map_starts = [0]  # every map's first keyframe, ascending (the last: the current map's)
        self._vi_try: tuple[int, float | None] = (-1, None)  # the last initialisation try: (map, its scale)
        self._reloc_try: tuple[float, np.ndarray] | None = None  # the last window placed in an earlier map: (t, T_wc)
        self._search_wait: tuple[int, float, int] = (-1, 0.0, 0)  # (map, no scale search before this time, failed ones)
        self._tracked: list[tuple[float, np.ndarray]] = []  # the current map's tracked windows (initialisation)
        self._placed: list[_Placed] = []  # tracked windows to be placed again (replace_windows)
        self._bias_fit = None if inertial is None else GyroBiasFit(inertial, inertial.config.rotation_rate_sigma)
        self._rotation_bias = np.zeros(3)  # the gyro bias the bearings' rotations gave (before the first keyframe)
        self._turning_since: float | None = None  # when the first map began to wait for parallax
        self._propagation: tuple[int, float, gtsam.PreintegratedCombinedMeasurements] | None = None
        self._last_gyro: tuple[tuple, np.ndarray] | None = None  # ((t0, t1, bias), the gyro's rotation)
        self.keyframes: dict[int, OdoKeyframe] = {}
        self.landmarks: dict[int, np.ndarray] = {}  # track id -> world point
        self.retired: dict[int, np.ndarray] = {}  # landmarks of maps given up on LOST (their keyframes keep them)
        self._angles: dict[int, float] = {}  # track id -> the angle (rad) its landmark was triangulated from
        self.counts = {s: 0 for s in (INIT, ROTATION, TRACKED, KEYFRAME, HELD, LOST, RELOCALISED, MERGED)}
        self._young = False  # the current map started after a LOST that no relocalisation recovered
        self._merge_try: tuple[int, Sim3] | None = None  # (map start, G): a young map's last placement in an earlier one
        self._anchors: list[int] = []  # the last keyframes of earlier maps that a relocalisation matched
        self.rejected_bundles = 0  # keyframe adjustments undone for rescaling the map (_scale_jumped)
        self._T = np.eye(4) if origin is None else np.asarray(origin, dtype=np.float64)
        self._prev_T = self._T.copy()
        self._prev_t: float | None = None
        self._t: float | None = None
        self._ref: _Frame | None = None  # the initialisation's reference (rotation is fitted against it)
        self._recent: list[_Frame] = []  # the windows since the reference, newest last (init_candidates)
        self._rays: dict[int, np.ndarray] = {}  # before initialisation: track id -> world bearing
        self._first: dict[int, tuple[float, np.ndarray]] = {}  # live track id -> (t, uv) where first tracked
        self._first_poses: dict[float, np.ndarray] = {}  # t -> T_wc of the windows in _first
        self._scale_hint: float | None = None  # median landmark depth to re-initialise with
        self._unit_depth = config.depth_scale  # the first map's median landmark depth, in world units
        self._carry: tuple[float, np.ndarray, np.ndarray] | None = None  # after LOST: (t, position, velocity)
        self._current = -1

    @property
    def initialized(self) -> bool:
        return bool(self.landmarks) and self._ref is None

    @property
    def pose(self) -> np.ndarray:
        return self._T.copy()

    # --- per window -----------------------------------------------------------------------

    def step(self, t_s: float, ids: np.ndarray, uv: np.ndarray) -> OdometryResult:
        """One window: its live track ``ids`` and undistorted pixels ``uv`` at time ``t_s``."""
        ids = np.asarray(ids, dtype=np.int64)
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        if len(ids) < self.config.min_tracks:
            return self._held(t_s)
        if self.initialized:
            return self._track(t_s, ids, uv)
        return self._initialise(t_s, ids, uv)

    def _held(self, t_s: float) -> OdometryResult:
        """Too few tracks: no measurement. No events usually means no motion, so the pose stays,
        unless an IMU says otherwise: its propagation once initialised, else the gyro's rotation."""
        T = None
        if self.inertial is not None and self._t is not None and self.inertial.stationary(self._t, t_s, self.gyro_bias):
            T = self._T.copy()  # at rest: propagating the last keyframe's velocity would only drift
        elif self.vi is not None:
            T = self._imu_pose(t_s)
        if T is None:
            T = self._T.copy()
            R = self._gyro(self._t, t_s)
            if R is not None:
                T[:3, :3] = T[:3, :3] @ R
        self._advance(t_s, T)
        self._prev_T = self._T.copy()  # and the velocity is forgotten
        self.counts[HELD] += 1
        return OdometryResult(self._T.copy(), HELD, self._current, 0, np.zeros(0, np.int64))

    def _advance(self, t_s: float, T: np.ndarray) -> None:
        self._prev_T, self._prev_t = self._T, self._t
        self._T, self._t = np.asarray(T, dtype=np.float64), t_s

    def predicted(self, t_s: float) -> np.ndarray:
        """The prediction of the pose at ``t_s``: the IMU's once initialised, else constant velocity,
        turned by the gyro where the IMU covers the step (PnP's starting pose, and the pose a map
        starts again from after LOST: the gyro knows a change of rate that the last step does not)."""
        T = self._imu_pose(t_s)
        if T is not None:
            return T
        step = np.eye(4)
        moving = self._prev_t is not None and self._t is not None and self._t > self._prev_t
        if moving:
            a = (t_s - self._t) / (self._t - self._prev_t)
            D = _inverse(self._prev_T) @ self._T  # the last step, in the camera frame
            step[:3, 3] = D[:3, 3] * a
        R = self._gyro(self._t, t_s)
        if R is not None:
            step[:3, :3] = R
        elif moving:
            step[:3, :3] = cv2.Rodrigues(so3_log(D[:3, :3]) * a)[0]
        return self._T @ step

    # --- the IMU --------------------------------------------------------------------------

    def add_imu(self, samples) -> None:
        """IMU samples (:class:`~event3r_stream.imu.ImuSamples`) up to the next window's end."""
        if self.inertial is not None:
            self.inertial.add(samples)

    @property
    def gyro_bias(self) -> np.ndarray:
        """The gyroscope bias estimate (zero until the visual-inertial initialisation; the windows
        turning in place before the first map take :meth:`_fit_gyro_bias`'s)."""
        kf = self.keyframes.get(self._current)
        if kf is not None and kf.bias is not None:
            return kf.bias[3:]
        return np.zeros(3) if self.vi is None else np.asarray(self.vi["initial_bias"][3:])

    def _imu_state(self, t_s: float) -> tuple[np.ndarray, np.ndarray] | None:
        """The pose and velocity at ``t_s`` propagated by the IMU from the current keyframe's
        state (None before the visual-inertial initialisation or across an IMU gap)."""
        kf = self.keyframes.get(self._current)
        if self.vi is None or kf is None or kf.velocity is None or not self.inertial.covers(kf.t_s, t_s):
            return None
        key = (kf.id, kf.bias.tobytes())
        if self._propagation is None or self._propagation[0] != key or self._propagation[1] > t_s:
            self._propagation = (key, kf.t_s, gtsam.PreintegratedCombinedMeasurements(self.inertial.params, make_bias(kf.bias)))
        _, t_reached, pim = self._propagation
        for acc, gyro, dt in self.inertial.held(t_reached, t_s):
            pim.integrateMeasurement(acc, gyro, dt)
        self._propagation = (key, max(t_reached, t_s), pim)
        nav = pim.predict(gtsam.NavState(gtsam.Pose3(kf.T_wc), kf.velocity), make_bias(kf.bias))
        return nav.pose().matrix(), np.asarray(nav.velocity())

    def _gyro(self, t0_s: float | None, t1_s: float, bias: np.ndarray | None = None) -> np.ndarray | None:
        """``R_01``: the gyro's rotation from ``t0`` to ``t1`` (less ``bias``, by default the bias
        estimate), None where the IMU does not cover the step (yet). The last one is kept: a
        tracked window asks for its step twice (the prediction, then the prior)."""
        ine = self.inertial
        if ine is None or t0_s is None or t1_s <= t0_s:
            return None
        bias = self.gyro_bias if bias is None else bias
        key = (t0_s, t1_s, bias.tobytes())
        if self._last_gyro is None or self._last_gyro[0] != key:
            if not ine.covers(t0_s, t1_s):
                return None
            self._last_gyro = (key, ine.rotation(t0_s, t1_s, bias))
        return self._last_gyro[1]

    def _gyro_turn(self, t0_s: float | None, t1_s: float, bias: np.ndarray | None = None
                   ) -> tuple[np.ndarray, float] | None:
        """``(R_01, sigma)``: :meth:`_gyro` and its sigma where ``rotation_prior`` is on; else None."""
        R = self._gyro(t0_s, t1_s, bias) if self.inertial is not None and self.inertial.config.rotation_prior else None
        return None if R is None else (R, self.inertial.rotation_sigma(t0_s, t1_s))

    def _imu_pose(self, t_s: float) -> np.ndarray | None:
        state = self._imu_state(t_s)
        return None if state is None else state[0]

    def final_inertial(self) -> Sim3 | None:
        """At the stream's end, where the world never became metric: one last visual-inertial
        initialisation on the last map with keyframes enough (a map lost near the end leaves a
        young one), with no later try to confirm it, the scale taken where
        its standard error is under ``final_scale_error`` (a scale that the whole stream measured
        loosely is nearer the truth than the visual unit). Returns the similarity applied to the
        world, as :meth:`step`'s ``aligned`` (None: none)."""
        return self._initialise_inertial(final=True)

    def _initialise_inertial(self, final: bool = False) -> Sim3 | None:
        """Try the visual-inertial initialisation on the current map's last keyframes; on success
        map the whole world by its similarity, refine the keyframes with the IMU in the bundle
        adjustment, and return the similarity. ``final``: :meth:`final_inertial` (the world
        mapped, the keyframes given no IMU states)."""
        if self.inertial is None or self.vi is not None or (final and not self.inertial.config.final_start):
            return None
        ic = self.inertial.config
        start = self._last_map() if final else self.map_start
        ids = self._map_keyframes(start)
        frames = self._init_frames(start)
        if frames:  # tracked windows older than the oldest frame it would use are not needed again
            self._tracked = [f for f in self._tracked if f[0] >= frames[0][0]]
        if len(ids) < 2 or len(frames) < ic.init_frames or frames[-1][0] - frames[0][0] < ic.init_min_span_s:
            return None
        init = initialise(self.inertial, list(range(len(frames))), [t for t, _, _ in frames], [T for _, T, _ in frames])
        init = None if init is None else self._searched(init, frames, final)
        previous, self._vi_try = self._vi_try, (self.map_start, None if init is None else init.scale)
        if init is None:
            return None
        if not final and (previous[0] != self.map_start or previous[1] is None
                          or abs(init.scale / previous[1] - 1.0) > ic.init_agreement):
            return None  # the scale is trusted once a try with one more keyframe confirms it
        G = Sim3(init.R, np.zeros(3), init.scale)
        self._map_world(G)
        self.vi = {"t_s": frames[-1][0], "frames": len(frames), "scale": init.scale,
                   "gravity_error": init.gravity_error, "initial_bias": init.bias.tolist(),
                   "scale_sigma": init.scale_sigma, "scale_method": init.method, "at_end": final, "map": start}
        if final:  # no IMU states: the windows' positions are smoothed with it, in this unit (mapping.smoothing)
            return G
        for i, (_, _, k) in enumerate(frames):
            if k is not None:
                self.keyframes[k].velocity = init.velocities[i]
                self.keyframes[k].bias = init.bias.copy()
        ids = [k for k in ids if self.keyframes[k].velocity is not None]
        self._local_bundle(ids[-1], chain=ids, first_bias_prior=True)
        return G

    def _searched(self, init: Initialisation, frames: list[tuple[float, np.ndarray, int | None]],
                  final: bool = False) -> Initialisation | None:
        """A try's result: the linear solve ``init`` where its standard error is under
        ``max_scale_error`` (small errors dilute it little); else the scale search's
        (:meth:`_search_scale`) where its own is under ``search_scale_error`` (``final_scale_error``
        with ``final``); else None. A search costs a few whole-map adjustments, so after each one
        that could not tell, the next waits longer (``search_backoff_s``; the last one waits for
        nothing): a motion that never gives the scale does not cost its price at every keyframe."""
        ic = self.inertial.config
        if init.scale_sigma <= ic.max_scale_error:
            return init
        t = frames[-1][0]
        _, after, failed = self._search_wait if self._search_wait[0] == self.map_start else (self.map_start, t, 0)
        if init.scale_sigma <= ic.search_from_error and (final or t >= after):
            found = self._search_scale(init, frames)
            if found is not None and found.scale_sigma <= (ic.final_scale_error if final else ic.search_scale_error):
                return found
            failed += 1  # the n-th search of this map that could not tell: the next waits n times search_backoff_s
            after = t + failed * ic.search_backoff_s
        self._search_wait = (self.map_start, after, failed)
        return None

    def _search_scale(self, init: Initialisation, frames: list[tuple[float, np.ndarray, int | None]]
                      ) -> Initialisation | None:
        """The scale at which the start's keyframes, their landmarks and the IMU agree best, and its
        standard error (in log, as ``scale_sigma``): the whole map's bundle adjustment with the IMU at scales about the
        linear solve's ``init``, the scale held by a range between the first and last keyframe
        (:func:`profile_minimum` of its final error), the first keyframe's rotation (gravity's
        direction) within ``gauge_tilt_sigma``. The linear solve takes the visual positions as
        exact; here they bend as far as the tracks allow (``search_pixel_sigma``), so the scale is
        found where the IMU no longer has to bend them. Returns ``init`` with the scale found, and
        the gravity, velocities and bias of the adjustment nearest it, for the keyframes."""
        ic = self.inertial.config
        index = {k: i for i, (_, _, k) in enumerate(frames) if k is not None}
        chain = list(index)
        store = self.landmarks if not chain or chain[0] >= self.map_start else self.retired  # a lost map's: retired
        obs = self._observations(chain, outside=False, landmarks=store) if len(chain) >= ic.search_keyframes else None
        if obs is None:
            return None
        ids, seen = np.unique(obs.lm, return_counts=True)
        if len(ids) > ic.search_landmarks:  # the longest tracks
            ids = ids[np.argsort(-seen, kind="stable")[:ic.search_landmarks]]
            keep = np.isin(obs.lm, ids)
            obs = Observations(obs.kf[keep], obs.lm[keep], obs.uv[keep])
        points = {int(j): store[int(j)] for j in ids}
        bundle = replace(self.config.bundle, pixel_sigma=ic.search_pixel_sigma, iterations=ic.search_iterations)
        bias = np.concatenate([np.zeros(3), init.bias[3:]])  # the accelerometer's prior: a calibrated IMU's, not the solve's
        times = {k: self.keyframes[k].t_s for k in chain}
        preintegrated: dict = {}  # the same samples and biases at every scale: integrated once
        solved: dict[float, Initialisation] = {}

        def cost(log_s: float) -> float:
            G = Sim3(init.R, np.zeros(3), float(np.exp(log_s)))
            poses = {k: (G @ Sim3.from_pose(self.keyframes[k].T_wc, 1.0)).T_wc for k in chain}
            pts = {j: G.s * (G.R @ X) for j, X in points.items()}
            terms = InertialTerms(self.inertial, chain, times,
                                  {k: init.velocities[index[k]] * (G.s / init.scale) for k in chain},
                                  {k: bias for k in chain}, set(), (ic.bias_acc_sigma, ic.bias_gyro_sigma),
                                  preintegrated)
            out = adjust(poses, pts, obs, self.K, {chain[0]}, bundle, scale_anchor=(chain[0], chain[-1]),
                         inertial=terms, fixed_rotation_sigma=ic.gauge_tilt_sigma)
            tilt = out.poses[chain[0]][:3, :3] @ poses[chain[0]][:3, :3].T
            solved[log_s] = replace(init, R=tilt @ init.R, scale=G.s,
                                    velocities={index[k]: tilt @ terms.velocity[k] for k in chain},
                                    bias=terms.bias[chain[0]])
            return out.cost

        found = profile_minimum(cost, float(np.log(init.scale)), float(np.log(ic.search_step)))
        if found is None:
            return None
        nearest = solved[min(solved, key=lambda x: abs(x - found[0]))]
        s = float(np.exp(found[0]))
        return replace(nearest, scale=s, velocities={i: v * (s / nearest.scale) for i, v in nearest.velocities.items()},
                       scale_sigma=found[1], method="search")

    def _init_frames(self, start: int | None = None) -> list[tuple[float, np.ndarray, int | None]]:
        """``(t, T_wc, keyframe id or None)`` of the current map's keyframes (bundle-adjusted)
        and of its tracked windows between them, at least ``init_frame_gap_s`` apart: the
        initialisation needs more poses than a slow camera makes keyframes. ``start``: an
        earlier map's first keyframe instead (its keyframes alone)."""
        gap = self.inertial.config.init_frame_gap_s
        keyframes = [(self.keyframes[k].t_s, self.keyframes[k].T_wc, k) for k in self._map_keyframes(start)]
        times = np.array([t for t, _, _ in keyframes])
        frames = list(keyframes)
        for t, T in (self._tracked if start in (None, self.map_start) else ()):
            if not len(times) or np.abs(times - t).min() >= gap:
                frames.append((t, T, None))
        frames.sort(key=lambda f: f[0])
        out: list[tuple[float, np.ndarray, int | None]] = []
        for f in frames:  # thin to the gap, keeping every keyframe
            if out and f[0] - out[-1][0] < gap and f[2] is None:
                continue
            out.append(f)
        return out[-self.inertial.config.init_max_frames:]

    def _map_keyframes(self, start: int | None = None) -> list[int]:
        """The current map's keyframes, ascending (ids grow; culled ones leave gaps); ``start``:
        those of the map that began there."""
        start = self.map_start if start is None else start
        i = bisect.bisect_right(self._map_starts, start)
        end = self._map_starts[i] if i < len(self._map_starts) else None
        out = []
        for k in reversed(self.keyframes):
            if k < start:
                break
            if end is None or k < end:
                out.append(k)
        return out[::-1]

    def _last_map(self) -> int:
        """The first keyframe of the last map with keyframes enough for the initialisation
        (``init_frames`` of them over ``init_min_span_s``): the current map, or the one before
        where that was lost near the end; the current one where none has."""
        ic = self.inertial.config
        for start in reversed(self._map_starts):
            times = [self.keyframes[k].t_s for k in self._map_keyframes(start)]
            if len(times) >= ic.init_frames and times[-1] - times[0] >= ic.init_min_span_s:
                return start
        return self.map_start

    def _refining(self) -> bool:
        """True for the first ``refine_keyframes`` keyframes after the initialisation: while the
        scale and the accelerometer bias settle, the whole map is adjusted with the IMU."""
        if self.vi is None:
            return False
        after = [k for k in self._map_keyframes() if self.keyframes[k].t_s > self.vi["t_s"]]
        return 0 < len(after) <= self.inertial.config.refine_keyframes and len(self._map_keyframes()) > self.config.window

    def _map_world(self, G: Sim3, keyframes: Iterable[int] | None = None) -> None:
        """Apply the similarity ``x -> s R x + t`` to every pose, landmark and world ray; or, given
        the current map's ``keyframes``, to the current map alone (them, its landmarks and its
        recent poses: a young map moved into an earlier one)."""
        def pose(T: np.ndarray) -> np.ndarray:
            return (G @ Sim3.from_pose(T, 1.0)).T_wc

        whole = keyframes is None
        for k in (self.keyframes if whole else keyframes):
            kf = self.keyframes[k]
            kf.T_wc = pose(kf.T_wc)
            kf.unit *= G.s
        for store in ((self.landmarks, self.retired) if whole else (self.landmarks,)):
            for j, X in store.items():
                store[j] = G.s * (G.R @ X) + G.t
        self._first_poses = {t: pose(T) for t, T in self._first_poses.items()}
        self._tracked = [(t, pose(T)) for t, T in self._tracked]
        self._T, self._prev_T = pose(self._T), pose(self._prev_T)
        if not whole:
            return
        self._rays = {j: G.R @ f for j, f in self._rays.items()}
        if self._ref is not None:
            self._ref = replace(self._ref, T_wc=pose(self._ref.T_wc))
        self._recent = [replace(f, T_wc=pose(f.T_wc)) for f in self._recent]
        if self._scale_hint is not None:
            self._scale_hint *= G.s
        self._unit_depth *= G.s

    # --- initialisation -------------------------------------------------------------------

    def _initialise(self, t_s: float, ids: np.ndarray, uv: np.ndarray) -> OdometryResult:
        c = self.config
        if self._ref is None:
            self._start_reference(_Frame(t_s, self._T.copy(), ids, uv))
            self._advance(t_s, self._T)
            self.counts[INIT] += 1
            return OdometryResult(self._T.copy(), INIT, self._current, len(ids), np.zeros(0, np.int64))
        ref = self._ref
        common, ia, ib = np.intersect1d(ref.ids, ids, return_indices=True)
        if len(common) < c.min_tracks:  # the reference is lost from view: start again from here,
            T = self.predicted(t_s)  # where the camera has turned meanwhile
            self._start_reference(_Frame(t_s, T, ids, uv))
            return self._rotation_result(t_s, T, len(common), np.zeros(0, np.int64), ids, uv)
        f0, f1 = _bearings(ref.uv[ia], self.K), _bearings(uv[ib], self.K)
        R_10, rot_in = rotation_between(f0, f1)
        parallax = np.linalg.norm(_project(f0 @ R_10.T, self.K) - uv[ib], axis=1)
        outliers = common[~rot_in & (parallax > 5 * max(np.median(parallax), 1.0))]
        T_rot = ref.T_wc.copy()
        T_rot[:3, :3] = self._ray_rotation(ids, uv, ref.T_wc[:3, :3] @ R_10.T)
        # the bearings' rotation absorbs any translation: the gyro's holds more
        sigma = max(c.bundle.pixel_sigma / self.K[0, 0] / np.sqrt(max(int(rot_in.sum()), 1)),
                    np.radians(c.rotation_only_sigma_deg))
        self._fit_gyro_bias(ref.t_s, t_s, R_10.T, sigma)
        turn = self._gyro_turn(self._t, t_s, None if self.keyframes else self._rotation_bias)
        if turn is not None:
            T_rot[:3, :3] = fuse_rotation(self._T[:3, :3] @ turn[0], turn[1], T_rot[:3, :3], sigma)
        made = None
        if float(np.median(parallax)) >= c.init_parallax_px:
            for frame in (ref, *self._recent):  # the widest baseline first
                made = self._two_view(frame, t_s, ids, uv)
                if made is not None:
                    break
        if made is None:
            result = self._rotation_result(t_s, T_rot, int(rot_in.sum()), outliers, ids, uv)
            if c.init_candidates:
                self._recent = [*self._recent, _Frame(t_s, self._T.copy(), ids, uv)][-c.init_candidates:]
            return result
        frame, T_cur, inl, common, landmarks = made
        self._young = self.map_start > 0
        self.landmarks.update(landmarks)
        self._advance(t_s, T_cur)
        self._ref, self._recent = None, []
        self._rays = {}
        self._carry = None
        kf0 = self._add_keyframe(frame.t_s, frame.T_wc, frame.ids, frame.uv)
        kf1 = self._add_keyframe(t_s, T_cur, ids, uv)
        moved = self._local_bundle(kf1)
        self.keyframes[kf1].landmarks_seen = self._seen_landmarks(kf1)
        self._T = self.keyframes[kf1].T_wc.copy()
        self.counts[KEYFRAME] += 1
        return OdometryResult(self._T.copy(), KEYFRAME, kf1, int(inl.sum()), common[~inl], new_keyframe=kf1,
                              moved=tuple(k for k in moved if k != kf1) + (kf0,))

    def _fit_gyro_bias(self, t_ref: float, t_s: float, R_01: np.ndarray, sigma: float) -> None:
        """While the first map waits for parallax, the bearings' rotation ``R_01`` since the
        reference (at ``t_ref``, held at ``sigma``) measures the gyro's bias over the span
        (:class:`~.inertial.GyroBiasFit`, the last ``bias_fit_s`` of them, a prior of
        ``rotation_rate_sigma``): a camera turning in place is otherwise left to the gyro, whose
        bias it drifts with. The fit is taken once the wait has lasted ``bias_fit_min_s`` (a
        translating camera's first windows, whose small translation the rotation absorbs, start
        their map sooner), and not where it is over three times the prior (an orbit about the
        scene). The map's start and tracking keep the gyro as it reads."""
        ic = None if self.inertial is None else self.inertial.config
        if ic is None or self.keyframes or not ic.fit_gyro_bias or not self.inertial.covers(t_ref, t_s) \
                or t_s - t_ref < 1e-3:
            return
        self._bias_fit.add(t_ref, t_s, R_01, sigma)
        self._bias_fit.forget_before(t_s - ic.bias_fit_s)
        self._turning_since = t_ref if self._turning_since is None else self._turning_since
        if t_s - self._turning_since < ic.bias_fit_min_s:
            return
        bias = self._bias_fit.solve()
        if np.linalg.norm(bias) < 3.0 * ic.rotation_rate_sigma:
            self._rotation_bias = bias

    def _start_reference(self, frame: _Frame) -> None:
        self._ref, self._recent = frame, []

    def _ray_rotation(self, ids: np.ndarray, uv: np.ndarray, fallback: np.ndarray) -> np.ndarray:
        """``R_wc`` that maps the tracks' bearings onto their world rays (landmarks at infinity):
        every track seen so far votes, so the rotation does not drift by chaining references."""
        has = np.fromiter((int(j) in self._rays for j in ids), bool, len(ids))
        if has.sum() < self.config.min_tracks:
            return fallback
        f_w = np.stack([self._rays[int(j)] for j in ids[has]])
        R, inl = rotation_between(_bearings(uv[has], self.K), f_w)
        return R if inl.sum() >= self.config.min_tracks else fallback

    def _rotation_result(self, t_s: float, T: np.ndarray, inliers: int, outliers: np.ndarray,
                         ids: np.ndarray, uv: np.ndarray) -> OdometryResult:
        """A window placed by rotation alone (and the IMU's position once initialised: a map
        starting again); its new tracks get world rays from this rotation."""
        T_imu = self._imu_pose(t_s)
        if T_imu is not None:
            T = T.copy()
            T[:3, 3] = T_imu[:3, 3]
        elif self._carry is not None:  # a map starting again after LOST: the camera did not stop
            t0, p0, v = self._carry
            T = T.copy()
            T[:3, 3] = p0 + v * min(t_s - t0, self.config.max_carry_s)
        f_w = _bearings(uv, self.K) @ T[:3, :3].T
        for j, f in zip(ids.tolist(), f_w):
            self._rays.setdefault(j, f)
        for j in outliers.tolist():
            self._rays.pop(j, None)
        self._advance(t_s, T)
        self.counts[ROTATION] += 1
        return OdometryResult(self._T.copy(), ROTATION, self._current, inliers, outliers)

    def _two_view(self, frame: _Frame, t_s: float, ids: np.ndarray, uv: np.ndarray):
        """The map's start from ``frame`` to this window (at ``t_s``): essential matrix (or, for a
        scene that is mostly one plane, a homography: ORB-SLAM's model selection), relative pose and
        triangulated landmarks, as ``(frame, T_wc, inliers, common ids, landmarks)``; None if not
        well posed (too few common tracks, too little angle, or a rotation explains as much).
        Where the gyro covers the two, its rotation replaces the model's and the tracks give the
        translation's direction alone (:func:`translation_given_rotation`)."""
        c = self.config
        common, ia, ib = np.intersect1d(frame.ids, ids, return_indices=True)
        if len(common) < c.init_min_inliers:
            return None
        T_ref, p0, p1 = frame.T_wc, frame.uv[ia], uv[ib]
        f0, f1 = _bearings(p0, self.K), _bearings(p1, self.K)
        E, mask = cv2.findEssentialMat(p0, p1, self.K, method=cv2.RANSAC, prob=0.999, threshold=c.ransac_px)
        if E is None or E.shape != (3, 3):
            return None
        H, h_mask = cv2.findHomography(p0, p1, cv2.RANSAC, c.ransac_px)
        motion = None
        if H is not None and _homography_share(H, E, self.K, p0, p1) > c.homography_share:
            motion = self._homography_motion(H, h_mask.reshape(-1) > 0, T_ref, f0, f1)
        if motion is None or motion[2].sum() < c.init_min_inliers:  # else the essential matrix, as without one
            _, R, t, mask = cv2.recoverPose(E, p0, p1, self.K, mask=mask)
            motion = R, t.reshape(3), mask.reshape(-1) > 0
        R, t, inl = motion
        turn = self._gyro_turn(frame.t_s, t_s)
        if turn is not None:
            R = turn[0].T
            t, inl = translation_given_rotation(f0, f1, R, c.ransac_px / self.K[0, 0], inl)
        if inl.sum() < c.init_min_inliers or inl.sum() < 1.5 * rotation_between(f0, f1)[1].sum():
            return None  # (the rotation explains as much: no baseline yet)
        T_cur = _moved(T_ref, R, t)
        X, ang = triangulate(T_ref, T_cur, f0, f1)
        z0, z1 = _in_camera(T_ref, X)[:, 2], _in_camera(T_cur, X)[:, 2]
        good = inl & (z0 > 0) & (z1 > 0) & (ang > np.radians(c.min_angle_deg) * 0.5)
        # enough angle over the model's inliers (under the gyro's rotation no rotation error adds to it)
        need = c.min_angle_deg if turn is None else c.gyro_init_angle_deg
        if good.sum() < c.init_min_inliers // 2 or np.median(ang[inl]) < np.radians(need):
            return None
        scale = (self._scale_hint or c.depth_scale) / float(np.median(z0[good]))
        # scale the new map about the reference camera
        T_cur[:3, 3] = T_ref[:3, 3] + scale * (T_cur[:3, 3] - T_ref[:3, 3])
        X = T_ref[:3, 3] + scale * (X - T_ref[:3, 3])
        self._remember_angles(common[good], ang[good])
        return frame, T_cur, inl, common, {int(j): x for j, x in zip(common[good], X[good])}

    def _homography_motion(self, H: np.ndarray, ransac: np.ndarray, T_ref: np.ndarray, f0: np.ndarray,
                           f1: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """``(R_10, unit t_10, inliers)`` of the homography's decomposition (``f0``, ``f1``: the
        correspondences' bearings in the reference and this window) that puts most of its
        RANSAC inliers in front of both cameras; None when none does, or when another comes close
        (an ambiguous decomposition: ORB-SLAM asks for 4/3 the runner-up's points)."""
        found = []
        _, Rs, ts, _ = cv2.decomposeHomographyMat(H, self.K)
        for R, t in zip(Rs, ts):
            t = t.reshape(3)
            if np.linalg.norm(t) < 1e-9:
                continue
            t = t / np.linalg.norm(t)
            T_cur = _moved(T_ref, R, t)
            X, _ = triangulate(T_ref, T_cur, f0, f1)
            found.append((R, t, ransac & (_in_camera(T_ref, X)[:, 2] > 0) & (_in_camera(T_cur, X)[:, 2] > 0)))
        found.sort(key=lambda m: -int(m[2].sum()))
        if not found or (len(found) > 1 and found[1][2].sum() >= 0.75 * found[0][2].sum()):
            return None
        return found[0]

    # --- tracking -------------------------------------------------------------------------

    def _track(self, t_s: float, ids: np.ndarray, uv: np.ndarray) -> OdometryResult:
        c = self.config
        has = np.fromiter((int(j) in self.landmarks for j in ids), bool, len(ids))
        if has.sum() < c.min_pnp_inliers:
            return self._lost(t_s, ids, uv)
        lm_ids = ids[has]
        X = np.stack([self.landmarks[int(j)] for j in lm_ids])
        T_guess = _inverse(self.predicted(t_s))  # T_cw
        rvec, _ = cv2.Rodrigues(T_guess[:3, :3])
        tvec = T_guess[:3, 3].copy()
        ok, rvec, tvec, inl = cv2.solvePnPRansac(X, uv[has], self.K, None, rvec, tvec.reshape(3, 1),
                                                 useExtrinsicGuess=True, iterationsCount=100,
                                                 reprojectionError=c.pnp_px, confidence=0.999,
                                                 flags=cv2.SOLVEPNP_ITERATIVE)
        if not ok or inl is None or len(inl) < c.min_pnp_inliers:
            return self._lost(t_s, ids, uv)
        inl = inl.reshape(-1)
        rvec, tvec = cv2.solvePnPRefineLM(X[inl], uv[has][inl], self.K, None, rvec, tvec)
        T_cw = np.eye(4)
        T_cw[:3, :3], T_cw[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.reshape(3)
        turn = self._gyro_turn(self._t, t_s)
        if turn is not None:  # the gyro's turn since the last window holds most of the rotation
            T_cw = refine_pose(X[inl], uv[has][inl], self.K, T_cw, (self._T[:3, :3] @ turn[0]).T, turn[1],
                               c.bundle.pixel_sigma, c.bundle.huber_k)
        T_wc = _inverse(T_cw)
        if self._implausible(t_s, T_wc):
            return self._lost(t_s, ids, uv)
        mask = np.zeros(len(lm_ids), bool)
        mask[inl] = True
        outliers = lm_ids[~mask]
        for j in outliers:
            self.landmarks.pop(int(j), None)
        self._advance(t_s, T_wc)
        self._remember_first(t_s, T_wc, ids, uv)
        kf = self.keyframes[self._current]
        if self._wants_keyframe(t_s, kf, ids, uv, int(mask.sum())):
            previous = self._current
            n = self._add_keyframe(t_s, T_wc, ids, uv)
            before = self._snapshot(previous, n)
            self._triangulate(n)
            moved = self._local_bundle(n)
            if self._scale_jumped(before):
                self._restore(before)
                moved = []
            self.keyframes[n].landmarks_seen = self._seen_landmarks(n)
            aligned = self._initialise_inertial()
            if aligned is not None:
                moved = list(self.keyframes)
            elif self._refining():
                moved = sorted(set(moved) | set(self._local_bundle(n, chain=self._map_keyframes(), first_bias_prior=True)))
            self._T = self.keyframes[n].T_wc.copy()
            self.counts[KEYFRAME] += 1
            return OdometryResult(self._T.copy(), KEYFRAME, n, int(mask.sum()), outliers, new_keyframe=n,
                                  moved=tuple(k for k in moved if k != n), aligned=aligned,
                                  replaced=self.replace_windows())
        self.counts[TRACKED] += 1
        if self.inertial is not None and self.vi is None:
            self._tracked.append((t_s, T_wc))
        if c.replace_windows:
            inliers = np.isin(ids, lm_ids[mask])  # placed again on these alone: tracks given a landmark since are
            # triangulated from the keyframes, whose errors they share (tried with every track: the sparse demo
            # 2.2-2.4 -> 2.3-3.1 % of its path)
            self._placed.append(_Placed(t_s, self._current, self.relative_sim(self._current, T_wc),
                                        ids[inliers], uv[inliers]))
        return OdometryResult(T_wc, TRACKED, self._current, int(mask.sum()), outliers)

    def _implausible(self, t_s: float, T_wc: np.ndarray) -> bool:
        """A pose that moved faster than ``max_speed_depths`` scene depths a second since the last
        window: PnP on landmarks that no longer agree with the map (their scale run away)."""
        depth = self._median_depth(self._current)
        if self._t is None or t_s <= self._t or not np.isfinite(depth):
            return False
        speed = np.linalg.norm(T_wc[:3, 3] - self._T[:3, 3]) / (t_s - self._t)
        return bool(speed > self.config.max_speed_depths * depth)

    def _wants_keyframe(self, t_s: float, kf: OdoKeyframe, ids: np.ndarray, uv: np.ndarray, tracked: int) -> bool:
        c = self.config
        if tracked < c.keyframe_tracked * max(kf.landmarks_seen, 1) or t_s - kf.t_s > c.max_keyframe_gap_s:
            return True
        common, ia, ib = np.intersect1d(kf.ids, ids, return_indices=True)
        if len(common) < c.min_tracks:
            return True
        R_ck = self._T[:3, :3].T @ kf.T_wc[:3, :3]
        moved = _project(_bearings(kf.uv[ia], self.K) @ R_ck.T, self.K) - uv[ib]
        return float(np.median(np.linalg.norm(moved, axis=1))) > c.keyframe_parallax_px

    def _remember_first(self, t_s: float, T_wc: np.ndarray, ids: np.ndarray, uv: np.ndarray) -> None:
        """Keep each live track's first tracked pose and pixel: a track born between keyframes is
        triangulated from there (a wider baseline than the next keyframe pair gives)."""
        first = self._first
        self._first = {j: first.get(j) or (t_s, p) for j, p in zip(ids.tolist(), uv)}
        poses = {**self._first_poses, t_s: T_wc}
        self._first_poses = {t: poses[t] for t in {t for t, _ in self._first.values()}}

    def _lost(self, t_s: float, ids: np.ndarray, uv: np.ndarray) -> OdometryResult:
        """PnP failed: re-initialise from the predicted pose, keeping the scale of the map (and,
        until it has, moving on at the last velocity: see :meth:`_rotation_result`)."""
        T = self.predicted(t_s)
        kfs = [self.keyframes[k] for k in self._map_keyframes()[-3:]]  # bundle-adjusted: steadier than the last step
        if len(kfs) >= 2 and kfs[-1].t_s > kfs[0].t_s:
            self._carry = (t_s, T[:3, 3].copy(), (kfs[-1].T_wc[:3, 3] - kfs[0].T_wc[:3, 3]) / (kfs[-1].t_s - kfs[0].t_s))
        depths = [self._median_depth(k) for k in list(self.keyframes)[-2:]]
        depths = [d for d in depths if np.isfinite(d) and d > 0]
        if depths:  # the last keyframes' depth pulled towards the world's unit: restarts do not walk the scale away
            w = self.config.restart_pull
            self._scale_hint = float(np.median(depths) ** (1 - w) * self._unit_depth ** w)
        self._retire_landmarks()
        self._advance(t_s, T)
        self._start_reference(_Frame(t_s, T.copy(), ids, uv))
        self._rays = {}
        self._first, self._first_poses = {}, {}
        self._map_starts.append(max(self.keyframes, default=-1) + 1)
        self._tracked = []
        self.counts[LOST] += 1
        return OdometryResult(T.copy(), LOST, self._current, 0, np.zeros(0, np.int64))

    @property
    def unit_depth(self) -> float:
        """The scene depth the world's unit stands for (world units): the first map's median
        landmark depth, kept through restarts (``restart_pull``) and metric starts."""
        return self._unit_depth

    @property
    def relocalising(self) -> bool:
        """A map was lost and no new one has started yet: :meth:`relocalise` may place the window."""
        return self._ref is not None and bool(self.keyframes)

    def relocalise(self, t_s: float, ids: np.ndarray, uv: np.ndarray, matches: list[PlaceMatch],
                   config: PlacesConfig) -> OdometryResult | None:
        """Place a window of a lost map in an earlier map: PnP-RANSAC on the landmarks of the
        keyframe tracks that its tracks ``ids`` (at ``uv``) matched (``matches``, best first; a
        track or landmark matched twice keeps its first match). Accepted, the window becomes a
        keyframe and its matched tracks take the landmarks' ids (``renamed``, for the tracker to
        follow), once the window before was placed alike (:meth:`_placed_alike`); None until then,
        or when the matches do not hold."""
        ids = np.asarray(ids, dtype=np.int64)
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        placed = self._place(ids, uv, matches, config, lambda j: self.landmarks.get(j, self.retired.get(j)))
        if placed is None:
            return None
        T_wc, rows, lm = placed
        last, self._reloc_try = self._reloc_try, (t_s, T_wc)
        if last is None or last[0] != self._t or not self._placed_alike(last[1], T_wc, t_s - last[0], config):
            return None  # taken once the next window is placed alike
        return self._relocalised(t_s, ids, uv, rows, lm, T_wc, matches[0].keyframe)

    def _placed_alike(self, T_a: np.ndarray, T_b: np.ndarray, dt: float, config: PlacesConfig) -> bool:
        """Whether two windows ``dt`` apart were placed alike: within ``merge_agreement`` of the
        scene depth (plus what the last velocity covers in ``dt``) and ``merge_agreement`` radians.
        A corridor or a repeated texture places one window wrongly, rarely two alike."""
        _, _, X = self.keyframe_landmarks(self._current)
        depth = float(np.median(X[:, 2])) if len(X) else self._unit_depth
        speed = 0.0 if self._carry is None else float(np.linalg.norm(self._carry[2]))
        turn = float(np.linalg.norm(so3_log(T_a[:3, :3].T @ T_b[:3, :3])))
        a = config.merge_agreement
        return bool(np.linalg.norm(T_b[:3, 3] - T_a[:3, 3]) < a * depth + speed * dt and turn < a)

    @property
    def merging(self) -> bool:
        """The current map started after a LOST that no relocalisation recovered, and is young
        enough to be moved whole into the earlier map it may be seeing (:meth:`merge`)."""
        return self._young and self.vi is None and len(self._map_keyframes()) <= self.config.window

    def merge(self, n: int, matches: list[PlaceMatch], config: PlacesConfig) -> OdometryResult | None:
        """Keyframe ``n`` of a young map (:attr:`merging`), its tracks matched to an earlier map's
        keyframes (``matches``): where PnP on those landmarks places it, the whole young map is
        moved into the earlier map's world by the similarity that puts ``n`` there (the scale from
        the matched landmarks' depths against the young map's), and goes on in it, once an earlier
        keyframe of the young map was placed by a similarity that agrees (``merge_agreement``:
        corridors and repeated texture place one keyframe wrongly, rarely two alike, as ORB-SLAM
        asks several keyframes to agree). The returned result is keyframe ``n``'s, with
        ``merged`` and ``renamed``; None until then."""
        kf = self.keyframes[n]
        placed = self._place(kf.ids, kf.uv, matches, config, self.retired.get)
        if placed is None:
            return None
        T_old, rows, lm = placed
        young = np.array([self.landmarks.get(int(j), (np.nan,) * 3) for j in kf.ids[rows]], dtype=np.float64)
        z_young = _in_camera(kf.T_wc, young)[:, 2]
        z_old = _in_camera(T_old, np.stack([self.retired[int(j)] for j in lm]))[:, 2]
        both = np.isfinite(z_young) & (z_young > 0)
        if both.sum() < 5:
            return None
        s = float(np.median(z_old[both] / z_young[both]))
        R = T_old[:3, :3] @ kf.T_wc[:3, :3].T
        G = Sim3(R, T_old[:3, 3] - s * R @ kf.T_wc[:3, 3], s)
        last, self._merge_try = self._merge_try, (self.map_start, G)
        if last is None or last[0] != self.map_start or not self._agree(last[1], G, kf, float(np.median(z_old)),
                                                                            config):
            return None
        keyframes = tuple(self._map_keyframes())
        self._map_world(G, keyframes)
        before = kf.ids[rows].copy()
        kf.ids = kf.ids.copy()
        kf.ids[rows] = lm
        self._retire_landmarks()  # the young map's keyframes keep their points; tracking goes on on the old ones
        self.landmarks = {j: self.retired.pop(j) for j in lm.tolist()}
        kf.relocalised_from = matches[0].keyframe
        self._anchors = [*self._anchors[-2:], matches[0].keyframe]
        self._young = False
        renamed = set(before.tolist())
        self._first = {int(b): self._first[int(a)] for a, b in zip(before, lm) if int(a) in self._first} | {
            j: v for j, v in self._first.items() if j not in renamed}
        self.counts[MERGED] += 1
        return OdometryResult(kf.T_wc.copy(), KEYFRAME, n, len(rows), np.zeros(0, np.int64), new_keyframe=n,
                              moved=tuple(k for k in keyframes if k != n), renamed=(before, lm.copy()),
                              merged=(G, keyframes))

    @staticmethod
    def _agree(G1: Sim3, G2: Sim3, kf: OdoKeyframe, depth: float, config: PlacesConfig) -> bool:
        """Whether ``G1`` and ``G2`` put keyframe ``kf`` (its landmarks at ``depth``, once moved)
        at the same place: within ``merge_agreement`` of the depth, in position, scale and angle."""
        S = Sim3.from_pose(kf.T_wc, 1.0)
        A, B = G1 @ S, G2 @ S
        a = config.merge_agreement
        turn = float(np.linalg.norm(so3_log(A.R.T @ B.R)))
        return bool(np.linalg.norm(A.t - B.t) < a * depth and abs(np.log(G1.s / G2.s)) < a and turn < a)

    def _place(self, ids: np.ndarray, uv: np.ndarray, matches: list[PlaceMatch], config: PlacesConfig,
               landmark: Callable[[int], np.ndarray | None]) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """PnP-RANSAC of tracks ``ids`` at ``uv`` on the landmarks (``landmark(id)``, None if it
        has none) their matches point to: ``(T_wc, rows of the inliers, their landmark ids)``, or None."""
        live = set(ids.tolist())
        pairs: dict[int, tuple[int, np.ndarray]] = {}  # window row -> landmark id, point
        taken: set[int] = set()
        for m in matches:
            for r, j in zip(m.rows.tolist(), m.keyframe_ids.tolist()):
                X_j = None if r in pairs or j in taken or (j in live and j != ids[r]) else landmark(j)
                if X_j is not None:
                    pairs[r] = (j, X_j)
                    taken.add(j)
        if len(pairs) < config.min_inliers:
            return None
        rows = np.fromiter(pairs, np.int64, len(pairs))
        lm = np.array([j for j, _ in pairs.values()], np.int64)
        X = np.stack([x for _, x in pairs.values()])
        ok, rvec, tvec, inl = cv2.solvePnPRansac(X, uv[rows], self.K, None, iterationsCount=200,
                                                 reprojectionError=config.pnp_px, confidence=0.999,
                                                 flags=cv2.SOLVEPNP_EPNP)
        if not ok or inl is None or len(inl) < max(config.min_inliers, config.min_inlier_share * len(rows)):
            return None
        inl = inl.reshape(-1)
        rvec, tvec = cv2.solvePnPRefineLM(X[inl], uv[rows][inl], self.K, None, rvec, tvec)
        T_cw = np.eye(4)
        T_cw[:3, :3], T_cw[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.reshape(3)
        T_wc = _inverse(T_cw)
        if not np.all(_in_camera(T_wc, X[inl])[:, 2] > 0):  # a pose with landmarks behind it is no place
            return None
        return T_wc, rows[inl], lm[inl]

    def has_landmark(self, ids: np.ndarray, earlier_maps: bool = False) -> np.ndarray:
        """Which track ids have a landmark (of an earlier map only, with ``earlier_maps``)."""
        if earlier_maps:
            return np.fromiter((int(j) in self.retired for j in ids), bool, len(ids))
        return np.fromiter((int(j) in self.landmarks or int(j) in self.retired for j in ids), bool, len(ids))

    @property
    def metric_at_end(self) -> int | None:
        """The first keyframe of the map the stream end's visual-inertial start was solved on
        (:meth:`final_inertial`); None without it (no start, or one while the stream ran)."""
        return self.vi["map"] if self.vi is not None and self.vi["at_end"] else None

    @property
    def map_start(self) -> int:
        """The current map's first keyframe id (the keyframes before it are earlier maps')."""
        return self._map_starts[-1]

    def map_of(self, k: int) -> int:
        """The first keyframe id of keyframe ``k``'s map (``map_start`` while that map was current)."""
        return self._map_starts[bisect.bisect_right(self._map_starts, k) - 1]

    def _relocalised(self, t_s: float, ids: np.ndarray, uv: np.ndarray, rows: np.ndarray, lm: np.ndarray,
                     T_wc: np.ndarray, source: int) -> OdometryResult:
        """Go on in the earlier map from pose ``T_wc``: tracks ``rows`` are landmarks ``lm``."""
        before = ids[rows].copy()
        ids = ids.copy()
        ids[rows] = lm
        self.landmarks = {int(j): self.landmarks.get(int(j), self.retired.pop(int(j), None)) for j in lm}
        self._ref, self._recent, self._rays, self._carry = None, [], {}, None
        self._advance(t_s, T_wc)
        self._prev_T, self._prev_t = self._T.copy(), None  # the motion before is not this map's
        self._first, self._first_poses = {}, {}
        self._remember_first(t_s, T_wc, ids, uv)
        n = self._add_keyframe(t_s, T_wc, ids, uv)
        self.keyframes[n].landmarks_seen = len(rows)
        self.keyframes[n].relocalised_from = source
        self._young = False
        self._anchors = [*self._anchors[-2:], source]  # (the bundle adjustment holds them: a few suffice)
        self.counts[KEYFRAME] += 1
        self.counts[RELOCALISED] += 1
        return OdometryResult(T_wc.copy(), KEYFRAME, n, len(rows), np.zeros(0, np.int64), new_keyframe=n,
                              renamed=(before, lm.copy()))

    def _retire_landmarks(self) -> None:
        """The landmarks no longer anchor tracking but stay in ``retired``, so that the keyframes
        that saw them keep their points (``keyframe_landmarks``)."""
        self.retired.update(self.landmarks)
        self.landmarks = {}

    # --- keyframes ------------------------------------------------------------------------

    def _add_keyframe(self, t_s: float, T_wc: np.ndarray, ids: np.ndarray, uv: np.ndarray) -> int:
        n = max(self.keyframes, default=-1) + 1
        kf = OdoKeyframe(n, t_s, np.asarray(T_wc, dtype=np.float64).copy(), ids.copy(), uv.copy())
        state = self._imu_state(t_s)
        if state is not None:  # the IMU's velocity and the bias of the keyframe before
            kf.velocity, kf.bias = state[1], self.keyframes[self._current].bias.copy()
        self.keyframes[n] = kf
        self._current = n
        return n

    def cullable(self, k: int) -> bool:
        """Whether keyframe ``k`` may be culled: no bundle adjustment holds it any more (it is
        older than the window and the earlier keyframes the window's adjustment holds fixed),
        no relocalisation is anchored on it, and no visual-inertial initialisation still waits
        for the current map's keyframes."""
        window = self._window(self._current)
        if k not in self.keyframes or not window or k >= window[0] - 2 * self.config.window or k in self._anchors:
            return False
        return not (self.inertial is not None and self.vi is None and k >= self.map_start)

    def cull(self, keyframes: Iterable[int]) -> None:
        """Forget ``keyframes`` (each :meth:`cullable`; a revisit, say, whose view older keyframes
        hold), and the earlier maps' landmarks no remaining keyframe saw: the odometry's memory
        then follows the keyframes kept, not the stream's length."""
        for k in keyframes:
            if not self.cullable(k):
                raise ValueError(f"keyframe {k} cannot be culled (the bundle adjustment or a relocalisation holds it)")
            del self.keyframes[k]
        seen = set(itertools.chain.from_iterable(kf.ids.tolist() for kf in self.keyframes.values()))
        self.retired = {j: X for j, X in self.retired.items() if j in seen}
        self._prune_angles()

    def _snapshot(self, previous: int, n: int) -> "_Snapshot":
        """What :meth:`_restore` puts back after keyframe ``n``'s triangulation and adjustment."""
        kfs = [self.keyframes[j] for j in self._window(n)]
        states = {kf.id: (kf.T_wc.copy(), kf.velocity, kf.bias) for kf in kfs}
        return _Snapshot(previous, self._median_depth(previous), states, dict(self.landmarks))

    def _scale_jumped(self, before: "_Snapshot") -> bool:
        """True when the new keyframe's landmarks and bundle adjustment changed the previous
        keyframe's median landmark depth more than ``max_scale_jump`` times: new landmarks that
        agree with a bad pose and outnumber the old ones, and the map rescaled to fit them (its
        depth then drifts without bound). A refinement moves it far less."""
        if before.keyframe not in self.keyframes or not np.isfinite(before.depth):
            return False
        ratio = self._median_depth(before.keyframe) / before.depth
        return not (1 / self.config.max_scale_jump <= ratio <= self.config.max_scale_jump)

    def _restore(self, before: "_Snapshot") -> None:
        """Undo a keyframe's triangulation and bundle adjustment (see :meth:`_scale_jumped`)."""
        for j, (T, velocity, bias) in before.states.items():
            kf = self.keyframes[j]
            kf.T_wc, kf.velocity, kf.bias = T, velocity, bias
        self.landmarks = before.landmarks
        self.rejected_bundles += 1

    def _window(self, n: int) -> list[int]:
        return sorted(self.keyframes)[-self.config.window:]

    def _triangulate(self, n: int) -> None:
        """New landmarks from the tracks of keyframe ``n`` that an older window keyframe saw, or
        else from where each was first tracked."""
        c = self.config
        new = self.keyframes[n]
        fresh = ~np.isin(new.ids, np.fromiter(self.landmarks, np.int64, len(self.landmarks)))
        for k in self._window(n)[:-1]:  # oldest first: the widest baseline
            if not fresh.any():
                break
            old = self.keyframes[k]
            common, ia, ib = np.intersect1d(old.ids, new.ids[fresh], return_indices=True)
            if len(common):
                ib = np.flatnonzero(fresh)[ib]
                fresh[ib[self._add_landmarks(common, old.T_wc, old.uv[ia], new, ib, c.min_angle_deg)]] = False
        by_window: dict[float, list[int]] = {}  # the rest, by the window where each was first tracked
        for i in np.flatnonzero(fresh):
            seen = self._first.get(int(new.ids[i]))
            if seen is not None and seen[0] < new.t_s:
                by_window.setdefault(seen[0], []).append(int(i))
        for t, rows in by_window.items():
            uv_a = np.array([self._first[int(new.ids[i])][1] for i in rows])
            self._add_landmarks(new.ids[rows], self._first_poses[t], uv_a, new, np.array(rows), c.first_seen_angle_deg)

    def _add_landmarks(self, ids: np.ndarray, T_a: np.ndarray, uv_a: np.ndarray, new: OdoKeyframe, rows: np.ndarray,
                       min_angle_deg: float) -> np.ndarray:
        """Triangulate tracks ``ids`` seen at ``uv_a`` from pose ``T_a`` and at rows ``rows`` of
        keyframe ``new``; keep those in front of both, at ``min_angle_deg`` at least and
        reprojecting well. Returns the mask of those kept."""
        c = self.config
        uv_b = new.uv[rows]
        X, ang = triangulate(T_a, new.T_wc, _bearings(uv_a, self.K), _bearings(uv_b, self.K))
        Xa, Xb = _in_camera(T_a, X), _in_camera(new.T_wc, X)
        err = np.maximum(np.linalg.norm(_project(Xa, self.K) - uv_a, axis=1),
                         np.linalg.norm(_project(Xb, self.K) - uv_b, axis=1))
        good = (Xa[:, 2] > 0) & (Xb[:, 2] > 0) & (ang > np.radians(min_angle_deg)) & (err < c.max_reprojection_px)
        for j, x in zip(ids[good], X[good]):
            self.landmarks[int(j)] = x
        self._remember_angles(ids[good], ang[good])
        return good

    def _remember_angles(self, ids: np.ndarray, angles: np.ndarray) -> None:
        """Keep each new landmark's triangulation angle (:meth:`parallax`); the angles of landmarks
        gone from the map are dropped once they are as many as the map's."""
        self._angles.update(zip(ids.tolist(), angles.tolist()))
        if len(self._angles) > 2 * (len(self.landmarks) + len(self.retired)) + 1000:
            self._prune_angles()

    def _prune_angles(self) -> None:
        """Only the angles of landmarks the map still has."""
        self._angles = {j: a for j, a in self._angles.items() if j in self.landmarks or j in self.retired}

    def _local_bundle(self, n: int, chain: list[int] | None = None, first_bias_prior: bool = False) -> list[int]:
        """Bundle adjustment over the window's keyframes (or over ``chain``); removes observations
        that stay bad. With the IMU initialised, consecutive keyframes from the one before the
        window are tied by IMU factors. Tracks live on through LOST, so keyframes of an earlier
        map see the new map's landmarks: they are held where they are, with the observations
        that agree with the new map (:meth:`_agreeing`), which tie it to the old one."""
        c = self.config
        window = self._window(n) if chain is None else chain
        lm = self.landmarks
        obs = self._observations(window)
        if obs is None:
            return []
        points_ids = np.unique(obs.lm)
        used = sorted(set(obs.kf.tolist()))
        terms = self._inertial_terms(window, first_bias_prior)
        anchor = None  # fewer than two fixed keyframes: the scale is kept by a range factor
        if terms is not None:  # the IMU holds the scale; the gauge is the keyframe before the window
            observed = set(used)  # keyframes of an older map in the chain are held where they are
            used = sorted(observed | set(terms.ids))
            fixed = {k for k in used if k not in window or k not in observed or k < self.map_start} or {used[0]}
            # a whole chain (initialisation, refinement): only the gauge's pose is held
            terms.fixed = fixed & set(terms.ids) - ({used[0]} if chain is not None else set())
        else:
            fixed = {k for k in used if k not in window or k < self.map_start}
            free = [k for k in used if k not in fixed]
            if not fixed and len(free) >= 2:
                fixed, anchor = {free[0]}, (free[0], free[1])
            elif len(fixed) == 1 and free:
                anchor = (next(iter(fixed)), free[0])
            if len(fixed) + (anchor is not None) < 2:
                return []
        poses = {k: self.keyframes[k].T_wc for k in used}
        points = {int(j): lm[int(j)] for j in points_ids}
        rotations = [] if terms is not None else self._gyro_rotations(used)  # (IMU factors hold the rotation)
        bundle = c.bundle if terms is None else replace(c.bundle, pixel_sigma=self.inertial.config.visual_pixel_sigma)
        # the whole map with the IMU, held by its first keyframe alone: gravity's direction is the IMU's to refine
        tilt = self.inertial.config.gauge_tilt_sigma if terms is not None and chain is not None and fixed == {used[0]} else None
        poses, points = bundle_adjust(poses, points, obs, self.K, fixed, bundle, scale_anchor=anchor,
                                      inertial=terms, rotations=rotations, fixed_rotation_sigma=tilt)
        if terms is not None:
            for k in terms.ids:
                self.keyframes[k].velocity, self.keyframes[k].bias = terms.velocity[k], terms.bias[k]
        for k, T in poses.items():
            self.keyframes[k].T_wc = T
        lm.update(points)
        err = reprojection_errors(poses, points, obs, self.K)
        bad = np.unique(obs.lm[err > c.max_reprojection_px])
        for j in bad:
            lm.pop(int(j), None)
        return [k for k in used if k not in fixed or tilt is not None]

    def _observations(self, window: list[int], outside: bool = True,
                      landmarks: dict[int, np.ndarray] | None = None) -> Observations | None:
        """The observations of the landmarks seen at least twice, one of them from ``window``;
        with ``outside``, also from keyframes near the window (keyframes of an earlier map: only
        those that agree with this one). ``landmarks``: the live ones unless given (a lost map's
        own, retired: its keyframes all count). None when too few landmarks."""
        lm = self.landmarks if landmarks is None else landmarks
        kf_rows, lm_rows, uv_rows = [], [], []
        members = set(window)
        for k, kfr in self.keyframes.items():
            if k not in members and (not outside or k < window[0] - 2 * self.config.window and k not in self._anchors):
                continue
            sel = np.fromiter((int(j) in lm for j in kfr.ids), bool, len(kfr.ids))
            if k < self.map_start and landmarks is None:
                sel[np.flatnonzero(sel)[~self._agreeing(kfr, kfr.ids[sel], kfr.uv[sel])]] = False
            kf_rows.append(np.full(sel.sum(), k))
            lm_rows.append(kfr.ids[sel])
            uv_rows.append(kfr.uv[sel])
        obs = Observations(np.concatenate(kf_rows), np.concatenate(lm_rows), np.concatenate(uv_rows))
        seen_in_window = np.unique(obs.lm[np.isin(obs.kf, window)])
        n_obs = np.bincount(np.searchsorted(seen_in_window, obs.lm[np.isin(obs.lm, seen_in_window)]),
                            minlength=len(seen_in_window))
        points_ids = seen_in_window[n_obs >= 2]
        if len(points_ids) < self.config.min_pnp_inliers:
            return None
        keep = np.isin(obs.lm, points_ids)
        return Observations(obs.kf[keep], obs.lm[keep], obs.uv[keep])

    def refine(self) -> list[int]:
        """At the end of a stream: a bundle adjustment over the current map's last
        ``final_keyframes`` keyframes, so that those the window left behind agree with every
        landmark seen since (solved again without the landmarks a pass found bad, three passes at
        most). Returns the keyframes it moved."""
        n = self.config.final_keyframes
        ids = self._map_keyframes()[-n:] if n > 0 else []
        if len(ids) <= self.config.window:  # the window's adjustments saw them together
            return []
        moved: set[int] = set()
        for _ in range(3):  # solved again while a pass removes landmarks that stayed bad (ORB-SLAM's two stages)
            before = len(self.landmarks)
            moved.update(self._local_bundle(ids[-1], chain=ids))
            if len(self.landmarks) == before:
                break
        return sorted(moved)

    @property
    def placing_from(self) -> float | None:
        """The time of the oldest window :meth:`replace_windows` may still place again (None: none)."""
        return self._placed[0].t_s if self._placed else None

    def replace_windows(self, final: bool = False) -> tuple[tuple[float, int, np.ndarray], ...]:
        """Tracked windows placed again, ``(t, keyframe, T_wc)``: those of keyframes the local
        bundle adjustment has left behind (every one kept, with ``final``), by PnP from their
        tracked pose on their inliers' landmarks as adjusted since. A window tracked against
        landmarks still unrefined carries their errors, which its keyframe, adjusted with them,
        no longer has. As in tracking, the gyro's turn from the window before (from the
        keyframe, for its first) is the rotation's prior. Once the visual-inertial
        initialisation has given the keyframes states, the windows between two are placed with
        the IMU too (:func:`~.inertial.place_windows`). Windows left with too few landmarks
        keep their pose."""
        first = self._window(self._current)[0] if self.keyframes else 0
        due = [p for p in self._placed if final or p.keyframe < first]
        self._placed = [p for p in self._placed if not (final or p.keyframe < first)]
        out = []
        for k, group in itertools.groupby(due, key=lambda p: p.keyframe):
            kf = self.keyframes.get(k)
            if kf is not None:
                out += self._replace_group(kf, list(group))
        return tuple(out)

    def _replace_group(self, kf: OdoKeyframe, group: list[_Placed]) -> list[tuple[float, int, np.ndarray]]:
        """The windows ``group`` tracked on keyframe ``kf`` (in time order), placed again."""
        placed, t_before, T_before = [], kf.t_s, kf.T_wc
        for p in group:
            found = self._place_again(p, kf, t_before, T_before)
            if found is not None:
                placed.append((p.t_s, *found))
            t_before, T_before = p.t_s, self._as_tracked(kf, p) if found is None else found[0]
        start, end = self._states_about(kf, placed)
        if start is not None:
            poses = place_windows(self.inertial, start, end, placed)
            placed = [(t, T, info) for (t, _, info), T in zip(placed, poses)]
        return [(t, kf.id, T) for t, T, _ in placed]

    def _states_about(self, kf: OdoKeyframe, placed: list) -> tuple[NavPoint | None, NavPoint | None]:
        """The solved states of keyframe ``kf`` and of the next keyframe of its map after the
        windows ``placed`` (None without the IMU's states, or with no windows)."""
        if not placed or self.vi is None or kf.velocity is None or kf.id < self.map_start:
            return None, None
        later = [k for k in self.keyframes.values() if k.id > kf.id and k.t_s > placed[-1][0]]
        nxt = min(later, key=lambda k: k.t_s) if later else None
        end = None if nxt is None or nxt.velocity is None else NavPoint(nxt.t_s, nxt.T_wc, nxt.velocity, nxt.bias)
        return NavPoint(kf.t_s, kf.T_wc, kf.velocity, kf.bias), end

    @staticmethod
    def _as_tracked(kf: OdoKeyframe, p: _Placed) -> np.ndarray:
        """Window ``p``'s ``T_wc`` as tracked, on its keyframe ``kf`` where that is now."""
        return (Sim3.from_pose(kf.T_wc, kf.unit) @ p.S_kc).T_wc

    def _place_again(self, p: _Placed, kf: OdoKeyframe, t_before: float, T_before: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray] | None:
        """Window ``p``'s pose on the landmarks as they are now, the gyro's turn since the pose
        ``T_before`` at ``t_before`` its rotation's prior, and the pose's information from its
        inliers (at the pixel sigma of the adjustments with the IMU); None: too few inliers."""
        c = self.config
        has = np.fromiter((int(j) in self.landmarks for j in p.ids), bool, len(p.ids))
        if has.sum() < c.min_pnp_inliers:
            return None
        X, uv = np.stack([self.landmarks[int(j)] for j in p.ids[has]]), p.uv[has]
        T_cw = _inverse(self._as_tracked(kf, p))
        turn = self._gyro_turn(t_before, p.t_s)
        prior = () if turn is None else ((T_before[:3, :3] @ turn[0]).T, turn[1])
        inliers = np.ones(len(X), bool)
        for _ in range(2):  # refined, then again without the points it leaves beyond PnP's threshold
            T_cw = refine_pose(X[inliers], uv[inliers], self.K, T_cw, *prior, pixel_sigma=c.bundle.pixel_sigma,
                               huber_k=c.bundle.huber_k)
            inliers = np.linalg.norm(_project(_in_camera(_inverse(T_cw), X), self.K) - uv, axis=1) < c.pnp_px
            if inliers.sum() < c.min_pnp_inliers:
                return None
        sigma = c.bundle.pixel_sigma if self.inertial is None else self.inertial.config.visual_pixel_sigma
        return _inverse(T_cw), pose_information(X[inliers], uv[inliers], self.K, T_cw, sigma, c.bundle.huber_k)

    def _gyro_rotations(self, used: list[int]) -> list[tuple[int, int, np.ndarray, float]]:
        """The gyro's turn between consecutive keyframes of ``used`` (sorted), as bundle terms."""
        out = []
        for a, b in zip(used[:-1], used[1:]):
            turn = self._gyro_turn(self.keyframes[a].t_s, self.keyframes[b].t_s)
            if turn is not None:
                out.append((a, b, *turn))
        return out

    def _agreeing(self, kf: OdoKeyframe, ids: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """Which of keyframe ``kf``'s observations ``uv`` of landmarks ``ids`` reproject in front
        of it and within ``max_reprojection_px``: an older map's keyframe keeps only those, so a new
        map that starts a little off neither drags it nor loses the landmarks it saw."""
        Xc = _in_camera(kf.T_wc, np.stack([self.landmarks[int(j)] for j in ids])) if len(ids) else np.zeros((0, 3))
        err = np.linalg.norm(_project(Xc, self.K) - uv, axis=1)
        return (Xc[:, 2] > 0) & (err < self.config.max_reprojection_px)

    def _inertial_terms(self, window: list[int], first_bias_prior: bool) -> InertialTerms | None:
        """The IMU part of a bundle adjustment over ``window``: consecutive keyframes from the one
        before it, as far back as every keyframe has a state (None before the initialisation)."""
        if self.vi is None:
            return None
        order = sorted(self.keyframes)
        start = order.index(window[0])
        ids = order[max(start - 1, 0):order.index(window[-1]) + 1]
        while ids and self.keyframes[ids[0]].velocity is None:
            ids = ids[1:]
        if len(ids) < 2 or any(self.keyframes[k].velocity is None for k in ids):
            return None
        kfs = [self.keyframes[k] for k in ids]
        ic = self.inertial.config
        return InertialTerms(self.inertial, ids, {k.id: k.t_s for k in kfs}, {k.id: k.velocity for k in kfs},
                             {k.id: k.bias for k in kfs}, set(),
                             (ic.bias_acc_sigma, ic.bias_gyro_sigma) if first_bias_prior else None)

    # --- results --------------------------------------------------------------------------

    def _seen_landmarks(self, k: int) -> int:
        return sum(int(j) in self.landmarks for j in self.keyframes[k].ids)

    def _median_depth(self, k: int) -> float:
        kfr = self.keyframes[k]
        X = [self.landmarks[int(j)] for j in kfr.ids if int(j) in self.landmarks]
        if not X:
            return float("nan")
        return float(np.median(_in_camera(kfr.T_wc, np.stack(X))[:, 2]))

    def keyframe_landmarks(self, k: int, near: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(track ids, undistorted pixels (N,2), camera-frame points (N,3))`` of the landmarks
        that keyframe ``k`` saw; with ``near``, then those that the keyframes within ``near`` of it
        in its map saw and it did not (a track lost and found again is a new landmark), in front of
        it, at their projections (which may fall outside the image: the caller crops)."""
        kfr = self.keyframes[k]
        ids = kfr.ids.tolist()
        seen = set(ids)
        for m in self._near_keyframes(k, near):
            extra = [j for j in self.keyframes[m].ids.tolist() if j not in seen]
            seen.update(extra)
            ids += extra
        found = [self.landmarks.get(j, self.retired.get(j)) for j in ids]  # no merged copy
        sel = np.fromiter((x is not None for x in found), bool, len(found))
        if not sel.any():
            return np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 3))
        Xc = _in_camera(kfr.T_wc, np.stack([x for x in found if x is not None])) / kfr.unit
        own = (np.arange(len(ids)) < len(kfr.ids))[sel]
        pixels = np.empty((len(Xc), 2))
        pixels[own] = kfr.uv[sel[:len(kfr.ids)]]
        pixels[~own] = _project(Xc[~own], self.K)
        keep = own | (Xc[:, 2] > 0)
        return np.asarray(ids, np.int64)[sel][keep], pixels[keep], Xc[keep]

    def _near_keyframes(self, k: int, near: int) -> list[int]:
        """The keyframes within ``near`` places of ``k`` (in id order) that belong to its map."""
        if near <= 0:
            return []
        order = list(self.keyframes)
        i = order.index(k)
        return [m for m in order[max(0, i - near):i + near + 1] if m != k and self.map_of(m) == self.map_of(k)]

    def parallax(self, k: int, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """How well the landmarks ``ids`` are measured about keyframe ``k``: the widest angle (rad)
        at each between the rays to two keyframes within ``window`` of ``k`` that saw it (``k``
        among them where it did), or the angle it was triangulated from when that is wider (a
        track's first pose, not a keyframe); and how many of those keyframes saw it."""
        found = [self.landmarks.get(int(j), self.retired.get(int(j))) for j in ids]
        X = np.stack([np.full(3, np.nan) if x is None else x for x in found]) if len(ids) else np.zeros((0, 3))
        best = np.array([self._angles.get(int(j), 0.0) for j in ids])
        views = np.zeros(len(ids), np.int64)
        rays = []
        for m in range(k - self.config.window, k + self.config.window + 1):
            kfm = self.keyframes.get(m)
            seen = np.isin(ids, kfm.ids) if kfm is not None else None
            if seen is None or not seen.any():
                continue
            views += seen
            ray = np.full_like(X, np.nan)
            ray[seen] = kfm.T_wc[:3, 3] - X[seen]
            rays.append(ray / np.linalg.norm(ray, axis=1, keepdims=True))
        for a, b in itertools.combinations(rays, 2):
            cos = np.sum(a * b, axis=1)
            both = np.isfinite(cos)
            best[both] = np.maximum(best[both], np.arccos(np.clip(cos[both], -1.0, 1.0)))
        return np.nan_to_num(best), views

    def relative_sim(self, a: int, T_wc: np.ndarray | int) -> Sim3:
        """``S_ab`` between keyframe ``a`` and a keyframe id or a pose, in ``a``'s own unit
        (and ``b``'s, for a keyframe)."""
        unit_a = self.keyframes[a].unit
        unit_b = unit_a
        if isinstance(T_wc, (int, np.integer)):
            unit_b, T_wc = self.keyframes[int(T_wc)].unit, self.keyframes[int(T_wc)].T_wc
        T = _inverse(self.keyframes[a].T_wc) @ np.asarray(T_wc)
        return Sim3(T[:3, :3], T[:3, 3] / unit_a, unit_b / unit_a)

    def summary(self) -> dict:
        """Counts by status and, with an IMU, the initialisation and the last keyframe's bias (and
        the gyro's bias fitted while the first map waited for parallax, ``bias_gyro_turning``)."""
        out: dict = {"counts": dict(self.counts), "rejected_bundles": self.rejected_bundles}
        if self.inertial is not None:
            last = self.keyframes.get(self._current)
            bias = None if last is None or last.bias is None else last.bias
            out["inertial"] = {"samples": len(self.inertial), "initialised": self.vi is not None, **(self.vi or {}),
                               **({} if bias is None else {"bias_acc": bias[:3].tolist(), "bias_gyro": bias[3:].tolist()}),
                               **({"bias_gyro_turning": self._rotation_bias.tolist()} if self._rotation_bias.any() else {})}
        return out
