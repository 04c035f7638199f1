"""Loop closure and relocalization by global-descriptor retrieval and pairwise verification.

The caller hands in one global descriptor per keyframe (a vector, e.g. pooled encoder features).
Candidates are the stored keyframes most similar by cosine similarity, excluding the most recent
ones (they are already linked by covisibility). Each candidate is verified by a callback that runs
the pair model and returns the relative pose (``geometry.keyframe_relative``) or ``None``; a
candidate is accepted when that measurement's quality is high enough. Accepted closures go into the
pose graph as robust factors (``PoseGraph.add_loop``), which can still reject them later.
Relocalization is the same search over all keyframes for a frame with no keyframe.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from .geometry import RelativePose

Verify = Callable[[int], RelativePose | None]


@dataclass(frozen=True)
class LoopConfig:
    """Retrieval and verification thresholds."""

    min_similarity: float = 0.8  # cosine similarity of descriptors
    top_k: int = 3  # candidates verified per query (MASt3R-SLAM retrieves 3)
    exclude_recent: int = 10  # the newest keyframes are not loop candidates
    min_quality: float = 0.3  # RelativePose.quality to accept


@dataclass(frozen=True)
class LoopClosure:
    """A verified closure: ``relative.S`` maps keyframe ``match`` into keyframe ``query``."""

    query: int
    match: int
    similarity: float
    relative: RelativePose


class LoopDetector:
    """A descriptor database over keyframes with retrieval and verified closures."""

    def __init__(self, config: LoopConfig = LoopConfig()) -> None:
        self.config = config
        self._ids: list[int] = []
        self._row: dict[int, int] = {}  # keyframe -> its row of _desc
        self._desc = np.zeros((0, 0), dtype=np.float32)

    def __len__(self) -> int:
        return len(self._ids)

    def add(self, kf: int, descriptor: np.ndarray) -> None:
        """Store a keyframe's descriptor (L2-normalized here)."""
        d = self._normalized(descriptor)
        if kf in self._ids:
            raise ValueError(f"keyframe {kf} already has a descriptor")
        if len(self._ids) == 0:
            self._desc = np.zeros((16, d.size), dtype=np.float32)
        elif d.size != self._desc.shape[1]:
            raise ValueError(f"descriptor of keyframe {kf} has {d.size} values, the others {self._desc.shape[1]}")
        if len(self._ids) == len(self._desc):
            self._desc = np.concatenate([self._desc, np.zeros_like(self._desc)])
        self._desc[len(self._ids)] = d
        self._row[kf] = len(self._ids)
        self._ids.append(kf)

    def remove(self, kf: int) -> None:
        """Forget keyframe ``kf``'s descriptor (a keyframe culled from the map); the others keep
        their order, and the storage shrinks once it is mostly empty."""
        row = self._row.pop(kf, None)
        if row is None:
            raise KeyError(f"keyframe {kf} has no descriptor")
        n = len(self._ids)
        self._desc[row:n - 1] = self._desc[row + 1:n]
        del self._ids[row]
        for later in self._ids[row:]:
            self._row[later] -= 1
        if len(self._desc) > 16 and 4 * len(self._ids) < len(self._desc):
            self._desc = self._desc[: len(self._desc) // 2].copy()

    def descriptor(self, kf: int) -> np.ndarray:
        """The stored (L2-normalized) descriptor of keyframe ``kf``."""
        return self._desc[self._row[kf]]

    @staticmethod
    def _normalized(descriptor: np.ndarray) -> np.ndarray:
        d = np.asarray(descriptor, dtype=np.float32).reshape(-1)
        n = float(np.linalg.norm(d))
        if not np.isfinite(n) or n == 0:
            raise ValueError("a descriptor must be a finite, non-zero vector")
        return d / n

    def similarities(self, descriptor: np.ndarray) -> dict[int, float]:
        """Cosine similarity of ``descriptor`` to every stored keyframe."""
        if not self._ids:
            return {}
        sims = self._desc[: len(self._ids)] @ self._normalized(descriptor)
        return dict(zip(self._ids, sims.astype(float).tolist()))

    def candidates(self, descriptor: np.ndarray, exclude_recent: int | None = None) -> list[tuple[int, float]]:
        """``(keyframe, similarity)`` above the threshold, best first, at most ``top_k``."""
        n_recent = self.config.exclude_recent if exclude_recent is None else exclude_recent
        eligible = self._ids[: max(len(self._ids) - n_recent, 0)]
        sims = self.similarities(descriptor)
        ranked = sorted(((kf, sims[kf]) for kf in eligible if sims[kf] >= self.config.min_similarity),
                        key=lambda c: -c[1])
        return ranked[: self.config.top_k]

    def _verified(self, query: int, cands: list[tuple[int, float]], verify: Verify) -> list[LoopClosure]:
        out = []
        for kf, sim in cands:
            rel = verify(kf)
            if rel is not None and rel.quality >= self.config.min_quality:
                out.append(LoopClosure(query, kf, sim, rel))
        return out

    def detect(self, kf: int, descriptor: np.ndarray, verify: Verify) -> list[LoopClosure]:
        """Loop closures of a new keyframe; then its descriptor is stored.

        ``verify(candidate)`` runs the pair (kf, candidate) and returns ``S_{kf,candidate}`` as a
        ``RelativePose`` (or ``None`` when it cannot).
        """
        closures = self._verified(kf, self.candidates(descriptor), verify)
        self.add(kf, descriptor)
        return closures

    def relocalize(self, descriptor: np.ndarray, verify: Verify, query: int = -1) -> LoopClosure | None:
        """The best verified keyframe for a lost frame (all keyframes are eligible), or ``None``."""
        closures = self._verified(query, self.candidates(descriptor, exclude_recent=0), verify)
        return max(closures, key=lambda c: c.relative.quality) if closures else None
