"""``event3r_stream.fused.FusedReconstruction``: geometric tracking and Event3R factors in one
Sim(3) pose graph, noise scales learned from residuals, landmark-corrected keyframe depth.

The loop runs on the room scene of ``tests/frontend_scenes.py`` (event windows of points on the
room's walls, a 1 m sweep towards a corner), built through ``assembly.build_reconstruction`` like
the commands build it. The pair model is an oracle (``RoomPairModel``: the room's exact
pointmaps at the true poses, each inference order in its own scale, confidence flat at 1) or a
wrong one (every pair rendered at a relative pose 8 degrees and 0.3 m off: confident,
self-consistent and wrong). Trajectories are Sim(3)-aligned to the truth from the first keyframe
on: windows before the odometry's initialisation are placed by rotation alone (no translation,
by design), which alone costs 5-6% ATE over all 40 windows here.
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

import frontend_scenes as fs
from event3r_stream.assembly import build_reconstruction
from event3r_stream.frontend.network import NetworkSource
from event3r_stream.frontend.weights import SourceWeights
from event3r_stream.fused import FusedConfig, FusedReconstruction
from event3r_stream.mapping.fusion import FusionMap
from event3r_stream.mapping.geometry import umeyama
from event3r_stream.mapping import densify, synthetic
from event3r_stream.mapping.posegraph import PoseGraph
from event3r_stream.mapping.sim3 import Sim3, so3_exp, so3_log
from event3r_stream.pipeline import KEYFRAME, PREDICTED, RESET, TRACKED, Reconstruction
from event3r_stream.poses import tum_rows
from event3r_stream.voxel import Voxelizer

REPO = Path(__file__).resolve().parents[1]
DT = 0.05


def grid_K() -> np.ndarray:
    """The pair model's depth grid ``K`` for the simulated sensor (what the loop stores pointmaps on)."""
    return Voxelizer(fs.event_camera(), bins=5, size=fs.GRID_SIZE).grid_camera.K


def model(truth: np.ndarray, wrong: bool = False) -> fs.RoomPairModel:
    return fs.RoomPairModel(truth, grid_K(), *fs.GRID_SIZE, wrong=wrong)


def run_loop(mode: str, windows, truth, wrong: bool = False, frames: dict | None = None, cut: int | None = None,
             frontend: dict | None = None):
    """The loop ``[frontend] mode`` builds (more ``[frontend]`` settings in ``frontend``), over
    ``windows``; a window's "voxel grid" carries its index for the oracle. ``frames[k]`` replaces
    window k's event frame; the tracks are cut before window ``cut``. Returns the window poses (the
    last one carrying the revisions of the stream's end too, which the runner applies last) and
    the loop, finished."""
    predictor = model(truth, wrong)
    cfg = {"frontend": {"mode": mode, **(frontend or {})}, "tracking": {"min_conf": 1.0}}
    _, recon = build_reconstruction(cfg, fs.event_camera(), predictor)
    poses = []
    for k, w in enumerate(windows):
        if k == cut:
            recon.geo.tracker.reset()
        vox = np.full((1, 1, 1), k, np.float32)
        prepared = recon.encode(vox, w)
        if frames and k in frames:
            prepared = type(prepared)(frames[k])
        poses.append(recon.step(vox, w.t_ref_s, k, prepared))
    finished = recon.finish()
    poses[-1] = replace(poses[-1], revised=poses[-1].revised + finished)
    return poses, recon


_RUNS: dict[tuple[str, bool], tuple[list, FusedReconstruction]] = {}


def room_run(mode: str, wrong: bool = False):
    """``run_loop`` on the shared room scene (once per process and setting: the tests only read it)."""
    if (mode, wrong) not in _RUNS:
        scene, windows = fs.room_event_scene()
        _RUNS[mode, wrong] = run_loop(mode, windows, scene.truth, wrong)
    return _RUNS[mode, wrong]


def trajectory(poses) -> np.ndarray:
    return np.stack([p.T_wc for p in poses])


def assert_keyframe_depth(states, scene, scale: float, coverage: float, error: float) -> None:
    """Each keyframe's stored depth covers ``coverage`` of the grid with confidence >= 1 there, and
    its median relative error against the room's true depth (after the trajectory's global
    ``scale``) is under ``error``."""
    times = {round(scene.t_ref_s(k), 6): k for k in range(len(scene))}
    K = grid_K()
    W, H = fs.GRID_SIZE
    errors = []
    for kf, t_s, S, depth, conf in states:
        assert depth.shape == (H, W) and conf.shape == (H, W)
        truth = synthetic.room_pointmap(scene.truth[times[round(t_s, 6)]], K, W, H)[..., 2]
        ok = depth > 0
        assert ok.mean() > coverage and np.all(conf[ok] >= 1), (kf, ok.mean())
        errors.append(float(np.median(np.abs(depth[ok] * scale / truth[ok] - 1))))
    assert np.median(errors) < error and max(errors) < 2 * error, errors


def aligned_positions(poses, truth) -> np.ndarray:
    """The window positions from the first keyframe on, Sim(3)-aligned onto the truth."""
    from event3r_stream.metrics import align
    from event3r_stream.poses import tum_rows

    k0 = [p.status for p in poses].index(KEYFRAME)
    stamps = DT * np.arange(k0, len(poses))
    _, est, _, _, _ = align(tum_rows(stamps, truth[k0:]), tum_rows(stamps, trajectory(poses)[k0:]))
    return est.positions_xyz


def from_first_keyframe(poses, truth) -> dict:
    k0 = [p.status for p in poses].index(KEYFRAME)
    return fs.ate(truth[k0:], trajectory(poses)[k0:], DT * np.arange(k0, len(poses)))


# --- the loop on the geometric source alone --------------------------------------------------


