"""The reconstruction loop of the geometric front end, with Event3R beside it in one graph.

Per window, the geometric source (:mod:`event3r_stream.frontend.geometric`) tracks the event
frame and gives the window's pose relative to its keyframe; it also decides the keyframes (by
parallax and track count). Each new keyframe becomes a node of the Sim(3) pose graph with:

* the geometric factor from the previous keyframe (the odometry's bundle-adjusted relative pose);
* with the network on (``[frontend] mode = "both"``), Event3R factors from the previous
  ``covisibility`` keyframes, under a robust kernel;

each source's sigmas times the noise scale :class:`~event3r_stream.frontend.SourceWeights`
learns from its residuals against the optimised graph, so a weak network changes little and a
strong one dominates. The keyframe's stored pointmap is Event3R's, brought to the landmarks'
scale and corrected where they measure it (``mapping.densify``), or the landmarks alone without
the network. Windows are placed as ``S_wk`` (optimised) times the odometry's keyframe-to-window
pose.

A keyframe's pointmap and its Event3R factors (the network's encoding and pairs, the
densification) are made on a densifying thread while the loop tracks the next windows, as
mapping runs beside tracking in PTAM. They join the map and the graph when the next keyframe
comes, or at :meth:`FusedReconstruction.finish` (the end of the stream): at fixed points of the
loop, so the results do not depend on the threads' timing.

The world is the odometry's: the first window is the origin, and the unit is the first
keyframe's median landmark depth (``[frontend.odometry] depth_scale``).
"""

from __future__ import annotations

import collections
import itertools
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, fields, replace
from typing import Any, Iterable

import numpy as np

from .camera import GridFit
from .config import build, check_keys, subtable
from .frontend.geometric import GeometricConfig, GeometricSource, WindowFrames
from .frontend.network import NetworkSource
from .frontend.weights import SourceWeights, WeightsConfig
from .imu import ImuSamples
from .mapping import densify
from .mapping.fusion import FusionConfig, FusionMap
from .mapping.odometry import HELD, INIT, KEYFRAME as ODO_KEYFRAME, LOST, MERGED, RELOCALISED, TRACKED as ODO_TRACKED
from .mapping.posegraph import PoseGraph
from .mapping.sim3 import Sim3
from .mapping.smoothing import WindowSteps
from .pipeline import KEYFRAME, PREDICTED, RESET, TRACKED, WindowPose
from .poses import interpolate, matrices, tum_rows
from .windowing import EventWindow

MODES = ("geometric", "network", "both")
PLACED = (INIT, ODO_KEYFRAME, ODO_TRACKED, RELOCALISED, MERGED)  # odometry statuses that measure a position


@dataclass(frozen=True)
class FusedConfig:
    """``[frontend]`` (mode, geometric settings, weights, densify) and ``[fusion]`` of the pipeline config."""

    mode: str = "both"
    covisibility: int = 1  # Event3R factors from a new keyframe to this many previous keyframes
    voxel_fraction: float = 0.01  # fusion voxel edge relative to the first keyframe's median depth
    recent_windows: int = 64  # windows' voxels kept so that a keyframe chosen late can be encoded
    revisit_baseline: float = 0.1  # a keyframe this near an older one (share of its depth) ...
    revisit_angle_deg: float = 10.0  # ... and turned less adds no pointmap: the map has its view (0: always adds)
    revisit_matches: float = 0.3  # ... nor one with this share of its tracks matched to an older keyframe's, over the
    # whole image (GeometricSource.seen_before: a view seen before, wherever its pose was put; 0: off)
    cull_revisits: int = 32  # revisits the odometry no longer adjusts are culled, this many at a time (0: kept)
    geometric: GeometricConfig = field(default_factory=GeometricConfig)
    weights: WeightsConfig = field(default_factory=WeightsConfig)
    densify: densify.DensifyConfig = field(default_factory=densify.DensifyConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)

    @classmethod
    def from_dict(cls, cfg: dict[str, Any]) -> "FusedConfig":
        """From the pipeline config's tables (missing values keep their defaults; an unknown key
        or a wrong type is a ValueError that names it). ``[frontend]`` holds this loop's keys and
        the geometric source's (:class:`GeometricConfig`) side by side."""
        fe = dict(subtable(cfg, "frontend"))
        own = {f.name for f in fields(cls)} - {"geometric", "fusion", "voxel_fraction"}
        source = {f.name for f in fields(GeometricConfig)}
        check_keys(fe, own | source, "frontend")
        geometric = {k: fe.pop(k) for k in source if k in fe}
        out = build(cls, fe, "frontend")
        if out.mode not in MODES:
            raise ValueError(f"[frontend] mode must be one of {MODES}, got {out.mode!r}")
        return replace(out, voxel_fraction=subtable(cfg, "tracking").get("voxel_fraction", 0.01),
                       geometric=build(GeometricConfig, geometric, "frontend"),
                       fusion=build(FusionConfig, subtable(cfg, "fusion"), "fusion"))


