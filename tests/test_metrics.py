"""Evaluation metrics against hand-computed values."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from event3r_stream import metrics


def test_depth_metrics_hand_computed_without_scaling():
    gt = np.array([1.0, 2.0, 3.0, 4.0])
    pred = np.array([1.0, 2.0, 3.0, 8.0])
    m = metrics.depth_metrics(pred, gt, median_scale=False)
    assert m["abs_rel"] == pytest.approx(0.25)  # (0 + 0 + 0 + 4/4) / 4
    assert m["delta1"] == pytest.approx(0.75)  # ratio 2 fails 1.25


def test_depth_metrics_median_scaling_removes_global_scale_and_masks_invalid():
    gt = np.array([[2.0, 4.0], [8.0, 0.0]])
    pred = np.array([[1.0, 2.0], [4.0, 5.0]])
    m = metrics.depth_metrics(pred, gt)
    assert m["scale"] == pytest.approx(2.0)
    assert m["abs_rel"] == pytest.approx(0.0)
    assert m["delta1"] == pytest.approx(1.0)
    assert m["pixels"] == 3


def test_constant_depth_baseline_is_worse_than_a_good_prediction():
    rng = np.random.default_rng(0)
    gt = rng.uniform(1, 10, (20, 20))
    good = metrics.depth_metrics(gt * 3 * rng.normal(1, 0.02, gt.shape), gt)
    const = metrics.constant_depth_metrics(gt)
    assert good["abs_rel"] < 0.05 < const["abs_rel"]


def _tum(t, positions, quats_xyzw):
    return np.column_stack([t, positions, quats_xyzw])


def test_ate_is_zero_for_a_similarity_transformed_trajectory():
    t = np.linspace(0, 2, 40)
    pos = np.column_stack([np.cos(t), np.sin(t), 0.1 * t])
    q = Rotation.from_euler("z", t[:, None]).as_quat()
    ref = _tum(t, pos, q)
    S = Rotation.from_euler("xyz", [0.3, -0.2, 1.0])
    est_pos = 0.5 * S.apply(pos) + [1.0, 2.0, 3.0]
    est_q = (S * Rotation.from_quat(q)).as_quat()
    m = metrics.trajectory_metrics(ref, _tum(t, est_pos, est_q))
    assert m["ate_rmse"] == pytest.approx(0.0, abs=1e-9)
    assert m["scale"] == pytest.approx(2.0)
    assert m["matched"] == 40
    assert m["rpe_rot_deg_rmse"] == pytest.approx(0.0, abs=1e-6)


def test_ate_of_an_estimate_that_never_moved_is_the_spread_of_the_reference():
    t = np.linspace(0, 2, 40)
    pos = np.column_stack([np.cos(t), np.sin(t), 0.1 * t])
    q = Rotation.from_euler("z", t[:, None]).as_quat()
    still = _tum(t, np.zeros_like(pos), np.tile([0.0, 0.0, 0.0, 1.0], (40, 1)))
    m = metrics.trajectory_metrics(_tum(t, pos, q), still)  # no Umeyama alignment exists
    spread = np.sqrt(np.mean(np.sum((pos - pos.mean(axis=0)) ** 2, axis=1)))
    assert m["ate_rmse"] == pytest.approx(spread) and m["scale"] == 1.0
    assert m["ate_standing_still"] == pytest.approx(spread)  # the report's trivial estimate is this one
    moving = metrics.trajectory_metrics(_tum(t, pos, q), _tum(t, 2.0 * pos, q))
    assert moving["ate_rmse"] == pytest.approx(0.0, abs=1e-9) and moving["ate_standing_still"] == pytest.approx(spread)


def test_a_straight_reference_is_still_aligned_in_sim3():
    # A slider's ground truth lies on a line: evo refuses its rank-1 cross-covariance, but the
    # least-squares similarity exists (free only about the line) and removes scale and rotation.
    t = np.linspace(0, 2, 40)
    pos = np.column_stack([2.0 * t, 0.5 * t, np.zeros_like(t)])
    q = np.tile([0.0, 0.0, 0.0, 1.0], (40, 1))
    S = Rotation.from_euler("xyz", [0.4, 1.1, -0.7])
    est_pos = 0.3 * S.apply(pos) + [1.0, -2.0, 0.5]
    noise = 0.01 * np.random.default_rng(0).normal(size=pos.shape)
    m = metrics.trajectory_metrics(_tum(t, pos, q), _tum(t, est_pos + noise, q))
    assert m["scale"] == pytest.approx(1 / 0.3, rel=0.02)
    assert m["ate_rmse"] < 1.5 * 0.01 * np.sqrt(3) / 0.3  # the noise, in the reference's scale
    bent = metrics.trajectory_metrics(_tum(t, pos, q), _tum(t, est_pos + [[0.0, 0.2, 0.0]] * (t[:, None] > 1), q))
    assert bent["ate_rmse"] > 2 * m["ate_rmse"]  # a step that alignment cannot remove still counts


def test_a_straight_references_turn_about_its_line_comes_from_the_cameras():
    """On a line the positions leave the similarity free about the line; the cameras'
    orientations fix it, so a map point seen by the estimate lands where the reference has it
    (a slider's map is placed right for Accuracy and Completion)."""
    t = np.linspace(0, 2, 40)
    pos = np.column_stack([2.0 * t, 0.5 * t, np.zeros_like(t)])
    rng = np.random.default_rng(1)
    cams = Rotation.from_euler("xyz", [0.3, -0.2, 1.0]) * Rotation.from_rotvec(rng.normal(scale=0.01, size=(40, 3)))
    S = Rotation.from_euler("xyz", [0.4, 1.1, -0.7])  # reference -> estimate, with scale 0.3 and a shift
    est_pos = 0.3 * S.apply(pos) + [1.0, -2.0, 0.5] + 0.003 * rng.normal(size=pos.shape)
    _, _, R, shift, s = metrics.align(_tum(t, pos, cams.as_quat()), _tum(t, est_pos, (S * cams).as_quat()))
    point = np.array([1.0, 3.0, 2.0])  # a point of the reference's world, as the estimate's map holds it
    seen = 0.3 * S.apply(point) + [1.0, -2.0, 0.5]
    np.testing.assert_allclose(s * R @ seen + shift, point, atol=0.05)
    assert np.degrees(Rotation.from_matrix(R @ S.as_matrix()).magnitude()) < 0.5


def test_ate_equals_a_known_residual_that_alignment_cannot_remove():
    # Cube corners, each pushed along x by d * (sign product): the push has zero mean and no
    # rotational or scale moment, so the best rigid alignment is the identity and ATE = d.
    corners = np.array([[a, b, c] for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)], dtype=float)
    d = 0.05
    est = corners + d * np.prod(corners, axis=1)[:, None] * [1, 0, 0]
    t = np.arange(8, dtype=float)
    q = np.tile([0, 0, 0, 1.0], (8, 1))
    m = metrics.trajectory_metrics(_tum(t, corners, q), _tum(t, est, q), correct_scale=False)
    assert m["ate_rmse"] == pytest.approx(d, rel=1e-9)