def test_geometric_mode_builds_the_graph_from_the_odometry():
    """``[frontend] mode = "geometric"``: no network; every odometry keyframe is a graph node with
    one geometric factor from the previous keyframe, the keyframe pointmaps are the landmarks
    alone, the statuses map onto the pipeline's, and the trajectory from the first keyframe on is
    within 2% of the path length."""
    scene, _ = fs.room_event_scene()
    poses, recon = room_run("geometric")
    assert isinstance(recon, FusedReconstruction) and recon.net is None
    odo = recon.geo.odometry
    assert sorted(recon.keyframes) == sorted(odo.keyframes) == recon.graph.keyframes
    assert len(recon._factors["geometric"]) == len(recon.keyframes) - 1 and not recon._factors["network"]
    statuses = [p.status for p in poses]
    assert set(statuses) <= {KEYFRAME, TRACKED}
    assert recon.counts[KEYFRAME] == statuses.count(KEYFRAME) == odo.counts["keyframe"]
    assert recon.counts[TRACKED] == statuses.count(TRACKED)
    assert recon.counts["rotation_only"] == odo.counts["init"] + odo.counts["rotation"]
    assert [p.index for p in poses] == list(range(len(poses)))
    m = from_first_keyframe(poses, scene.truth)
    assert m["ate_rmse"] < 0.02 * m["path_length"], m
    # keyframe pointmaps from the landmarks alone: semi-dense, on the room's walls
    states = recon.keyframe_states()
    assert [s[0] for s in states] == sorted(recon.keyframes)
    assert_keyframe_depth(states, scene, m["scale"], coverage=0.5, error=0.05)
    ids, pts, conf = recon.map_points()
    assert len(pts) > 0 and np.isfinite(pts).all()
    summary = recon.summary()
    assert summary["mode"] == "geometric" and set(summary["noise_scale"]) == {"geometric"}
    assert summary["odometry"]["counts"] == odo.counts


@pytest.mark.parametrize("mode", ["geometric", "both"])
def test_a_refined_keyframe_is_densified_again_once_when_the_window_leaves_it(monkeypatch, mode):
    """The bundle adjustment moves each keyframe's landmarks with every keyframe of its window;
    the keyframe's pointmap is made again from them once, when the window has left it, not after
    each adjustment; at the stream's end, every keyframe of the map once more, from the final
    landmarks (the first keyframe too, whose pose holds the gauge and never moves). The stored
    depth is the landmarks' (the room's true depth within 5%); with the network (an oracle here),
    its depth is kept for every keyframe that the end densifies again."""
    calls, finish_at = [], []
    restore, finish = FusedReconstruction._restore, FusedReconstruction.finish

    made_again = []  # the keyframes whose pointmap a densifying made again (not skipped)
    replace_keyframe = FusionMap.replace_keyframe

    def spy(self, k):
        calls.append((k, sorted(self.keyframes)[-self.geo.config.odometry.window - 1:]))
        return restore(self, k)

    def replacing(self, k, *args):
        made_again.append(k)
        return replace_keyframe(self, k, *args)

    def finishing(self):
        finish_at.append((len(calls), len(made_again)))
        return finish(self)

    monkeypatch.setattr(FusedReconstruction, "_restore", spy)
    monkeypatch.setattr(FusedReconstruction, "finish", finishing)
    monkeypatch.setattr(FusionMap, "replace_keyframe", replacing)
    scene, windows = fs.room_event_scene()
    poses, recon = run_loop(mode, windows, scene.truth, frontend={"odometry": {"window": 3}})
    (n_calls, n_made), = finish_at
    during, at_end = calls[:n_calls], [k for k, _ in calls[n_calls:]]
    assert len(during) > 2 and at_end, calls
    assert all(k not in recent for k, recent in during), during
    assert len({k for k, _ in during}) == len(during) and sorted(at_end) == recon.fmap.keyframes
    assert sorted(made_again[n_made:]) == recon.fmap.keyframes  # none skipped for want of the network's depth
    assert all(k in recon.fmap for k, _ in calls) and not recon._stale
    m = from_first_keyframe(poses, scene.truth)
    assert_keyframe_depth(recon.keyframe_states(), scene, m["scale"], coverage=0.5, error=0.05)


def test_a_revisit_adds_no_keyframe_to_the_map_and_moves_no_pose():
    """The camera jumps back to the sweep's middle and goes over it again (relocalised into the
    same map): the second pass's keyframes are nodes of the graph, but those that see what an
    older keyframe saw add no pointmap, so the map grows by far less than with every keyframe
    added (``revisit_baseline = 0``, ``revisit_matches = 0``); the poses are the same either way."""
    import test_frontend

    scene, windows, view = test_frontend.looped_room(second_from=12)
    truth = scene.truth[view]
    n = len(scene)
    on, recon = run_loop("geometric", windows, truth, cut=n)
    off, every = run_loop("geometric", windows, truth, cut=n, frontend={"revisit_baseline": 0.0, "revisit_matches": 0.0})
    assert recon.geo.odometry.counts["relocalised"] == 1
    assert recon.counts["revisits"] >= 3 and every.counts["revisits"] == 0
    assert set(recon.keyframes) == set(every.keyframes) == set(every.fmap.keyframes)
    assert len(recon.fmap.keyframes) == len(recon.keyframes) - recon.counts["revisits"]
    added = len(every.fmap) - len(recon.fmap)
    assert added > 0.2 * len(every.fmap), (len(recon.fmap), len(every.fmap))
    np.testing.assert_allclose(trajectory(on), trajectory(off), atol=1e-9)


