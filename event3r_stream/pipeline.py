"""The per-window reconstruction loop: Event3R pairs against keyframes -> poses, keyframes, map.

For every voxelized window, the current keyframe and the window run through Event3R in both
orders (the keyframe's encoding is cached); the two orders give a relative Sim(3) with its
uncertainty (``mapping.geometry``); the Kalman motion model gates it; the keyframe policy
decides whether the window becomes a keyframe (then: covisibility and loop-closure factors,
ISAM2, fusion); otherwise the window refines the keyframe's pointmap. The recipe is the one
of :mod:`event3r_stream.mapping`'s docstring.

The world is in the first keyframe's scale (the network's normalized units); the first window
is the first keyframe and the origin.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from .config import build
from .frontend.network import PairModel
from .mapping import geometry
from .mapping.fusion import FusionConfig, FusionMap
from .mapping.keyframes import Covisibility, KeyframePolicy
from .mapping.loop_closure import LoopConfig, LoopDetector
from .mapping.motion import MotionConfig, MotionModel
from .mapping.posegraph import PoseGraph
from .mapping.sim3 import Sim3

__all__ = ["PairModel", "Reconstruction", "TrackingConfig", "WindowPose"]

# What a window's pose is based on.
KEYFRAME, TRACKED, PREDICTED, RESET = "keyframe", "tracked", "predicted", "reset"


@dataclass(frozen=True)
class TrackingConfig:
    """Settings of the loop (``[tracking]``, ``[keyframe]``, ``[loop]``, ``[motion]``, ``[fusion]``
    tables of ``configs/pipeline/*.toml``)."""

    covisibility: int = 2  # between-factors from a new keyframe to this many previous ones
    loop_closure: bool = True
    cached_encodings: int = 4  # keyframe encodings kept; older ones are re-encoded on demand
    voxel_fraction: float = 0.01  # fusion voxel size relative to the first keyframe's median depth
    min_conf: float = 1.5
    fit_stride: int = 2  # relative poses and overlap from every n-th pixel in each direction
    keyframe: KeyframePolicy = field(default_factory=KeyframePolicy)
    loop: LoopConfig = field(default_factory=LoopConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)

    @classmethod
    def from_dict(cls, cfg: dict[str, Any]) -> "TrackingConfig":
        """Build from the pipeline config's tables (missing values keep their defaults; an
        unknown key or a wrong type is a ValueError that names it)."""
        tables = {"keyframe": KeyframePolicy, "loop": LoopConfig, "motion": MotionConfig, "fusion": FusionConfig}
        return replace(build(cls, cfg.get("tracking", {}), "tracking", exclude=tuple(tables)),
                       **{name: build(kind, cfg.get(name, {}), name) for name, kind in tables.items()})


@dataclass(frozen=True)
class WindowPose:
    """The outcome of one window: its camera-to-world pose at the centre-bin time."""

    index: int
    t_s: float
    T_wc: np.ndarray
    keyframe: int  # the keyframe it was measured against (or became)
    quality: float
    status: str  # KEYFRAME, TRACKED, PREDICTED (gate rejected) or RESET (tracking re-anchored)
    moved: tuple[int, ...] = ()  # keyframes whose optimized poses changed
    # the pose as keyframe ``anchor[0]``'s optimised pose times the rigid ``anchor[1]`` (T_kc), so
    # that the written trajectory follows later optimisation (None: ``T_wc`` as it is)
    anchor: tuple[int, np.ndarray] | None = None
    revised: tuple[tuple[int, int, np.ndarray], ...] = ()  # (earlier window index, keyframe, T_kc)
    # keyframes culled at this window: (keyframe, the keyframe its windows now hang on, S_nk between them)
    culled: tuple[tuple[int, int, Sim3], ...] = ()


@dataclass
class _Keyframe:
    id: int
    window: int
    t_s: float
    vox: np.ndarray  # float16: kept to re-encode the keyframe when its encoding was dropped
    encoded: Any | None
    first_quality: float | None = None  # of the first window measured against it (the policy's reference)


class Reconstruction:
    """Streaming state: keyframes, pose graph, motion model, loop detector, fusion map."""

    def __init__(self, model: PairModel, K: np.ndarray, size: tuple[int, int], config: TrackingConfig | None = None):
        """``K`` and ``size = (width, height)`` describe the model grid the pointmaps live on."""
        self.model = model
        self.K = np.asarray(K, dtype=np.float64)
        self.size = size
        self.config = config or TrackingConfig()
        self.graph = PoseGraph()
        self.motion = MotionModel(self.config.motion)
        self.covis = Covisibility(window=self.config.covisibility)
        self.loops = LoopDetector(self.config.loop)
        self.fmap: FusionMap | None = None  # made with the first keyframe (its scale sets the voxel size)
        self.keyframes: dict[int, _Keyframe] = {}
        self.current = -1
        self.counts = {KEYFRAME: 0, TRACKED: 0, PREDICTED: 0, RESET: 0, "loops": 0, "revisits": 0}
        self._pending: tuple[int, float, np.ndarray, Any] | None = None

    # --- the loop ------------------------------------------------------------------------

    def encode(self, vox: np.ndarray, window: Any = None, imu: Any = None) -> Any:
        """The window's encoding (the network's encoder only; ``window``, the events, and ``imu``,
        its IMU samples, are not needed: this loop uses neither). It reads no state of the loop,
        so a runner may call it from another thread, for the next window while ``step`` runs."""
        return self.model.encode(vox)

    def step(self, vox: np.ndarray, t_s: float, index: int, encoded: Any | None = None) -> WindowPose:
        """Process one voxelized window (model grid) at its centre-bin time ``t_s``.

        ``encoded``: the window's ``encode(vox)`` when it was computed ahead; else it is made here.
        """
        enc = self.encode(vox) if encoded is None else encoded
        if not self.keyframes:
            if self._pending is None:
                self._pending = (index, t_s, vox, enc)
                self.counts[KEYFRAME] += 1
                return WindowPose(index, t_s, np.eye(4), 0, 1.0, KEYFRAME)
            ab, ba = self._pair(self._pending[3], enc)
            self._first_keyframe(ab)
        else:
            ab, ba = self._pair(self._encoding(self.current), enc)
        return self._track(vox, enc, t_s, index, ab, ba)

    def _track(self, vox, enc, t_s, index, ab, ba) -> WindowPose:
        kf = self.current
        stored = self.fmap.keyframe(kf)[0]
        try:
            rel = self._relative(ab, ba, stored)
        except ValueError:  # too few confident pixels: no measurement
            rel = None
        self.motion.predict(t_s)
        if rel is None:
            return self._predicted(index, t_s, kf)
        S_wk = self.graph.pose(kf)
        S_wc = S_wk @ rel.S
        gate = self.motion.update(S_wc.T_wc, max(rel.sigmas[3] * S_wk.s, 1e-3), max(rel.sigmas[0], 1e-3))
        if gate.lost:
            return self._recover(vox, enc, t_s, index, S_wc, rel, ba)
        if not gate.accepted:
            return self._predicted(index, t_s, kf)
        if self.keyframes[kf].first_quality is None:
            self.keyframes[kf].first_quality = rel.quality
        if self._wants_keyframe(ab, rel, kf):
            revisit = self._revisit(enc, t_s, index, kf)
            if revisit is not None:
                return revisit
            n, moved = self._add_keyframe(vox, enc, t_s, index, S_wc, {kf: rel}, ba)
            self.counts[KEYFRAME] += 1
            return WindowPose(index, t_s, self.graph.pose(n).T_wc, n, rel.quality, KEYFRAME, moved)
        self.fmap.update_keyframe(kf, rel.scale_a * ab.pts1, ab.conf1)  # onto the stored pointmap's scale
        self.counts[TRACKED] += 1
        return WindowPose(index, t_s, S_wc.T_wc, kf, rel.quality, TRACKED)

    def _revisit(self, enc, t_s: float, index: int, kf: int) -> WindowPose | None:
        """Before a new keyframe: an older keyframe that already covers the window, if any.

        Candidates come from descriptor retrieval (the current keyframe and its covisible
        neighbours excluded); the first whose pair with the window passes the keyframe policy
        becomes the current keyframe, tied to the previous one by a robust loop factor. This keeps
        the keyframes (and the memory) bounded by the space explored, not by time.
        """
        if not self.config.loop_closure:
            return None
        skip = {kf} | self.covis.neighbors(kf)
        for cand, _ in self.loops.candidates(self._descriptor(enc), exclude_recent=0):
            if cand in skip:
                continue
            ab, ba = self._pair(self._encoding(cand), enc)
            try:
                rel = self._relative(ab, ba, self.fmap.keyframe(cand)[0])
            except ValueError:
                continue
            if self._wants_keyframe(ab, rel, cand):
                continue
            moved: tuple[int, ...] = ()
            link = self._verify(cand, self._encoding(kf), self.fmap.keyframe(kf)[0])  # S_{kf,cand}
            if link is not None and link.quality >= self.config.loop.min_quality:
                self.graph.add_loop(kf, cand, link)
                self.covis.link(kf, cand)
                self.counts["loops"] += 1
                moved = tuple(sorted(self.graph.update()))
                self.graph.reject_inconsistent_loops()
                if moved:
                    self.fmap.set_poses({k: self.graph.pose(k) for k in moved})
            self.current = cand
            self.counts["revisits"] += 1
            return WindowPose(index, t_s, (self.graph.pose(cand) @ rel.S).T_wc, cand, rel.quality, TRACKED, moved)
        return None

    def _predicted(self, index: int, t_s: float, kf: int) -> WindowPose:
        self.counts[PREDICTED] += 1
        return WindowPose(index, t_s, self.motion.pose(), kf, 0.0, PREDICTED)

    def _recover(self, vox, enc, t_s, index, S_wc: Sim3, rel, ba) -> WindowPose:
        """Tracking lost: relocalize against all keyframes, else re-anchor on the measurement."""
        measured = {self.current: rel}
        if self.config.loop_closure and len(self.loops):
            closure = self.loops.relocalize(self._descriptor(enc), lambda c: self._verify(c, enc))
            if closure is not None:
                ab_m, ba_m = self._pair(self._encoding(closure.match), enc)
                try:
                    rel_m = self._relative(ab_m, ba_m, self.fmap.keyframe(closure.match)[0])
                    measured, ba = {closure.match: rel_m}, ba_m
                    S_wc = self.graph.pose(closure.match) @ rel_m.S
                except ValueError:
                    pass
        self.motion.reset(t_s, S_wc.T_wc)
        n, moved = self._add_keyframe(vox, enc, t_s, index, S_wc, measured, ba)
        self.counts[RESET] += 1
        return WindowPose(index, t_s, self.graph.pose(n).T_wc, n, rel.quality, RESET, moved)

    # --- keyframes -------------------------------------------------------------------------

    def _first_keyframe(self, ab: geometry.PairOutput) -> None:
        index, t_s, vox, enc = self._pending
        self._pending = None
        try:
            depth = geometry.median_depth(ab.pts1, ab.conf1, self.config.min_conf)
        except ValueError:  # no confident pixel yet: the voxel size in units of the first pointmap
            depth = 1.0
        voxel = self.config.voxel_fraction * (depth if np.isfinite(depth) and depth > 0 else 1.0)
        self.fmap = FusionMap(FusionConfig(**{**self.config.fusion.__dict__, "voxel_size": voxel}))
        self.keyframes[0] = _Keyframe(0, index, t_s, vox.astype(np.float16), enc)
        self.graph.add_keyframe(0, Sim3.identity())
        self.graph.update()
        self.covis.add(0)
        self.loops.add(0, self._descriptor(enc))
        self.fmap.add_keyframe(0, ab.pts1, ab.conf1, self.graph.pose(0))
        self.motion.reset(t_s, np.eye(4))
        self.current = 0

    def _add_keyframe(self, vox, enc, t_s, index, S_wc: Sim3, measured: dict, ba) -> tuple[int, tuple[int, ...]]:
        """Make the window keyframe ``n``: graph node, factors, loop closures, fusion.

        ``measured`` maps keyframes to their ``RelativePose`` to the window, all measured with the
        window's pointmap ``ba.pts1``, which becomes the keyframe's stored pointmap.
        """
        n = max(self.keyframes) + 1
        self.keyframes[n] = _Keyframe(n, index, t_s, vox.astype(np.float16), enc)
        self.graph.add_keyframe(n, S_wc)
        for other in self.covis.add(n):
            rel = measured.get(other)
            if rel is None:
                ab_o, ba_o = self._pair(self._encoding(other), enc)
                try:
                    rel = self._relative(ab_o, ba_o, self.fmap.keyframe(other)[0], ba.pts1)
                except ValueError:
                    continue
            self.graph.add_between(other, n, rel)
        for m, rel in measured.items():
            if m not in self.covis.neighbors(n):
                self.graph.add_between(m, n, rel)
                self.covis.link(n, m)
        if self.config.loop_closure:
            for c in self.loops.detect(n, self._descriptor(enc), lambda c: self._verify(c, enc, ba.pts1)):
                self.graph.add_loop(n, c.match, c.relative)
                self.covis.link(n, c.match)
                self.counts["loops"] += 1
        else:
            self.loops.add(n, self._descriptor(enc))
        moved = set(self.graph.update())
        self.graph.reject_inconsistent_loops()
        self.fmap.add_keyframe(n, ba.pts1, ba.conf1, self.graph.pose(n))
        moved.discard(n)
        if moved:
            self.fmap.set_poses({k: self.graph.pose(k) for k in moved})
        self.current = n
        self._trim_encodings()
        return n, tuple(sorted(moved))

    def _verify(self, candidate: int, enc, pts_query: np.ndarray | None = None):
        """``S_{query,candidate}`` from the pair (query window, candidate keyframe), or None."""
        ab, ba = self._pair(enc, self._encoding(candidate))
        try:
            return self._relative(ab, ba, pts_query, self.fmap.keyframe(candidate)[0])
        except ValueError:
            return None

    def _relative(self, ab, ba, pts_a: np.ndarray | None, pts_b: np.ndarray | None = None) -> geometry.RelativePose:
        """``geometry.keyframe_relative`` over the configured pixel grid and confidence."""
        n = self.config.fit_stride
        sub = lambda pts: None if pts is None else pts[::n, ::n]  # noqa: E731
        return geometry.keyframe_relative(ab.subsampled(n), ba.subsampled(n), sub(pts_a), sub(pts_b),
                                          geometry.PairNoise(min_conf=self.config.min_conf))

    def _wants_keyframe(self, ab: geometry.PairOutput, rel: geometry.RelativePose, kf: int) -> bool:
        """The keyframe policy on a window measured against keyframe ``kf`` (``ab`` = (keyframe, window))."""
        sub = ab.subsampled(self.config.fit_stride)  # the window's pixels tested, in the whole keyframe image
        overlap = geometry.overlap_fraction(sub.pts2, sub.conf2, self.K, self.size, self.config.min_conf)
        return self.config.keyframe.decide(rel, overlap, self.keyframes[kf].first_quality)[0]

    def _encoding(self, kf: int):
        k = self.keyframes[kf]
        if k.encoded is None:
            k.encoded = self.model.encode(k.vox.astype(np.float32))
        return k.encoded

    def _trim_encodings(self) -> None:
        for kf in sorted(self.keyframes)[: -self.config.cached_encodings]:
            self.keyframes[kf].encoded = None

    # --- model glue ------------------------------------------------------------------------

    def _pair(self, e1, e2) -> tuple[geometry.PairOutput, geometry.PairOutput]:
        """Both inference orders of (e1, e2) as mapping's ``PairOutput`` s."""
        p = self.model.predict_encoded(e1, e2).numpy()
        ab = geometry.PairOutput(p["pts1"][0], p["conf1"][0], p["pts2_in_1"][0], p["conf2_in_1"][0])
        ba = geometry.PairOutput(p["pts2"][0], p["conf2"][0], p["pts1_in_2"][0], p["conf1_in_2"][0])
        return ab, ba

    def _descriptor(self, enc) -> np.ndarray:
        return np.asarray(self.model.descriptor(enc).cpu().numpy()[0], dtype=np.float32)

    def finish(self) -> tuple[tuple[int, int, np.ndarray], ...]:
        """The end of the stream: this loop defers nothing, and revises no window."""
        return ()

    def smoothed(self, rows: np.ndarray) -> np.ndarray:
        """The trajectory ``rows`` as they are: this loop reads no IMU."""
        return rows

    # --- results ---------------------------------------------------------------------------

    def keyframe_states(self) -> list[tuple[int, float, Sim3, np.ndarray, np.ndarray]]:
        """``(id, t_s, S_wk, depth (H,W) in world scale, conf)`` of every keyframe, by id."""
        out = []
        if self.fmap is None:
            return out
        for kf in sorted(self.fmap.keyframes):
            pts, conf, pose = self.fmap.keyframe(kf)
            out.append((kf, self.keyframes[kf].t_s, pose, (pose.s * pts[..., 2]).astype(np.float32),
                        np.asarray(conf, dtype=np.float32)))
        return out

    def summary(self) -> dict[str, Any]:
        """What the run's summary reports about the front end."""
        return {"mode": "network"}

    def keyframe_poses(self) -> dict[int, Sim3]:
        """Every keyframe's current optimised ``S_wk``."""
        return self.graph.poses()

    def map_points(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(ids, points, confidence)`` of the fused map."""
        if self.fmap is None:
            return np.zeros(0, np.uint64), np.zeros((0, 3), np.float32), np.zeros(0, np.float32)
        return self.fmap.points()
