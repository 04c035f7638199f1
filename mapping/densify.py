"""Keyframe depth from two sources: triangulated landmarks where they are, a network's dense depth
between them (CNN-SLAM style: geometry where it speaks, the network where it is silent), each
weighted by how well it measures.

Landmarks arrive as pixels on the keyframe's depth grid with their depth: the keyframe's own, and
those that the ``near_keyframes`` beside it saw and that fall in its view, at their projections
(tracks die and corners are found again under new ids, so a keyframe's own tracks miss much of
what its neighbours measured on the same surfaces). The network's depth is
first brought to the landmarks' scale (the median ratio: one scale per keyframe, which is how the
two sources agree). Then, in log depth, each pixel fuses two estimates by their precision:

* the landmarks around it, spread by a Gaussian kernel, each weighted by its own log-depth
  error: ``landmark_sigma`` at best, more where it was triangulated from little parallax
  (:func:`log_depth_sigma`: a track's pixel error over the angle), and ``unverified_factor``
  times more where fewer than three keyframes saw it. Their weight ``w`` is about the
  number of well-measured landmarks within the kernel;
* the network's depth, with the error it shows on this keyframe: the robust spread of its
  residuals at the landmarks, less the landmarks' own (``min_network_sigma`` at least), taken
  ``network_sigma_z`` standard errors above that (a spread measured on 50 landmarks is a sixth
  uncertain, and the landmarks sit where the scene is textured: a network no better than a
  constant, measured a little better by chance, would otherwise fill the pixels where it alone
  speaks).

Between landmarks, what the kernel spreads is a blend of two guesses: the landmarks' own depth,
and the network's depth corrected by the landmarks' residuals (CNN-SLAM: the network's shape, the
landmarks' offset). Which serves a keyframe is measured on it, not set: the blend's share
(``residual_shares``) is the one whose leave-one-out prediction of each landmark from the others
errs least. A network that knows the scene's shape takes the residuals; one that paints a layout
leaves the landmarks' depth.

Where no landmark is near (their kernel count under ``min_weight``) the network's error is not
measured at all: the landmarks sit on texture, and a network's errors on the blank walls and
floors between them are its largest (a room seen rolled: its near floor painted as the far
wall). There its depth is kept only where its error bound is under ``network_alone_ratio`` of a
constant depth's.

So a weak network (its depth no better than the landmarks' spread) leaves the pixels near
landmarks to them and speaks little elsewhere, and a strong one (an oracle's residuals are the
landmarks' noise) gives the whole keyframe its depth. A pixel whose fused error is no better
than a constant depth's (the landmarks' log-depth spread) is not measured: NaN, confidence 0.
The confidence is ``1 + `` the pixel's precision in landmarks (``w + (landmark_sigma /
network sigma)^2``).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from .geometry import depth_to_pointmap


@dataclass(frozen=True)
class DensifyConfig:
    """How landmarks correct a dense depth map."""

    sigma_px: float = 6.0  # kernel width on the depth grid (pixels)
    landmark_sigma: float = 0.05  # a landmark's log-depth error, at best
    track_px: float = 1.0  # a track's pixel error (sensor pixels): its landmark's log-depth error is this over the parallax
    min_network_sigma: float = 0.01  # the network's log-depth error is learned per keyframe, at least this
    min_landmarks: int = 5  # fewer: the keyframe's scale cannot be measured
    min_weight: float = 0.5  # landmarks alone give a pixel depth where their kernel weight reaches this
    max_ratio: float = 20.0  # landmarks more than this many times nearer or farther than the median are dropped
    unverified_factor: float = 2.0  # a landmark fewer than three keyframes saw: its log-depth error times this
    network_sigma_z: float = 2.0  # the network weighted at its error this many standard errors above the one measured
    near_keyframes: int = 3  # the landmarks of the keyframes this near that a keyframe sees but did not track join its own
    residual_shares: tuple[float, ...] = (0.0, 0.25, 0.5, 0.75, 1.0)  # between landmarks, the shares of the
    # network corrected by their residuals (against their own depth) tried per keyframe, by leave-one-out ((0,): never)
    network_alone_ratio: float = 0.7  # where no landmark is near, the network's depth only where its error bound is
    # under this share of a constant depth's (1: wherever it beats a constant)


@dataclass(frozen=True)
class CorrectedDepth:
    """A keyframe's depth after correction, its confidence and the network-to-landmark scale."""

    depth: np.ndarray  # (H, W), NaN where nothing measures
    conf: np.ndarray  # (H, W), 0 where nothing measures
    scale: float  # landmark depth / network depth (NaN when it could not be measured)
    landmarks: int
    network_sigma: float = float("nan")  # the network's log-depth error on this keyframe (NaN: not measured)
    residual_share: float = 0.0  # between landmarks: the share of the network corrected by their residuals


