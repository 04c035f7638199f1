"""Tiny synthetic training pairs for the model tests: a textured plane seen by two cameras.

Ground truth is exact (ray-plane intersection); the voxel grids are brightness differences of the
textured plane between T+1 camera positions along a small motion inside each window, so they
depend on the geometry and have temporal structure. Not a simulator: only for tests.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import Dataset


def _rotation(rvec: np.ndarray) -> np.ndarray:
    theta = np.linalg.norm(rvec)
    if theta < 1e-12:
        return np.eye(3)
    k = rvec / theta
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * Kx + (1 - np.cos(theta)) * Kx @ Kx


def plane_pair(seed: int, width: int = 64, height: int = 48, bins: int = 5, labeled: bool = True) -> dict[str, torch.Tensor]:
    """One sample dict as ARCHITECTURE.md "Internal interfaces" gives it."""
    rng = np.random.default_rng(seed)
    f = 0.8 * width
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    n = np.array([rng.uniform(-0.4, 0.4), rng.uniform(-0.4, 0.4), 1.0])
    n /= np.linalg.norm(n)
    dist = rng.uniform(1.5, 4.0)
    e1 = np.cross(n, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    freq = rng.uniform(4, 12, size=2)
    phase = rng.uniform(0, 2 * np.pi, size=2)
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # (H, W, 3), z = 1

    def hit(R: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Depth along camera z and the point in view 1's frame, camera (R, c) in view 1's frame."""
        z = (dist - n @ c) / (rays @ R.T @ n)
        return z, c + (z[..., None] * rays) @ R.T

    def texture(p: np.ndarray) -> np.ndarray:
        a, b = p @ e1, p @ e2
        return np.sin(freq[0] * a + phase[0]) * np.sin(freq[1] * b + phase[1]) + 0.5 * np.sin(2.3 * freq[0] * b)

    def voxels(R: np.ndarray, c: np.ndarray, vel: np.ndarray) -> np.ndarray:
        frames = [texture(hit(R, c + (k / bins - 0.5) * vel)[1]) for k in range(bins + 1)]
        return (4.0 * np.diff(np.stack(frames), axis=0)).astype(np.float32)

    R2 = _rotation(rng.normal(scale=0.05, size=3))
    t2 = rng.normal(scale=0.15, size=3)
    vel1, vel2 = rng.normal(scale=0.05, size=3), rng.normal(scale=0.05, size=3)
    sample = {
        "vox1": torch.from_numpy(voxels(np.eye(3), np.zeros(3), vel1)),
        "vox2": torch.from_numpy(voxels(R2, t2, vel2)),
    }
    if labeled:
        z1, p1 = hit(np.eye(3), np.zeros(3))
        z2, p2 = hit(R2, t2)
        T12 = np.eye(4)
        T12[:3, :3], T12[:3, 3] = R2, t2
        sample.update(
            pts1=torch.from_numpy(p1.astype(np.float32)), pts2=torch.from_numpy(p2.astype(np.float32)),
            depth1=torch.from_numpy(z1.astype(np.float32)), depth2=torch.from_numpy(z2.astype(np.float32)),
            valid1=torch.from_numpy(z1 > 0), valid2=torch.from_numpy(z2 > 0),
            K=torch.from_numpy(K.astype(np.float32)), T_12=torch.from_numpy(T12.astype(np.float32)),
        )
    return sample


class PlanePairs(Dataset):
    """``count`` deterministic :func:`plane_pair` samples (seeds ``seed0 ...``)."""

    def __init__(self, count: int, seed0: int = 0, labeled: bool = True, **kwargs: int):
        self.samples = [plane_pair(seed0 + i, labeled=labeled, **kwargs) for i in range(count)]

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return self.samples[i]
