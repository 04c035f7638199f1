"""Pointmap geometry: depth <-> pointmap, focal from a pointmap, weighted Umeyama, pair -> Sim(3).

A pointmap is ``(H, W, 3)`` float, the 3D point seen by each pixel, with a confidence ``(H, W)``
(DUSt3R's ``1 + exp``, so >= 1). Pixel ``(u, v)`` is column ``u``, row ``v``; integer coordinates
are pixel centres. Transforms follow ``sim3``: ``S_ab`` maps frame ``b`` into frame ``a``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .sim3 import Sim3, project_to_so3, so3_log

_EPS = 1e-12


def pixel_grid(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Column ``u`` and row ``v`` coordinates of every pixel, each ``(H, W)`` float64."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    return u, v


def depth_to_pointmap(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Back-project a depth map ``(H, W)`` (z along the optical axis) through pinhole ``K``."""
    depth = np.asarray(depth)
    K = np.asarray(K, dtype=np.float64)
    u, v = pixel_grid(*depth.shape)
    x = (u - K[0, 2]) / K[0, 0]
    y = (v - K[1, 2]) / K[1, 1]
    return np.stack([x * depth, y * depth, depth], axis=-1).astype(np.result_type(depth, np.float32))


def pointmap_to_depth(pts: np.ndarray) -> np.ndarray:
    """The z coordinate of a pointmap in its own camera frame: its depth map."""
    return np.asarray(pts)[..., 2]


