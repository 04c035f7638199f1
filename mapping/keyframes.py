"""Keyframe policy and covisibility: when a window becomes a keyframe, which keyframes it links to.

A window is measured against the current keyframe (``geometry.relative_sim3`` and
``geometry.overlap_fraction``); it becomes a new keyframe when the overlap falls below a third
(as MASt3R-SLAM), when the pair's confident share or quality is too low, or when the camera moved
far enough (translation relative to the scene depth, or rotation). Each new keyframe is linked by
between-factors to the last ``window`` keyframes (covisibility edges); loop closures add more.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import RelativePose
from .sim3 import so3_log


@dataclass(frozen=True)
class KeyframePolicy:
    """Thresholds of the keyframe decision."""

    min_overlap: float = 1 / 3  # share of the window's pixels seen confidently in the keyframe
    min_valid: float = 0.3  # share of confident pixels in the pair
    min_quality: float = 0.2  # RelativePose.quality
    # ... and under this share of the keyframe's first measured quality: when the windows next to
    # a keyframe already measure poorly, the model (not the baseline) limits the quality and a
    # successor would measure no better (a new keyframe every window: unbounded memory)
    quality_drop: float = 0.5
    max_translation: float = 0.25  # camera motion relative to the keyframe's median depth
    max_rotation: float = np.radians(20.0)

    def decide(self, rel: RelativePose, overlap: float, reference: float | None = None) -> tuple[bool, str]:
        """``(new_keyframe, reason)`` for a window measured against the current keyframe.

        ``rel.S`` is ``S_kw`` (the window in the keyframe's frame), ``overlap`` from
        ``geometry.overlap_fraction`` of the window's points in the keyframe's image,
        ``reference`` the quality of the keyframe's first measurement (None: the quality test is
        absolute).
        """
        depth_k = rel.S.s * rel.depth_b  # the scene depth in the keyframe's units
        moved = float(np.linalg.norm(rel.S.t)) / max(depth_k, 1e-12)
        turned = float(np.linalg.norm(so3_log(rel.S.R)))
        if overlap < self.min_overlap:
            return True, f"overlap {overlap:.2f} < {self.min_overlap:.2f}"
        if rel.valid_fraction < self.min_valid:
            return True, f"confident share {rel.valid_fraction:.2f} < {self.min_valid:.2f}"
        if rel.quality < self.min_quality and (reference is None or rel.quality < self.quality_drop * reference):
            return True, f"quality {rel.quality:.2f} < {self.min_quality:.2f}"
        if moved > self.max_translation:
            return True, f"moved {moved:.2f} x depth > {self.max_translation:.2f}"
        if turned > self.max_rotation:
            return True, f"turned {np.degrees(turned):.1f} deg > {np.degrees(self.max_rotation):.1f}"
        return False, "tracking"


class Covisibility:
    """Keyframes in insertion order and the edges between them (sequential and loop)."""

    def __init__(self, window: int = 3) -> None:
        if window < 1:
            raise ValueError(f"covisibility window must be >= 1, got {window}")
        self.window = window
        self._order: list[int] = []
        self._edges: dict[int, set[int]] = {}

    def __len__(self) -> int:
        return len(self._order)

    def add(self, kf: int) -> list[int]:
        """Register a new keyframe; returns the keyframes to link it to (the last ``window``)."""
        if kf in self._edges:
            raise ValueError(f"keyframe {kf} is already registered")
        links = self._order[-self.window:][::-1]
        self._order.append(kf)
        self._edges[kf] = set()
        for other in links:
            self.link(kf, other)
        return links

    def link(self, a: int, b: int) -> None:
        """An edge between two registered keyframes (e.g. a loop closure)."""
        for kf in (a, b):
            if kf not in self._edges:
                raise ValueError(f"keyframe {kf} is not registered")
        self._edges[a].add(b)
        self._edges[b].add(a)

    def neighbors(self, kf: int) -> set[int]:
        return set(self._edges[kf])

    def recent(self, n: int) -> list[int]:
        """The last ``n`` keyframes, newest first."""
        return self._order[-n:][::-1] if n > 0 else []

    @property
    def keyframes(self) -> list[int]:
        return list(self._order)
