"""The geometric source: event frames -> feature tracks -> monocular odometry over keyframes.

Needs no trained weights. Per window, :meth:`GeometricSource.frame` (keyframe-independent, so
the runner's encoder thread makes it) builds an 8-bit event frame at sensor resolution on the
undistorted grid from at most ``events_per_pixel`` events around the window's centre (fewer
events smear less). On a very sparse stream (:class:`Sparse`) each frame takes the later half of
the previous window's events too (``borrow_share``): its tracks live long enough for a slow
camera to build parallax, though two frames that share events make KLT find only part of the
motion, so denser streams do not (with an IMU, such frames are turned by the gyro to the
window's centre time: ``sparse_imu_frame_kind``). While the tracks die fast (one step from the
last window's frame keeps fewer than ``substep_below`` of them: a fast camera, whose flow and
change of scale KLT cannot take in one step), the tracker tries, beside the one step, up to
``substeps`` sub-frames stepping from the last window's centre to this one's, each of its own
share of the events, which :meth:`prepare` makes wherever the window holds at least
``substep_events`` per pixel for each (:meth:`GeometricSource._track`);
:meth:`GeometricSource.observe` tracks corners into it and runs the odometry. Between two
keyframes the source states a relative pose with its noise (:meth:`factor`), and for each
keyframe the landmarks it saw (:meth:`landmarks`).
"""

from __future__ import annotations

import collections
import functools
from dataclasses import dataclass, field, replace

import numpy as np

from ..camera import Camera, GridFit
from ..eventframe import EventFrames
from ..events import Events
from ..imu import ImuCalibration, ImuSamples
from ..mapping.geometry import in_image
from ..mapping.inertial import Inertial, InertialConfig
from ..mapping.odometry import Odometry, OdometryConfig, OdometryResult
from ..mapping.places import Places, PlacesConfig
from ..mapping.sim3 import Sim3
from ..mapping.tracks import FeatureTracker, TrackerConfig, Tracks
from ..windowing import EventWindow

NAME = "geometric"


def _kept(before: np.ndarray, tracks: Tracks) -> float:
    """The share of the track ids ``before`` that ``tracks`` still hold (NaN without any before)."""
    return float(np.isin(before, tracks.ids).mean()) if len(before) else float("nan")


def _apart(before: np.ndarray, a: Tracks, b: Tracks) -> float:
    """The median distance (pixels) between where ``a`` and ``b`` put the track ids ``before``
    that both kept (0 when they share fewer than 10)."""
    common, ia, ib = np.intersect1d(a.ids, b.ids, return_indices=True)
    old = np.isin(common, before)
    if old.sum() < 10:
        return 0.0
    return float(np.median(np.linalg.norm(a.pts[ia[old]] - b.pts[ib[old]], axis=1)))


def _extent(uv: np.ndarray) -> np.ndarray:
    """The 10-90 % extent of pixels ``uv`` (N, 2), in u and in v."""
    return np.percentile(uv, 90, axis=0) - np.percentile(uv, 10, axis=0)


@dataclass(frozen=True)
class GeometricConfig:
    """``[frontend]`` settings of the geometric source (nested ``tracker`` / ``odometry`` tables)."""

    frame_kind: str = "count"
    imu_frame_kind: str = "count"  # with an IMU ("compensated": its gyro turns each window's events to the centre time)
    sparse_imu_frame_kind: str = "compensated"  # ... on a sparse stream, whose frames reach into the previous window
    events_per_pixel: float = 1.0  # the frame holds at most this many events per pixel (nearest the window's centre)
    borrow_below: float = 0.18  # a stream with fewer events per pixel per window (running mean) borrows the previous window's
    borrow_share: float = 0.5  # ... latest events, this share of them
    substeps: int = 4  # at most this many sub-frames a window when its tracks die fast (1: never)
    substep_below: float = 0.65  # ... when one step from the last window's frame keeps fewer of its tracks
    substep_events: float = 0.4  # ... each sub-frame holding at least this many events per pixel
    substep_disagree_px: float = 2.0  # ... whose tracks are kept where they keep more, or end this far from one step's (median)
    rot_sigma: float = 0.003  # stated noise of a keyframe-to-keyframe rotation (rad)
    trans_sigma: float = 0.02  # ... of its translation, relative to the baseline plus the scene depth / 100
    scale_sigma: float = 0.02  # ... of its log scale (monocular scale drift per keyframe)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    inertial: InertialConfig = field(default_factory=InertialConfig)
    relocalise: PlacesConfig = field(default_factory=PlacesConfig)


