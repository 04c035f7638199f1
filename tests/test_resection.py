"""The pose refinement with the gyro's rotation as a prior, and the rotation fusion (numpy only)."""

from __future__ import annotations

import numpy as np

from event3r_stream.mapping.resection import fuse_rotation, refine_pose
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
