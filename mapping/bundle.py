"""Keyframe bundle adjustment in gtsam: poses and landmarks from pixel observations.

One Levenberg-Marquardt solve over a sliding set of keyframes (``Pose3``, camera-to-world) and
the landmarks they see (``Point3``), each observation a ``GenericProjectionFactorCal3_S2`` under
a Huber kernel (a track that slid off its corner is down-weighted, not followed). Keyframes
named ``fixed`` (those outside the window that see the same landmarks) get tight priors. The
monocular gauge (6 degrees of freedom and the scale) needs two fixed keyframes, or one and a
``scale_anchor``: a range factor that keeps the distance between two keyframes' centres, so that
the second keyframe's direction and rotation stay free (the initial pair's errors are not frozen).
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from .inertial import InertialTerms


@dataclass(frozen=True)
class BundleConfig:
    """Settings of :func:`bundle_adjust`."""

    pixel_sigma: float = 1.0  # observation noise (pixels)
    huber_k: float = 1.345  # Huber width, in sigmas
    iterations: int = 8
    fixed_sigma: float = 1e-6  # prior sigma of the fixed keyframes (rad / world units)


@dataclass(frozen=True)
class Observations:
    """Pixel observations: keyframe ``kf[i]`` sees landmark ``lm[i]`` at ``uv[i]`` (undistorted pixels)."""

    kf: np.ndarray
    lm: np.ndarray
    uv: np.ndarray


def _X(kf: int) -> int:
    return gtsam.symbol("x", kf)


def _L(lm: int) -> int:
    return gtsam.symbol("l", lm)


def reprojection_errors(T_wc: dict[int, np.ndarray], points: dict[int, np.ndarray], obs: Observations,
                        K: np.ndarray) -> np.ndarray:
    """Pixel distance of every observation from its landmark's projection (inf behind the camera)."""
    err = np.empty(len(obs.kf))
    for kf in np.unique(obs.kf):
        sel = np.flatnonzero(obs.kf == kf)
        T = T_wc[int(kf)]
        X = np.stack([points[int(j)] for j in obs.lm[sel]])
        Xc = (X - T[:3, 3]) @ T[:3, :3]
        z = Xc[:, 2]
        uv = (Xc[:, :2] / np.where(z > 1e-9, z, 1e-9)[:, None]) * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        e = np.linalg.norm(uv - obs.uv[sel], axis=1)
        err[sel] = np.where(z > 1e-9, e, np.inf)
    return err


@dataclass(frozen=True)
class Adjusted:
    """A bundle adjustment's result: the refined poses and points, and the graph's final error
    (half the whitened residuals' sum of squares, robust kernels applied)."""

    poses: dict[int, np.ndarray]
    points: dict[int, np.ndarray]
    cost: float


def bundle_adjust(T_wc: dict[int, np.ndarray], points: dict[int, np.ndarray], obs: Observations,
                  K: np.ndarray, fixed: set[int], config: BundleConfig = BundleConfig(),
                  scale_anchor: tuple[int, int] | None = None, inertial: InertialTerms | None = None,
                  rotations: list[tuple[int, int, np.ndarray, float]] = (), fixed_rotation_sigma: float | None = None
                  ) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray]]:
    """:func:`adjust`'s poses and points."""
    result = adjust(T_wc, points, obs, K, fixed, config, scale_anchor, inertial, rotations, fixed_rotation_sigma)
    return result.poses, result.points


