"""Places the geometric front end has seen: what a lost window is matched against to relocalise.

Each keyframe leaves a place: a thumbnail of its event frame (zero-mean, the global descriptor,
retrieved by cosine similarity with :class:`~.loop_closure.LoopDetector`) and a binary descriptor
(OpenCV's ORB, upright: no orientation, at a fixed size) at each of its tracks' pixels. A window's
tracks are described the same way and matched to a retrieved keyframe's: mutual nearest
neighbours in Hamming distance that pass Lowe's ratio test. The matches whose keyframe track has
a landmark are the 2D-3D correspondences that :meth:`~.odometry.Odometry.relocalise` verifies
with PnP-RANSAC, as ORB-SLAM relocalises (bag-of-words retrieval there, a thumbnail here: the
places of one session are few).
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

from .loop_closure import LoopConfig, LoopDetector


@dataclass(frozen=True)
class PlacesConfig:
    """``[frontend.relocalise]`` of the pipeline config."""

    enabled: bool = True  # false: a lost map is never matched to earlier keyframes (a new map starts)
    thumbnail: tuple[int, int] = (32, 24)  # the global descriptor's size (width, height)
    min_similarity: float = 0.3  # cosine similarity of the thumbnails to try a keyframe
    candidates: int = 3  # keyframes tried per window, most similar first
    patch_px: int = 31  # the binary descriptor's patch edge
    max_hamming: int = 80  # of 256 bits: matches further apart are dropped
    ratio: float = 0.85  # best / second-best Hamming distance below this
    min_inliers: int = 12  # PnP inliers to accept a relocalisation
    min_inlier_share: float = 0.5  # ... and their share of the matched landmarks
    pnp_px: float = 3.0  # PnP RANSAC threshold (pixels)
    merge_agreement: float = 0.1  # a young map is merged once two of its keyframes place it alike (share of depth,
    # log scale, radians); a window is relocalised once it and the one before are placed alike


@dataclass(frozen=True)
class PlaceMatch:
    """A retrieved keyframe and the window's tracks matched to its tracks."""

    keyframe: int
    similarity: float
    rows: np.ndarray  # rows of the window's tracks
    keyframe_ids: np.ndarray  # the keyframe's track ids they matched