def test_relative_pose_errors():
    T_gt = np.eye(4)
    T_gt[:3, 3] = [1, 0, 0]
    T_pred = np.eye(4)
    T_pred[:3, :3] = Rotation.from_euler("z", 10, degrees=True).as_matrix()
    T_pred[:3, 3] = [0, 5, 0]
    e = metrics.relative_pose_errors(T_pred, T_gt)
    assert e["rot_deg"] == pytest.approx(10.0)
    assert e["trans_dir_deg"] == pytest.approx(90.0)


def test_reconstruction_metrics_of_offset_planes():
    g = np.linspace(0, 1, 30)
    xx, yy = np.meshgrid(g, g)
    gt = np.column_stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)])
    pred = gt + [0, 0, 0.1]
    m = metrics.reconstruction_metrics(pred, gt)
    assert m["accuracy"] == pytest.approx(0.1)
    assert m["completion"] == pytest.approx(0.1)
    assert m["normal_consistency"] == pytest.approx(1.0)
    half = pred[pred[:, 0] < 0.5]
    assert metrics.reconstruction_metrics(half, gt)["completion"] > 0.2


def test_evo_ate_equals_a_direct_umeyama_computation():
    from event3r_stream.mapping.geometry import umeyama

    rng = np.random.default_rng(3)
    t = np.linspace(0, 4, 60)
    ref = np.column_stack([np.cos(t), np.sin(2 * t), 0.3 * t])
    S = Rotation.from_euler("xyz", [0.2, 0.5, -0.4])
    est = 0.7 * S.apply(ref) + [0.5, -1.0, 2.0] + rng.normal(0, 0.02, ref.shape)
    q = np.tile([0, 0, 0, 1.0], (60, 1))
    m = metrics.trajectory_metrics(_tum(t, ref, q), _tum(t, est, q))
    fit = umeyama(est, ref)  # maps the estimate onto the reference
    direct = np.sqrt(np.mean(np.sum((fit.apply(est) - ref) ** 2, axis=1)))
    assert m["ate_rmse"] == pytest.approx(direct, rel=1e-6)
    assert m["ate_rmse"] > 0.01


def test_non_positive_predictions_count_as_errors_and_constant_baseline_is_the_median_spread():
    gt = np.array([1.0, 2.0, 4.0, 8.0])
    bad = metrics.depth_metrics(np.array([1.0, 2.0, -4.0, 8.0]), gt, median_scale=False)
    assert bad["pixels"] == 4 and bad["abs_rel"] == pytest.approx((1 - 1e-6 / 4) / 4)
    const = metrics.constant_depth_metrics(gt)
    assert const["abs_rel"] == pytest.approx(np.mean(np.abs(np.median(gt) - gt) / gt))


def test_log_depth_correlation_ignores_scale_and_power_and_sees_inversion():
    rng = np.random.default_rng(0)
    gt = rng.uniform(1, 10, (12, 16))
    gt[0, 0] = np.nan  # not scored
    assert metrics.log_depth_correlation(3 * gt**2, gt) == pytest.approx(1.0)
    assert metrics.log_depth_correlation(1 / gt, gt) == pytest.approx(-1.0)
    assert abs(metrics.log_depth_correlation(rng.uniform(1, 10, gt.shape), gt)) < 0.2
    assert np.isnan(metrics.log_depth_correlation(np.ones_like(gt), gt))  # a constant orders nothing
