"""Sources of measurements for the reconstruction loop, each behind one small interface.

A source takes a window in and gives measurements with their noise out; the loop
(:class:`event3r_stream.fused.FusedReconstruction`) puts them in one pose graph:

* :mod:`.geometric`: event frames -> feature tracks -> monocular odometry over keyframes (no
  trained weights): each window's pose, the keyframes, the landmarks, and a relative-pose
  factor between consecutive keyframes;
* :mod:`.network`: Event3R on pairs of keyframes: relative Sim(3) factors and a dense pointmap
  per keyframe.

Each source's factors carry the noise the source states for them, times a scale that
:class:`.weights.SourceWeights` learns from the source's residuals against the optimised graph:
a weak network's factors then count for little, a strong one's for much.
"""

from .weights import SourceWeights

__all__ = ["SourceWeights"]
