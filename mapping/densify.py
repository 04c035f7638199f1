"""Keyframe depth from two sources: triangulated landmarks where they are, a network's dense depth
between them (CNN-SLAM style: geometry where it speaks, the network where it is silent).

Landmarks arrive as pixels on the keyframe's depth grid with their depth. The network's depth is
first brought to the landmarks' scale (the median ratio: one scale per keyframe, which is how the
two sources agree), then corrected per pixel: the log-depth residuals at the landmarks are
spread by a Gaussian kernel and mixed with the network's own depth by weight, so a pixel near
many landmarks takes their depth and one far from all keeps the scaled network depth. The
confidence says how much measures a pixel: ``1 + `` the kernel weight of the landmarks around it
(1 where only the network speaks, higher where geometry does; 0 where neither does).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter

from .geometry import depth_to_pointmap


@dataclass(frozen=True)
class DensifyConfig:
    """How landmarks correct a dense depth map."""

    sigma_px: float = 6.0  # kernel width on the depth grid (pixels)
    prior_weight: float = 0.5  # the network's weight at a pixel, against the landmarks' kernel weight
    min_landmarks: int = 5  # fewer: the keyframe's scale cannot be measured
    min_weight: float = 0.5  # landmarks alone give a pixel depth where their kernel weight reaches this
    max_deviation: float = 4.0  # landmarks further than this many robust sigmas from the median log depth are dropped


@dataclass(frozen=True)
class CorrectedDepth:
    """A keyframe's depth after correction, its confidence and the network-to-landmark scale."""

    depth: np.ndarray  # (H, W), NaN where nothing measures
    conf: np.ndarray  # (H, W), 0 where nothing measures
    scale: float  # landmark depth / network depth (NaN when it could not be measured)
    landmarks: int


def _splat(shape: tuple[int, int], uv: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sum of ``values`` and count per nearest pixel."""
    H, W = shape
    u = np.rint(uv[:, 0]).astype(np.int64)
    v = np.rint(uv[:, 1]).astype(np.int64)
    ok = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    idx = v[ok] * W + u[ok]
    total = np.bincount(idx, values[ok], minlength=H * W).reshape(H, W)
    count = np.bincount(idx, minlength=H * W).reshape(H, W).astype(np.float64)
    return total, count


def _plausible(z: np.ndarray, config: DensifyConfig) -> np.ndarray:
    """Finite positive depths within ``max_deviation`` robust sigmas (1.4826 MAD) of the median
    log depth: a landmark triangulated from too little parallax lands near infinity (or behind)
    and, spread by the kernel, would paint a whole region at that depth."""
    ok = np.isfinite(z) & (z > 0)
    if ok.sum() < 3:
        return ok
    logz = np.log(np.where(ok, z, 1.0))
    med = np.median(logz[ok])
    sigma = max(1.4826 * float(np.median(np.abs(logz[ok] - med))), 0.05)
    return ok & (np.abs(logz - med) <= config.max_deviation * sigma)


def landmark_depth(shape: tuple[int, int], uv: np.ndarray, z: np.ndarray, config: DensifyConfig = DensifyConfig()
                   ) -> CorrectedDepth:
    """Semi-dense depth from landmarks alone: the kernel-weighted (log) depth of the landmarks
    around each pixel, where their weight passes ``min_weight``; nothing elsewhere."""
    keep = _plausible(z, config)
    total, count = _splat(shape, uv[keep], np.log(z[keep]))
    s = config.sigma_px
    w = gaussian_filter(count, s, mode="constant") * (2 * np.pi * s * s)
    r = gaussian_filter(total, s, mode="constant") * (2 * np.pi * s * s)
    ok = w >= config.min_weight
    depth = np.where(ok, np.exp(r / np.where(ok, w, 1.0)), np.nan)
    return CorrectedDepth(depth, np.where(ok, 1.0 + w, 0.0), float("nan"), int(keep.sum()))


def correct_depth(net_depth: np.ndarray, uv: np.ndarray, z: np.ndarray, config: DensifyConfig = DensifyConfig()
                  ) -> CorrectedDepth:
    """The network's ``net_depth (H, W)`` corrected by landmarks at pixels ``uv (N, 2)`` with depth ``z``.

    With too few landmarks the depth is returned as it is (scale NaN): the caller chains the scale
    from elsewhere (e.g. the previous keyframe).
    """
    H, W = net_depth.shape
    net = np.where(np.isfinite(net_depth) & (net_depth > 0), net_depth, np.nan)
    u = np.clip(np.rint(uv[:, 0]).astype(np.int64), 0, W - 1) if len(uv) else np.zeros(0, np.int64)
    v = np.clip(np.rint(uv[:, 1]).astype(np.int64), 0, H - 1) if len(uv) else np.zeros(0, np.int64)
    at = net[v, u] if len(uv) else np.zeros(0)
    keep = _plausible(z, config) & np.isfinite(at)
    ones = np.isfinite(net).astype(np.float64)
    if keep.sum() < config.min_landmarks:
        return CorrectedDepth(net, ones, float("nan"), int(keep.sum()))
    scale = float(np.median(z[keep] / at[keep]))
    residual = np.log(z[keep] / (scale * at[keep]))
    total, count = _splat((H, W), uv[keep], residual)
    s = config.sigma_px
    w = gaussian_filter(count, s, mode="constant") * (2 * np.pi * s * s)  # landmarks' kernel weight per pixel
    r = gaussian_filter(total, s, mode="constant") * (2 * np.pi * s * s)
    correction = r / (w + config.prior_weight)
    depth = scale * net * np.exp(correction)
    return CorrectedDepth(depth, np.where(np.isfinite(depth), 1.0 + w, 0.0), scale, int(keep.sum()))


def to_pointmap(corrected: CorrectedDepth, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(pts (H, W, 3), conf (H, W))`` of a corrected depth through pinhole ``K`` (NaN points, 0
    confidence where nothing measures)."""
    depth = np.where(np.isfinite(corrected.depth), corrected.depth, np.nan)
    return depth_to_pointmap(depth, K).astype(np.float32), corrected.conf.astype(np.float32)