@dataclass(frozen=True)
class WindowFrames:
    """What the encoder thread makes of a window for the tracker: its frame and, where its events
    fill them, the sub-frames that step to it from the last window's (tried while the tracks die
    fast: :meth:`GeometricSource._track`)."""

    frame: np.ndarray  # (H, W) uint8
    steps: np.ndarray | None = None  # (n, H, W) uint8, the last at the window's centre


@dataclass
class Sparse:
    """Whether a stream is too sparse for frames of one window's events: the running mean of its
    windows' events per pixel below ``below``. The state changes only once the mean passes
    ``hysteresis`` times ``below`` on the way back, so the frames do not flip between borrowing
    and not (a frame that borrows after one that did not shares that frame's latest events
    while holding more of its own). Empty windows (a pause) leave the mean as it was."""

    below: float  # events per pixel per window
    pixels: int
    rate: float = 0.2  # weight of the newest window in the running mean
    hysteresis: float = 1.25
    mean: float | None = None
    sparse: bool = False

    def update(self, events: int) -> bool:
        """Take a window of ``events``; whether its frame should borrow the previous window's."""
        if events > 0:
            x = events / self.pixels
            self.mean = x if self.mean is None else (1 - self.rate) * self.mean + self.rate * x
            self.sparse = self.mean < self.below * (self.hysteresis if self.sparse else 1.0)
        return self.sparse


