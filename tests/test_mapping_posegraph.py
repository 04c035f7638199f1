"""Sim(3) pose graph: loop closure lowers ATE (evo), wrong loops are rejected, ISAM2 == batch LM."""

import numpy as np
import pytest
from evo.core import metrics
from evo.core.trajectory import PoseTrajectory3D

from event3r_stream.mapping import synthetic as syn
from event3r_stream.mapping.posegraph import PoseGraph
from event3r_stream.mapping.sim3 import Sim3, so3_exp, so3_log

N = 60
SIGMAS = np.full(7, 0.01)


def ate(graph: PoseGraph, T_wc: np.ndarray) -> float:
    """evo ATE (translation RMSE after Sim(3) alignment) of the graph's keyframes against T_wc."""
    stamps = np.arange(len(T_wc), dtype=float)
    ref = PoseTrajectory3D(poses_se3=list(T_wc), timestamps=stamps)
    est = PoseTrajectory3D(poses_se3=[graph.pose(k).T_wc for k in range(len(T_wc))], timestamps=stamps)
    est.align(ref, correct_scale=True)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    return float(ape.get_statistic(metrics.StatisticsType.rmse))


@pytest.fixture(scope="module")
def loop():
    T = syn.loop_trajectory(N)
    odo = syn.drifting_odometry(T, np.random.default_rng(1), scale_bias=0.003, rot_bias=0.003)
    return T, odo


def odometry_graph(T: np.ndarray, odo: list[Sim3]) -> PoseGraph:
    g = PoseGraph()
    for k, S in enumerate(syn.chain(Sim3.from_pose(T[0]), odo)):
        g.add_keyframe(k, S)
        if k > 0:
            g.add_between(k - 1, k, odo[k - 1], SIGMAS)
        g.update()
    return g


def true_relative(T: np.ndarray, a: int, b: int) -> Sim3:
    return Sim3.from_pose(T[a]).inverse() @ Sim3.from_pose(T[b])


def test_gauge_prior_pins_the_first_keyframe(loop) -> None:
    T, odo = loop
    g = odometry_graph(T, odo)
    g.add_loop(N - 1, 0, true_relative(T, N - 1, 0), SIGMAS)
    g.update()
    rot, trans, logs = g.pose(0).distance(Sim3.from_pose(T[0]))
    assert rot < 1e-3 and trans < 1e-3 and logs < 1e-3


def test_loop_closure_lowers_ate(loop) -> None:
    T, odo = loop
    g = odometry_graph(T, odo)
    before = ate(g, T)
    g.add_loop(N - 1, 0, true_relative(T, N - 1, 0), SIGMAS)
    g.update()
    after = ate(g, T)
    assert before > 0.05
    assert after < 0.3 * before
    assert g.reject_inconsistent_loops() == []


def test_wrong_loop_closure_is_rejected(loop) -> None:
    T, odo = loop
    g = odometry_graph(T, odo)
    good = g.add_loop(N - 1, 0, true_relative(T, N - 1, 0), SIGMAS)
    g.update()
    reference = ate(g, T)
    # keyframes 45 and 15 are on opposite sides of the loop; claim they coincide
    wrong = g.add_loop(45, 15, Sim3.identity(), SIGMAS)
    g.update()
    assert g.factor_chi2(wrong) > 100 * g.factor_chi2(good)
    assert g.reject_inconsistent_loops() == [wrong]
    assert g.factor_ids(loops_only=True) == [good]
    assert ate(g, T) == pytest.approx(reference, rel=0.05)


def test_robust_kernel_down_weights_a_wrong_loop(loop) -> None:
    T, odo = loop
    plain, robust = odometry_graph(T, odo), odometry_graph(T, odo)
    before = ate(plain, T)
    for g, is_loop in ((plain, False), (robust, True)):
        g.add_between(45, 15, Sim3.identity(), SIGMAS, loop=is_loop)
        g.update(extra_iterations=20)
    assert ate(robust, T) < 0.5 * ate(plain, T)
    assert ate(plain, T) > 3 * before


