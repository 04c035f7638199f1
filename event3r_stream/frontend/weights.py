"""How much each source of measurements counts: noise scales learned from residuals.

After each optimisation, the squared Mahalanobis error of a source's recent factors, computed
with the sigmas the source stated (before any scaling), tells how far off those sigmas are: for
a source whose sigmas are right, its median is the median of a chi-square with the factor's
degrees of freedom. The scale is the square root of the ratio (variance component estimation
in its simplest, robust form), bounded, and multiplies the sigmas of the source's next factors.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2


@dataclass(frozen=True)
class WeightsConfig:
    """Settings of :class:`SourceWeights`."""

    recent: int = 20  # factors per source whose residuals set its scale
    min_factors: int = 3  # below this many, the source keeps its prior scale
    bounds: tuple[float, float] = (0.3, 100.0)
    dof: int = 7  # Sim(3) factors


class SourceWeights:
    """Per-source noise scale (1: the source's own sigmas are right; 10: ten times too small)."""

    def __init__(self, config: WeightsConfig = WeightsConfig(), prior: dict[str, float] | None = None):
        self.config = config
        self._prior = dict(prior or {})
        self._chi2: dict[str, collections.deque] = {}
        self._scale: dict[str, float] = dict(self._prior)
        self._median = float(chi2.median(config.dof))

    def scale(self, source: str) -> float:
        """The current noise scale of ``source``."""
        return self._scale.get(source, 1.0)

    def observe(self, source: str, chi2_stated: list[float]) -> float:
        """Replace the source's recent residuals (``chi2`` with its stated sigmas) and return its
        new scale."""
        d = self._chi2.setdefault(source, collections.deque(maxlen=self.config.recent))
        d.clear()
        d.extend(float(c) for c in chi2_stated[-self.config.recent:] if np.isfinite(c))
        if len(d) >= self.config.min_factors:
            lo, hi = self.config.bounds
            self._scale[source] = float(np.clip(np.sqrt(np.median(d) / self._median), lo, hi))
        return self.scale(source)

    def summary(self) -> dict[str, float]:
        """Every source's scale (what ``summary.json`` reports)."""
        return {k: round(v, 4) for k, v in sorted(self._scale.items())}