class GeometricSource:
    """Frames, tracker and odometry of one sensor (see the module docstring)."""

    name = NAME

    def __init__(self, camera: Camera, config: GeometricConfig = GeometricConfig(), rectify_map: np.ndarray | None = None,
                 imu: ImuCalibration | None = None):
        """``imu``: the calibration of the recording's IMU when it has one (and ``[frontend.inertial]``
        is enabled); its samples then come through :meth:`add_imu`."""
        self.config = config
        inertial = Inertial(imu, config.inertial) if imu is not None and config.inertial.enabled else None
        kind = config.frame_kind if inertial is None else config.imu_frame_kind
        self.frames = EventFrames(camera, kind=kind, rectify_map=rectify_map)
        self._sparse_frames = self.frames if inertial is None or config.sparse_imu_frame_kind == kind \
            else EventFrames(camera, kind=config.sparse_imu_frame_kind, rectify_map=rectify_map)
        self.K = self.frames.camera.K
        self.tracker = FeatureTracker(config.tracker)
        self.odometry = Odometry(self.K, config.odometry, inertial=inertial)
        self.places = Places(config.relocalise) if config.relocalise.enabled else None
        self._frames: collections.OrderedDict[float, np.ndarray] = collections.OrderedDict()  # recent, by t_s
        self._placed = -1  # the last keyframe whose place was looked at
        self._pixels = camera.width * camera.height
        self._max_events = int(config.events_per_pixel * self._pixels)
        self._sparse = Sparse(config.borrow_below, self._pixels)
        self._previous: Events | None = None  # the encoder thread's last window
        self._fast = False  # the tracks die fast: the next window's sub-frames are tried (observe)

    # --- per window -----------------------------------------------------------------------

    def prepare(self, window: EventWindow, imu: ImuSamples | None = None) -> WindowFrames:
        """The window's :meth:`frame` and, where the window holds the events, its sub-frames
        (:meth:`_subframes`), which :meth:`observe` tries while the tracks die fast. They are made
        whatever the tracks did: a choice made here, a window or two ahead of the tracker on
        another thread, would depend on the threads' timing."""
        prev = self._previous
        frame = self.frame(window, imu)
        n = min(self.config.substeps, int(len(window.events) / self._pixels / self.config.substep_events))
        if n < 2 or prev is None or self._sparse.sparse:
            return WindowFrames(frame)
        ev = Events.concatenate([prev, window.events]) if len(prev) else window.events
        return WindowFrames(frame, self._subframes(ev, window, n, self._angular_velocity(imu)))

    def frame(self, window: EventWindow, imu: ImuSamples | None = None) -> np.ndarray:
        """The window's event frame (uint8, sensor resolution, undistorted; on a sparse stream
        with the previous window's latest events too); with the window's IMU samples, compensated
        by the gyro's mean rate (less the odometry's bias estimate)."""
        ev, prev = window.events, self._previous
        self._previous = window.events
        sparse = self._sparse.update(len(ev))
        if sparse and prev is not None and len(prev):
            ev = Events.concatenate([prev[len(prev) - int(round(self.config.borrow_share * len(prev))):], ev])
        t0, dt = window.t0_us, window.dt_us
        ev = self._nearest(ev, window.t_ref_us)
        if len(ev):  # a span centred on the window's reference time, where a compensated frame is turned to
            half = max(window.t_ref_us - min(t0, int(ev.t[0])), max(window.t_end_us, int(ev.t[-1]) + 1) - window.t_ref_us)
            t0, dt = window.t_ref_us - half, 2 * half
        return (self._sparse_frames if sparse else self.frames)(ev, t0, dt, self._angular_velocity(imu))

    def _subframes(self, ev: Events, window: EventWindow, n: int, omega: np.ndarray | None) -> np.ndarray:
        """``n`` frames centred on the ``n`` times that step from the last window's centre to this
        one's (the last at this one's), each of the events ``ev`` of its own ``dt / n`` span
        (at most ``events_per_pixel`` per pixel, nearest its centre)."""
        step = window.dt_us / n
        out = []
        for j in range(n):
            c = window.t_ref_us - (n - 1 - j) * step
            a, b = np.searchsorted(ev.t, [c - step / 2, c + step / 2])
            out.append(self.frames(self._nearest(ev[int(a):int(b)], c), int(c - step / 2), int(step), omega))
        return np.stack(out)

    def _nearest(self, ev: Events, t_us: float) -> Events:
        """At most ``events_per_pixel`` per pixel of ``ev`` (time-ordered): those nearest ``t_us``."""
        if len(ev) <= self._max_events:
            return ev
        i = int(np.searchsorted(ev.t, t_us))
        a = min(max(0, i - self._max_events // 2), len(ev) - self._max_events)
        return ev[a:a + self._max_events]

    def _angular_velocity(self, imu: ImuSamples | None) -> np.ndarray | None:
        """The camera's mean angular velocity over the samples (None without samples or IMU)."""
        inertial = self.odometry.inertial
        if imu is None or not len(imu) or inertial is None:
            return None
        w = imu.gyro.mean(axis=0) - self.odometry.gyro_bias
        return inertial.calibration.T_cam_imu[:3, :3] @ w

    def observe(self, t_s: float, frame: np.ndarray | WindowFrames) -> OdometryResult:
        """Track the frame and run the odometry: the window's pose in the odometry's world.

        A blank frame (a pause: no events) is not tracked, so the tracks and the last frame survive
        it and tracking picks up against the same map when events come back. With sub-frames the
        tracks are followed through them (:meth:`_track`)."""
        frames = frame if isinstance(frame, WindowFrames) else WindowFrames(frame)
        frame = frames.frame
        if not frame.any():
            return self.odometry.step(t_s, np.zeros(0, np.int64), np.zeros((0, 2)))
        tracks, frame = self._track(frames)
        result = None
        if self.places is not None and self.odometry.relocalising:
            matches = self.places.match(frame, tracks.pts, self.odometry.has_landmark)
            result = self.odometry.relocalise(t_s, tracks.ids, tracks.pts, matches, self.config.relocalise)
        if result is None:
            result = self.odometry.step(t_s, tracks.ids, tracks.pts)
            if result.new_keyframe is not None and self.places is not None and self.odometry.merging:
                merged = self._merged(frame, result.new_keyframe)
                if merged is not None:
                    result = replace(merged, outliers=result.outliers)
        if result.renamed is not None:
            self.tracker.rename(*result.renamed)
        if len(result.outliers):
            self.tracker.drop(result.outliers)
        self._remember_places(t_s, frame)
        return result

    def _track(self, frames: WindowFrames) -> tuple[Tracks, np.ndarray]:
        """The tracks into the window and the frame they end on. While the tracks die fast (one
        step keeps fewer than ``substep_below`` of them), the window is tracked two ways from the
        same state: one step into its frame, and through its sub-frames one after the other. KLT
        takes a large motion better in small steps, and a step too large for it can still pass
        the forward-backward check on the wrong texture: the sub-frames' tracks are kept where
        they keep more of the tracks, or where the two ways put the tracks they share more than
        ``substep_disagree_px`` apart (median); else the one step's (noisy sub-frames lose more
        tracks than one step on the denser frame). The next window is tried again while either
        the one step loses tracks fast or the sub-frames were kept."""
        tracker, before = self.tracker, self.tracker.tracks().ids
        steps = frames.steps if self._fast else None
        start = tracker.snapshot() if steps is not None else None
        one = tracker.track(frames.frame)  # the one step, as without sub-frames
        self._fast = not _kept(before, one) >= self.config.substep_below  # (nothing to judge by: tried)
        if steps is None:
            return one, frames.frame
        one_state = tracker.snapshot()
        tracker.restore(start)
        for sub in steps[:-1]:
            if sub.any():
                tracker.follow(sub)
        tracks = tracker.track(steps[-1])
        if _apart(before, one, tracks) > self.config.substep_disagree_px or _kept(before, tracks) > _kept(before, one):
            self._fast = True
            tracker.stats["stepped"] += 1
            return tracks, steps[-1]
        tracker.restore(one_state)
        return one, frames.frame

    def _merged(self, frame: np.ndarray, n: int) -> OdometryResult | None:
        """The young map moved into an earlier one where its new keyframe ``n`` is recognised there."""
        odo = self.odometry
        matches = self.places.match(frame, odo.keyframes[n].uv, functools.partial(odo.has_landmark, earlier_maps=True),
                                    before=odo.map_start)
        return odo.merge(n, matches, self.config.relocalise) if matches else None

    def _remember_places(self, t_s: float, frame: np.ndarray) -> None:
        """The new keyframes' places, from their frames (a map's first keyframe is an earlier window)."""
        if self.places is None:
            return
        self._frames[t_s] = frame
        while len(self._frames) > 16:
            self._frames.popitem(last=False)
        for k in range(self._placed + 1, max(self.odometry.keyframes, default=-1) + 1):
            kf = self.odometry.keyframes[k]
            if kf.t_s in self._frames:
                self.places.add(k, self._frames[kf.t_s], kf.ids, kf.uv)
            self._placed = k

    def seen_before(self, k: int, share: float, spread: float = 0.7) -> list[int]:
        """The older keyframes (not among the odometry's window before ``k``) whose places show
        keyframe ``k``'s whole view, most matches first: at least ``share`` of ``k``'s described
        tracks matched to theirs, spread over the image (their 10-90 % extent, in each direction,
        at least ``spread`` of all the described tracks': a view that overlaps half of an old one
        is not seen before). Appearance alone, where the poses cannot tell: a relocalisation that
        put the camera a little off, or a map that started after a loss and was never merged,
        sees an old view from a pose of its own."""
        if self.places is None or share <= 0:
            return []
        ids = self.places.described(k)  # none without a place (a blank frame, or every track at the border)
        matches = self.places.match_place(k, before=k - self.config.odometry.window)
        kf = self.odometry.keyframes[k]
        row = {int(j): i for i, j in enumerate(kf.ids)}
        uv = kf.uv[[row[int(j)] for j in ids]]
        return [m.keyframe for m in sorted(matches, key=lambda m: -len(m.rows))
                if len(m.rows) >= max(share * len(ids), 2) and np.all(_extent(uv[m.rows]) >= spread * _extent(uv))]

    def cull(self, keyframes: list[int]) -> None:
        """Forget ``keyframes`` (each ``odometry.cullable``) and their places."""
        self.odometry.cull(keyframes)
        if self.places is not None:
            for k in keyframes:
                self.places.remove(k)

    def add_imu(self, samples: ImuSamples) -> None:
        """IMU samples up to the end of the next window to observe (ignored without an IMU)."""
        self.odometry.add_imu(samples)

    # --- measurements ---------------------------------------------------------------------

    def factor(self, a: int, b: int) -> tuple[Sim3, np.ndarray]:
        """``S_ab`` between odometry keyframes (each in the unit it was made in: the same unless the
        world was made metric between them) and its stated sigmas (gtsam order: rotation,
        translation, log scale)."""
        S = self.odometry.relative_sim(a, b)
        c = self.config
        depth = self.median_depth(a)
        sig_t = c.trans_sigma * (float(np.linalg.norm(S.t)) + 0.01 * (depth if np.isfinite(depth) else 1.0))
        return S, np.array([c.rot_sigma] * 3 + [max(sig_t, 1e-4)] * 3 + [c.scale_sigma])

    def landmarks(self, k: int, grid: GridFit, near: int = 0
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Keyframe ``k``'s landmarks on a depth grid: pixels ``(N, 2)`` (grid coordinates), depth,
        the parallax (rad) their depth was measured from and how many keyframes near ``k`` saw
        each (:meth:`Odometry.parallax`); with
        ``near``, also those of the keyframes within ``near`` of it that it sees and did not track
        (:meth:`Odometry.keyframe_landmarks`)."""
        ids, uv, X = self.odometry.keyframe_landmarks(k, near)
        inside = in_image(uv, self.frames.camera.width, self.frames.camera.height)
        ids, uv, X = ids[inside], uv[inside], X[inside]
        if not len(uv):
            return np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0, np.int64)
        gu, gv = grid.apply(uv[:, 0], uv[:, 1])
        return np.stack([gu, gv], axis=1), X[:, 2], *self.odometry.parallax(k, ids)

    def median_depth(self, k: int) -> float:
        """Median landmark depth of keyframe ``k`` (NaN without landmarks)."""
        _, _, X = self.odometry.keyframe_landmarks(k)
        return float(np.median(X[:, 2])) if len(X) else float("nan")