@dataclass(frozen=True)
class Prepared:
    """What the encoder thread makes of a window: its event frame. The network encodes only the
    windows that become keyframes (:meth:`FusedReconstruction._densify`), a fifth of them or
    fewer: encoding every window ahead cost a core's time for encodings that were thrown away."""

    frame: WindowFrames  # the event frame (and its sub-frames while the tracks die fast)
    imu: ImuSamples | None = None  # the IMU samples that came with the window


@dataclass(frozen=True)
class _Densified:
    """A keyframe's pointmap made on the densifying thread, and what it brings to the loop."""

    pts: np.ndarray  # (H, W, 3), its own frame, world units
    conf: np.ndarray
    encoding: Any = None  # the network's, for the next keyframes' pairs
    net_depth: np.ndarray | None = None  # the network's depth, kept to correct again after refinement
    relative: tuple[tuple[int, Any], ...] = ()  # (previous keyframe, Event3R's relative pose)
    network_sigma: float = float("nan")  # the network's log-depth error learned against the landmarks
    residual_share: float = float("nan")  # the share of its shape, corrected by them, taken between them


def _chained(corrected: densify.CorrectedDepth, net_pts: np.ndarray, previous: np.ndarray | None
             ) -> densify.CorrectedDepth:
    """Without landmarks, the network's depth scaled to the previous keyframe's median depth."""
    ref = 1.0
    if previous is not None and np.isfinite(previous[..., 2]).any():
        ref = float(np.nanmedian(previous[..., 2]))
    med = float(np.nanmedian(net_pts[..., 2]))
    s = ref / med if med > 0 else 1.0
    return densify.CorrectedDepth(corrected.depth * s, corrected.conf, float("nan"), corrected.landmarks)