def test_isam2_equals_batch_levenberg_marquardt(loop) -> None:
    T, odo = loop
    g = odometry_graph(T, odo)
    g.add_loop(N - 1, 0, true_relative(T, N - 1, 0), SIGMAS)
    g.add_loop(40, 10, true_relative(T, 40, 10), SIGMAS)
    g.update()
    batch = g.batch_optimize()
    for k in range(N):  # the loop is 3 m across: 2 mm is well below the noise of the odometry
        rot, trans, logs = g.pose(k).distance(batch[k])
        assert rot < 1e-3 and trans < 2e-3 and logs < 1e-3


def test_remove_pending_and_committed_factors(loop) -> None:
    T, odo = loop
    g = odometry_graph(T, odo)
    base = {k: S.matrix() for k, S in g.poses().items()}
    fid = g.add_loop(45, 15, Sim3.identity(), SIGMAS)
    g.remove_factor(fid)  # never reached ISAM2
    g.update()
    for k in range(N):
        np.testing.assert_allclose(g.pose(k).matrix(), base[k], atol=1e-6)
    fid = g.add_loop(45, 15, Sim3.identity(), SIGMAS)
    g.update()
    assert not np.allclose(g.pose(45).matrix(), base[45], atol=1e-3)
    g.remove_factor(fid)
    for k in range(N):
        np.testing.assert_allclose(g.pose(k).matrix(), base[k], atol=1e-3)
    with pytest.raises(ValueError, match="no factor"):
        g.remove_factor(fid)


def test_bad_use_is_reported() -> None:
    g = PoseGraph()
    g.add_keyframe(0, Sim3.identity())
    with pytest.raises(ValueError, match="already"):
        g.add_keyframe(0, Sim3.identity())
    with pytest.raises(ValueError, match="not in the pose graph"):
        g.add_between(0, 1, Sim3.identity(), SIGMAS)
    g.add_keyframe(1, Sim3.identity())
    with pytest.raises(ValueError, match="7 positive"):
        g.add_between(0, 1, Sim3.identity(), np.array([0.1, 0.0]))


def test_update_reports_the_keyframes_that_moved(loop) -> None:
    T, odo = loop
    g = odometry_graph(T, odo)
    g.add_keyframe(N, g.pose(N - 1) @ odo[-1])
    g.add_between(N - 1, N, odo[-1], SIGMAS)
    g.add_between(N - 2, N, odo[-2] @ odo[-1], SIGMAS)
    assert g.update() == [N - 2, N - 1, N]
    g.add_loop(N, 1, true_relative(T, N - 1, 0), SIGMAS)
    before = g.poses()
    assert g.update() == list(range(N + 1))  # a loop closure may move every keyframe
    after = g.poses()
    assert max(before[k].distance(after[k])[1] for k in range(N)) > 0.01


@pytest.mark.parametrize("installed", ["4.2", "4.2.0", "4.1.1", "3.9"])
def test_an_older_gtsam_is_refused_at_import_with_the_version_needed(installed):
    from event3r_stream.mapping import check_gtsam_version

    with pytest.raises(ImportError, match=r"gtsam >= 4\.3.*pip install 'gtsam>=4\.3'"):
        check_gtsam_version(installed)


@pytest.mark.parametrize("installed", ["4.3", "4.3.0", "4.3a0", "5.0.1"])
def test_gtsam_4_3_and_newer_are_accepted(installed):
    from event3r_stream.mapping import check_gtsam_version

    check_gtsam_version(installed)


