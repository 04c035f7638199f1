"""The per-window loop of ``event3r_stream.mapping``'s docstring, on a simulated camera circling a room."""

import numpy as np
from evo.core import metrics
from evo.core.trajectory import PoseTrajectory3D

from event3r_stream.mapping import geometry, synthetic
from event3r_stream.mapping.fusion import FusionConfig, FusionMap
from event3r_stream.mapping.keyframes import Covisibility, KeyframePolicy
from event3r_stream.mapping.loop_closure import LoopConfig, LoopDetector
from event3r_stream.mapping.motion import MotionModel
from event3r_stream.mapping.posegraph import PoseGraph
from event3r_stream.mapping.sim3 import Sim3

W, H, F = 32, 24, 26.0
K = synthetic.pinhole(W, H, F)
N = 96  # windows: one full circle and a quarter more
DT = 0.05
T = synthetic.loop_trajectory(80)[np.arange(N) % 80]
ANGLE = 2 * np.pi * (np.arange(N) % 80) / 80


def ate(est: list[np.ndarray], ref: list[np.ndarray]) -> float:
    stamps = np.arange(len(ref), dtype=float)
    r = PoseTrajectory3D(poses_se3=ref, timestamps=stamps)
    e = PoseTrajectory3D(poses_se3=est, timestamps=stamps)
    e.align(r, correct_scale=True)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((r, e))
    return float(ape.get_statistic(metrics.StatisticsType.rmse))


def test_streaming_loop_tracks_closes_the_loop_and_fuses() -> None:
    rng = np.random.default_rng(0)

    def model(i: int, j: int) -> tuple[geometry.PairOutput, geometry.PairOutput]:
        """The pair model on windows i and j, each order in its own arbitrary scale."""
        return synthetic.pair_outputs(T[i], T[j], K, W, H, rng, rel_noise=0.004,
                                      scales=tuple(rng.uniform(0.7, 1.4, 2)))

    def descriptor(i: int) -> np.ndarray:
        m = np.arange(1, 5)
        return np.concatenate([np.cos(m * ANGLE[i]), np.sin(m * ANGLE[i])]) + rng.normal(size=8) * 0.02

    graph, motion, policy = PoseGraph(), MotionModel(), KeyframePolicy()
    covis, loops = Covisibility(window=2), LoopDetector(LoopConfig(exclude_recent=5))
    fmap = FusionMap(FusionConfig(voxel_size=0.05))
    window_of: dict[int, int] = {}  # keyframe id -> the window it was made from
    first, _ = model(0, 1)
    graph.add_keyframe(0, Sim3.from_pose(T[0]))
    graph.update()
    fmap.add_keyframe(0, first.pts1, first.conf1, graph.pose(0))
    covis.add(0)
    loops.add(0, descriptor(0))
    window_of[0] = 0
    motion.reset(0.0, T[0])
    kf, closures, trajectory, seen = 0, [], [T[0]], 0

    for w in range(1, N):
        t = w * DT
        ab, ba = model(window_of[kf], w)
        stored = {k: fmap.keyframe(k)[0] for k in (kf,)}
        rel = geometry.keyframe_relative(ab, ba, pts_a=stored[kf])
        S_ww = graph.pose(kf) @ rel.S
        motion.predict(t)
        gate = motion.update(S_ww.T_wc, max(rel.sigmas[3] * S_ww.s, 0.01), max(rel.sigmas[0], 0.01))
        assert not gate.lost
        trajectory.append(S_ww.T_wc if gate.accepted else motion.pose())
        if not gate.accepted:
            continue
        new, _ = policy.decide(rel, geometry.overlap_fraction(ab.pts2, ab.conf2, K, (W, H)))
        if new:
            n = max(window_of) + 1
            window_of[n] = w
            graph.add_keyframe(n, S_ww)
            for other in covis.add(n):
                if other == kf:
                    graph.add_between(kf, n, rel)
                else:
                    graph.add_between(other, n, geometry.keyframe_relative(
                        *model(window_of[other], w), fmap.keyframe(other)[0], ba.pts1))

            def verify(c: int) -> geometry.RelativePose:
                return geometry.keyframe_relative(*model(w, window_of[c]), ba.pts1, fmap.keyframe(c)[0])

            for c in loops.detect(n, descriptor(w), verify):
                graph.add_loop(n, c.match, c.relative)
                covis.link(n, c.match)
                closures.append((n, c.match))
            moved = graph.update()
            assert graph.reject_inconsistent_loops() == []
            fmap.add_keyframe(n, ba.pts1, ba.conf1, graph.pose(n))
            fmap.set_poses({k: graph.pose(k) for k in moved})
            kf = n
        else:
            s = geometry.scale_between(ab.pts1, stored[kf], (ab.conf1 >= 1.5).astype(float))
            fmap.update_keyframe(kf, s * ab.pts1, ab.conf1)
        d = fmap.delta(seen)
        assert not d.full and d.version == fmap.version
        seen = d.version

    assert closures, "the camera came back to the start: a loop closure is expected"
    assert all(window_of[a] >= 80 and window_of[b] < 20 for a, b in closures)
    kfs = sorted(window_of)
    assert 8 <= len(kfs) <= 60
    poses = graph.poses()
    err = ate([poses[k].T_wc for k in kfs], [T[window_of[k]] for k in kfs])
    extent = 1.5  # the circle's radius
    assert err < 0.05 * extent
    assert ate(trajectory, list(T)) < 0.1 * extent
    # the fused map lies on the walls of the room (after alignment the scale is the graph's)
    _, pts, _ = fmap.points()
    S_align = geometry.umeyama(np.stack([poses[k].t for k in kfs]), np.stack([T[window_of[k]][:3, 3] for k in kfs]))
    world = S_align.apply(pts.astype(np.float64))
    dist = np.min(np.abs(np.abs(world) - np.array([3.0, 1.5, 3.0])), axis=1)
    assert np.median(dist) < 0.05
