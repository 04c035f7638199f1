"""Loop closure: retrieval by descriptor, verification by a pair prediction, relocalization."""

import numpy as np
import pytest

from event3r_stream.mapping import geometry as geo
from event3r_stream.mapping import synthetic as syn
from event3r_stream.mapping.loop_closure import LoopConfig, LoopDetector
from event3r_stream.mapping.sim3 import Sim3, so3_exp

W, H, F = 48, 36, 40.0
K = syn.pinhole(W, H, F)
N = 40
T = syn.loop_trajectory(N)
ANGLES = 2 * np.pi * np.arange(N) / N


def descriptor(angle: float, rng: np.random.Generator) -> np.ndarray:
    """A place descriptor: smooth in the viewing angle, with noise."""
    m = np.arange(1, 5)
    return np.concatenate([np.cos(m * angle), np.sin(m * angle)]) + rng.normal(size=8) * 0.05


def verifier(query: int, aliased: set[int], rng: np.random.Generator, calls: list[int]):
    """The pair model's answer for (query, candidate); aliased places get inconsistent orders."""

    def verify(kf: int) -> geo.RelativePose | None:
        calls.append(kf)
        ab, ba = syn.pair_outputs(T[query], T[kf], K, W, H, rng)
        if kf in aliased:  # the two orders do not agree on where the other view is
            ba = geo.PairOutput(ba.pts1, ba.conf1, ba.pts2 @ so3_exp([0.0, 0.4, 0.1]).T, ba.conf2)
        return geo.relative_sim3(ab, ba)

    return verify


def filled(rng: np.random.Generator, upto: int = N - 1) -> LoopDetector:
    det = LoopDetector(LoopConfig(min_similarity=0.8, exclude_recent=10, top_k=3))
    for k in range(upto):
        det.add(k, descriptor(ANGLES[k], rng))
    return det


def test_loop_closure_is_retrieved_and_verified() -> None:
    rng = np.random.default_rng(0)
    det = filled(rng)
    calls: list[int] = []
    closures = det.detect(N - 1, descriptor(ANGLES[N - 1], rng), verifier(N - 1, set(), rng, calls))
    assert calls and all(c < N - 1 - 10 for c in calls)  # recent keyframes are not candidates
    assert {c.match for c in closures} <= {0, 1, 2} and 0 in {c.match for c in closures}
    best = next(c for c in closures if c.match == 0)
    true = Sim3.from_pose(T[N - 1]).inverse() @ Sim3.from_pose(T[0])
    rot, trans, logs = true.distance(best.relative.S)
    assert rot < 0.01 and trans < 0.02 and logs < 0.01
    assert len(det) == N  # the query was stored


def test_aliased_candidate_fails_verification() -> None:
    rng = np.random.default_rng(1)
    det = filled(rng)
    det.add(N - 1, descriptor(ANGLES[N - 1], rng))
    calls: list[int] = []
    query = 24  # looks like keyframe 0 (aliasing) but 0 is far away
    far_away = {k for k in range(N) if abs(k - query) > 3}
    closures = det.detect(N, descriptor(ANGLES[0], rng), verifier(query, far_away, rng, calls))
    assert 0 in calls
    assert closures == []


def test_relocalization_searches_all_keyframes() -> None:
    rng = np.random.default_rng(2)
    det = filled(rng)
    calls: list[int] = []
    found = det.relocalize(descriptor(ANGLES[35], rng), verifier(35, set(), rng, calls))
    assert found is not None and found.match in {34, 35, 36}
    assert det.relocalize(descriptor(ANGLES[35], rng), lambda kf: None) is None


def test_descriptor_errors() -> None:
    det = LoopDetector()
    det.add(0, np.ones(4))
    with pytest.raises(ValueError, match="already"):
        det.add(0, np.ones(4))
    with pytest.raises(ValueError, match="has 3 values"):
        det.add(1, np.ones(3))
    with pytest.raises(ValueError, match="non-zero"):
        det.add(2, np.zeros(4))


def test_a_removed_keyframe_is_no_candidate_and_the_rest_keep_their_order() -> None:
    """A culled keyframe's descriptor is forgotten: retrieval never returns it, the others keep
    their descriptors and their order (the newest stay excluded)."""
    rng = np.random.default_rng(4)
    det = filled(rng)
    query = descriptor(ANGLES[3], rng)
    best = det.candidates(query)[0][0]
    kept = {k: det.descriptor(k).copy() for k in range(N - 1) if k != best}
    det.remove(best)
    assert best not in [k for k, _ in det.candidates(query)] and len(det) == N - 2
    for k, d in kept.items():
        np.testing.assert_array_equal(det.descriptor(k), d)
    recent = descriptor(ANGLES[N - 2], rng)
    assert all(k < N - 1 - 10 for k, _ in det.candidates(recent))
    for k in list(kept)[:-4]:
        det.remove(k)
    assert len(det) == 4
    np.testing.assert_array_equal(det.descriptor(list(kept)[-1]), kept[list(kept)[-1]])
    with pytest.raises(KeyError):
        det.remove(best)