def log_depth_sigma(parallax: np.ndarray, focal_px: float, config: DensifyConfig = DensifyConfig(),
                    views: np.ndarray | None = None) -> np.ndarray:
    """Each landmark's log-depth error from the ``parallax`` (rad) it was measured from: a ray's
    error (``track_px`` over the focal length) over the angle, ``landmark_sigma`` at least; times
    ``unverified_factor`` where fewer than three keyframes saw it (``views``): two rays always
    meet somewhere, so a wrong track is only caught by a third view."""
    ray = config.track_px / focal_px
    sigma = np.maximum(config.landmark_sigma, ray / np.maximum(np.asarray(parallax, np.float64), 1e-6))
    return sigma if views is None else np.where(np.asarray(views) < 3, config.unverified_factor * sigma, sigma)


def _splat(shape: tuple[int, int], uv: np.ndarray, weights: np.ndarray, values: Sequence[np.ndarray]
           ) -> tuple[np.ndarray, list[np.ndarray]]:
    """Sum of ``weights`` per nearest pixel, and the weighted sum of each array of ``values``."""
    H, W = shape
    u = np.rint(uv[:, 0]).astype(np.int64)
    v = np.rint(uv[:, 1]).astype(np.int64)
    ok = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    idx = v[ok] * W + u[ok]
    count = np.bincount(idx, weights[ok], minlength=H * W).reshape(H, W)
    return count, [np.bincount(idx, weights[ok] * x[ok], minlength=H * W).reshape(H, W) for x in values]


_MAD_ERROR = 1.17  # the standard error of a normal sample's 1.4826 MAD, times sqrt(n), over its sigma


def _robust_sigma(x: np.ndarray) -> float:
    """1.4826 times the median absolute deviation: a standard deviation that outliers do not move."""
    return 1.4826 * float(np.median(np.abs(x - np.median(x))))


def _plausible(z: np.ndarray, config: DensifyConfig) -> np.ndarray:
    """Finite positive depths within ``max_ratio`` times of the median (nearer or farther): a
    landmark triangulated from too little parallax lands near infinity (or behind) and, spread by
    the kernel, would paint a whole region at that depth. A bound on the ratio, not on the
    landmarks' spread: a near object is few of a view's landmarks, and a gate at a few robust
    sigmas of the log depth took it for an outlier (the box in the first views of
    ``val_lowlight_room``, five times nearer than the room; the street's far facades); the
    landmarks' own errors weigh the rest."""
    ok = np.isfinite(z) & (z > 0)
    if ok.sum() < 3:
        return ok
    logz = np.log(np.where(ok, z, 1.0))
    return ok & (np.abs(logz - np.median(logz[ok])) <= np.log(config.max_ratio))


def _blur(image: np.ndarray, sigma_px: float) -> np.ndarray:
    """A Gaussian filter, zero outside the image (OpenCV's: scipy.ndimage's kernel at its default
    truncation, for a third of the time)."""
    return cv2.GaussianBlur(image, (0, 0), sigma_px, sigmaY=sigma_px, borderType=cv2.BORDER_CONSTANT)


def _kernel_sums(shape: tuple[int, int], uv: np.ndarray, sigma_px: float, weights: np.ndarray | None = None,
                 values: Sequence[np.ndarray] = ()) -> tuple[np.ndarray, list[np.ndarray]]:
    """Gaussian-kernel sum of the points' ``weights`` (1 each if None) around each pixel (about a
    point's own weight at its pixel) and the same sums of their weighted ``values``, one image for
    each array of them."""
    count, totals = _splat(shape, uv, np.ones(len(uv)) if weights is None else weights, values)
    norm = 2 * np.pi * sigma_px * sigma_px
    return _blur(count, sigma_px) * norm, [_blur(t, sigma_px) * norm for t in totals]


def _count(shape: tuple[int, int], uv: np.ndarray, sigma_px: float, w: np.ndarray, weights: np.ndarray | None
           ) -> np.ndarray:
    """How many landmarks are about each pixel (the kernel sum of ones): their kernel sum ``w``
    itself where they are not ``weights``-ed."""
    return w if weights is None else _kernel_sums(shape, uv, sigma_px)[0]


def _weights(sigma: np.ndarray | None, keep: np.ndarray, config: DensifyConfig) -> np.ndarray | None:
    """The kept landmarks' weights: how many landmarks of error ``landmark_sigma`` each is worth."""
    return None if sigma is None else (config.landmark_sigma / np.asarray(sigma, np.float64)[keep]) ** 2


def landmark_depth(shape: tuple[int, int], uv: np.ndarray, z: np.ndarray, config: DensifyConfig = DensifyConfig(),
                   sigma: np.ndarray | None = None) -> CorrectedDepth:
    """Semi-dense depth from landmarks alone (log-depth errors ``sigma``, ``landmark_sigma`` each
    if None): the kernel- and precision-weighted (log) depth of the landmarks around each pixel,
    where their kernel weight (as many) passes ``min_weight``; nothing elsewhere."""
    keep = _plausible(z, config)
    log_z = np.log(z[keep])
    weights = _weights(sigma, keep, config)
    w, (r,) = _kernel_sums(shape, uv[keep], config.sigma_px, weights, [log_z])
    ok = (_count(shape, uv[keep], config.sigma_px, w, weights) >= config.min_weight) & (w > 0)
    depth = np.where(ok, np.exp(r / np.where(ok, w, 1.0)), np.nan)
    return CorrectedDepth(depth, np.where(ok, 1.0 + w, 0.0), float("nan"), int(keep.sum()))


