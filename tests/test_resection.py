"""The pose refinement with the gyro's rotation as a prior, and the rotation fusion (numpy only)."""

from __future__ import annotations

import cv2
import numpy as np

from event3r_stream.mapping.resection import fuse_rotation, refine_pose, translation_given_rotation
from event3r_stream.mapping.sim3 import so3_exp, so3_log

K = np.array([[200.0, 0, 160], [0, 200, 120], [0, 0, 1]])


def _scene(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points 2-4 units ahead of a camera turned and moved off the origin, as ``(X, T_cw)``."""
    T_cw = np.eye(4)
    T_cw[:3, :3] = so3_exp(np.array([0.05, -0.1, 0.03]))
    T_cw[:3, 3] = [0.2, -0.1, 0.3]
    Xc = np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-0.8, 0.8, n), rng.uniform(2, 4, n)])
    return (Xc - T_cw[:3, 3]) @ T_cw[:3, :3], T_cw  # world points seen at Xc


def _pixels(X: np.ndarray, T_cw: np.ndarray) -> np.ndarray:
    Xc = X @ T_cw[:3, :3].T + T_cw[:3, 3]
    return Xc[:, :2] / Xc[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]


def _errors(T: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """Rotation (degrees) and camera-centre errors."""
    rot = np.degrees(np.linalg.norm(so3_log(T[:3, :3].T @ T_true[:3, :3])))
    centre = lambda A: -A[:3, :3].T @ A[:3, 3]  # noqa: E731
    return float(rot), float(np.linalg.norm(centre(T) - centre(T_true)))


def test_exact_points_bring_a_perturbed_pose_back():
    rng = np.random.default_rng(0)
    X, T_true = _scene(rng, 40)
    start = T_true.copy()
    start[:3, :3] = so3_exp(np.array([0.03, 0.02, -0.04])) @ T_true[:3, :3]
    start[:3, 3] += [0.05, -0.04, 0.06]
    rot, centre = _errors(refine_pose(X, _pixels(X, T_true), K, start), T_true)
    assert rot < 1e-6 and centre < 1e-7


def test_the_gyros_rotation_steadies_a_pose_from_few_noisy_points():
    """Twelve points tracked to 1.5 px: alone they trade rotation for translation; with the true
    rotation held at 0.01 degrees, both the rotation and the camera centre come out closer."""
    worse = {"alone": [], "prior": []}
    for seed in range(20):
        rng = np.random.default_rng(seed)
        X, T_true = _scene(rng, 12)
        uv = _pixels(X, T_true) + rng.normal(size=(12, 2)) * 1.5
        for name, prior in (("alone", None), ("prior", T_true[:3, :3])):
            worse[name].append(_errors(refine_pose(X, uv, K, T_true, prior, np.radians(0.01)), T_true))
    alone, prior = np.mean(worse["alone"], axis=0), np.mean(worse["prior"], axis=0)
    assert prior[0] < 0.05 < alone[0], (alone, prior)
    assert prior[1] < 0.7 * alone[1], (alone, prior)


def test_a_loose_prior_changes_nothing_and_a_tight_one_wins():
    rng = np.random.default_rng(3)
    X, T_true = _scene(rng, 30)
    uv = _pixels(X, T_true)
    off = so3_exp(np.array([0.0, 0.02, 0.0])) @ T_true[:3, :3]
    loose = refine_pose(X, uv, K, T_true, off, 10.0)
    tight = refine_pose(X, uv, K, T_true, off, 1e-7)
    assert _errors(loose, T_true)[0] < 1e-3
    assert np.degrees(np.linalg.norm(so3_log(tight[:3, :3].T @ off))) < 1e-3


def test_fused_rotation_lies_between_in_proportion_to_the_sigmas():
    R_a, R_b = np.eye(3), so3_exp(np.array([0.0, 0.0, 0.3]))
    assert np.allclose(so3_log(fuse_rotation(R_a, 1.0, R_b, 1.0)), [0, 0, 0.15])
    assert np.allclose(so3_log(fuse_rotation(R_a, 2.0, R_b, 1.0)), [0, 0, 0.24])  # 4 / (4 + 1)
    assert np.allclose(fuse_rotation(R_a, 1e-9, R_b, 1.0), R_a)


def _two_views(rng: np.random.Generator, n: int, baseline: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Bearings of ``n`` points 2-4 units ahead from two cameras ``x_1 = R x_0 + t`` (``baseline``
    long, mostly sideways), as ``(f0, f1, R, unit t)``."""
    X0 = np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-0.8, 0.8, n), rng.uniform(2, 4, n)])
    R = so3_exp(np.array([0.02, -0.05, 0.01]))
    t = np.array([0.9, -0.2, 0.3]) * baseline / np.linalg.norm([0.9, -0.2, 0.3])
    X1 = X0 @ R.T + t
    return X0 / X0[:, 2:], X1 / X1[:, 2:], R, t / baseline


def test_the_translation_under_a_known_rotation_comes_with_its_sign():
    rng = np.random.default_rng(4)
    f0, f1, R, t = _two_views(rng, 60, 0.05)
    found, inl = translation_given_rotation(f0, f1, R, 0.002)
    assert inl.all() and np.degrees(np.arccos(min(found @ t, 1.0))) < 1e-4
    found, _ = translation_given_rotation(f1, f0, R.T, 0.002)  # the way back: -R^T t
    assert np.degrees(np.arccos(min(found @ (-R.T @ t), 1.0))) < 1e-4


def test_under_the_gyros_rotation_the_translation_beats_the_essential_matrix():
    """A tenth of a unit's baseline at 2-4 units, bearings off by a pixel (f = 200) and a quarter
    of the pairs moved 5-20 px off their epipolar lines: the essential matrix's RANSAC (rotation
    unknown) leaves the translation's direction tens of degrees off; with the rotation known it
    is a third of that, and the wrong pairs stay out (over ten draws)."""
    ours, essential, wrong_kept, good_kept = [], [], 0, []
    for seed in range(10):
        rng = np.random.default_rng(seed)
        f0, f1, R, t = _two_views(rng, 120, 0.1)
        wrong = rng.choice(120, 30, replace=False)
        normal = np.cross(t, f0[wrong] @ R.T)[:, :2]  # across the epipolar line, in the image
        off = rng.uniform(5, 20, 30) * rng.choice([-1, 1], 30) / K[0, 0]
        f1[wrong, :2] += normal / np.linalg.norm(normal, axis=1)[:, None] * off[:, None]
        f1 = f1 + np.column_stack([rng.normal(size=(120, 2)) / K[0, 0], np.zeros(120)])
        p0, p1 = f0[:, :2] * K[0, 0] + K[:2, 2], f1[:, :2] / f1[:, 2:] * K[0, 0] + K[:2, 2]
        E, mask = cv2.findEssentialMat(p0, p1, K, method=cv2.RANSAC, prob=0.999, threshold=1.0)
        _, _, t_e, mask = cv2.recoverPose(E, p0, p1, K, mask=mask)
        found, inl = translation_given_rotation(f0, f1, R, 2.0 / K[0, 0], mask.reshape(-1) > 0)
        ours.append(np.degrees(np.arccos(np.clip(found @ t, -1, 1))))
        essential.append(np.degrees(np.arccos(np.clip(t_e.reshape(3) @ t, -1, 1))))
        wrong_kept += int(inl[wrong].sum())
        good_kept.append(np.delete(inl, wrong).mean())
    assert np.mean(ours) < 0.4 * np.mean(essential), (ours, essential)
    assert wrong_kept <= 0.05 * 300 and np.median(good_kept) > 0.9, (wrong_kept, good_kept)