def test_a_replaced_factor_moves_the_graph_to_the_new_measurement():
    """A factor measured again (a bundle adjustment refined its keyframes) is swapped in ISAM2:
    the old measurement no longer counts, both before and after it reached ISAM2."""
    graph = PoseGraph()
    graph.add_keyframe(0, Sim3.identity())
    graph.add_keyframe(1, Sim3(np.eye(3), [1.0, 0, 0], 1.0))
    fid = graph.add_between(0, 1, Sim3(np.eye(3), [1.0, 0, 0], 1.0), np.full(7, 0.01))
    graph.update()
    fid = graph.replace_between(fid, Sim3(np.eye(3), [0.0, 2.0, 0], 1.0), np.full(7, 0.01))
    graph.update(extra_iterations=5)
    np.testing.assert_allclose(graph.pose(1).t, [0.0, 2.0, 0.0], atol=1e-3)
    fid = graph.replace_between(fid, Sim3(np.eye(3), [1.0, 1.0, 1.0], 1.0), np.full(7, 0.01))
    graph.replace_between(fid, Sim3(np.eye(3), [0.0, 0.0, 3.0], 1.0), np.full(7, 0.01))  # replaces a pending one
    graph.update(extra_iterations=5)
    np.testing.assert_allclose(graph.pose(1).t, [0.0, 0.0, 3.0], atol=1e-3)
    assert len(graph.factor_ids()) == 1


def test_transform_maps_every_pose_and_keeps_the_factors(loop) -> None:
    """A world made metric and gravity-aligned: every S_wk becomes G S_wk, the gauge prior with
    it, the relative factors still hold, and the graph goes on taking keyframes."""
    T, odo = loop
    n = 12
    g = odometry_graph(T[:n], odo[: n - 1])
    before = g.poses()
    chi_before = [g.factor_chi2(fid) for fid in g.factor_ids()]
    G = Sim3(so3_exp(np.array([0.2, -0.4, 1.0])), np.zeros(3), 2.5)
    g.transform(G)
    after = g.poses()
    for k, S in before.items():
        np.testing.assert_allclose((G @ S).matrix(), after[k].matrix(), atol=1e-6)
    np.testing.assert_allclose([g.factor_chi2(fid) for fid in g.factor_ids()], chi_before, atol=1e-6)
    g.add_keyframe(n, after[n - 1] @ odo[n - 1])
    g.add_between(n - 1, n, odo[n - 1], SIGMAS)
    g.update()
    np.testing.assert_allclose(g.pose(n).matrix(), (after[n - 1] @ odo[n - 1]).matrix(), atol=1e-3)
    np.testing.assert_allclose(g.pose(0).matrix(), (G @ before[0]).matrix(), atol=1e-6)  # the prior moved too


def test_a_removed_keyframe_leaves_the_others_where_its_factors_put_them(loop) -> None:
    """Keyframes culled from a chain, their factors replaced by the composed ones between their
    neighbours (exact odometry: the same information), leave every other pose where it was; the
    removed nodes and their factors are gone, ISAM2 is rebuilt once for the batch, and the graph
    goes on growing and optimising after it. The gauge prior's keyframe cannot be removed."""
    T, _ = loop
    exact = [true_relative(T, k, k + 1) for k in range(N - 1)]
    g = odometry_graph(T, exact)
    before = g.poses()
    for k in (10, 11, 30):
        prev, nxt = max(j for j in g.keyframes if j < k), k + 1
        (f_in,) = [f for f in g.factors_of(k) if g.factor(f)[1] == k]
        (f_out,) = [f for f in g.factors_of(k) if g.factor(f)[0] == k]
        composed = g.factor(f_in)[2] @ g.factor(f_out)[2]
        g.remove_keyframe(k)
        g.add_between(prev, nxt, composed, SIGMAS * np.sqrt(2))
        assert k not in g and not g.factors_of(k)
    g.update()
    after = g.poses()
    assert set(after) == set(before) - {10, 11, 30}
    for k, S in after.items():
        assert np.linalg.norm(S.t - before[k].t) < 1e-6 and np.linalg.norm(so3_log(S.R.T @ before[k].R)) < 1e-6, k
    assert len(g.factor_ids()) == N - 1 - 3
    g.add_keyframe(N, after[N - 1] @ exact[0])
    g.add_between(N - 1, N, exact[0], SIGMAS)
    assert g.update() == [N - 1, N]
    np.testing.assert_allclose(g.pose(N).t, (after[N - 1] @ exact[0]).t, atol=1e-6)
    with pytest.raises(ValueError, match="gauge prior"):
        g.remove_keyframe(0)
    with pytest.raises(ValueError, match="not in the pose graph"):
        g.remove_keyframe(10)
