"""Pointmap geometry: Sim3 convention, Umeyama, focal estimation, pair -> relative Sim(3)."""

import numpy as np
import pytest

from event3r_stream.mapping import geometry as geo
from event3r_stream.mapping import synthetic as syn
from event3r_stream.mapping.sim3 import Sim3, so3_exp

W, H, F = 64, 48, 52.0


def random_sim3(rng: np.random.Generator) -> Sim3:
    return Sim3(so3_exp(rng.normal(size=3)), rng.normal(size=3) * 2, float(np.exp(rng.normal() * 0.5)))


def test_sim3_gtsam_roundtrip_and_convention() -> None:
    rng = np.random.default_rng(0)
    S = random_sim3(rng)
    G = S.to_gtsam()
    p = rng.normal(size=3)
    np.testing.assert_allclose(np.asarray(G.transformFrom(p)), S.apply(p), atol=1e-12)
    np.testing.assert_allclose(np.asarray(G.transformFrom(np.zeros(3))), S.T_wc[:3, 3], atol=1e-12)
    back = Sim3.from_gtsam(G)
    np.testing.assert_allclose(back.matrix(), S.matrix(), atol=1e-12)
    np.testing.assert_allclose(Sim3.from_matrix(S.matrix()).matrix(), S.matrix(), atol=1e-12)
    T = random_sim3(rng)
    np.testing.assert_allclose((S @ T).matrix(), S.matrix() @ T.matrix(), atol=1e-12)
    np.testing.assert_allclose((S @ S.inverse()).matrix(), np.eye(4), atol=1e-12)
    gt = S.to_gtsam().compose(T.to_gtsam())
    np.testing.assert_allclose(Sim3.from_gtsam(gt).matrix(), (S @ T).matrix(), atol=1e-12)


def test_umeyama_recovers_known_sim3_from_noisy_weighted_points() -> None:
    rng = np.random.default_rng(1)
    S = random_sim3(rng)
    src = rng.normal(size=(2000, 3)) * 2
    dst = S.apply(src) + rng.normal(size=src.shape) * 0.01 * S.s
    w = rng.uniform(0.5, 3.0, size=len(src))
    # a fifth of the points are gross outliers with almost no weight
    out = rng.random(len(src)) < 0.2
    dst[out] += rng.normal(size=(out.sum(), 3)) * 5
    w[out] = 1e-6
    est = geo.umeyama(src, dst, w)
    rot, trans, logs = S.distance(est)
    assert rot < 2e-3 and trans < 5e-3 * (1 + np.linalg.norm(S.t)) and logs < 2e-3
    # without weights the outliers bias it: the weights are what make it work
    rot_u, trans_u, logs_u = S.distance(geo.umeyama(src, dst))
    assert max(rot_u, logs_u) > 5 * max(rot, logs)


def test_moments_add_up_to_the_fit_over_both_sets_with_its_residual() -> None:
    rng = np.random.default_rng(4)
    S = random_sim3(rng)
    src = rng.normal(size=(600, 3)) + [0.0, 0.0, 4.0]  # camera-frame-like: in front, off the origin
    dst = S.apply(src) + rng.normal(size=src.shape) * 0.05
    w = rng.uniform(0.5, 3.0, size=len(src))
    a, b = slice(0, 200), slice(200, None)
    joint, rms = (geo.Moments.of(src[a], dst[a], w[a]) + geo.Moments.of(src[b], dst[b], w[b])).fit()
    np.testing.assert_allclose(joint.matrix(), geo.umeyama(src, dst, w).matrix(), atol=1e-9)
    direct = np.sqrt((w * np.linalg.norm(joint.apply(src) - dst, axis=1) ** 2).sum() / w.sum())
    assert rms == pytest.approx(direct, rel=1e-6)
    assert 0.5 * 0.05 * np.sqrt(3) < rms < 2 * 0.05 * np.sqrt(3)  # the noise put in
    # far from the origin: umeyama centres first and keeps its precision
    far = np.array([3e5, -2e5, 1e5])
    rot, trans, logs = S.distance(geo.umeyama(src + far, S.apply(src + far), w))
    assert rot < 1e-8 and logs < 1e-8 and trans < 1e-6 * np.linalg.norm(S.apply(far))