def test_revisits_seen_again_are_culled_so_the_graph_stops_growing():
    """The camera goes over the sweep's second half again and again: from the third pass on,
    each revisit sees the view of the previous pass's revisit, which is then culled once the
    odometry no longer adjusts it (``cull_revisits = 1``: one at a time). The graph, the
    odometry and the places keep as many keyframes after six passes as after four, where
    without culling they grow with every pass; the map keeps the same keyframes, and the written
    trajectory (each window on its keyframe, a culled one's windows moved onto the keyframe
    after it) is the one without culling, within 0.5 % of the path."""
    import test_frontend
    from event3r_stream.runner import placed_rows, window_anchors

    def written(poses, recon) -> np.ndarray:
        rows = tum_rows([p.t_s for p in poses], trajectory(poses))
        anchors = window_anchors(poses)
        assert all(kf in recon.graph for kf, _ in anchors.values())
        return placed_rows(rows, anchors, recon.keyframe_poses())

    kept = {}
    for passes in (4, 6):
        scene, windows, view = test_frontend.looped_room(second_from=12, passes=passes)
        poses, recon = run_loop("geometric", windows, scene.truth[view], cut=len(scene), frontend={"cull_revisits": 1})
        odo = recon.geo.odometry
        culled = [c[0] for p in poses for c in p.culled]
        assert culled and not set(culled) & (set(odo.keyframes) | set(recon.graph.keyframes))
        assert sorted(recon.keyframes) == sorted(odo.keyframes) == recon.graph.keyframes
        assert len(recon.geo.places) == len(odo.keyframes)
        with pytest.raises(ValueError, match="cannot be culled"):  # the bundle adjustment's
            odo.cull([max(odo.keyframes)])
        kept[passes] = len(recon.keyframes)
    off, every = run_loop("geometric", windows, scene.truth[view], cut=len(scene), frontend={"cull_revisits": 0})
    assert kept[6] <= kept[4] < len(every.keyframes) - 10, (kept, len(every.keyframes))
    assert set(recon.fmap.keyframes) == set(every.fmap.keyframes)
    path = float(np.sum(np.linalg.norm(np.diff(trajectory(off)[:, :3, 3], axis=0), axis=1)))
    assert np.abs(written(poses, recon)[:, 1:4] - written(off, every)[:, 1:4]).max() < 5e-3 * path