def correct_depth(net_depth: np.ndarray, uv: np.ndarray, z: np.ndarray, config: DensifyConfig = DensifyConfig(),
                  sigma: np.ndarray | None = None) -> CorrectedDepth:
    """The network's ``net_depth (H, W)`` corrected by landmarks at pixels ``uv (N, 2)`` with depth
    ``z`` and log-depth errors ``sigma`` (``landmark_sigma`` each if None).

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
    log_z = np.log(z[keep])
    sl = config.landmark_sigma
    residual = log_z - np.log(scale * at[keep])  # its variance: the network's error and the landmarks'
    sn = float(np.sqrt(max(_robust_sigma(residual) ** 2 - sl**2, config.min_network_sigma**2)))
    # measured at few landmarks it is uncertain: weighted at its upper bound (a network as good as a
    # constant, measured a little better by chance at the textured pixels, does not fill the rest)
    bound = sn * (1.0 + config.network_sigma_z * _MAD_ERROR / np.sqrt(keep.sum()))
    weights = _weights(sigma, keep, config)
    w, (w_log_z, w_residual) = _kernel_sums((H, W), uv[keep], config.sigma_px, weights, [log_z, residual])
    share = _residual_share(w, w_log_z, w_residual, uv[keep], log_z, residual,
                            np.ones(keep.sum()) if weights is None else weights, config)
    with np.errstate(invalid="ignore", divide="ignore"):
        safe = np.where(w > 0, w, 1.0)
        network = np.log(scale * net)
        has_net = np.isfinite(network)
        own = np.where(w > 0, w_log_z / safe, 0.0)
        corrected = np.nan_to_num(network) + np.where(w > 0, w_residual / safe, 0.0)
        landmarks = np.where(has_net, share * corrected + (1.0 - share) * own, own)
        prec_net = np.where(has_net, 1.0 / bound**2, 0.0)
        precision = w / sl**2 + prec_net
        fused = (w / sl**2 * landmarks + prec_net * np.nan_to_num(network)) / precision
    constant_sigma = max(_robust_sigma(log_z), sl)  # a constant depth's error on this keyframe
    ok = precision >= 1.0 / constant_sigma**2
    near = _count((H, W), uv[keep], config.sigma_px, w, weights) >= config.min_weight
    ok &= near | (bound <= config.network_alone_ratio * constant_sigma)
    depth = np.where(ok, np.exp(np.where(ok, fused, 0.0)), np.nan)
    conf = np.where(ok, 1.0 + sl**2 * precision, 0.0)
    return CorrectedDepth(depth, conf, scale, int(keep.sum()), sn, share)


@functools.lru_cache(maxsize=8)
def _own_weight(sigma_px: float) -> float:
    """A point's own weight at its pixel in :func:`_kernel_sums` (the discrete kernel's peak, normalised)."""
    delta = np.pad(np.ones((1, 1)), int(4 * sigma_px) + 1)
    return float(_blur(delta, sigma_px).max() * 2 * np.pi * sigma_px * sigma_px)


def _residual_share(w: np.ndarray, w_log_z: np.ndarray, w_residual: np.ndarray, uv: np.ndarray,
                    log_z: np.ndarray, residual: np.ndarray, weights: np.ndarray, config: DensifyConfig) -> float:
    """The share of ``residual_shares`` whose blend predicts each landmark best from the others
    (leave-one-out, mean absolute log error over the landmarks with neighbours in the kernel):
    its own contribution taken out of the kernel sums ``w``, ``w_log_z`` and ``w_residual`` at
    its pixel ``uv``. The first share where too few landmarks have neighbours."""
    H, W = w.shape
    u, v = np.rint(uv[:, 0]).astype(np.int64), np.rint(uv[:, 1]).astype(np.int64)
    inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)  # (those outside are not in the sums)
    at = (np.clip(v, 0, H - 1), np.clip(u, 0, W - 1))
    own = _own_weight(config.sigma_px) * weights
    rest = w[at] - own
    ok = inside & (rest > 0.05 * float(np.median(weights)))
    shares = config.residual_shares
    if ok.sum() < config.min_landmarks or len(shares) < 2:
        return float(shares[0])
    rest = rest[ok]
    depth = (w_log_z[at][ok] - (own * log_z)[ok]) / rest
    network = log_z[ok] - residual[ok]  # the (scaled) network's log depth at the landmark
    corrected = network + (w_residual[at][ok] - (own * residual)[ok]) / rest
    errors = [float(np.mean(np.abs(a * corrected + (1.0 - a) * depth - log_z[ok]))) for a in shares]
    return float(shares[int(np.argmin(errors))])


def to_pointmap(corrected: CorrectedDepth, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(pts (H, W, 3), conf (H, W))`` of a corrected depth through pinhole ``K`` (NaN points, 0
    confidence where nothing measures)."""
    depth = np.where(np.isfinite(corrected.depth), corrected.depth, np.nan)
    return depth_to_pointmap(depth, K).astype(np.float32), corrected.conf.astype(np.float32)