def test_umeyama_rejects_degenerate_input() -> None:
    with pytest.raises(ValueError, match="at least 3"):
        geo.umeyama(np.zeros((2, 3)), np.zeros((2, 3)))


def test_focal_estimation_recovers_known_focal_with_outliers() -> None:
    K = syn.pinhole(W, H, F)
    pts = syn.room_pointmap(syn.loop_trajectory(8)[3], K, W, H)
    assert geo.estimate_focal(pts) == pytest.approx(F, rel=1e-9)
    rng = np.random.default_rng(2)
    bad = pts.copy()
    mask = rng.random((H, W)) < 0.1
    bad[mask] *= rng.uniform(0.5, 2.0, size=(mask.sum(), 1)) * np.array([1.3, 0.7, 1.0])
    bad += rng.normal(size=bad.shape) * 0.002
    assert geo.estimate_focal(bad) == pytest.approx(F, rel=0.02)


def test_depth_pointmap_roundtrip() -> None:
    K = syn.pinhole(W, H, F)
    depth = np.random.default_rng(3).uniform(1, 5, size=(H, W)).astype(np.float32)
    pts = geo.depth_to_pointmap(depth, K)
    assert pts.shape == (H, W, 3) and pts.dtype == np.float32
    np.testing.assert_array_equal(geo.pointmap_to_depth(pts), depth)
    uv, z = geo.project(pts.astype(np.float64), K)
    u, v = geo.pixel_grid(H, W)
    np.testing.assert_allclose(uv[..., 0], u, atol=1e-4)
    np.testing.assert_allclose(uv[..., 1], v, atol=1e-4)


def test_relative_sim3_from_both_orders_in_their_own_scales() -> None:
    K = syn.pinhole(W, H, F)
    T = syn.loop_trajectory(40)
    ab, ba = syn.pair_outputs(T[0], T[2], K, W, H, np.random.default_rng(4), scales=(1.3, 0.7))
    rel = geo.relative_sim3(ab, ba)
    # order (a,b) is in scale 1.3 of the world, order (b,a) in 0.7: S_ab maps 0.7-b into 1.3-a
    true = Sim3(np.eye(3), np.zeros(3), 1.3) @ Sim3.from_pose(T[0]).inverse() @ Sim3.from_pose(T[2]) \
        @ Sim3(np.eye(3), np.zeros(3), 1 / 0.7)
    rot, trans, logs = true.distance(rel.S)
    assert rot < 3e-3 and trans < 0.01 and logs < 3e-3
    assert rel.quality > 0.8 and rel.rot_disagreement < 0.01
    assert rel.depth_b == pytest.approx(geo.median_depth(ba.pts1, ba.conf1), rel=0.05)
    # re-expressed in world scale on both sides it is the true relative pose
    world = rel.rescaled(1 / 1.3, 1 / 0.7)
    rot, trans, logs = (Sim3.from_pose(T[0]).inverse() @ Sim3.from_pose(T[2])).distance(world.S)
    assert rot < 3e-3 and trans < 0.01 and logs < 3e-3


def test_relative_sim3_disagreeing_orders_lower_quality_and_raise_sigmas() -> None:
    K = syn.pinhole(W, H, F)
    T = syn.loop_trajectory(40)
    rng = np.random.default_rng(5)
    ab, ba = syn.pair_outputs(T[0], T[2], K, W, H, rng)
    good = geo.relative_sim3(ab, ba)
    # order (b, a) predicts a's points wrongly (rotated about b): the two estimates disagree
    R = so3_exp([0.0, 0.15, 0.0])
    bad_ba = geo.PairOutput(ba.pts1, ba.conf1, ba.pts2 @ R.T, ba.conf2)
    bad = geo.relative_sim3(ab, bad_ba)
    assert bad.rot_disagreement > 0.1
    assert bad.quality < 0.2 * good.quality
    assert np.all(bad.sigmas[:3] > 5 * good.sigmas[:3])