class Places:
    """Keyframes' thumbnails and track descriptors (see the module docstring)."""

    def __init__(self, config: PlacesConfig = PlacesConfig()):
        self.config = config
        self._retrieval = LoopDetector(LoopConfig(min_similarity=config.min_similarity, top_k=config.candidates,
                                                  exclude_recent=0))
        self._orb = cv2.ORB_create(edgeThreshold=config.patch_px, patchSize=config.patch_px)
        self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
        self._tracks: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # keyframe -> (track ids, descriptors)
        self._order: list[int] = []  # the keyframes described, as added (ascending ids)

    def __len__(self) -> int:
        return len(self._tracks)

    def described(self, keyframe: int) -> np.ndarray:
        """The ids of ``keyframe``'s tracks that have a descriptor (none for a keyframe with no place)."""
        return self._tracks[keyframe][0] if keyframe in self._tracks else np.zeros(0, np.int64)

    def thumbnail(self, frame: np.ndarray) -> np.ndarray | None:
        """The frame's global descriptor (None for a blank frame)."""
        small = cv2.resize(frame, self.config.thumbnail, interpolation=cv2.INTER_AREA).astype(np.float32)
        small -= small.mean()
        return small.reshape(-1) if np.any(small) else None

    def describe(self, frame: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Binary descriptors at pixels ``uv``: ``(rows of uv described, (n, 32) uint8)``. Pixels
        too near the border for a patch are left out."""
        kps = [cv2.KeyPoint(float(u), float(v), float(self.config.patch_px), -1, 0, 0, i)
               for i, (u, v) in enumerate(np.asarray(uv, dtype=np.float64))]
        kps, desc = self._orb.compute(np.ascontiguousarray(frame, dtype=np.uint8), kps)
        if desc is None or not kps:
            return np.zeros(0, np.int64), np.zeros((0, 32), np.uint8)
        return np.array([k.class_id for k in kps], np.int64), desc

    def add(self, keyframe: int, frame: np.ndarray, ids: np.ndarray, uv: np.ndarray) -> None:
        """Remember keyframe ``keyframe``'s place: its frame and its tracks ``ids`` at ``uv``."""
        if keyframe in self._tracks:
            return
        thumb = self.thumbnail(frame)
        rows, desc = self.describe(frame, uv)
        if thumb is None or not len(rows):
            return
        self._retrieval.add(keyframe, thumb)
        self._order.append(keyframe)
        self._tracks[keyframe] = (np.asarray(ids, dtype=np.int64)[rows], desc)

    def remove(self, keyframe: int) -> None:
        """Forget ``keyframe``'s place (a keyframe culled from the map; none is fine)."""
        if self._tracks.pop(keyframe, None) is None:
            return
        self._retrieval.remove(keyframe)
        del self._order[bisect.bisect_left(self._order, keyframe)]

    def match(self, frame: np.ndarray, uv: np.ndarray, usable: Callable[[np.ndarray], np.ndarray] | None = None,
              before: int | None = None) -> list[PlaceMatch]:
        """The keyframes most like ``frame`` (those before keyframe ``before`` only, if given), each
        with the window's tracks (at ``uv``) matched to its tracks for which ``usable(track ids)``
        is true (those with a landmark, say: fewer distractors)."""
        thumb = self.thumbnail(frame)
        if thumb is None or not len(self._tracks):
            return []
        rows, desc = self.describe(frame, uv)
        return self._matches(thumb, rows, desc, usable, before)

    def match_place(self, keyframe: int, before: int) -> list[PlaceMatch]:
        """Keyframe ``keyframe``'s own place, as :meth:`add` described it, matched like a window
        to the keyframes before ``before``; the matches' ``rows`` index :meth:`described`."""
        if keyframe not in self._tracks:
            return []
        ids, desc = self._tracks[keyframe]
        return self._matches(self._retrieval.descriptor(keyframe), np.arange(len(ids)), desc, None, before)

    def _matches(self, thumb: np.ndarray, rows: np.ndarray, desc: np.ndarray,
                 usable: Callable[[np.ndarray], np.ndarray] | None, before: int | None) -> list[PlaceMatch]:
        """The retrieved keyframes' tracks matched to descriptors ``desc`` (of ``rows``)."""
        if len(rows) < 2:
            return []
        out = []
        recent = 0 if before is None else len(self._order) - bisect.bisect_left(self._order, before)
        for kf, sim in self._retrieval.candidates(thumb, exclude_recent=recent):
            kf_ids, kf_desc = self._tracks[kf]
            if usable is not None:
                keep = usable(kf_ids)
                kf_ids, kf_desc = kf_ids[keep], kf_desc[keep]
            if len(kf_desc) < 2:
                continue
            i, j = self._mutual(desc, kf_desc)
            if len(i):
                out.append(PlaceMatch(kf, sim, rows[i], kf_ids[j]))
        return out

    def _mutual(self, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rows of ``a`` and ``b`` that are each other's nearest neighbour, near enough and distinct
        enough (ratio test on ``a``'s side)."""
        back = {m.queryIdx: m.trainIdx for m in self._matcher.match(b, a)}
        rows, cols = [], []
        for pair in self._matcher.knnMatch(a, b, k=2):
            if len(pair) < 2:
                continue
            m, second = pair
            if (m.distance <= self.config.max_hamming and m.distance < self.config.ratio * max(second.distance, 1)
                    and back.get(m.trainIdx) == m.queryIdx):
                rows.append(m.queryIdx)
                cols.append(m.trainIdx)
        return np.array(rows, np.int64), np.array(cols, np.int64)
