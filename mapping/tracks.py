"""Feature tracks across windows: corners, pyramidal KLT, a forward-backward check, bucketing.

The geometric front end's tracker, on 8-bit event frames (``event3r_stream.eventframe``). Each
feature keeps the id it was detected with for as long as it is tracked, so that downstream
(``mapping.odometry``) a track is one landmark's observations across many windows:

* **KLT** (OpenCV's pyramidal Lucas-Kanade) from the previous frame into the new one, then back
  again from where it found the features inside the image; a feature whose round trip misses its
  start by more than ``fb_threshold`` pixels, or that leaves the image, is lost.
* **Bucketing**: the image is cut into ``bucket_px`` cells holding at most ``per_bucket``
  features each, so that tracks cover the view rather than pile up on one textured object.
* **Re-detection** (Shi-Tomasi corners) when the live tracks fall under ``redetect_fraction``
  of ``max_features``, only in cells with room and away from live features.
* ``drop(ids)`` removes tracks found wrong by the geometry (RANSAC outliers).
* **Sub-frames**: ``follow(frame)`` carries the tracks through an intermediate frame (no
  re-detection), so that a fast motion is followed in steps KLT can take; ``snapshot()`` /
  ``restore()`` let a window be tracked two ways and the better kept.

No frame is kept beyond the last one: the tracker's memory does not grow with the run.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class TrackerConfig:
    """Settings of :class:`FeatureTracker` (``[frontend]`` of the pipeline config)."""

    max_features: int = 300
    bucket_px: int = 24  # bucketing cell edge (pixels)
    per_bucket: int = 3  # features at most per cell
    quality: float = 0.01  # Shi-Tomasi quality, relative to the frame's strongest corner
    min_distance: int = 6  # pixels between features
    window: int = 21  # KLT patch edge (pixels)
    levels: int = 3  # KLT pyramid levels above the frame
    fb_threshold: float = 1.0  # forward-backward round trip (pixels)
    redetect_fraction: float = 0.8  # re-detect when fewer live tracks than this share of max_features
    border: int = 3  # pixels at the image edge where no feature is kept


@dataclass(frozen=True)
class Tracks:
    """The live tracks after a frame: ids and positions (pixels, ``(N, 2)`` float32 ``(u, v)``)."""

    ids: np.ndarray
    pts: np.ndarray
    new: np.ndarray  # (N,) bool: detected on this frame

    def __len__(self) -> int:
        return int(self.ids.shape[0])


class FeatureTracker:
    """Tracks corners from frame to frame (see the module docstring)."""

    def __init__(self, config: TrackerConfig = TrackerConfig()):
        self.config = config
        c = config
        self._lk = dict(winSize=(c.window, c.window), maxLevel=c.levels,
                        criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
        self._prev: np.ndarray | None = None
        self._ids = np.zeros(0, np.int64)
        self._pts = np.zeros((0, 2), np.float32)
        self._next_id = 0
        self.stats = {"frames": 0, "followed": 0, "stepped": 0, "detected": 0, "lost_klt": 0, "lost_fb": 0,
                      "dropped": 0}  # frames: track() calls (a window tracked two ways counts twice);
        # followed: intermediate frames; stepped: windows whose sub-frames were kept

    def reset(self) -> None:
        """Forget every track (the next frame starts afresh)."""
        self._prev = None
        self._ids = np.zeros(0, np.int64)
        self._pts = np.zeros((0, 2), np.float32)

    def tracks(self) -> Tracks:
        """The live tracks as of the last frame."""
        return Tracks(self._ids.copy(), self._pts.copy(), np.zeros(len(self._ids), bool))

    def track(self, frame: np.ndarray) -> Tracks:
        """Follow the live tracks into ``frame`` (``(H, W)`` uint8), re-detect when they thin out."""
        frame = np.ascontiguousarray(frame, dtype=np.uint8)
        self.stats["frames"] += 1
        if self._prev is not None and len(self._ids):
            self._follow(frame)
        new = np.zeros(len(self._ids), bool)
        if len(self._ids) < self.config.redetect_fraction * self.config.max_features:
            n_before = len(self._ids)
            self._detect(frame)
            new = np.arange(len(self._ids)) >= n_before
        self._prev = frame
        return Tracks(self._ids.copy(), self._pts.copy(), new)

    def follow(self, frame: np.ndarray) -> None:
        """Follow the live tracks into an intermediate ``frame`` (uint8), without re-detecting."""
        frame = np.ascontiguousarray(frame, dtype=np.uint8)
        if self._prev is not None and len(self._ids):
            self._follow(frame)
        self._prev = frame
        self.stats["followed"] += 1

    def snapshot(self) -> tuple:
        """The tracker's state (tracks, last frame, next id), for :meth:`restore`."""
        return self._ids.copy(), self._pts.copy(), self._prev, self._next_id

    def restore(self, state: tuple) -> None:
        """Back to a :meth:`snapshot` (to track a frame two ways and keep the better)."""
        self._ids, self._pts, self._prev, self._next_id = state

    def drop(self, ids: np.ndarray) -> None:
        """Remove the tracks ``ids`` (e.g. RANSAC outliers); unknown ids are ignored."""
        keep = ~np.isin(self._ids, np.asarray(ids, dtype=np.int64))
        self.stats["dropped"] += int((~keep).sum())
        self._ids, self._pts = self._ids[keep], self._pts[keep]

    def rename(self, ids: np.ndarray, new_ids: np.ndarray) -> None:
        """Live tracks ``ids`` carry ``new_ids`` from now on (a relocalised track is an old landmark)."""
        to = dict(zip(np.asarray(ids, dtype=np.int64).tolist(), np.asarray(new_ids, dtype=np.int64).tolist()))
        self._ids = np.array([to.get(j, j) for j in self._ids.tolist()], np.int64)

    # --- steps ----------------------------------------------------------------------------

    def _follow(self, frame: np.ndarray) -> None:
        p0 = self._pts.reshape(-1, 1, 2)
        p1, ok1, _ = cv2.calcOpticalFlowPyrLK(self._prev, frame, p0, None, **self._lk)
        p1 = p1.reshape(-1, 2)
        inside = self._inside(p1, frame.shape)
        ok_klt = (ok1.reshape(-1) == 1) & inside
        # back again only where the step found the point inside (KLT tracks each point on its own)
        ahead = np.flatnonzero(ok_klt)
        fb = np.full(len(p1), np.inf)
        if len(ahead):
            p0b, ok2, _ = cv2.calcOpticalFlowPyrLK(frame, self._prev, p1[ahead].reshape(-1, 1, 2), None, **self._lk)
            ok_klt[ahead] = ok2.reshape(-1) == 1
            fb[ahead] = np.linalg.norm(p0b.reshape(-1, 2) - self._pts[ahead], axis=1)
        good = ok_klt & (fb <= self.config.fb_threshold)
        self.stats["lost_klt"] += int((~ok_klt).sum())
        self.stats["lost_fb"] += int((ok_klt & ~good).sum())
        self._ids, self._pts = self._ids[good], p1[good].astype(np.float32)

    def _inside(self, pts: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
        b = self.config.border
        h, w = shape[:2]
        return (pts[:, 0] >= b) & (pts[:, 0] < w - b) & (pts[:, 1] >= b) & (pts[:, 1] < h - b)

    def _bucket(self, pts: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
        cell = self.config.bucket_px
        cols = -(-shape[1] // cell)
        return (pts[:, 1] // cell).astype(np.int64) * cols + (pts[:, 0] // cell).astype(np.int64)

    def _detect(self, frame: np.ndarray) -> None:
        c = self.config
        room = c.max_features - len(self._ids)
        if room <= 0 or not frame.any():
            return
        mask = np.full(frame.shape, 255, np.uint8)
        for u, v in self._pts:
            cv2.circle(mask, (int(round(u)), int(round(v))), c.min_distance, 0, -1)
        corners = cv2.goodFeaturesToTrack(frame, maxCorners=2 * c.max_features, qualityLevel=c.quality,
                                          minDistance=c.min_distance, mask=mask, blockSize=5)
        if corners is None:
            return
        cand = corners.reshape(-1, 2).astype(np.float32)
        cand = cand[self._inside(cand, frame.shape)]
        # bucketing: cells keep at most per_bucket features (live ones first, then the strongest corners)
        n_cells = (-(-frame.shape[0] // c.bucket_px)) * (-(-frame.shape[1] // c.bucket_px))
        used = np.bincount(self._bucket(self._pts, frame.shape), minlength=n_cells) if len(self._pts) \
            else np.zeros(n_cells, np.int64)
        chosen = []
        for i, b in enumerate(self._bucket(cand, frame.shape)):
            if used[b] < c.per_bucket:
                used[b] += 1
                chosen.append(i)
                if len(chosen) >= room:
                    break
        if not chosen:
            return
        new_pts = cand[chosen]
        new_ids = np.arange(self._next_id, self._next_id + len(new_pts), dtype=np.int64)
        self._next_id += len(new_pts)
        self.stats["detected"] += len(new_pts)
        self._ids = np.concatenate([self._ids, new_ids])
        self._pts = np.concatenate([self._pts, new_pts]).astype(np.float32)