def project(pts: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates ``(..., 2)`` and depth ``(...)`` of camera-frame points through ``K``."""
    z = pts[..., 2]
    zs = np.where(np.abs(z) > _EPS, z, _EPS)
    u = K[0, 0] * pts[..., 0] / zs + K[0, 2]
    v = K[1, 1] * pts[..., 1] / zs + K[1, 2]
    return np.stack([u, v], axis=-1), z


def estimate_focal(
    pts: np.ndarray,
    principal_point: tuple[float, float] | None = None,
    weights: np.ndarray | None = None,
    iterations: int = 10,
) -> float:
    """The single focal length (pixels) that best explains a pointmap in its own camera frame.

    As DUSt3R: pixels centred on the principal point (the image centre by default), least-squares
    start, then Weiszfeld iterations (weights 1/max(residual, 1e-8)) minimizing the sum of pixel
    distances ``|(u, v) - f (x/z, y/z)|``, robust to a minority of bad points.
    """
    pts = np.asarray(pts, dtype=np.float64)
    H, W = pts.shape[:2]
    cx, cy = ((W - 1) / 2, (H - 1) / 2) if principal_point is None else principal_point
    u, v = pixel_grid(H, W)
    pix = np.stack([u - cx, v - cy], axis=-1).reshape(-1, 2)
    z = pts[..., 2].reshape(-1)
    w = np.ones_like(z) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    ok = (z > _EPS) & np.isfinite(pts.reshape(-1, 3)).all(axis=1) & (w > 0)
    if ok.sum() < 2:
        raise ValueError("estimate_focal: fewer than 2 valid points in the pointmap")
    xy = pts.reshape(-1, 3)[ok, :2] / z[ok, None]
    pix, w = pix[ok], w[ok]
    num, den = (w * (pix * xy).sum(1)), (w * (xy * xy).sum(1))
    f = num.sum() / max(den.sum(), _EPS)
    for _ in range(iterations):
        r = np.linalg.norm(pix - f * xy, axis=1)
        wi = w / np.maximum(r, 1e-8)
        f = (wi * (pix * xy).sum(1)).sum() / max((wi * (xy * xy).sum(1)).sum(), _EPS)
    return float(f)


@dataclass(frozen=True)
class Moments:
    """Weighted first and second moments of correspondences ``dst ~ S.apply(src)``.

    They are all a similarity fit needs (Umeyama's closed form and its residual), and they add:
    the fit over two sets of correspondences is the fit over the sum of their moments.
    """

    w: float  # total weight
    src: np.ndarray  # (3,) sum w * src
    dst: np.ndarray  # (3,) sum w * dst
    cross: np.ndarray  # (3, 3) sum w * dst src^T
    src_sq: float  # sum w |src|^2
    dst_sq: float  # sum w |dst|^2
    n: int  # number of correspondences

    @classmethod
    def of(cls, src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> "Moments":
        src = np.asarray(src, dtype=np.float64).reshape(-1, 3)
        dst = np.asarray(dst, dtype=np.float64).reshape(-1, 3)
        w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
        if src.shape != dst.shape or len(w) != len(src):
            raise ValueError(f"umeyama: mismatched shapes {src.shape}, {dst.shape}, weights {w.shape}")
        ws = src * w[:, None]
        return cls(float(w.sum()), ws.sum(0), w @ dst, dst.T @ ws, float((ws * src).sum()),
                   float(w @ (dst * dst).sum(1)), len(src))

    def __add__(self, other: "Moments") -> "Moments":
        return Moments(self.w + other.w, self.src + other.src, self.dst + other.dst, self.cross + other.cross,
                       self.src_sq + other.src_sq, self.dst_sq + other.dst_sq, self.n + other.n)

    def fit(self, with_scale: bool = True) -> tuple[Sim3, float]:
        """Umeyama's weighted least-squares similarity and its weighted rms residual."""
        if self.n < 3 or self.w <= 0:
            raise ValueError("umeyama: needs at least 3 points with positive total weight")
        mu_s, mu_d = self.src / self.w, self.dst / self.w
        cov = self.cross / self.w - np.outer(mu_d, mu_s)
        var_s = self.src_sq / self.w - mu_s @ mu_s
        var_d = self.dst_sq / self.w - mu_d @ mu_d
        U, D, Vt = np.linalg.svd(cov)
        E = np.array([1.0, 1.0, np.sign(np.linalg.det(U) * np.linalg.det(Vt))])
        R = (U * E) @ Vt
        trace = float(D @ E)
        s = trace / var_s if with_scale and var_s > _EPS else 1.0
        if with_scale and not (var_s > _EPS and s > 0):
            raise ValueError("umeyama: degenerate point set (all source points coincide)")
        # mean |dst_c - s R src_c|^2 = var_d - 2 s tr(D E) + s^2 var_s (>= 0 up to rounding)
        mse = max(var_d - 2.0 * s * trace + s * s * var_s, 0.0)
        return Sim3(project_to_so3(R), mu_d - s * R @ mu_s, s), float(np.sqrt(mse))


def umeyama(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None, with_scale: bool = True) -> Sim3:
    """Weighted least-squares similarity ``S`` with ``dst ~ S.apply(src)`` (Umeyama 1991).

    ``src``, ``dst``: ``(N, 3)`` corresponding points; ``weights`` ``(N,)`` >= 0. Both sets are
    first shifted to their centroids, so that points far from the origin keep their precision.
    """
    src = np.asarray(src, dtype=np.float64).reshape(-1, 3)
    dst = np.asarray(dst, dtype=np.float64).reshape(-1, 3)
    c_s = src.mean(0) if len(src) else np.zeros(3)
    c_d = dst.mean(0) if len(dst) else np.zeros(3)
    S, _ = Moments.of(src - c_s, dst - c_d, weights).fit(with_scale)
    return Sim3(S.R, S.t + c_d - S.s * S.R @ c_s, S.s)


def scale_between(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> float:
    """Weighted least-squares scalar ``s`` with ``dst ~ s * src`` (same frame, same pixels)."""
    src = np.asarray(src, dtype=np.float64).reshape(-1, 3)
    dst = np.asarray(dst, dtype=np.float64).reshape(-1, 3)
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    ok = np.isfinite(src).all(1) & np.isfinite(dst).all(1) & (w > 0)
    den = (w[ok] * (src[ok] * src[ok]).sum(1)).sum()
    if den <= _EPS:
        raise ValueError("scale_between: no valid points")
    return float((w[ok] * (src[ok] * dst[ok]).sum(1)).sum() / den)


@dataclass(frozen=True)
class PairOutput:
    """One inference order of a pair model (DUSt3R/Event3R): view 1's and view 2's pointmaps.

    ``pts1`` is view 1's points in view 1's frame, ``pts2`` view 2's points in view 1's frame
    (DUSt3R's ``pts3d`` and ``pts3d_in_other_view``), each ``(H, W, 3)``; ``conf1``, ``conf2``
    ``(H, W)``.
    """

    pts1: np.ndarray
    conf1: np.ndarray
    pts2: np.ndarray
    conf2: np.ndarray

    def __post_init__(self) -> None:
        for name in ("pts1", "pts2"):
            a = np.asarray(getattr(self, name), dtype=np.float64)
            if a.ndim != 3 or a.shape[2] != 3:
                raise ValueError(f"PairOutput.{name}: expected (H, W, 3), got {a.shape}")
            object.__setattr__(self, name, a)
        for name, pts in (("conf1", self.pts1), ("conf2", self.pts2)):
            c = np.asarray(getattr(self, name), dtype=np.float64)
            if c.shape != pts.shape[:2]:
                raise ValueError(f"PairOutput.{name}: expected {pts.shape[:2]}, got {c.shape}")
            object.__setattr__(self, name, c)

    def subsampled(self, step: int) -> "PairOutput":
        """Every ``step``-th pixel in each direction (pose fits need far fewer than all)."""
        if step == 1:
            return self
        return PairOutput(self.pts1[::step, ::step], self.conf1[::step, ::step],
                          self.pts2[::step, ::step], self.conf2[::step, ::step])


@dataclass(frozen=True)
class RelativePose:
    """A relative Sim(3) ``S_ab`` (maps frame ``b`` into frame ``a``) measured from one pair.

    ``sigmas``: 7 standard deviations in gtsam's tangent order ``[rot(3) rad, trans(3) in b's
    units, log scale]``; ``rot_disagreement`` (rad), ``trans_disagreement`` (relative to b's median
    depth) and ``scale_disagreement`` (|log ratio|) compare the estimates from the two inference
    orders; ``valid_fraction`` is the share of confident pixels used; ``residual`` the weighted rms
    fit residual relative to the scene depth; ``quality`` in [0, 1] summarizes them (1 = perfect).
    ``depth_b`` is the median depth of b's points in b's frame (the translation unit);
    ``scale_a`` the factor that took the pair's own pointmap of a onto the stored one
    (``keyframe_relative``; 1 when the measurement is in the pair's own scale).
    """

    S: Sim3
    sigmas: np.ndarray
    rot_disagreement: float
    trans_disagreement: float
    scale_disagreement: float
    valid_fraction: float
    residual: float
    quality: float
    depth_b: float
    scale_a: float = 1.0

    def rescaled(self, scale_a: float, scale_b: float) -> "RelativePose":
        """The same measurement between pointmaps ``scale_a * a`` and ``scale_b * b``."""
        S = Sim3(self.S.R, scale_a * self.S.t, self.S.s * scale_a / scale_b)
        sig = self.sigmas.copy()
        sig[3:6] *= scale_b
        return RelativePose(S, sig, self.rot_disagreement, self.trans_disagreement, self.scale_disagreement,
                            self.valid_fraction, self.residual, self.quality, self.depth_b * scale_b,
                            self.scale_a * scale_a)


@dataclass(frozen=True)
class PairNoise:
    """How a pair's fit turns into the sigmas of a between-factor (floors and tolerances)."""

    min_conf: float = 1.5  # pixels with confidence below this are not used
    rot_floor: float = 0.01  # rad
    trans_floor: float = 0.01  # relative to the scene depth
    scale_floor: float = 0.01  # log scale
    tolerance: float = 0.05  # disagreement (rad / relative / log) at which quality halves


def _confident(pts: np.ndarray, conf: np.ndarray, min_conf: float) -> np.ndarray:
    return (conf >= min_conf) & np.isfinite(pts).all(-1) & np.isfinite(conf)


def relative_sim3(ab: PairOutput, ba: PairOutput, noise: PairNoise = PairNoise()) -> RelativePose:
    """Relative ``S_ab`` from a pair predicted in both orders, with its uncertainty.

    Order (a, b) gives a's and b's points in a's frame; order (b, a) gives them in b's frame. The
    same pixels seen in both frames give two independent Umeyama estimates of ``S_ab`` (from b's
    pixels and from a's pixels, weights ``conf * conf'``); the result is the joint fit over both,
    and the disagreement between the two estimates, the fit residual and the share of confident
    pixels set the sigmas (added in quadrature to floors) and the quality.
    """
    if ab.pts1.shape != ba.pts2.shape or ab.pts2.shape != ba.pts1.shape:
        raise ValueError(f"relative_sim3: orders disagree on view sizes: {ab.pts1.shape}/{ab.pts2.shape} vs "
                         f"{ba.pts2.shape}/{ba.pts1.shape}")
    # b's pixels: src in b's frame (order b,a view 1), dst in a's frame (order a,b view 2)
    mb = _confident(ba.pts1, ba.conf1, noise.min_conf) & _confident(ab.pts2, ab.conf2, noise.min_conf)
    ma = _confident(ba.pts2, ba.conf2, noise.min_conf) & _confident(ab.pts1, ab.conf1, noise.min_conf)
    if mb.sum() < 3 or ma.sum() < 3:
        raise ValueError(f"relative_sim3: too few confident pixels ({int(ma.sum())} of a, {int(mb.sum())} of b)")
    m_b = Moments.of(ba.pts1[mb], ab.pts2[mb], ba.conf1[mb] * ab.conf2[mb])
    m_a = Moments.of(ba.pts2[ma], ab.pts1[ma], ba.conf2[ma] * ab.conf1[ma])
    S_from_b, S_from_a = m_b.fit()[0], m_a.fit()[0]
    S, rms = (m_b + m_a).fit()

    depth_b = float(np.median(np.abs(ba.pts1[..., 2][mb])))
    depth_a = float(np.median(np.abs(ab.pts1[..., 2][ma])))
    d = S_from_b.inverse() @ S_from_a  # maps b -> b, identity when the orders agree
    rot_d = float(np.linalg.norm(so3_log(d.R)))
    trans_d = float(np.linalg.norm(d.t)) / max(depth_b, _EPS)
    scale_d = abs(float(np.log(d.s)))
    residual = rms / max(depth_a, _EPS)
    valid = float(mb.mean() + ma.mean()) / 2

    info = 1.0 / np.sqrt(max(valid, 1e-3))  # fewer confident pixels -> less information
    sig_r = info * np.sqrt(noise.rot_floor**2 + rot_d**2 + residual**2)
    sig_t = info * depth_b * np.sqrt(noise.trans_floor**2 + trans_d**2 + residual**2)
    sig_s = info * np.sqrt(noise.scale_floor**2 + scale_d**2 + residual**2)
    sigmas = np.array([sig_r] * 3 + [sig_t] * 3 + [sig_s])
    worst = max(rot_d, trans_d, scale_d, residual) / noise.tolerance
    quality = valid / (1.0 + worst**2)
    return RelativePose(S, sigmas, rot_d, trans_d, scale_d, valid, residual, quality, depth_b)


def keyframe_relative(ab: PairOutput, ba: PairOutput, pts_a: np.ndarray | None = None,
                      pts_b: np.ndarray | None = None, noise: PairNoise = PairNoise()) -> RelativePose:
    """``relative_sim3`` of a pair, re-expressed between the stored pointmaps of a and/or b.

    Each inference has its own arbitrary scale while a keyframe's pointmap is stored once (its
    canonical scale): the pair's own pointmap of a (order a,b) and of b (order b,a) are scaled
    onto the stored ``pts_a`` / ``pts_b`` (same pixels, same frame), so that the result is a
    measurement between the stored keyframes, as the pose graph needs.
    """
    rel = relative_sim3(ab, ba, noise)
    if pts_a is None and pts_b is None:
        return rel
    s_a = 1.0 if pts_a is None else scale_between(ab.pts1, pts_a, (ab.conf1 >= noise.min_conf).astype(float))
    s_b = 1.0 if pts_b is None else scale_between(ba.pts1, pts_b, (ba.conf1 >= noise.min_conf).astype(float))
    return rel.rescaled(s_a, s_b)


def in_image(uv: np.ndarray, width: int, height: int) -> np.ndarray:
    """Which pixels ``uv`` (``(..., 2)``, ``(u, v)``) fall on a ``width x height`` image (its
    pixels' extent, centres at integers)."""
    u, v = uv[..., 0], uv[..., 1]
    return (u >= -0.5) & (u <= width - 0.5) & (v >= -0.5) & (v <= height - 0.5)


def overlap_fraction(pts_b_in_a: np.ndarray, conf_b: np.ndarray, K_a: np.ndarray, size_a: tuple[int, int],
                     min_conf: float = 1.5) -> float:
    """Share of b's pixels that are confident and whose points land inside a's image, in front.

    ``size_a`` is ``(width, height)``. The keyframe policy uses it as the overlap with a keyframe.
    """
    pts = np.asarray(pts_b_in_a, dtype=np.float64)
    ok = _confident(pts, np.asarray(conf_b), min_conf)
    uv, z = project(pts, np.asarray(K_a, dtype=np.float64))
    w, h = size_a
    inside = (z > 0) & in_image(uv, w, h)
    return float((ok & inside).mean())


def median_depth(pts: np.ndarray, conf: np.ndarray | None = None, min_conf: float = 1.5) -> float:
    """Median z of a pointmap in its own frame over its confident pixels (the scene's scale)."""
    pts = np.asarray(pts, dtype=np.float64)
    ok = np.isfinite(pts).all(-1) if conf is None else _confident(pts, np.asarray(conf), min_conf)
    if not ok.any():
        raise ValueError("median_depth: no confident points")
    return float(np.median(pts[ok][:, 2]))