class FusedReconstruction:
    """Geometric tracking and keyframes, Event3R factors and pointmaps, one pose graph, fusion."""

    def __init__(self, geometric: GeometricSource, network: NetworkSource | None, K: np.ndarray,
                 size: tuple[int, int], grid: GridFit, config: FusedConfig = FusedConfig()):
        """``K``, ``size = (width, height)`` and ``grid`` (sensor -> grid) describe the depth grid
        the keyframe pointmaps live on (the model's)."""
        self.geo = geometric
        self.net = network
        self.K = np.asarray(K, dtype=np.float64)
        self.size = size
        self.grid = grid
        self.config = config
        self.graph = PoseGraph()
        self.weights = SourceWeights(config.weights)
        self.fmap: FusionMap | None = None
        self.keyframes: dict[int, float] = {}  # id -> t_s
        self.current = -1
        self.counts = {KEYFRAME: 0, TRACKED: 0, PREDICTED: 0, RESET: 0, "rotation_only": 0, "revisits": 0}
        self._recent: collections.OrderedDict[float, np.ndarray] = collections.OrderedDict()  # t_s -> voxels
        self._encodings: dict[int, Any] = {}
        self._factors: dict[str, dict[int, float]] = {"geometric": {}, "network": {}}  # id -> noise scale at add
        self._odometry_factor: dict[int, tuple[int, int]] = {}  # keyframe k -> (previous keyframe, factor id)
        self._revisits: set[int] = set()  # keyframes that added no pointmap: the map had their view
        self._superseded: set[int] = set()  # revisits whose view a later revisit saw again (to cull)
        self._net_depth: dict[int, np.ndarray] = {}  # the network's depth of the latest and the stale keyframes
        self._stale: set[int] = set()  # map keyframes whose landmarks moved since their pointmap was made
        self._depth_fit: dict[int, tuple[float, float]] = {}  # keyframe -> the network's log-depth error
        # there, and the share of its shape taken between the landmarks (densify.CorrectedDepth)
        self._densifier: ThreadPoolExecutor | None = None  # makes the keyframes' pointmaps beside the loop
        self._pending: tuple[int, Future] | None = None  # the keyframe being densified
        self._unanchored: list[tuple[int, float, np.ndarray | None]] = []  # windows before the first keyframes:
        # (index, t_s, T_wc by rotation; None when held: no events, no motion)
        self._placeable: dict[float, int] = {}  # t_s -> index of tracked windows the odometry may place again
        inertial = geometric.odometry.inertial
        self._steps = WindowSteps(inertial) if inertial is not None and inertial.config.smooth_windows else None

    # --- the loop ------------------------------------------------------------------------

    def encode(self, vox: np.ndarray, window: EventWindow, imu: ImuSamples | None = None) -> Prepared:
        """The window's frame: keyframe-independent, so the runner's encoder thread makes it for
        the next window while ``step`` runs. ``imu``: the samples since the last window's, to its
        end (they turn a compensated frame; ``step`` hands them to the odometry)."""
        return Prepared(self.geo.prepare(window, imu), imu)

    def step(self, vox: np.ndarray, t_s: float, index: int, encoded: Prepared) -> WindowPose:
        """Process one window (``encoded``: its :meth:`encode`) at its centre-bin time ``t_s``."""
        if self.net is not None:
            self._remember(t_s, vox)
        if encoded.imu is not None:
            self.geo.add_imu(encoded.imu)
        r = self.geo.observe(t_s, encoded.frame)
        if self._steps is not None and self.geo.odometry.vi is None:  # a metric world smooths nothing
            self._steps.add(t_s, r.status in PLACED, self.geo.odometry.gyro_bias, self.geo.odometry.map_start)
        moved: tuple[int, ...] = ()
        if r.aligned is not None:
            self._align(r.aligned)
        if r.merged is not None:
            self._merge(*r.merged)
        culled: tuple[tuple[int, int, Sim3], ...] = ()
        if r.new_keyframe is not None:
            culled = self._cull_revisits()
            moved = self._keyframes_from_odometry(r.moved)
            if r.aligned is not None:
                moved = tuple(sorted(set(moved) | set(self.keyframes) - {r.new_keyframe}))
        if r.status == ODO_KEYFRAME:
            status = KEYFRAME
        elif r.status == HELD:
            status = PREDICTED
        elif r.status == LOST:
            status = RESET
        else:
            status = TRACKED
            if r.keyframe < 0:
                self.counts["rotation_only"] += 1
        self.counts[status] += 1
        revised = self._revise_unanchored(r.keyframe, index, t_s, None if r.status == HELD else r.T_wc)
        if r.status == ODO_TRACKED:
            self._placeable[t_s] = index
        revised += self._replaced(r.replaced)
        anchor = None
        T_wc = r.T_wc
        if r.keyframe in self.keyframes:
            S_kc = self.geo.odometry.relative_sim(r.keyframe, r.T_wc)  # in the keyframe's unit, s = 1
            anchor = (r.keyframe, S_kc.T_wc)
            T_wc = (self.graph.pose(r.keyframe) @ S_kc).T_wc
        return WindowPose(index, t_s, T_wc, max(r.keyframe, 0), float(r.inliers), status, moved, anchor, revised,
                          culled)

    def _revise_unanchored(self, kf: int, index: int, t_s: float, T_wc: np.ndarray | None
                           ) -> tuple[tuple[int, int, np.ndarray], ...]:
        """Windows placed before the odometry initialised got its rotation only. Once the first two
        keyframes exist, those between them are placed on the motion between the two (the
        translation interpolated in time, and the rotation too where the window was held, else
        its own: the gyro's and the bearings'; anchored on the nearer); those before the first
        that were measured (``T_wc`` not None) keep their rotation and move back along that
        motion for ``max_carry_s`` at most (the camera moved while the map waited for parallax,
        or for tracks that stayed in view), anchored on the first."""
        if kf not in self.keyframes:
            self._unanchored.append((index, t_s, T_wc))
            return ()
        if not self._unanchored:
            return ()
        first = min(self.keyframes)
        later = [k for k in sorted(self.keyframes) if k != first]
        pending, self._unanchored = self._unanchored, []
        if not later:
            return ()
        odo = self.geo.odometry
        t0, t1 = self.keyframes[first], self.keyframes[later[0]]
        if t1 <= t0:
            return ()
        T_01 = odo.relative_sim(first, later[0]).T_wc  # in the first's unit
        between = [(i, t, T_w) for i, t, T_w in pending if t0 <= t <= t1]
        out = []
        if between:  # each anchored on the nearer keyframe, so that both keyframes' later refinement carries them
            T = interpolate(tum_rows([t0, t1], np.stack([np.eye(4), T_01])), [t for _, t, _ in between])
            T_10 = np.linalg.inv(T_01)
            for (i, t, T_w), T_kc in zip(between, T):
                if T_w is not None:
                    T_kc[:3, :3] = odo.relative_sim(first, T_w).T_wc[:3, :3]
                out.append((i, first, T_kc) if t - t0 <= t1 - t else (i, later[0], T_10 @ T_kc))
        velocity = T_01[:3, 3] / (t1 - t0)
        carry = self.geo.config.odometry.max_carry_s
        for i, t, T_w in pending:
            if t < t0 and T_w is not None:
                T_kc = odo.relative_sim(first, T_w).T_wc
                T_kc[:3, 3] = -velocity * min(t0 - t, carry)
                out.append((i, first, T_kc))
        return tuple(sorted(out, key=lambda x: x[0]))

    def _replaced(self, placed: tuple[tuple[float, int, np.ndarray], ...]) -> tuple[tuple[int, int, np.ndarray], ...]:
        """The odometry's windows placed again (``(t, keyframe, T_wc)``), as revisions
        ``(index, keyframe, T_kc)`` of the windows' anchors; the windows it will not place again
        are forgotten."""
        odo, out = self.geo.odometry, []
        for t_s, k, T_wc in placed:
            index = self._placeable.get(t_s)
            if index is not None and k in self.keyframes:
                out.append((index, k, odo.relative_sim(k, T_wc).T_wc))
        pending = odo.placing_from
        self._placeable = {t: i for t, i in self._placeable.items() if pending is not None and t >= pending}
        return tuple(out)

    def _remember(self, t_s: float, vox: np.ndarray) -> None:
        self._recent[t_s] = np.array(vox, dtype=np.float32)  # a copy: encoded as the encoder thread made it
        while len(self._recent) > self.config.recent_windows:
            self._recent.popitem(last=False)

    # --- keyframes -------------------------------------------------------------------------

    def _keyframes_from_odometry(self, odo_moved: tuple[int, ...]) -> tuple[int, ...]:
        """Graph nodes, factors and pointmaps for the odometry's keyframes not in the graph yet."""
        odo = self.geo.odometry
        new = sorted(k for k in odo.keyframes if k not in self.keyframes)
        self._refresh_odometry_factors(odo_moved)
        for k in new:
            self._add_keyframe(k)
        moved = set(self.graph.update())
        self._learn_weights()
        refined = {k for k in odo_moved if k in self.keyframes} - set(new)
        moved = (moved | refined | self._restore_settled(refined)) - set(new)
        self._place(moved)
        self.current = new[-1]
        return tuple(sorted(moved))

    def _add_keyframe(self, k: int) -> None:
        """Keyframe ``k``'s node and geometric factor now; its pointmap and Event3R factors on the
        densifying thread, added when the next keyframe comes (or at :meth:`finish`)."""
        self._settle()
        odo = self.geo.odometry.keyframes[k]
        self.keyframes[k] = odo.t_s
        prev = [p for p in sorted(self.keyframes) if p < k]
        if prev:
            p = prev[-1]
            S_pk = self.graph.pose(p) @ self.geo.odometry.relative_sim(p, k)
            self.graph.add_keyframe(k, S_pk)
            S, sig = self.geo.factor(p, k)
            self._odometry_factor[k] = (p, self._add_factor("geometric", p, k, S, sig, robust=False))
            if odo.relocalised_from in self.keyframes:  # where the lost map was placed in an earlier one
                S, sig = self.geo.factor(odo.relocalised_from, k)
                self._add_factor("geometric", odo.relocalised_from, k, S, sig, robust=True)
        else:
            self.graph.add_keyframe(k, Sim3.from_pose(odo.T_wc, odo.unit))
        # a revisit, by its pose or by its view: the graph has the keyframe, the map its view
        views = self.geo.seen_before(k, self.config.revisit_matches)
        if views or self._covered(k, [*(self.fmap.keyframes if self.fmap is not None else ()), *self._revisits]):
            self.counts["revisits"] += 1
            self._superseded.update(self._revisits.intersection(views))  # k holds their view now (_cull_revisits)
            self._revisits.add(k)
            return
        uv, z, sigma = self._landmarks(k)
        vox = self._recent.get(odo.t_s) if self.net is not None else None
        previous = [(p, self._encodings.get(p), self.fmap.keyframe(p)[0] if self.fmap is not None and p in self.fmap
                     else None) for p in prev[-self.config.covisibility:]]
        if self._densifier is None:
            self._densifier = ThreadPoolExecutor(max_workers=1, thread_name_prefix="keyframe-densify")
        self._pending = (k, self._densifier.submit(self._densify, uv, z, sigma, vox, previous))

    def _landmarks(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Keyframe ``k``'s landmarks on the depth grid: pixels, depth and log-depth error."""
        uv, z, parallax, views = self.geo.landmarks(k, self.grid, self.config.densify.near_keyframes)
        return uv, z, densify.log_depth_sigma(parallax, float(self.geo.K[0, 0]), self.config.densify, views)

    def _covered(self, k: int, keyframes: Iterable[int]) -> bool:
        """Whether one of the older ``keyframes`` (not among the odometry's window before ``k``)
        sees what ``k`` sees: within ``revisit_baseline`` of ``k``'s median depth and
        ``revisit_angle_deg``. Among the map's keyframes and the revisits (whose views the map
        has), one makes ``k`` a revisit that adds no pointmap, so the map's memory is bounded by
        the views of the space explored, not by time."""
        c = self.config
        depth = self.geo.median_depth(k)
        if c.revisit_baseline <= 0 or not np.isfinite(depth):
            return False
        S_k = self.graph.pose(k)
        reach = c.revisit_baseline * depth * S_k.s
        cos = np.cos(np.radians(c.revisit_angle_deg))
        for j in keyframes:
            if j >= k - self.geo.config.odometry.window:
                continue
            S_j = self.graph.pose(j)
            if np.linalg.norm(S_j.t - S_k.t) < reach and (np.trace(S_j.R.T @ S_k.R) - 1) / 2 > cos:
                return True
        return False

    def _cull_revisits(self) -> tuple[tuple[int, int, Sim3], ...]:
        """Revisits (keyframes with no pointmap) whose view a later revisit saw again, once the
        odometry no longer adjusts them, leave the graph, the odometry and the places,
        ``cull_revisits`` at a time (ISAM2 is rebuilt for each batch), as ORB-SLAM culls
        redundant keyframes: the newest of a view's revisits stays to be recognised. Memory then
        follows the views of the space explored, not the stream's length. Returns ``(culled,
        the keyframe its windows now hang on, S_nk)``."""
        if self.config.cull_revisits <= 0 or self.fmap is None:
            return ()
        odo = self.geo.odometry
        old = sorted(k for k in self._superseded if k in self._odometry_factor and odo.cullable(k))
        if len(old) < self.config.cull_revisits:
            return ()
        culled = tuple(self._cull(k) for k in old)
        self.geo.cull(old)
        self._superseded.difference_update(old)
        self._revisits.difference_update(old)
        return culled

    def _cull(self, k: int) -> tuple[int, int, Sim3]:
        """Keyframe ``k`` out of the graph: its odometry factors become one from the keyframe
        before it to the one after it, and its other geometric factors (relocalisations) move
        onto the one after it, each measured again by the odometry."""
        p, _ = self._odometry_factor.pop(k)
        n = next(m for m, (q, _) in self._odometry_factor.items() if q == k)
        S_nk = self.graph.pose(n).inverse() @ self.graph.pose(k)
        linked = {frozenset((a, b)) for a, b, *_ in map(self.graph.factor, self.graph.factors_of(n))}
        for fid in self.graph.factors_of(k):
            a, b, _, _, robust = self.graph.factor(fid)
            geometric = self._factors["geometric"].pop(fid, None) is not None
            self._factors["network"].pop(fid, None)
            x = a if b == k else b
            if geometric and x not in (p, n) and frozenset((x, n)) not in linked:
                self._add_factor("geometric", min(x, n), max(x, n), *self.geo.factor(min(x, n), max(x, n)), robust=robust)
                linked.add(frozenset((x, n)))
        self.graph.remove_keyframe(k)
        self._odometry_factor[n] = (p, self._add_factor("geometric", p, n, *self.geo.factor(p, n), robust=False))
        del self.keyframes[k]
        return k, n, S_nk

    def _settle(self) -> None:
        """The pending keyframe's pointmap into the map and its Event3R factors into the graph."""
        if self._pending is None:
            return
        k, job = self._pending
        self._pending = None
        d = job.result()
        if d.encoding is not None:  # kept for the next keyframes' pairs
            self._encodings[k] = d.encoding
            for old in sorted(self._encodings)[: -self.config.covisibility - 1]:
                del self._encodings[old]
        if np.isfinite(d.network_sigma):
            self._depth_fit[k] = (d.network_sigma, d.residual_share)
        if d.net_depth is not None:  # kept while the bundle adjustment may still refine the landmarks
            self._net_depth[k] = d.net_depth
            self._prune_net_depth()
        if self.fmap is None:
            depth = np.nanmedian(d.pts[..., 2]) if np.isfinite(d.pts[..., 2]).any() else 1.0
            voxel = self.config.voxel_fraction * (float(depth) if np.isfinite(depth) and depth > 0 else 1.0)
            self.fmap = FusionMap(FusionConfig(**{**self.config.fusion.__dict__, "voxel_size": voxel}))
        self.fmap.add_keyframe(k, d.pts, d.conf, self.graph.pose(k))
        for p, rel in d.relative:
            self._add_factor("network", p, k, rel.S, rel.sigmas, robust=True)

    def finish(self) -> tuple[tuple[int, int, np.ndarray], ...]:
        """The end of the stream: the last keyframe's pointmap and factors in; the odometry's final
        bundle adjustment (:meth:`~.mapping.odometry.Odometry.refine`), whose keyframes' factors are
        measured again; every map keyframe densified again from the final landmarks (its own and
        its neighbours' moved though its pose may not have: the first keyframe holds the gauge);
        the graph optimised; the densifying thread released.
        Returns the windows the odometry placed again on the final landmarks, as
        :attr:`WindowPose.revised` holds them."""
        self._settle()
        moved = tuple(k for k in self.geo.odometry.refine() if k in self.keyframes)
        aligned = self.geo.odometry.final_inertial()
        if aligned is not None:
            self._align(aligned)
            moved = tuple(sorted(self.keyframes))
        self._refresh_odometry_factors(moved)
        self._restore_settled(self.fmap.keyframes if self.fmap is not None else (), everything=True)
        self._place(set(self.graph.update()) | set(moved))
        if self._densifier is not None:
            self._densifier.shutdown()
            self._densifier = None
        return self._replaced(self.geo.odometry.replace_windows(final=True))

    def smoothed(self, rows: np.ndarray) -> np.ndarray:
        """The run's trajectory ``rows`` (TUM, the windows' in order) with the windows' positions
        smoothed with the IMU (:mod:`~.mapping.smoothing`) where the odometry never made its world
        metric; else as they are. For the stream's end: the windows' final poses. A map started
        after a loss that the smoothing took onto the first one's world (its own scale and offset)
        is moved there with its keyframes and their pointmaps (``keyframes.h5``, the map)."""
        odo = self.geo.odometry
        metric = odo.metric_at_end
        if self._steps is None or (odo.vi is not None and metric is None) or not len(rows):
            return rows
        out = np.array(rows, dtype=np.float64)
        sigma = odo.inertial.config.smooth_position_sigma * odo.unit_depth
        out[:, 1:4] = self._steps.smooth(out[:, 0], matrices(out)[:, :3, :3], out[:, 1:4], sigma, metric)
        if self.fmap is not None:  # (the pose graph is done with by then: only the map's poses move)
            for start, G in self._steps.moved.items():
                self.fmap.set_poses({k: G @ self.fmap.pose(k) for k in self.fmap.keyframes if odo.map_of(k) == start})
        return out

    def _place(self, moved: Iterable[int]) -> None:
        """The map's keyframes among ``moved`` re-fused at their optimised poses."""
        if moved and self.fmap is not None:
            self.fmap.set_poses({k: self.graph.pose(k) for k in moved if k in self.fmap})

    def _align(self, G: Sim3) -> None:
        """The odometry mapped its world by ``G`` (metric and gravity-aligned with the IMU): so do
        the graph and the map, whose voxels keep their size relative to the scene."""
        self._settle()  # the pending keyframe's pointmap joins the map before it is rebuilt
        self.graph.transform(G)
        if self.fmap is None:
            return
        old = self.fmap
        self.fmap = FusionMap(FusionConfig(**{**old.config.__dict__, "voxel_size": old.config.voxel_size * G.s}))
        for kf in sorted(old.keyframes):
            pts, conf, _ = old.keyframe(kf)
            self.fmap.add_keyframe(kf, pts, conf, self.graph.pose(kf))

    def _merge(self, G: Sim3, keyframes: tuple[int, ...]) -> None:
        """The odometry moved a young map (``keyframes``) into an earlier one by ``G``: so do the
        graph and the map (the factors into it are measured again with the odometry's moved ones)."""
        self._settle()
        nodes = {k for k in keyframes if k in self.keyframes}
        self._refresh_odometry_factors(tuple(sorted(nodes)))
        self.graph.transform(G, nodes)
        self._place(nodes)

    def _densify(self, uv: np.ndarray, z: np.ndarray, sigma: np.ndarray, vox: np.ndarray | None,
                 previous: list[tuple[int, Any, np.ndarray | None]]) -> _Densified:
        """A keyframe's pointmap (its frame, world units) from its landmarks ``uv``, ``z`` (log-depth
        errors ``sigma``) on the grid and, with ``vox``, the network's depth; Event3R's relative poses to the ``previous``
        keyframes ``(id, encoding, pointmap)``. Runs on the densifying thread: reads no state
        that the loop changes."""
        W, H = self.size
        if vox is None:
            return _Densified(*densify.to_pointmap(densify.landmark_depth((H, W), uv, z, self.config.densify, sigma),
                                                   self.K))
        enc = self.net.encode(vox)
        pairs = {p: self.net.pair(enc_p, enc) for p, enc_p, _ in previous if enc_p is not None}
        if pairs:
            net_pts = pairs[max(pairs)][1].pts1  # order (k, latest p): k's points in k's frame
        else:
            net_pts = self.net.pair(enc, enc)[0].pts1
        corrected = densify.correct_depth(net_pts[..., 2], uv, z, self.config.densify, sigma)
        net_depth = None
        if np.isfinite(corrected.scale):
            net_depth = net_pts[..., 2].astype(np.float32)
        else:  # too few landmarks: chain the scale from the previous keyframe
            corrected = _chained(corrected, net_pts, previous[-1][2] if previous else None)
        pts, conf = densify.to_pointmap(corrected, self.K)
        relative = []
        for p, _, pts_p in previous:
            if p in pairs and pts_p is not None:
                try:
                    relative.append((p, self.net.relative(*pairs[p], pts_p, pts)))
                except ValueError:
                    continue
        return _Densified(pts, conf, enc, net_depth, tuple(relative), corrected.network_sigma,
                          corrected.residual_share)

    def _restore_settled(self, refined: Iterable[int], everything: bool = False) -> set[int]:
        """The map's ``refined`` keyframes marked stale; then the stale keyframes that the
        odometry's bundle adjustment no longer holds in its window (all of them with
        ``everything``: the stream's end) densified again from their landmarks, once: a keyframe
        is adjusted with each of the window's next keyframes, and densifying and re-fusing it
        after each adjustment cost more than the rest of the loop. Until then the map holds its
        first pointmap, at the pose the graph gives it. Returns the keyframes densified."""
        if self.fmap is not None:
            self._stale.update(k for k in refined if k in self.fmap)
        # (keyframes enter in ascending ids: the newest are the last)
        recent = set(itertools.islice(reversed(self.keyframes), self.geo.config.odometry.window + 1))
        done = {k for k in self._stale if everything or k not in recent}
        for k in sorted(done):
            self._restore(k)
        self._stale -= done
        self._prune_net_depth()
        return done

    def _prune_net_depth(self) -> None:
        """The network's depth kept for the stale keyframes and the newest ones only: those the
        window still adjusts, and those the stream's end densifies again (the last
        ``final_keyframes``, the final bundle adjustment's), a grid of floats each."""
        odo = self.geo.config.odometry
        for old in sorted(self._net_depth)[: -max(odo.window, odo.final_keyframes) - 1]:
            if old not in self._stale:
                del self._net_depth[old]

    def _restore(self, k: int) -> None:
        """Keyframe ``k``'s stored pointmap again from its landmarks as the bundle adjustment left
        them (with the network's depth when it is still kept)."""
        if self.fmap is None or k not in self.fmap or (self.net is not None and k not in self._net_depth):
            return
        W, H = self.size
        uv, z, sigma = self._landmarks(k)
        if self.net is None:
            corrected = densify.landmark_depth((H, W), uv, z, self.config.densify, sigma)
        else:
            corrected = densify.correct_depth(self._net_depth[k], uv, z, self.config.densify, sigma)
            if not np.isfinite(corrected.scale):
                return
            self._depth_fit[k] = (corrected.network_sigma, corrected.residual_share)
        self.fmap.replace_keyframe(k, *densify.to_pointmap(corrected, self.K), self.graph.pose(k))

    # --- factors and weights --------------------------------------------------------------

    def _add_factor(self, source: str, a: int, b: int, S: Sim3, sigmas: np.ndarray, robust: bool) -> int:
        scale = self.weights.scale(source)
        fid = self.graph.add_between(a, b, S, np.asarray(sigmas) * scale, loop=robust)
        self._factors[source][fid] = scale
        return fid

    def _refresh_odometry_factors(self, odo_moved: tuple[int, ...]) -> None:
        """The odometry's factors into and out of the keyframes its bundle adjustment just moved,
        measured again: the graph follows the refined keyframes rather than their first guess."""
        after = {k: p for k, (p, _) in self._odometry_factor.items()}
        for k in sorted({k for k in odo_moved if k in self._odometry_factor}
                        | {n for n, p in after.items() if p in odo_moved}):
            p, fid = self._odometry_factor[k]
            S, sig = self.geo.factor(p, k)
            scale = self.weights.scale("geometric")
            del self._factors["geometric"][fid]
            fid = self.graph.replace_between(fid, S, np.asarray(sig) * scale)
            self._factors["geometric"][fid] = scale
            self._odometry_factor[k] = (p, fid)

    def _learn_weights(self) -> None:
        """Each source's noise scale from its recent factors' residuals (chi2 with stated sigmas)."""
        for source, factors in self._factors.items():  # (the poses of these factors only: the graph grows)
            recent = list(itertools.islice(reversed(factors.items()), self.config.weights.recent))[::-1]
            if recent:
                chi = [self.graph.factor_chi2(fid) * scale**2 for fid, scale in recent]
                self.weights.observe(source, chi)

    # --- results ---------------------------------------------------------------------------

    def keyframe_states(self) -> list[tuple[int, float, Sim3, np.ndarray, np.ndarray]]:
        """``(id, t_s, S_wk, depth (H,W) in world scale, conf)`` of every keyframe, by id."""
        if self.fmap is None:
            return []
        out = []
        for kf in sorted(self.fmap.keyframes):
            pts, conf, pose = self.fmap.keyframe(kf)
            depth = np.nan_to_num(pose.s * pts[..., 2], nan=0.0)
            out.append((kf, self.keyframes[kf], pose, depth.astype(np.float32), np.asarray(conf, np.float32)))
        return out

    def map_points(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(ids, points, confidence)`` of the fused map."""
        if self.fmap is None:
            return np.zeros(0, np.uint64), np.zeros((0, 3), np.float32), np.zeros(0, np.float32)
        return self.fmap.points()

    def keyframe_poses(self) -> dict[int, Sim3]:
        """Every keyframe's current optimised ``S_wk``."""
        return self.graph.poses()

    def summary(self) -> dict[str, Any]:
        """What the run's summary reports about the sources: their counts, learned noise scales and
        the network's learned depth error."""
        odo = self.geo.odometry
        smoothed = self._steps is not None and self._steps.smoothed > 0
        sources = (["events"] + (["imu"] if odo.vi is not None or smoothed else [])
                   + (["network"] if self.net is not None else []))
        return {"mode": self.config.mode, "sources": sources, "odometry": odo.summary(),
                "smoothed_windows": 0 if self._steps is None else self._steps.smoothed,
                "tracker": dict(self.geo.tracker.stats), "noise_scale": self.weights.summary(),
                "network_depth_sigma": self._network_depth(0), "network_depth_share": self._network_depth(1)}

    def _network_depth(self, i: int) -> float | None:
        """The network's log-depth error against the landmarks (``i`` 0), or the share of its shape
        taken between them (1), median over the keyframes (None without the network, or before a
        keyframe measured it)."""
        values = [fit[i] for fit in self._depth_fit.values()]
        return round(float(np.median(values)), 4) if values else None
