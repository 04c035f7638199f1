"""DUSt3R-style global alignment: spanning-tree init and joint optimisation recover poses and focal."""

import numpy as np
import pytest
import torch

from event3r_stream.mapping import alignment as al
from event3r_stream.mapping import geometry as geo
from event3r_stream.mapping import synthetic as syn
from event3r_stream.mapping.sim3 import Sim3, so3_log

W, H, F = 32, 24, 26.0
K = syn.pinhole(W, H, F)
T = syn.loop_trajectory(40)[[0, 1, 2, 3]]


def all_pairs(rng: np.random.Generator, rel_noise: float = 0.01) -> list[al.Edge]:
    edges = []
    for i in range(len(T)):
        for j in range(i + 1, len(T)):
            ab, ba = syn.pair_outputs(T[i], T[j], K, W, H, rng, rel_noise=rel_noise,
                                      scales=tuple(rng.uniform(0.5, 2.0, 2)))
            edges += [(i, j, ab), (j, i, ba)]
    return edges


def relative_errors(T_est: np.ndarray) -> tuple[float, float]:
    """Worst rotation (rad) and centre error (after Sim(3) alignment, relative to the extent)."""
    rot = max(float(np.linalg.norm(so3_log((T_est[0, :3, :3].T @ T_est[k, :3, :3]).T @ (T[0, :3, :3].T @ T[k, :3, :3]))))
              for k in range(len(T)))
    S = geo.umeyama(T_est[:, :3, 3], T[:, :3, 3])
    extent = np.linalg.norm(T[:, :3, 3] - T[:, :3, 3].mean(0), axis=1).max()
    return rot, float(np.linalg.norm(S.apply(T_est[:, :3, 3]) - T[:, :3, 3], axis=1).max() / extent)


def test_spanning_tree_reaches_every_view_by_the_best_edges() -> None:
    edges = all_pairs(np.random.default_rng(0))
    steps = al.spanning_tree(len(T), edges)
    assert len(steps) == len(T) - 1
    placed = {steps[0][1]}
    for e, u, v in steps:
        assert u in placed and v not in placed
        assert {edges[e][0], edges[e][1]} == {u, v}
        placed.add(v)
    assert placed == set(range(len(T)))
    with pytest.raises(ValueError, match="not connected"):
        al.spanning_tree(len(T) + 1, edges)


@pytest.fixture
def one_thread():
    """The problem is tiny: one thread avoids thread contention on a shared machine."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.mark.slow
def test_global_alignment_recovers_poses_and_focal(one_thread) -> None:
    edges = all_pairs(np.random.default_rng(1))
    res = al.global_alignment(len(T), edges, iterations=150)
    assert res.losses[-1] < res.losses[0]
    np.testing.assert_allclose(res.focals, F, rtol=0.02)
    rot, centre = relative_errors(res.T_wc)
    assert rot < np.radians(1.0) and centre < 0.03
    # the world points of each view agree with its pose: view k's points seen from camera k
    for k in range(len(T)):
        cam = Sim3.from_pose(res.T_wc[k]).inverse().apply(res.points[k])
        np.testing.assert_allclose(cam[..., 2], res.depths[k], rtol=1e-4, atol=1e-5)


def test_bad_edges_are_reported() -> None:
    edges = all_pairs(np.random.default_rng(2))
    with pytest.raises(ValueError, match="does not join"):
        al.global_alignment(len(T), [(0, 0, edges[0][2])], iterations=1)
    with pytest.raises(ValueError, match="no edges"):
        al.global_alignment(len(T), [], iterations=1)
