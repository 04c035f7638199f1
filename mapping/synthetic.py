"""Synthetic pointmaps and trajectories with known truth, for the mapping tests and benchmarks.

A "room" is a box seen from inside; views are rendered as exact pointmaps by ray casting, then
perturbed the way a pair model errs (noise, a per-inference scale, low-confidence pixels).
"""

from __future__ import annotations

import numpy as np

from .geometry import PairOutput, pixel_grid
from .sim3 import Sim3, so3_exp


def pinhole(width: int, height: int, focal: float) -> np.ndarray:
    """A centred pinhole ``K``."""
    return np.array([[focal, 0, (width - 1) / 2], [0, focal, (height - 1) / 2], [0, 0, 1.0]])


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, -1.0, 0.0])) -> np.ndarray:
    """Camera-to-world ``T_wc`` (x right, y down, z forward) at ``eye`` looking at ``target``."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = eye
    return T


def room_pointmap(T_wc: np.ndarray, K: np.ndarray, width: int, height: int,
                  half_extent: tuple[float, float, float] = (3.0, 1.5, 3.0)) -> np.ndarray:
    """Exact camera-frame pointmap ``(H, W, 3)`` of the inside of an axis-aligned box at the origin."""
    u, v = pixel_grid(height, width)
    rays_c = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    R, c = T_wc[:3, :3], T_wc[:3, 3]
    rays_w = rays_c @ R.T
    ext = np.asarray(half_extent, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_hi = (ext - c) / rays_w
        t_lo = (-ext - c) / rays_w
    t_exit = np.where(rays_w > 0, t_hi, np.where(rays_w < 0, t_lo, np.inf)).min(-1)
    return rays_c * t_exit[..., None]  # z of rays_c is 1, so t_exit is the depth


def noisy(pts: np.ndarray, rng: np.random.Generator, rel_noise: float) -> tuple[np.ndarray, np.ndarray]:
    """Add noise proportional to depth; confidence falls with the noise drawn (DUSt3R-like, >= 1)."""
    depth = np.abs(pts[..., 2:3])
    n = rng.normal(size=pts.shape) * rel_noise * depth
    conf = 1.0 + 4.0 * np.exp(-np.linalg.norm(n, axis=-1) / (rel_noise * depth[..., 0] + 1e-12) / 2)
    return pts + n, conf


def pair_outputs(T_wa: np.ndarray, T_wb: np.ndarray, K: np.ndarray, width: int, height: int,
                 rng: np.random.Generator, rel_noise: float = 0.005,
                 scales: tuple[float, float] = (1.0, 1.0)) -> tuple[PairOutput, PairOutput]:
    """Both inference orders of views a and b of the room, each order in its own arbitrary scale."""
    pa = room_pointmap(T_wa, K, width, height)
    pb = room_pointmap(T_wb, K, width, height)
    S_ab = Sim3.from_pose(T_wa).inverse() @ Sim3.from_pose(T_wb)
    out = []
    for (p1, p2, S_12), s in zip(((pa, pb, S_ab), (pb, pa, S_ab.inverse())), scales):
        n1, c1 = noisy(p1, rng, rel_noise)
        n2, c2 = noisy(S_12.apply(p2), rng, rel_noise)
        out.append(PairOutput(s * n1, c1, s * n2, c2))
    return out[0], out[1]


def loop_trajectory(n: int, radius: float = 1.5, height: float = 0.0) -> np.ndarray:
    """``(n, 4, 4)`` camera-to-world poses on a circle in the room, looking outwards and around."""
    poses = []
    for k in range(n):
        a = 2 * np.pi * k / n
        eye = np.array([radius * np.cos(a), height + 0.2 * np.sin(3 * a), radius * np.sin(a)])
        target = eye + np.array([np.cos(a + 0.6), 0.0, np.sin(a + 0.6)])
        poses.append(look_at(eye, target))
    return np.stack(poses)


def drifting_odometry(T_wc: np.ndarray, rng: np.random.Generator, rot_noise: float = 0.002,
                      trans_noise: float = 0.005, scale_bias: float = 0.01,
                      rot_bias: float = 0.01) -> list[Sim3]:
    """Relative ``S_{k,k+1}`` measurements of a trajectory (true keyframe scale 1) that drift.

    Each measurement carries noise plus a constant rotation bias (rad, about y) and a scale bias
    (the measured scale ratio is ``1 + scale_bias`` instead of 1), so chaining them drifts.
    """
    meas = []
    for k in range(len(T_wc) - 1):
        rel = Sim3.from_pose(T_wc[k]).inverse() @ Sim3.from_pose(T_wc[k + 1])
        dR = so3_exp(rng.normal(size=3) * rot_noise + np.array([0.0, rot_bias, 0.0]))
        meas.append(Sim3(dR @ rel.R, rel.t + rng.normal(size=3) * trans_noise, 1.0 + scale_bias))
    return meas


def chain(start: Sim3, relatives: list[Sim3]) -> list[Sim3]:
    """Dead reckoning: ``S_w0 = start``, ``S_w(k+1) = S_wk @ S_k(k+1)``."""
    out = [start]
    for rel in relatives:
        out.append(out[-1] @ rel)
    return out