def test_a_view_seen_before_adds_no_pointmap_though_no_pose_says_so():
    """The camera jumps back to the sweep's middle, and no earlier map is recognised geometrically
    (relocalisation asks for more PnP inliers than there are tracks): a new map starts where the
    prediction puts it, away from the first pass's keyframes, so no pose makes its keyframes
    revisits. Their views match the first pass's keyframes' tracks over the whole image, so most
    add no pointmap (``revisit_matches``): fewer than half of them add one, and the map grows by
    under 60 % of what it grows with the rule off, where every one of them adds a copy of the room
    beside it (over a quarter of the first pass's cells; the young map's first keyframes, whose
    landmarks few keyframes saw yet, cover fewer pixels than its later ones). The poses are the
    same either way, and the first pass alone, which sees each view once, has no such revisit."""
    import test_frontend

    scene, windows, view = test_frontend.looped_room(second_from=12)
    truth = scene.truth[view]
    n = len(scene)
    unplaced = {"relocalise": {"min_inliers": 10_000}}
    on, recon = run_loop("geometric", windows, truth, cut=n, frontend=unplaced)
    off, every = run_loop("geometric", windows, truth, cut=n, frontend={**unplaced, "revisit_matches": 0.0})
    odo = recon.geo.odometry
    assert odo.counts["relocalised"] == odo.counts["merged"] == 0 and odo.map_start > 0, odo.counts
    second = [k for k in recon.keyframes if k >= odo.map_start]
    assert every.counts["revisits"] == 0 and recon.counts["revisits"] >= max(len(second) // 2, 2), (recon.counts, second)
    np.testing.assert_allclose(trajectory(on), trajectory(off), atol=1e-9)
    _, first = run_loop("geometric", windows[:n], truth[:n])
    assert first.counts["revisits"] == 0 and set(first.fmap.keyframes) == set(first.keyframes)
    assert set(second) <= set(every.fmap.keyframes)
    assert len(set(second) & set(recon.fmap.keyframes)) < 0.5 * len(second), (second, sorted(recon.fmap.keyframes))
    grown, grown_every = len(recon.fmap) - len(first.fmap), len(every.fmap) - len(first.fmap)
    assert grown_every > 0.25 * len(first.fmap) and grown < 0.6 * grown_every, (len(first.fmap), grown, grown_every)


def test_a_young_map_merged_into_an_old_one_takes_its_graph_nodes_and_pointmaps_along():
    """The odometry moves a young map into the first one (``test_frontend``'s merge scene): the
    loop moves the young keyframes' graph nodes by the same similarity, measures their factors
    again and re-fuses their pointmaps there, so the windows after the merge are where the
    first pass put the same views and each map keyframe is fused at its graph pose."""
    import test_frontend

    scene, windows, view = test_frontend.looped_room(second_from=0, first_from=16)
    first = len(scene) - 16
    poses, recon = run_loop("geometric", windows, scene.truth[view], cut=first)
    odo = recon.geo.odometry
    assert odo.counts["merged"] == 1
    young = [k for k in recon.keyframes if k >= odo.map_start]
    assert len(young) >= 4
    err, later = test_frontend.same_views(poses, view, first)
    path = float(np.sum(np.linalg.norm(np.diff(trajectory(poses[:first])[:, :3, 3], axis=0), axis=1)))
    assert len(later) >= 15 and np.median(err) < 0.03 * path, (err / path).round(4)
    for k in recon.fmap.keyframes:
        S = recon.graph.pose(k)
        assert np.linalg.norm(recon.fmap.keyframe(k)[2].t - S.t) < 0.01 * path, k


def test_a_pause_through_the_loop_is_counted_as_predicted():
    """Four windows without events in the fused loop: their frames are blank, so the windows are
    PREDICTED at the last pose (the odometry holds it) and counted so; afterwards the loop tracks
    on without a reset and the trajectory stays within 2% of the path."""
    scene, windows, empty = fs.paused_scene()
    poses, recon = run_loop("geometric", windows, scene.truth)
    statuses = [p.status for p in poses]
    assert [statuses[k] for k in empty] == [PREDICTED] * len(empty)
    assert recon.counts[PREDICTED] == len(empty)
    for k in empty:
        np.testing.assert_allclose(poses[k].T_wc, poses[empty[0] - 1].T_wc, atol=1e-9)
    assert statuses[empty[0] - 1] in (KEYFRAME, TRACKED)
    # the scene did not change: tracking picks up against the same map, no reset
    assert set(statuses[empty[-1] + 1:]) <= {KEYFRAME, TRACKED}, statuses
    assert recon.counts[RESET] == 0
    m = from_first_keyframe(poses, scene.truth)
    assert m["ate_rmse"] < 0.02 * m["path_length"], m


def test_a_textureless_window_through_the_loop_is_counted_and_tracking_resumes():
    """A constant frame in the middle of the sweep: the loop raises nothing, counts the window
    (PREDICTED or RESET) and tracks again afterwards."""
    scene, windows = fs.room_event_scene()
    W, H = fs.EVENT_SIZE
    poses, recon = run_loop("both", windows, scene.truth, frames={20: np.full((H, W), 77, np.uint8)})
    statuses = [p.status for p in poses]
    assert statuses[20] in (PREDICTED, RESET)
    assert recon.counts[PREDICTED] + recon.counts[RESET] >= 1
    assert all(np.isfinite(p.T_wc).all() for p in poses)
    assert set(statuses[-5:]) <= {KEYFRAME, TRACKED}, statuses


# --- Event3R beside the geometry ----------------------------------------------------------------


def test_an_oracle_network_is_trusted_more_than_a_wrong_one():
    """With the network on (mode "both"), each new keyframe gets Event3R factors to the previous
    ``covisibility`` keyframes. An oracle's factors agree with the geometry: their learned noise
    scale is small, far smaller than a wrong network's (whose residuals are many times its stated
    sigmas), its depth's learned error is the floor where the wrong one's is not and its shape is
    taken between the landmarks (``network_depth_share``), the trajectory
    from the first keyframe on stays under 1% of the path length, the stored keyframe depth on the
    room's walls."""
    scene, _ = fs.room_event_scene()
    oracle_poses, oracle = room_run("both")
    wrong_poses, wrong = room_run("both", wrong=True)
    for recon in (oracle, wrong):
        assert isinstance(recon.net, NetworkSource)
        n_kf = len(recon.keyframes)
        assert len(recon._factors["network"]) >= n_kf - 2  # (a few pairs may be refused)
        assert recon.net.model.pairs >= n_kf
    s_oracle, s_wrong = oracle.weights.scale("network"), wrong.weights.scale("network")
    assert s_oracle < 1.0 and s_wrong > 3.0 and s_wrong > 5 * s_oracle, (s_oracle, s_wrong)
    m = from_first_keyframe(oracle_poses, scene.truth)
    assert m["ate_rmse"] < 0.01 * m["path_length"], m
    assert oracle.summary()["noise_scale"]["network"] == pytest.approx(s_oracle, abs=1e-4)
    # and the depth: the oracle's matches the landmarks (its learned error is the floor), the wrong one's does not
    floor = densify.DensifyConfig().min_network_sigma
    assert oracle.summary()["network_depth_sigma"] == pytest.approx(floor)
    assert wrong.summary()["network_depth_sigma"] > 3 * floor
    assert oracle.summary()["network_depth_share"] >= 0.75  # its shape carries the depth between landmarks
    # the keyframe depth (Event3R's, brought to the landmarks' scale) is the room's, up to the
    # trajectory's one global scale, and dense
    assert_keyframe_depth(oracle.keyframe_states(), scene, m["scale"], coverage=0.9, error=0.03)


def test_a_wrong_network_loses_to_the_geometry():
    """A confident, self-consistent and wrong network (mode "both") barely moves the trajectory:
    its factors are robust and down-weighted by the scale learned from their residuals, so the
    poses stay within 1.5% of the path of the geometric-only loop's (both Sim(3)-aligned) and the
    ATE from the first keyframe on under 1%, within 0.75% of the geometric loop's."""
    scene, _ = fs.room_event_scene()
    geo_poses, _ = room_run("geometric")
    wrong_poses, wrong = room_run("both", wrong=True)
    m = from_first_keyframe(wrong_poses, scene.truth)
    assert m["ate_rmse"] < 0.01 * m["path_length"], m
    g = from_first_keyframe(geo_poses, scene.truth)
    assert m["ate_rmse"] < g["ate_rmse"] + 0.0075 * g["path_length"], (m, g)
    # both aligned onto the truth (each loop has its own monocular scale): the same trajectory
    diff = np.linalg.norm(aligned_positions(wrong_poses, scene.truth) - aligned_positions(geo_poses, scene.truth),
                          axis=1)
    assert diff.max() < 0.015 * g["path_length"], (diff.max(), g["path_length"])
    # the residuals say why: the network's chi-square is many times what its sigmas predict
    poses = wrong.graph.poses()
    chi_net = [wrong.graph.factor_chi2(fid, poses) * s ** 2 for fid, s in wrong._factors["network"].items()]
    chi_geo = [wrong.graph.factor_chi2(fid, poses) * s ** 2 for fid, s in wrong._factors["geometric"].items()]
    assert np.median(chi_net) > 10 * max(np.median(chi_geo), 1.0), (np.median(chi_net), np.median(chi_geo))


# --- the graph and its weights -----------------------------------------------------------------

GEO_SIGMAS = np.array([0.003] * 3 + [0.005] * 3 + [0.02])
NET_SIGMAS = np.array([0.01] * 7)
N_KF = 10


def keyframe_chain(seed: int = 0):
    """True keyframe poses along a 1 m sweep and noisy geometric relative poses between them."""
    rng = np.random.default_rng(seed)
    S = [Sim3.from_pose(T, 1.0) for T in fs.smooth_trajectory(N_KF, span=1.0)]
    geo = []
    for k in range(N_KF - 1):
        r = S[k].inverse() @ S[k + 1]
        geo.append(Sim3(so3_exp(rng.normal(size=3) * 0.003) @ r.R, r.t + rng.normal(size=3) * 0.005, 1.0))
    return S, geo


WRONG = Sim3.from_pose(fs.pose([0.2, 0.05, 0.0], yaw=np.radians(10.0)), 1.1)  # what the wrong network adds


def graph(S, geo, network: list[tuple[int, int]] = (), robust: bool = True, net_scale: float = 1.0):
    """The geometric chain and wrong "network" factors ``(a, b)`` (robust as FusedReconstruction
    adds them, or Gaussian), keyframe by keyframe like the loop. Returns the graph and the
    network factors' ids."""
    g = PoseGraph()
    g.add_keyframe(0, S[0])
    pose, ids = S[0], []
    for k in range(N_KF - 1):
        pose = pose @ geo[k]
        g.add_keyframe(k + 1, pose)
        g.add_between(k, k + 1, geo[k], GEO_SIGMAS)
        for a, b in network:
            if b == k + 1:
                ids.append(g.add_between(a, b, (S[a].inverse() @ S[b]) @ WRONG, NET_SIGMAS * net_scale, loop=robust))
        g.update()
    return g, ids


def pull(g, reference: dict[int, Sim3]) -> tuple[float, float]:
    """The largest position (world units) and rotation (degrees) difference from ``reference``."""
    P = g.poses()
    return (max(float(np.linalg.norm(P[k].t - reference[k].t)) for k in P),
            max(fs.rotation_deg(P[k].R, reference[k].R) for k in P))


def test_a_wrong_robust_network_factor_loses_to_consistent_geometric_factors():
    """One wrong "network" factor (10 degrees and 0.2 m off, sigmas like a confident network's)
    between keyframes 2 and 6 of a chain of consistent geometric factors: under the robust
    kernel FusedReconstruction gives network factors, the optimised poses stay near the geometric
    ones (4 cm and 0.2 degrees on a 1 m path), several times nearer than the same factor taken as
    Gaussian would leave them; its residual stays large (it is not satisfied)."""
    S, geo = keyframe_chain()
    reference = graph(S, geo)[0].poses()
    robust, ids = graph(S, geo, [(2, 6)], robust=True)
    gaussian, _ = graph(S, geo, [(2, 6)], robust=False)
    (dr, ar), (dg, ag) = pull(robust, reference), pull(gaussian, reference)
    assert dr < 0.06 and ar < 0.3, (dr, ar)
    assert dr < 0.4 * dg and ar < 0.2 * ag, (dr, dg, ar, ag)
    assert robust.factor_chi2(ids[0]) > 100


def test_learned_noise_scales_make_a_systematically_wrong_network_lose():
    """A network wrong in every pair (factors to the two previous keyframes, all biased alike)
    pulls even robust factors off at its stated sigmas; the chi-square of its residuals against
    the optimised graph gives SourceWeights a scale near 10, the geometric factors one near 1, and
    with the network's sigmas times that scale the poses stay near the geometric ones."""
    S, geo = keyframe_chain()
    reference = graph(S, geo)[0].poses()
    pairs = [(a, b) for b in range(1, N_KF) for a in (b - 1, b - 2) if a >= 0]
    g, ids = graph(S, geo, pairs)
    at_stated = pull(g, reference)
    poses = g.poses()
    weights = SourceWeights()
    net_scale = weights.observe("network", [g.factor_chi2(f, poses) for f in ids])
    geo_ids = [f for f in g.factor_ids() if f not in ids]
    geo_scale = weights.observe("geometric", [g.factor_chi2(f, poses) for f in geo_ids])
    assert net_scale > 5 and geo_scale < 2.5, (net_scale, geo_scale)
    reweighted = pull(graph(S, geo, pairs, net_scale=net_scale)[0], reference)
    assert reweighted[0] < 0.05 and reweighted[1] < 0.2, reweighted
    assert reweighted[0] < 0.3 * at_stated[0], (reweighted, at_stated)


# --- keyframe depth from landmarks and the network --------------------------------------------


def depth_scene(seed: int = 0, n_landmarks: int = 80):
    """True depth of a room view on a 64x48 grid, a network depth at 0.4 times the scale with a
    20% bump over one region, and landmarks (true depth, 1% noise) at random pixels, some in
    the bump, none in the top right corner."""
    rng = np.random.default_rng(seed)
    W, H = 64, 48
    K = synthetic.pinhole(W, H, 50.0)
    truth = synthetic.room_pointmap(fs.pose([0.3, 0.0, -0.5], yaw=np.radians(30)), K, W, H)[..., 2]
    v, u = np.mgrid[0:H, 0:W]
    bump = 0.2 * np.exp(-((u - 20) ** 2 + (v - 24) ** 2) / (2 * 6.0 ** 2))
    net = 0.4 * truth * (1 + bump)
    uv = np.stack([rng.uniform(0, W - 1, 3 * n_landmarks), rng.uniform(0, H - 1, 3 * n_landmarks)], axis=1)
    uv = uv[~((uv[:, 0] > 36) & (uv[:, 1] < 20))][:n_landmarks]  # none in the top right corner
    iu, iv = np.rint(uv).astype(int).T
    z = truth[iv, iu] * (1 + 0.01 * rng.normal(size=n_landmarks))
    return truth, net, uv, z, bump


def test_correct_depth_brings_the_network_to_the_landmarks_scale_and_weighs_it_by_its_error():
    """``densify.correct_depth``: the network's depth is brought to the landmarks' scale (the
    median ratio) and fused with them by precision, its error learned from its residuals at the
    landmarks. A network right but for its scale and a bump is trusted: dense, the landmarks'
    depth near them, the rescaled network far from them. A network whose depth is noise (50%) is
    not: the landmarks' depth near them, nothing where it alone would speak; its learned error is
    the noise's."""
    truth, net, uv, z, bump = depth_scene()
    rel = lambda d: np.abs(d / truth - 1)  # noqa: E731
    H, W = truth.shape
    v, u = np.mgrid[0:H, 0:W]
    dist = np.min(np.hypot(u[..., None] - uv[:, 0], v[..., None] - uv[:, 1]), axis=-1)
    near, far = dist < 2.0, dist > 2 * densify.DensifyConfig().sigma_px
    assert far.any()

    good = densify.correct_depth(net, uv, z)
    assert good.landmarks == len(z)
    assert good.scale == pytest.approx(1 / 0.4, rel=0.05)
    assert good.network_sigma < 0.03
    assert np.all(good.conf >= 1.0) and good.conf[near].mean() > good.conf[far].mean() + 1  # dense
    assert np.median(rel(good.depth)[near]) < 0.02 and rel(net)[near].min() > 0.5
    np.testing.assert_allclose(good.depth[far], good.scale * net[far], rtol=0.03)
    in_bump = bump > 0.1  # the landmarks pull the bump towards their depth
    assert np.median(rel(good.depth)[near & in_bump]) < 0.9 * np.median(rel(good.scale * net)[near & in_bump])

    noise = np.exp(0.5 * np.random.default_rng(1).normal(size=truth.shape))
    bad = densify.correct_depth(0.4 * truth * noise, uv, z)
    assert bad.network_sigma == pytest.approx(0.5, rel=0.15)
    assert np.median(rel(bad.depth)[near]) < 0.03 and np.median(rel(bad.scale * 0.4 * truth * noise)[near]) > 0.2
    alone = dist > 3 * densify.DensifyConfig().sigma_px  # the network alone: no better than a constant
    assert alone.sum() > 20 and np.all(bad.conf[alone] == 0) and np.isnan(bad.depth[alone]).all()


def test_a_landmark_triangulated_near_infinity_does_not_paint_its_region():
    """A few landmarks at 100x the scene's depth (too little parallax) are dropped by the robust
    gate: the depth around them stays the scene's, from the landmarks alone and corrected."""
    truth, net, uv, z, _ = depth_scene()
    z = z.copy()
    z[:3] *= 100.0
    iu, iv = np.rint(uv[:3]).astype(int).T
    for out in (densify.landmark_depth(truth.shape, uv, z), densify.correct_depth(net, uv, z)):
        assert out.landmarks == len(z) - 3
        np.testing.assert_allclose(out.depth[iv, iu], truth[iv, iu], rtol=0.3)


def test_a_near_object_seen_by_few_landmarks_keeps_its_depth():
    """A box five times nearer than the room fills the bottom left quarter of the view and holds 10
    of the 62 landmarks: a gate on the landmarks' spread would take them for outliers and paint the
    box at the room's depth. Within ``max_ratio`` of the median they stay, and the box's depth is
    theirs, from the landmarks alone and corrected (the network here is 50% noise, and knows no box)."""
    truth, _, uv, z, _ = depth_scene()
    net = 0.4 * truth * np.exp(0.5 * np.random.default_rng(1).normal(size=truth.shape))
    box = np.zeros(truth.shape, bool)
    box[22:, :30] = True
    near = float(np.median(truth)) / 5.0
    rng = np.random.default_rng(3)
    inside = np.stack([rng.uniform(2, 26, 10), rng.uniform(25, 46, 10)], axis=1)
    uv = np.concatenate([uv[~box[np.rint(uv[:, 1]).astype(int), np.rint(uv[:, 0]).astype(int)]], inside])
    iu, iv = np.rint(uv).astype(int).T
    z = np.where(box, near, truth)[iv, iu] * (1 + 0.01 * rng.normal(size=len(uv)))
    core = np.zeros_like(box)
    core[32:42, 6:20] = True
    for out in (densify.landmark_depth(truth.shape, uv, z), densify.correct_depth(net, uv, z)):
        assert out.landmarks == len(z) == 62
        assert np.median(np.abs(out.depth[core] / near - 1)) < 0.1


def test_a_landmark_measured_from_little_parallax_counts_for_less():
    """Each landmark of the scene has a twin at its pixel 60% too far, triangulated from half a
    degree where the good ones had 30 (``log_depth_sigma``: a pixel's ray error over the angle, at
    least ``landmark_sigma``). Counted alike, the twins pull the depth near the landmarks a quarter
    off, from the landmarks alone and corrected (the network here is 50% noise); weighted by their
    errors, the depth stays within a few per cent of the truth."""
    truth, _, uv, z, _ = depth_scene()
    net = 0.4 * truth * np.exp(0.5 * np.random.default_rng(1).normal(size=truth.shape))
    uv2, z2 = np.concatenate([uv, uv]), np.concatenate([z, 1.6 * z])
    parallax = np.radians(np.r_[np.full(len(z), 30.0), np.full(len(z), 0.5)])
    sigma = densify.log_depth_sigma(parallax, 50.0)
    assert sigma[0] == densify.DensifyConfig().landmark_sigma and sigma[-1] == pytest.approx(0.02 / np.radians(0.5))
    iu, iv = np.rint(uv).astype(int).T
    rel = lambda d: float(np.median(np.abs(d[iv, iu] / truth[iv, iu] - 1)))  # noqa: E731
    for fuse in (lambda s: densify.landmark_depth(truth.shape, uv2, z2, sigma=s),
                 lambda s: densify.correct_depth(net, uv2, z2, sigma=s)):
        assert rel(fuse(None).depth) > 0.15 and rel(fuse(sigma).depth) < 0.03


def test_a_landmark_only_two_keyframes_saw_counts_for_less():
    """The same twins, 60% too far, now measured from the same parallax as the good landmarks but
    seen by two keyframes where the good ones were seen by four: ``unverified_factor`` doubles
    their log-depth error (a wrong track's two rays still meet; a third view would have caught
    it), so they weigh a quarter as much and the depth near the landmarks is pulled a tenth off
    instead of a quarter."""
    truth, _, uv, z, _ = depth_scene()
    uv2, z2 = np.concatenate([uv, uv]), np.concatenate([z, 1.6 * z])
    parallax = np.full(len(z2), np.radians(30.0))
    views = np.r_[np.full(len(z), 4), np.full(len(z), 2)]
    plain = densify.log_depth_sigma(parallax, 50.0)
    sigma = densify.log_depth_sigma(parallax, 50.0, views=views)
    factor = densify.DensifyConfig().unverified_factor
    np.testing.assert_array_equal(sigma, np.where(views < 3, factor, 1.0) * plain)
    iu, iv = np.rint(uv).astype(int).T
    rel = lambda d: float(np.median(np.abs(d[iv, iu] / truth[iv, iu] - 1)))  # noqa: E731
    assert rel(densify.landmark_depth(truth.shape, uv2, z2, sigma=plain).depth) > 0.2
    assert rel(densify.landmark_depth(truth.shape, uv2, z2, sigma=sigma).depth) < 0.12


def test_a_network_measured_on_few_landmarks_is_weighted_at_its_error_bound():
    """A network whose error (log-depth noise) is 0.9 times a constant depth's: measured on 200
    landmarks it is known to be better and fills every pixel. Measured on 15 it is as good by its
    residuals, but ``network_sigma_z`` standard errors above them it is not: the pixels where it
    alone would speak, far from the landmarks, are left empty (with the bound off, they are filled).
    (The gate on the network alone, ``network_alone_ratio``, is opened here: it has its own test.)"""
    H, W = depth_scene()[0].shape
    v, u = np.mgrid[0:H, 0:W]
    config = densify.DensifyConfig(network_alone_ratio=1.0)
    for n, dense in ((200, True), (15, False)):
        truth, _, uv, z, _ = depth_scene(n_landmarks=n)
        spread = float(np.std(np.log(z)))
        net = 0.4 * truth * np.exp(0.9 * spread * np.random.default_rng(1).normal(size=truth.shape))
        out = densify.correct_depth(net, uv, z, config)
        assert out.network_sigma < spread
        plain = densify.correct_depth(net, uv, z, replace(config, network_sigma_z=0.0))
        assert np.isfinite(plain.depth).all() and plain.network_sigma == out.network_sigma
        assert np.isfinite(out.depth).all() == dense
        if not dense:
            dist = np.min(np.hypot(u[..., None] - uv[:, 0], v[..., None] - uv[:, 1]), axis=-1)
            empty = np.isnan(out.depth)
            assert empty.mean() > 0.05 and dist[empty].min() > dist[~empty].mean()


def test_between_landmarks_a_network_that_knows_the_shape_is_corrected_by_their_residuals():
    """Between landmarks the kernel spreads a blend of their own depth and the network's corrected
    by their residuals, its share picked per keyframe by leave-one-out at the landmarks. A network
    with the scene's shape, off by a smooth 30 % tilt across the view, takes most of it, and between
    the landmarks (3 to 8 px from the nearest) errs under 0.75 times as much as the landmarks' depth
    spread alone. Networks that know nothing of the scene (smooth random layouts, or noise) take a
    quarter at most."""
    truth, _, uv, z, _ = depth_scene(n_landmarks=40)
    H, W = truth.shape
    v, u = np.mgrid[0:H, 0:W]
    dist = np.min(np.hypot(u[..., None] - uv[:, 0], v[..., None] - uv[:, 1]), axis=-1)
    between = (dist > 3) & (dist < 8)
    shaped = 0.4 * truth * np.exp(0.3 * u / W)
    out = densify.correct_depth(shaped, uv, z)
    alone = densify.correct_depth(shaped, uv, z, densify.DensifyConfig(residual_shares=(0.0,)))
    assert out.residual_share >= 0.5 and alone.residual_share == 0.0
    both = between & np.isfinite(out.depth) & np.isfinite(alone.depth)
    assert both.sum() > 0.9 * between.sum()
    rel = lambda d: float(np.median(np.abs(d[both] / truth[both] - 1)))  # noqa: E731
    assert rel(out.depth) < 0.75 * rel(alone.depth)
    for seed in range(4):
        field = gaussian_filter(np.random.default_rng(seed).normal(size=truth.shape), 8.0)
        layout = 0.4 * float(np.median(truth)) * np.exp(0.5 * field / np.abs(field).max())
        assert densify.correct_depth(layout, uv, z).residual_share <= 0.25
    noise = 0.4 * truth * np.exp(0.5 * np.random.default_rng(1).normal(size=truth.shape))
    assert densify.correct_depth(noise, uv, z).residual_share <= 0.25


def test_the_network_alone_where_no_landmark_is_near_must_be_well_under_a_constant():
    """Where no landmark is near (the scene's top right corner, their kernel count under
    ``min_weight``) the network's error is not measured, and a network's largest errors are on the
    blank surfaces between landmarks: its depth is kept there only where its error bound is under
    ``network_alone_ratio`` of a constant depth's. A network at 0.8 of the landmarks' log-depth
    spread by its residuals leaves those pixels empty (and fills them with the ratio at 1); one at
    a twentieth fills them."""
    truth, _, uv, z, _ = depth_scene(n_landmarks=200)
    alone = densify._kernel_sums(truth.shape, uv, densify.DensifyConfig().sigma_px)[0] < densify.DensifyConfig().min_weight
    assert alone.sum() > 50
    spread = float(np.std(np.log(z)))
    noise = np.random.default_rng(1).normal(size=truth.shape)
    weak = 0.4 * truth * np.exp(0.8 * spread * noise)
    out = densify.correct_depth(weak, uv, z)
    assert np.isnan(out.depth[alone]).all() and np.all(out.conf[alone] == 0) and np.isfinite(out.depth[~alone]).all()
    opened = densify.correct_depth(weak, uv, z, densify.DensifyConfig(network_alone_ratio=1.0))
    assert np.isfinite(opened.depth).all()
    good = densify.correct_depth(0.4 * truth * np.exp(0.05 * spread * noise), uv, z)
    assert np.isfinite(good.depth).all()


def test_correct_depth_with_too_few_landmarks_leaves_the_scale_unmeasured():
    """Fewer than ``min_landmarks`` usable landmarks (here 4, and landmarks with invalid depth that
    do not count): the scale is NaN and the network depth is returned as it is, for the caller to
    chain the scale from elsewhere; invalid network pixels are NaN with confidence 0."""
    truth, net, uv, z, _ = depth_scene(n_landmarks=8)
    uv = uv.copy()
    uv[:4] = [[30.0, 20.0], [40.0, 30.0], [10.0, 40.0], [50.0, 10.0]]
    z = z.copy()
    z[4:] = [np.nan, -1.0, 0.0, np.inf]
    net = net.copy()
    net[0, :5] = [np.nan, 0.0, -2.0, np.inf, 1.0]
    out = densify.correct_depth(net, uv, z)
    assert np.isnan(out.scale) and out.landmarks == 4
    ok = np.isfinite(net) & (net > 0)
    np.testing.assert_array_equal(out.depth[ok], net[ok])
    assert np.isnan(out.depth[~ok]).all() and np.all(out.conf[~ok] == 0) and np.all(out.conf[ok] == 1)
    pts, conf = densify.to_pointmap(out, synthetic.pinhole(64, 48, 50.0))
    assert pts.shape == (48, 64, 3) and np.isnan(pts[0, 0]).all() and conf[0, 0] == 0


# --- assembly ------------------------------------------------------------------------------------


def test_the_frontend_mode_picks_the_loop():
    """``[frontend] mode``: "network" is the Event3R-only loop, "geometric" the fused loop
    without the network, "both" (the default) with it; anything else is refused by name."""
    scene, _ = fs.room_event_scene()
    cam, predictor = fs.event_camera(), model(scene.truth)
    assert FusedConfig.from_dict({}).mode == "both"
    _, recon = build_reconstruction({"frontend": {"mode": "network"}}, cam, predictor)
    assert isinstance(recon, Reconstruction)
    geometric = {"frontend": {"mode": "geometric", "odometry": {"min_tracks": 20}}}
    vox, recon = build_reconstruction(geometric, cam, predictor)
    assert isinstance(recon, FusedReconstruction) and recon.net is None
    assert recon.geo.odometry.config.min_tracks == 20
    assert recon.size == fs.GRID_SIZE and np.allclose(recon.K, vox.grid_camera.K)
    _, recon = build_reconstruction({}, cam, predictor)
    assert isinstance(recon, FusedReconstruction) and isinstance(recon.net, NetworkSource)
    assert recon.config.mode == "both"
    with pytest.raises(ValueError, match="mode"):
        FusedConfig.from_dict({"frontend": {"mode": "optical"}})


def test_the_frontend_package_is_shipped():
    """Every package under ``event3r_stream/`` is in ``pyproject.toml``'s explicit package list,
    or a wheel (a non-editable install) lacks it and ``import event3r_stream.fused`` fails."""
    project = tomllib.loads((REPO / "pyproject.toml").read_text())
    listed = set(project["tool"]["setuptools"]["packages"])
    found = {"event3r_stream." + ".".join(p.parent.relative_to(REPO / "event3r_stream").parts)
             for p in (REPO / "event3r_stream").rglob("__init__.py") if p.parent != REPO / "event3r_stream"}
    found = {re.sub(r"\.$", "", f) for f in found}
    missing = sorted(found - listed)
    assert not missing, missing


def test_the_written_trajectory_follows_the_optimised_keyframes():
    """Every window measured against a keyframe carries its anchor (keyframe, T_kc), so the runner
    writes it on the keyframe's final optimised pose; the windows placed before the odometry
    initialised are revised onto the motion between the first two keyframes, each anchored on the
    nearer of the two. Placed that way the
    trajectory is at least as good as the poses as they streamed out, and the revised early
    windows move with the camera instead of standing at the origin."""
    scene, _ = fs.room_event_scene()
    poses, recon = room_run("geometric")
    final = recon.keyframe_poses()
    anchors = {p.index: p.anchor for p in poses if p.anchor is not None}
    k0 = [p.status for p in poses].index(KEYFRAME)
    revised = {i: (kf, T) for p in poses for i, kf, T in p.revised if i < k0}
    placed_again = {i: kf for p in poses for i, kf, _ in p.revised if i >= k0}
    assert set(range(k0, len(poses))) <= set(anchors)  # from the init keyframe on, every window
    assert revised  # the earlier windows, placed when the odometry initialised
    # later, the tracked windows placed again on the adjusted landmarks, on the keyframe they were tracked on
    tracked = {p.index for p in poses if p.status == TRACKED and p.index >= k0}
    assert placed_again and set(placed_again) <= tracked
    assert all(kf == anchors[i][0] for i, kf in placed_again.items())
    first, second = sorted(final)[:2]
    t0, t1 = recon.keyframes[first], recon.keyframes[second]
    assert all(kf == (first if DT * i - t0 <= t1 - DT * i else second) for i, (kf, _) in revised.items())
    anchors.update({i: (kf, T) for p in poses for i, kf, T in p.revised})
    placed = trajectory(poses).copy()
    for i, (kf, T_kc) in anchors.items():
        placed[i] = (final[kf] @ Sim3(T_kc[:3, :3], T_kc[:3, 3], 1.0)).T_wc
    stamps = DT * np.arange(len(poses))
    streamed, written = fs.ate(scene.truth, trajectory(poses), stamps), fs.ate(scene.truth, placed, stamps)
    assert written["ate_rmse"] <= streamed["ate_rmse"] + 0.002 * streamed["path_length"], (written, streamed)
    assert written["ate_rmse"] < 0.02 * written["path_length"], written
    early = sorted(revised)  # they move now (the rotation-only poses stood at the origin)
    assert np.ptp(placed[early, :3, 3], axis=0).max() > 0.2 * np.ptp(scene.truth[early, :3, 3], axis=0).max()
    # and each keeps the turn it was measured with, not one interpolated between the keyframes
    streamed = trajectory(poses)[:, :3, :3]
    pairs = [(a, b) for a, b in zip(early[:-1], early[1:]) if revised[a][0] == revised[b][0]]
    assert pairs
    for a, b in pairs:
        kept, measured = placed[a, :3, :3].T @ placed[b, :3, :3], streamed[a].T @ streamed[b]
        assert np.linalg.norm(so3_log(kept.T @ measured)) < 1e-6, (a, b)


def test_windows_before_a_restarted_reference_move_back_along_the_first_motion():
    """The first three windows show noise, so the odometry's reference starts again once the room
    comes into view and the map's first keyframe is later. The windows measured by rotation
    only before that keyframe are placed back along the map's first motion (the camera moved
    meanwhile), for ``max_carry_s`` at most, instead of standing where the reference began."""
    scene, windows = fs.room_event_scene()
    W, H = fs.EVENT_SIZE
    noise = cv2.GaussianBlur(np.random.default_rng(0).integers(0, 255, (H, W)).astype(np.uint8), (0, 0), 1.0)
    poses, recon = run_loop("geometric", windows, scene.truth, frames={k: noise for k in range(3)})
    final = recon.keyframe_poses()
    first = min(final)
    k0 = round(recon.keyframes[first] / DT)  # the window that became the first keyframe
    carry = recon.geo.config.odometry.max_carry_s
    early = [i for i in range(k0) if DT * (k0 - i) <= carry]
    revised = {i: (kf, T) for p in poses for i, kf, T in p.revised}
    assert early and set(early) <= set(revised), (k0, sorted(revised))

    def placed(kf: int, T_kc: np.ndarray) -> np.ndarray:
        return (final[kf] @ Sim3(T_kc[:3, :3], T_kc[:3, 3], 1.0)).T_wc[:3, 3]

    later = [p for p in poses if p.anchor is not None]  # the estimate onto the truth, from these
    S = umeyama(np.stack([placed(*p.anchor) for p in later]), scene.truth[[p.index for p in later], :3, 3])
    for i in early:
        moved = np.linalg.norm(scene.truth[i, :3, 3] - scene.truth[k0, :3, 3])
        err = np.linalg.norm(S.apply(placed(*revised[i])) - scene.truth[i, :3, 3])
        assert err < 0.5 * moved, (i, err, moved)