def test_relative_sim3_rejects_mismatched_orders() -> None:
    K = syn.pinhole(W, H, F)
    T = syn.loop_trajectory(40)
    ab, ba = syn.pair_outputs(T[0], T[2], K, W, H, np.random.default_rng(6))
    small = geo.PairOutput(ba.pts1[:10], ba.conf1[:10], ba.pts2[:10], ba.conf2[:10])
    with pytest.raises(ValueError, match="orders disagree"):
        geo.relative_sim3(ab, small)
    with pytest.raises(ValueError, match="conf1"):
        geo.PairOutput(ab.pts1, ab.conf1[:3], ab.pts2, ab.conf2)


def test_overlap_fraction() -> None:
    K = syn.pinhole(W, H, F)
    T = syn.loop_trajectory(40)
    rng = np.random.default_rng(7)
    near, _ = syn.pair_outputs(T[0], T[1], K, W, H, rng)
    far, _ = syn.pair_outputs(T[0], T[6], K, W, H, rng)
    o_near = geo.overlap_fraction(near.pts2, near.conf2, K, (W, H), min_conf=1.0)
    o_far = geo.overlap_fraction(far.pts2, far.conf2, K, (W, H), min_conf=1.0)
    assert o_near > 0.7 and o_far < 0.1


def test_keyframe_relative_measures_between_stored_pointmaps() -> None:
    K = syn.pinhole(W, H, F)
    T = syn.loop_trajectory(40)
    ab, ba = syn.pair_outputs(T[0], T[2], K, W, H, np.random.default_rng(8), scales=(1.3, 0.7))
    stored_a = 2.0 * syn.room_pointmap(T[0], K, W, H)  # keyframe a was stored at twice world scale
    stored_b = 0.5 * syn.room_pointmap(T[2], K, W, H)
    rel = geo.keyframe_relative(ab, ba, stored_a, stored_b)
    true = Sim3(np.eye(3), np.zeros(3), 2.0) @ Sim3.from_pose(T[0]).inverse() @ Sim3.from_pose(T[2]) \
        @ Sim3(np.eye(3), np.zeros(3), 1 / 0.5)
    rot, trans, logs = true.distance(rel.S)
    assert rot < 3e-3 and trans < 0.02 and logs < 3e-3
    # on the stored points of b it acts like the truth (within 3 cm at a scale of twice the world)
    rel_b = rel.S.apply(stored_b.reshape(-1, 3))
    np.testing.assert_allclose(rel_b, (true.apply(stored_b.reshape(-1, 3))), atol=0.03)
    # the factor that took the pair's pointmap of a (predicted at 1.3x the world) onto the stored one
    assert rel.scale_a == pytest.approx(2.0 / 1.3, rel=0.01)


def test_tum_rows_roundtrip_and_order() -> None:
    from event3r_stream.poses import matrices, tum_rows

    T = syn.loop_trajectory(5)
    rows = tum_rows(np.arange(5) * 0.05, T)
    assert rows.shape == (5, 8)
    np.testing.assert_allclose(matrices(rows), T, atol=1e-12)
    np.testing.assert_allclose(rows[:, 0], np.arange(5) * 0.05)
    # x y z w: a rotation about z by 90 degrees has qz = qw = sqrt(1/2)
    Rz = np.eye(4)
    Rz[:3, :3] = so3_exp([0, 0, np.pi / 2])
    np.testing.assert_allclose(tum_rows([0.0], Rz[None])[0, 4:], [0, 0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-12)
