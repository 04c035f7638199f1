"""Keyframe policy on synthetic pairs, covisibility edges."""

import numpy as np
import pytest

from event3r_stream.mapping import geometry as geo
from event3r_stream.mapping import synthetic as syn
from event3r_stream.mapping.keyframes import Covisibility, KeyframePolicy
from event3r_stream.mapping.sim3 import Sim3, so3_exp

W, H, F = 64, 48, 52.0
K = syn.pinhole(W, H, F)


def measure(T_wk: np.ndarray, T_wf: np.ndarray, rng: np.random.Generator) -> tuple[geo.RelativePose, float]:
    kf, fk = syn.pair_outputs(T_wk, T_wf, K, W, H, rng)
    return geo.relative_sim3(kf, fk), geo.overlap_fraction(kf.pts2, kf.conf2, K, (W, H))


def test_keyframes_follow_overlap_along_a_trajectory() -> None:
    rng = np.random.default_rng(0)
    T = syn.loop_trajectory(120)[:50]
    policy = KeyframePolicy()
    current, keyframes, reasons = 0, [0], []
    for f in range(1, len(T)):
        rel, overlap = measure(T[current], T[f], rng)
        new, reason = policy.decide(rel, overlap)
        if new:
            current = f
            keyframes.append(f)
            reasons.append(reason)
    gaps = np.diff(keyframes)
    assert 4 <= len(keyframes) <= 25
    assert gaps.min() >= 2  # not every frame
    assert all(r != "tracking" for r in reasons)


def test_each_reason_triggers_a_keyframe() -> None:
    rng = np.random.default_rng(1)
    T = syn.loop_trajectory(120)
    rel, overlap = measure(T[0], T[1], rng)
    policy = KeyframePolicy()
    assert policy.decide(rel, overlap) == (False, "tracking")
    assert policy.decide(rel, 0.2)[1].startswith("overlap")
    weak = geo.RelativePose(rel.S, rel.sigmas, 0, 0, 0, 0.1, 0, rel.quality, rel.depth_b)
    assert policy.decide(weak, overlap)[1].startswith("confident")
    poor = geo.RelativePose(rel.S, rel.sigmas, 0, 0, 0, rel.valid_fraction, 0, 0.05, rel.depth_b)
    assert policy.decide(poor, overlap)[1].startswith("quality")
    assert policy.decide(poor, overlap, reference=0.4)[1].startswith("quality")  # fell from 0.4
    assert policy.decide(poor, overlap, reference=0.08) == (False, "tracking")  # as poor as ever
    far = geo.RelativePose(Sim3(np.eye(3), [0, 0, 0.5 * rel.depth_b], 1.0), rel.sigmas, 0, 0, 0,
                           rel.valid_fraction, 0, rel.quality, rel.depth_b)
    assert policy.decide(far, overlap)[1].startswith("moved")
    turned = geo.RelativePose(Sim3(so3_exp([0, 0.5, 0]), np.zeros(3), 1.0), rel.sigmas, 0, 0, 0,
                              rel.valid_fraction, 0, rel.quality, rel.depth_b)
    assert policy.decide(turned, overlap)[1].startswith("turned")


def test_covisibility_links_to_the_last_keyframes() -> None:
    cov = Covisibility(window=3)
    assert cov.add(10) == []
    assert cov.add(11) == [10]
    cov.add(12)
    assert cov.add(13) == [12, 11, 10]
    assert cov.add(14) == [13, 12, 11]
    assert cov.neighbors(10) == {11, 12, 13}
    cov.link(14, 10)
    assert 14 in cov.neighbors(10)
    assert cov.recent(2) == [14, 13]
    with pytest.raises(ValueError, match="already"):
        cov.add(12)
    with pytest.raises(ValueError, match="not registered"):
        cov.link(10, 99)