def adjust(T_wc: dict[int, np.ndarray], points: dict[int, np.ndarray], obs: Observations,
           K: np.ndarray, fixed: set[int], config: BundleConfig = BundleConfig(),
           scale_anchor: tuple[int, int] | None = None, inertial: InertialTerms | None = None,
           rotations: list[tuple[int, int, np.ndarray, float]] = (),
           fixed_rotation_sigma: float | None = None) -> Adjusted:
    """Refine the keyframe poses ``T_wc`` (4x4) and landmark ``points`` (3,) from ``obs``.

    Returns the refined poses (fixed ones unchanged) and points. Every observed keyframe and
    landmark must be in ``T_wc`` / ``points``; ``fixed`` must hold at least two keyframes seeing
    common landmarks, or one keyframe and a ``scale_anchor`` ``(a, b)`` whose centre distance is kept;
    otherwise the monocular problem keeps a scale freedom. With ``inertial`` (IMU factors between
    its keyframes, which set the scale) one fixed keyframe is enough; its velocities and biases
    are updated in place with the solution. ``rotations``: ``(a, b, R_ab, sigma)``, a measured
    rotation of keyframe ``b`` in keyframe ``a``'s frame (the gyro's) held at ``sigma`` radians.
    ``fixed_rotation_sigma``: the fixed keyframes' rotations are held this loosely (radians) and
    come back as solved (with the IMU: the gravity direction left to it).
    """
    cal = gtsam.Cal3_S2(float(K[0, 0]), float(K[1, 1]), float(K[0, 1]), float(K[0, 2]), float(K[1, 2]))
    pix = gtsam.noiseModel.Isotropic.Sigma(2, config.pixel_sigma)
    noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(config.huber_k), pix)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    prior = gtsam.noiseModel.Diagonal.Sigmas(np.array([config.fixed_sigma if fixed_rotation_sigma is None
                                                        else fixed_rotation_sigma] * 3 + [config.fixed_sigma] * 3))
    for kf, T in T_wc.items():
        pose = gtsam.Pose3(np.asarray(T, dtype=np.float64))
        values.insert(_X(kf), pose)
        if kf in fixed:
            graph.add(gtsam.PriorFactorPose3(_X(kf), pose, prior))
    if scale_anchor is not None:
        a, b = scale_anchor
        dist = float(np.linalg.norm(np.asarray(T_wc[a])[:3, 3] - np.asarray(T_wc[b])[:3, 3]))
        # loose, so that Levenberg-Marquardt can move (a stiff one made it reject every step); the
        # distance is made exact afterwards by rescaling, which no reprojection error sees
        sigma = gtsam.noiseModel.Isotropic.Sigma(1, max(dist, 1e-9) * 1e-2)
        graph.add(gtsam.RangeFactorPose3(_X(a), _X(b), dist, sigma))
    for j, X in points.items():
        values.insert(_L(j), np.asarray(X, dtype=np.float64))
    for kf, lm, uv in zip(obs.kf.tolist(), obs.lm.tolist(), obs.uv.astype(np.float64)):
        graph.add(gtsam.GenericProjectionFactorCal3_S2(uv, noise, _X(kf), _L(lm), cal))
    if inertial is not None:
        inertial.add_to(graph, values, _X)
    for a, b, R_ab, sigma in rotations:
        _add_rotation(graph, T_wc, a, b, R_ab, sigma)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(config.iterations)
    try:
        result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    except RuntimeError:  # an indeterminate system (too few observations): keep the input
        return Adjusted(dict(T_wc), dict(points), float("inf"))
    held = fixed if fixed_rotation_sigma is None else set()
    poses = {kf: (T_wc[kf] if kf in held else result.atPose3(_X(kf)).matrix()) for kf in T_wc}
    pts = {j: result.atPoint3(_L(j)) for j in points}
    if inertial is not None:
        inertial.velocity, inertial.bias = inertial.read(result)
    cost = float(graph.error(result))
    if scale_anchor is not None:
        _rescale_about(poses, pts, scale_anchor, dist, fixed)
    return Adjusted(poses, pts, cost)


def _add_rotation(graph: gtsam.NonlinearFactorGraph, T_wc: dict[int, np.ndarray], a: int, b: int,
                  R_ab: np.ndarray, sigma: float) -> None:
    """A between factor on the rotation of ``b`` in ``a`` alone: its translation (the current
    one) is held a thousand units loose, so that only the rotation is measured."""
    D = np.linalg.inv(np.asarray(T_wc[a], dtype=np.float64)) @ np.asarray(T_wc[b], dtype=np.float64)
    measured = gtsam.Pose3(gtsam.Rot3(np.asarray(R_ab, dtype=np.float64)), D[:3, 3])
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma] * 3 + [1e3] * 3))
    graph.add(gtsam.BetweenFactorPose3(_X(a), _X(b), measured, noise))


def _rescale_about(poses: dict[int, np.ndarray], pts: dict[int, np.ndarray], anchor: tuple[int, int],
                   dist: float, fixed: set[int]) -> None:
    """Scale the free cameras and the points about keyframe ``a``'s centre so that ``|c_a - c_b|``
    is ``dist`` again: a similarity about a fixed camera changes no projection (scale is the
    monocular gauge), so the fit stays optimal and the scale does not drift call by call."""
    a, b = anchor
    c = poses[a][:3, 3].copy()
    now = float(np.linalg.norm(poses[b][:3, 3] - c))
    if not (now > 1e-12 and np.isfinite(now)):
        return
    s = dist / now
    for kf, T in poses.items():
        if kf not in fixed:
            T = T.copy()
            T[:3, 3] = c + s * (T[:3, 3] - c)
            poses[kf] = T
    for j, X in pts.items():
        pts[j] = c + s * (np.asarray(X) - c)
