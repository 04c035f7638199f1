"""The network source: Event3R on pairs of keyframes, both inference orders.

A pair gives each keyframe's dense pointmap in its own frame and a relative Sim(3) with the
sigmas that ``mapping.geometry`` derives from confidence and the two orders' agreement; the
relative pose is re-expressed between the keyframes' stored pointmaps (whatever scale the loop
stored them in), so that it is a factor between graph nodes.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from ..mapping import geometry

NAME = "network"


class PairModel(Protocol):
    """What the source needs of a predictor (:class:`event3r_stream.model.predictor.Predictor`)."""

    def encode(self, vox: Any) -> Any: ...
    def predict_encoded(self, e1: Any, e2: Any) -> Any: ...
    def descriptor(self, enc: Any) -> Any: ...


class NetworkSource:
    """Pairs through the model and the relative poses between stored pointmaps."""

    name = NAME

    def __init__(self, model: PairModel, min_conf: float = 1.0, fit_stride: int = 2):
        self.model = model
        self.min_conf = min_conf
        self.fit_stride = fit_stride

    def encode(self, vox: np.ndarray) -> Any:
        """The window's encoding (reads no state: the runner's encoder thread calls it)."""
        return self.model.encode(vox)

    def pair(self, enc_a: Any, enc_b: Any) -> tuple[geometry.PairOutput, geometry.PairOutput]:
        """Both inference orders of (a, b): ``ab`` (a's frame) and ``ba`` (b's frame)."""
        p = self.model.predict_encoded(enc_a, enc_b).numpy()
        ab = geometry.PairOutput(p["pts1"][0], p["conf1"][0], p["pts2_in_1"][0], p["conf2_in_1"][0])
        ba = geometry.PairOutput(p["pts2"][0], p["conf2"][0], p["pts1_in_2"][0], p["conf1_in_2"][0])
        return ab, ba

    def relative(self, ab: geometry.PairOutput, ba: geometry.PairOutput, pts_a: np.ndarray,
                 pts_b: np.ndarray) -> geometry.RelativePose:
        """``S_ab`` between the stored pointmaps ``pts_a`` and ``pts_b`` (ValueError when too few
        pixels are confident)."""
        n = self.fit_stride
        return geometry.keyframe_relative(ab.subsampled(n), ba.subsampled(n), pts_a[::n, ::n], pts_b[::n, ::n],
                                          geometry.PairNoise(min_conf=self.min_conf))
