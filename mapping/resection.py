"""Camera poses with the gyroscope's rotation as a prior: from known points, and between two views.

PnP on a few landmarks tracked to a pixel or two trades rotation for translation (on a narrow
field of view a small turn and a small sideways step move the image alike), while the gyroscope
measures the turn since the last window to a few hundredths of a degree. :func:`refine_pose` is
Gauss-Newton on the Huber-weighted reprojection errors and, when given, the rotation's distance
from the gyro's, so that the points decide the translation and the gyro most of the rotation.
Between two views a short baseline leaves the essential matrix's rotation degrees off (3-4° on
the sparse validation sequences, where the gyro's is within 0.1°): :func:`translation_given_rotation`
takes the rotation as known and finds only the translation's direction from the tracks.
"""

from __future__ import annotations

import cv2
import numpy as np


def refine_pose(X: np.ndarray, uv: np.ndarray, K: np.ndarray, T_cw: np.ndarray,
                R_cw_prior: np.ndarray | None = None, rotation_sigma: float = np.inf,
                pixel_sigma: float = 1.0, huber_k: float = 1.345, iterations: int = 6) -> np.ndarray:
    """The world-to-camera pose ``T_cw`` (4x4) refined on points ``X`` (N, 3) seen at undistorted
    pixels ``uv`` (N, 2), with ``R_cw_prior`` (3x3) held at ``rotation_sigma`` (radians, per axis)
    when given. Perturbations act on the camera frame: ``x_c -> Exp(w) x_c + v``."""
    R, t = np.array(T_cw[:3, :3], dtype=np.float64), np.array(T_cw[:3, 3], dtype=np.float64)
    X, uv = np.asarray(X, dtype=np.float64), np.asarray(uv, dtype=np.float64)
    prior = R_cw_prior is not None and np.isfinite(rotation_sigma) and rotation_sigma > 0
    for _ in range(iterations):
        e, J = _residuals(X, uv, K, R, t)
        w = np.sqrt(_huber_weights(e, pixel_sigma, huber_k))
        Jw = (J * w[:, None, None]).reshape(-1, 6)
        H = Jw.T @ Jw
        g = Jw.T @ (e * w[:, None]).reshape(-1)
        if prior:
            r = _log(R_cw_prior.T @ R)  # d r / d w = R^T (to first order): J^T J = I
            H[:3, :3] += np.eye(3) / rotation_sigma ** 2
            g[:3] += R @ r / rotation_sigma ** 2
        try:
            step = -np.linalg.solve(H + 1e-9 * np.eye(6), g)
        except np.linalg.LinAlgError:
            break
        dR = _exp(step[:3])
        R, t = dR @ R, dR @ t + step[3:]
        if np.linalg.norm(step) < 1e-9:
            break
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = R, t
    return out


def pose_information(X: np.ndarray, uv: np.ndarray, K: np.ndarray, T_cw: np.ndarray, pixel_sigma: float = 1.0,
                     huber_k: float = 1.345) -> np.ndarray:
    """The (6, 6) information of the pose ``T_cw`` from points ``X`` seen at pixels ``uv``
    (Huber-weighted, at ``pixel_sigma``), in gtsam's ``Pose3`` tangent ``[rotation, translation]``
    of ``T_wc`` (the camera-frame perturbation :func:`refine_pose` uses, negated: the same matrix)."""
    e, J = _residuals(np.asarray(X, dtype=np.float64), np.asarray(uv, dtype=np.float64), K, T_cw[:3, :3], T_cw[:3, 3])
    Jw = (J * np.sqrt(_huber_weights(e, pixel_sigma, huber_k))[:, None, None]).reshape(-1, 6)
    return Jw.T @ Jw


