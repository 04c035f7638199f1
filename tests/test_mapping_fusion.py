"""Fusion map: confidence-weighted voxel fusion, re-fusion of moved keyframes, deltas, PLY."""

from collections import defaultdict

import numpy as np
import pytest

from event3r_stream.mapping import synthetic as syn
from event3r_stream.mapping.fusion import FusionConfig, FusionMap, key_centres, voxel_keys
from event3r_stream.mapping.sim3 import Sim3, so3_exp

W, H, F = 40, 30, 32.0
K = syn.pinhole(W, H, F)
VOXEL = 0.05


def keyframe_view(T_wc: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    pts, conf = syn.noisy(syn.room_pointmap(T_wc, K, W, H), rng, 0.002)
    return pts.astype(np.float32), conf.astype(np.float32)


def reference_fusion(entries: list[tuple[np.ndarray, np.ndarray]]) -> dict[int, tuple[np.ndarray, float]]:
    """An independent, slow voxel average: key -> (weighted mean point, total weight)."""
    acc: dict[int, list] = defaultdict(lambda: [np.zeros(3), 0.0])
    for pts, w in entries:
        keys, ok = voxel_keys(pts, VOXEL)
        for key, p, wi in zip(keys.tolist(), pts[ok], w[ok]):
            acc[key][0] += wi * p
            acc[key][1] += wi
    return {k: (s / w, w) for k, (s, w) in acc.items()}


def as_dict(fmap: FusionMap) -> dict[int, tuple[np.ndarray, float]]:
    keys, pts, conf = fmap.points()
    return {k: (p, c) for k, p, c in zip(keys.tolist(), pts, conf)}


def assert_same_map(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_allclose(a[k][0], b[k][0], atol=1e-5)
        assert a[k][1] == pytest.approx(b[k][1], rel=1e-5)


def test_fusion_matches_an_independent_voxel_average() -> None:
    rng = np.random.default_rng(0)
    T = syn.loop_trajectory(12)
    fmap = FusionMap(FusionConfig(voxel_size=VOXEL, max_depth_jump=None))
    entries = []
    for k in (0, 1, 2):
        pts, conf = keyframe_view(T[k], rng)
        fmap.add_keyframe(k, pts, conf, Sim3.from_pose(T[k]))
        ok = conf >= fmap.config.min_conf
        entries.append((Sim3.from_pose(T[k]).apply(pts[ok].astype(np.float64)), conf[ok]))
    assert_same_map(as_dict(fmap), reference_fusion(entries))
    # the fused points lie on the room's walls
    _, pts, _ = fmap.points()
    dist_to_wall = np.min(np.abs(np.abs(pts) - np.array([3.0, 1.5, 3.0])), axis=1)
    assert np.percentile(dist_to_wall, 95) < 0.02


def test_fusing_the_same_keyframe_twice_changes_only_confidence() -> None:
    rng = np.random.default_rng(1)
    T = syn.loop_trajectory(12)
    pts, conf = keyframe_view(T[3], rng)
    fmap = FusionMap(FusionConfig(voxel_size=VOXEL))
    fmap.add_keyframe(0, pts, conf, Sim3.from_pose(T[3]))
    keys1, pts1, conf1 = fmap.points()
    fmap.update_keyframe(0, pts, conf)  # the same prediction again
    keys2, pts2, conf2 = fmap.points()
    np.testing.assert_array_equal(keys1, keys2)
    np.testing.assert_allclose(pts2, pts1, atol=1e-6)
    np.testing.assert_allclose(conf2, 2 * conf1, rtol=1e-6)
    fmap.add_keyframe(1, pts, conf, Sim3.from_pose(T[3]))  # or as a second keyframe
    keys3, pts3, conf3 = fmap.points()
    np.testing.assert_array_equal(keys1, keys3)
    np.testing.assert_allclose(pts3, pts1, atol=1e-6)
    np.testing.assert_allclose(conf3, 3 * conf1, rtol=1e-6)


def test_moving_one_keyframe_moves_exactly_its_points() -> None:
    rng = np.random.default_rng(2)
    T = syn.loop_trajectory(12)
    fmap = FusionMap(FusionConfig(voxel_size=VOXEL))
    views = {k: keyframe_view(T[k], rng) for k in (0, 6)}  # opposite sides: no shared cells
    for k, (pts, conf) in views.items():
        fmap.add_keyframe(k, pts, conf, Sim3.from_pose(T[k]))
    before = as_dict(fmap)
    v0 = fmap.version
    # keyframe 6 moves (a loop closure): 3 degrees and 4 cm
    moved = Sim3(so3_exp([0.0, 0.05, 0.0]), [0.04, 0.0, 0.0], 1.0) @ Sim3.from_pose(T[6])
    assert fmap.set_poses({0: Sim3.from_pose(T[0]), 6: moved}) == [6]

    def world(k: int, pose: Sim3) -> tuple[np.ndarray, np.ndarray]:
        pts, conf = views[k]
        ok = fmap.valid(pts, conf)
        return pose.apply(pts[ok].astype(np.float64)), conf[ok]

    ref0 = reference_fusion([world(0, Sim3.from_pose(T[0]))])
    ref6_old = reference_fusion([world(6, Sim3.from_pose(T[6]))])
    ref6_new = reference_fusion([world(6, moved)])
    assert not ref0.keys() & ref6_old.keys() and not ref0.keys() & ref6_new.keys()
    after = as_dict(fmap)
    assert_same_map(after, {**ref0, **ref6_new})
    assert {k: before[k] for k in ref0}.keys() == ref0.keys()
    for k in ref0:  # keyframe 0's cells are untouched, bit for bit
        np.testing.assert_array_equal(after[k][0], before[k][0])
    d = fmap.delta(v0)
    assert set(d.keys.tolist()) <= ref6_new.keys() and not set(d.keys.tolist()) & ref0.keys()
    assert set(d.removed.tolist()) == ref6_old.keys() - ref6_new.keys()
    # a pose change far below a voxel is not worth re-fusing
    tiny = Sim3(np.eye(3), [1e-4, 0.0, 0.0], 1.0) @ moved
    assert fmap.set_poses({6: tiny}) == []


def test_deltas_replay_to_the_same_map() -> None:
    rng = np.random.default_rng(3)
    T = syn.loop_trajectory(12)
    fmap = FusionMap(FusionConfig(voxel_size=VOXEL))
    mirror: dict[int, tuple[np.ndarray, float]] = {}
    seen = 0

    def sync() -> None:
        nonlocal seen
        d = fmap.delta(seen)
        if d.full:
            mirror.clear()
        for k in d.removed.tolist():
            mirror.pop(k, None)
        mirror.update({k: (p, c) for k, p, c in zip(d.keys.tolist(), d.points, d.conf)})
        seen = d.version

    for k in range(4):
        fmap.add_keyframe(k, *keyframe_view(T[k], rng), Sim3.from_pose(T[k]))
        sync()
    fmap.set_poses({1: Sim3(so3_exp([0.02, 0, 0]), [0.1, 0, 0], 1.05) @ Sim3.from_pose(T[1])})
    fmap.remove_keyframe(2)
    sync()
    assert_same_map(mirror, as_dict(fmap))
    assert fmap.delta(fmap.version).keys.size == 0


def test_a_replaced_keyframe_is_fused_as_if_it_had_been_added_so() -> None:
    """``replace_keyframe`` (a keyframe densified again, a pose moved): the map of the
    independent voxel average of the other keyframes and the new pointmap, in one version."""
    rng = np.random.default_rng(5)
    T = syn.loop_trajectory(12)
    fmap = FusionMap(FusionConfig(voxel_size=VOXEL, max_depth_jump=None))
    views = [keyframe_view(T[k], rng) for k in range(3)]
    for k, (pts, conf) in enumerate(views):
        fmap.add_keyframe(k, pts, conf, Sim3.from_pose(T[k]))
    pts, conf = syn.noisy(syn.room_pointmap(T[1], K, W, H), rng, 0.002)  # a new estimate of keyframe 1
    pose = Sim3(so3_exp([0.0, 0.01, 0.0]), [0.02, 0.0, 0.0], 1.0) @ Sim3.from_pose(T[1])
    version = fmap.version
    fmap.replace_keyframe(1, pts, conf, pose)
    assert fmap.version == version + 1
    entries = []
    for (p, c), S in ((views[0], Sim3.from_pose(T[0])), ((pts, conf), pose), (views[2], Sim3.from_pose(T[2]))):
        ok = c >= fmap.config.min_conf
        entries.append((S.apply(np.asarray(p, np.float32)[ok].astype(np.float64)), np.asarray(c, np.float32)[ok]))
    assert_same_map(as_dict(fmap), reference_fusion(entries))


def test_memory_is_bounded_by_volume_not_by_time() -> None:
    rng = np.random.default_rng(4)
    T = syn.loop_trajectory(8)
    fmap = FusionMap(FusionConfig(voxel_size=VOXEL, tombstone_versions=2))
    for k in range(8):
        fmap.add_keyframe(k, *keyframe_view(T[k], rng), Sim3.from_pose(T[k]))
    once = fmap.map_nbytes
    for _ in range(5):  # the same room again: new predictions and jittered poses
        for k in range(8):
            fmap.update_keyframe(k, *keyframe_view(T[k], rng))
        jitter = {k: Sim3(so3_exp(rng.normal(size=3) * 0.003), rng.normal(size=3) * 0.01, 1.0) @ Sim3.from_pose(T[k])
                  for k in range(8)}
        fmap.set_poses(jitter)
    assert fmap.map_nbytes <= 1.2 * once


def test_outliers_and_low_confidence_are_rejected() -> None:
    T = syn.loop_trajectory(12)
    pts = syn.room_pointmap(T[0], K, W, H).astype(np.float32)
    conf = np.full((H, W), 3.0, np.float32)
    conf[:5] = 1.1  # unsure rows
    pts[20, 20] *= 1.6  # a flying pixel
    fmap = FusionMap(FusionConfig(voxel_size=VOXEL))
    fmap.add_keyframe(0, pts, conf, Sim3.from_pose(T[0]))
    _, fused, _ = fmap.points()
    world = Sim3.from_pose(T[0]).apply(pts.astype(np.float64))

    def nearest(p: np.ndarray) -> float:
        return float(np.min(np.linalg.norm(fused - p, axis=1)))

    assert nearest(world[20, 20]) > 0.1
    assert all(nearest(world[r, c]) > VOXEL for r, c in ((0, 5), (2, 30), (4, 17)))
    assert nearest(world[25, 10]) < VOXEL


def test_ply_bytes_and_downsampled_view() -> None:
    rng = np.random.default_rng(5)
    T = syn.loop_trajectory(12)
    fmap = FusionMap(FusionConfig(voxel_size=VOXEL))
    fmap.add_keyframe(0, *keyframe_view(T[0], rng), Sim3.from_pose(T[0]))
    data = fmap.to_ply_bytes()
    header, body = data.split(b"end_header\n", 1)
    assert b"format binary_little_endian 1.0" in header and f"element vertex {len(fmap)}".encode() in header
    arr = np.frombuffer(body, dtype="<f4").reshape(-1, 4)
    _, pts, conf = fmap.points()
    np.testing.assert_array_equal(arr[:, :3], pts)
    np.testing.assert_array_equal(arr[:, 3], conf)
    small, small_conf = fmap.downsampled(4 * VOXEL)
    assert len(small) < len(pts) / 3
    assert small_conf.sum() == pytest.approx(conf.sum(), rel=1e-5)


def test_bad_input_is_reported() -> None:
    fmap = FusionMap()
    with pytest.raises(ValueError, match=r"expected pts \(H, W, 3\)"):
        fmap.add_keyframe(0, np.zeros((4, 4)), np.zeros((4, 4)), Sim3.identity())
    fmap.add_keyframe(0, np.ones((4, 4, 3)), np.full((4, 4), 2.0), Sim3.identity())
    with pytest.raises(ValueError, match="already in the map"):
        fmap.add_keyframe(0, np.ones((4, 4, 3)), np.full((4, 4), 2.0), Sim3.identity())
    with pytest.raises(ValueError, match="update of shape"):
        fmap.update_keyframe(0, np.ones((3, 4, 3)), np.full((3, 4), 2.0))


def test_voxel_keys_and_centres_are_inverse() -> None:
    pts = np.random.default_rng(6).uniform(-50, 50, size=(1000, 3))
    keys, ok = voxel_keys(pts, VOXEL)
    assert ok.all()
    assert np.abs(key_centres(keys, VOXEL) - pts).max() <= VOXEL / 2 + 1e-9
    far = np.array([[0.0, 0.0, 1e6]])  # beyond +-2^20 cells
    assert not voxel_keys(far, VOXEL)[1].any()