def _residuals(X: np.ndarray, uv: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """Reprojection errors (N, 2) of ``X`` under ``x_c = R X + t`` and their Jacobians (N, 2, 6)
    in the perturbation ``x_c -> Exp(w) x_c + v``: the projection's times ``[-[x_c]x, I]``."""
    fx, fy = K[0, 0], K[1, 1]
    Xc = X @ R.T + t
    x, y, z = Xc[:, 0], Xc[:, 1], np.maximum(Xc[:, 2], 1e-9)
    e = np.stack([fx * x / z + K[0, 2], fy * y / z + K[1, 2]], axis=1) - uv
    J = np.zeros((len(X), 2, 6))
    J[:, 0, :] = np.stack([-fx * x * y / z ** 2, fx * (1 + x ** 2 / z ** 2), -fx * y / z,
                           fx / z, np.zeros_like(z), -fx * x / z ** 2], axis=1)
    J[:, 1, :] = np.stack([-fy * (1 + y ** 2 / z ** 2), fy * x * y / z ** 2, fy * x / z,
                           np.zeros_like(z), fy / z, -fy * y / z ** 2], axis=1)
    return e, J


def _huber_weights(e: np.ndarray, pixel_sigma: float, huber_k: float) -> np.ndarray:
    """Each residual's weight (N,): Huber's on its norm in sigmas, over ``pixel_sigma`` squared."""
    norm = np.linalg.norm(e, axis=1) / pixel_sigma
    return np.where(norm <= huber_k, 1.0, huber_k / np.maximum(norm, 1e-12)) / pixel_sigma ** 2


def _exp(w: np.ndarray) -> np.ndarray:
    """One rotation vector's matrix (``sim3.so3_exp`` is batched through scipy: for one rotation
    per Gauss-Newton step its object creation costs more than the step's algebra)."""
    return cv2.Rodrigues(np.asarray(w, dtype=np.float64).reshape(3, 1))[0]


def _log(R: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(R, dtype=np.float64))[0].reshape(3)


def fuse_rotation(R_a: np.ndarray, sigma_a: float, R_b: np.ndarray, sigma_b: float) -> np.ndarray:
    """The information-weighted mean of two estimates of one rotation (per-axis sigmas in
    radians): ``R_a`` turned towards ``R_b`` by ``sigma_a^2 / (sigma_a^2 + sigma_b^2)`` of the way."""
    w = sigma_a ** 2 / max(sigma_a ** 2 + sigma_b ** 2, 1e-30)
    return R_a @ _exp(w * _log(R_a.T @ R_b))


def _off_plane(A: np.ndarray, Rf0: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Each ``f1``'s angle off the epipolar plane of ``t`` (M, 3) and ``R f0`` (N, 3): (M, N)."""
    t = np.atleast_2d(t)
    return np.abs(t @ A.T) / np.maximum(np.linalg.norm(np.cross(t[:, None], Rf0[None]), axis=2), 1e-9)


def translation_given_rotation(f0: np.ndarray, f1: np.ndarray, R_10: np.ndarray, threshold: float,
                               inliers: np.ndarray | None = None, hypotheses: int = 64, iterations: int = 3
                               ) -> tuple[np.ndarray, np.ndarray]:
    """The unit translation ``t_10`` (``x_1 = R_10 x_0 + t_10``) of bearings ``f0`` -> ``f1`` (N, 3)
    under a known rotation, and its inliers (``f1`` within ``threshold`` radians of the epipolar
    plane). Each pair's constraint ``t . (R f0 x f1) = 0`` is linear in ``t``: two pairs give a
    hypothesis (RANSAC over ``hypotheses`` pairs of ``inliers``, all if None), the best one's
    inliers the weighted least singular vector; its sign the one that puts more points in
    front of both views."""
    Rf0 = f0 @ R_10.T
    Rf0 = Rf0 / np.linalg.norm(Rf0, axis=1)[:, None]
    f1 = f1 / np.linalg.norm(f1, axis=1)[:, None]
    A = np.cross(Rf0, f1)
    pool = np.flatnonzero(np.ones(len(A), bool) if inliers is None else inliers)
    if len(pool) < 2:
        return np.zeros(3), np.zeros(len(A), bool)
    pick = np.random.default_rng(0).integers(0, len(pool), (hypotheses, 2))
    T = np.cross(A[pool[pick[:, 0]]], A[pool[pick[:, 1]]])
    T = T[np.linalg.norm(T, axis=1) > 1e-12]
    T /= np.linalg.norm(T, axis=1)[:, None]
    if not len(T):
        return np.zeros(3), np.zeros(len(A), bool)
    t = T[np.argmax((_off_plane(A, Rf0, T) < threshold).sum(axis=1))]
    inl = _off_plane(A, Rf0, t)[0] < threshold
    for _ in range(iterations):
        if inl.sum() < 2:
            break
        w = 1.0 / np.maximum(np.linalg.norm(np.cross(t, Rf0[inl]), axis=1), 1e-9)
        t = np.linalg.svd(A[inl] * w[:, None])[2][-1]
        inl = _off_plane(A, Rf0, t)[0] < threshold
    # depths along both rays (d0 R f0 - d1 f1 = -t, least squares per pair: 2x2 normal equations)
    a, b = Rf0[inl], f1[inl]
    ab, aa, bb = np.sum(a * b, 1), np.sum(a * a, 1), np.sum(b * b, 1)
    det = aa * bb - ab ** 2
    r0, r1 = -(a @ t), b @ t
    d0, d1 = (bb * r0 + ab * r1) / np.where(det > 1e-12, det, np.inf), (ab * r0 + aa * r1) / np.where(det > 1e-12, det, np.inf)
    if ((d0 < 0) & (d1 < 0)).sum() > ((d0 > 0) & (d1 > 0)).sum():
        t = -t
    return t, inl
