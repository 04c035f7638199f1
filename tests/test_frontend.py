"""The geometric front end on synthetic data with known truth: ``mapping.tracks.FeatureTracker``,
``mapping.odometry.Odometry``, ``mapping.bundle.bundle_adjust``,
``event3r_stream.frontend.geometric.GeometricSource`` and ``frontend.weights.SourceWeights``.

The odometry is fed directly with the pixels of a random point cloud (ids = point indices, 0.3 px
noise); the source with event windows of the same kind of scene (``tests/frontend_scenes.py``:
every visible point projected at 20 times inside the window, a few events around each), so that
the real event frames, corners and KLT run. Trajectories are Sim(3)-aligned to the truth with
``metrics.trajectory_metrics`` (evo) and judged against their path length.
"""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.stats import chi2

import frontend_scenes as fs
from event3r_stream.camera import Camera
from event3r_stream.frontend.geometric import GeometricConfig, GeometricSource, Sparse, WindowFrames
from event3r_stream.fused import FusedConfig
from event3r_stream.frontend.weights import SourceWeights, WeightsConfig
from event3r_stream.mapping import synthetic
from event3r_stream.mapping.geometry import umeyama
from event3r_stream.mapping.bundle import Observations, bundle_adjust, reprojection_errors
from event3r_stream.events import Events
from event3r_stream.mapping.odometry import (HELD, INIT, KEYFRAME, LOST, MERGED, RELOCALISED, ROTATION, TRACKED,
                                             Odometry, OdometryConfig, _bearings, triangulate)
from event3r_stream.mapping.places import PlaceMatch, PlacesConfig
from event3r_stream.mapping.sim3 import Sim3, so3_exp
from event3r_stream.mapping.tracks import FeatureTracker
from event3r_stream.windowing import EventWindow

W, H, F = 320, 240, 250.0  # the odometry-level camera
K = synthetic.pinhole(W, H, F)
N = 40
DT = 0.05
STAMPS = DT * np.arange(N)
MOVING = (TRACKED, KEYFRAME)


def run_odometry(T: np.ndarray, X: np.ndarray, seed: int, odo: Odometry | None = None, t0: float = 0.0):
    """Feed ``Odometry.step`` the tracks of ``X`` seen from each pose of ``T`` (0.3 px noise),
    window k at ``t0 + k DT``. Returns the results and the odometry."""
    rng = np.random.default_rng(seed + 100)
    odo = Odometry(K) if odo is None else odo
    results = []
    for k, Tk in enumerate(T):
        ids, uv = fs.tracks(Tk, X, K, W, H, rng, noise_px=0.3)
        results.append(odo.step(t0 + DT * k, ids, uv))
    return results, odo


def poses_of(results) -> np.ndarray:
    return np.stack([r.T_wc for r in results])


def first_keyframe(statuses) -> int:
    return list(statuses).index(KEYFRAME)


def initial_pair_problem(seed: int = 0, direction_error_deg: float = 5.0):
    """The initial pair's bundle adjustment: windows 0 and 4 of the sweep, points triangulated
    from noisy tracks with the second keyframe's baseline turned by ``direction_error_deg``."""
    rng = np.random.default_rng(seed)
    X = fs.cloud(300, seed=seed)
    T = fs.smooth_trajectory(N, span=1.0)
    ia, p0 = fs.tracks(T[0], X, K, W, H, rng)
    ib, p1 = fs.tracks(T[4], X, K, W, H, rng)
    common, a, b = np.intersect1d(ia, ib, return_indices=True)
    truth = np.linalg.inv(T[0]) @ T[4]
    guess = truth.copy()
    guess[:3, 3] = so3_exp(np.array([0.0, 0.0, np.radians(direction_error_deg)])) @ truth[:3, 3]
    Xg, _ = triangulate(np.eye(4), guess, _bearings(p0[a], K), _bearings(p1[b], K))
    obs = Observations(np.r_[np.zeros(len(common), int), np.ones(len(common), int)], np.r_[common, common],
                       np.r_[p0[a], p1[b]])
    return {0: np.eye(4), 1: guess}, {int(j): x for j, x in zip(common, Xg)}, obs, truth


def check_accuracy(ok: bool, what) -> None:
    """Assert an accuracy ``ok``, saying what was measured when it fails."""
    assert ok, what


def assert_ate_within(m: dict, share: float) -> None:
    """ATE under ``share`` of the path length (see :func:`check_accuracy`)."""
    check_accuracy(m["ate_rmse"] < share * m["path_length"],
                   f"ATE {m['ate_rmse'] / m['path_length']:.2%} of the path ({m})")


# --- the odometry on pixel tracks -------------------------------------------------------------


@pytest.mark.parametrize("seed", range(6))
def test_odometry_recovers_a_simulated_trajectory(seed):
    """400 random points at 2-5 m, a 1 m sweep with yaw and pitch over 40 windows (2.5 cm and
    ~0.3 degrees a window), tracks with 0.3 px noise: the odometry initialises within the first
    windows, never loses track and its trajectory (every window, those placed by rotation alone
    before the initialisation included) is within 2% of the path length after Sim(3) alignment."""
    X = fs.cloud(400, seed=seed)
    T = fs.smooth_trajectory(N, span=1.0)
    results, odo = run_odometry(T, X, seed)
    statuses = [r.status for r in results]
    assert statuses[0] == INIT
    assert first_keyframe(statuses) <= 8, statuses
    assert odo.counts[LOST] == 0 and odo.counts[HELD] == 0, odo.counts
    assert all(s in MOVING for s in statuses[first_keyframe(statuses):]), statuses
    m = fs.ate(T, poses_of(results), STAMPS)
    assert_ate_within(m, 0.02)
    rot = max(fs.rotation_deg(T[0][:3, :3].T @ Tk[:3, :3], r.T_wc[:3, :3]) for Tk, r in zip(T, results))
    check_accuracy(m["rpe_rot_deg_rmse"] < 0.35 and rot < 1.5,
                   f"rotation: RPE {m['rpe_rot_deg_rmse']:.2f} deg, worst window {rot:.2f} deg")


def test_the_final_bundle_adjustment_brings_back_keyframes_the_window_left_behind():
    """``Odometry.refine`` (the stream's end) adjusts the map's keyframes together: the keyframes
    older than the window, knocked 2 cm off their place (1 % of a 2 m sweep), come back within a
    fifth of that, held by the landmarks they saw; the first (the gauge) stays; those knocked
    are among the keyframes it reports moved."""
    X = fs.cloud(400, seed=0)
    T = fs.smooth_trajectory(2 * N, span=2.0)
    _, odo = run_odometry(T, X, 0)
    ids = sorted(odo.keyframes)
    old = ids[2:-odo.config.window]
    assert len(old) >= 2, ids
    place = {k: odo.keyframes[k].T_wc[:3, 3].copy() for k in ids}
    rng = np.random.default_rng(1)
    for k in old:
        odo.keyframes[k].T_wc[:3, 3] += rng.normal(0.0, 0.02 / np.sqrt(3), 3)
    knocked = np.array([np.linalg.norm(odo.keyframes[k].T_wc[:3, 3] - place[k]) for k in old])
    moved = odo.refine()
    back = np.array([np.linalg.norm(odo.keyframes[k].T_wc[:3, 3] - place[k]) for k in old])
    assert set(old) <= set(moved) and ids[0] not in moved
    assert np.all(back < 0.2 * knocked), (knocked, back)


@pytest.mark.parametrize("seed", range(3))
def test_tracked_windows_placed_again_on_the_adjusted_landmarks_come_nearer_the_truth(seed):
    """A 2 m sweep tracked to 1 px: each tracked window is placed again once (by the keyframe
    steps, as the local adjustment leaves its keyframe behind, and at the stream's end), and,
    each hung on its keyframe's final pose as the files do, the windows placed again are nearer
    the truth (RMS, Sim(3) alignment of the keyframes) than as tracked, by 7 % at least (10-12 %
    on these seeds). Off (``replace_windows = false``) none is."""
    X = fs.cloud(400, seed=seed)
    T = fs.smooth_trajectory(2 * N, span=2.0)

    def run(config: OdometryConfig):
        rng = np.random.default_rng(seed + 100)
        odo, tracked, placed = Odometry(K, config), {}, {}
        for k, Tk in enumerate(T):
            r = odo.step(DT * k, *fs.tracks(Tk, X, K, W, H, rng, noise_px=1.0))
            if r.status == TRACKED:
                tracked[k] = (r.keyframe, odo.relative_sim(r.keyframe, r.T_wc))
            for t, kf, T_wc in r.replaced:
                assert round(t / DT) not in placed
                placed[round(t / DT)] = (kf, odo.relative_sim(kf, T_wc))
        odo.refine()
        for t, kf, T_wc in odo.replace_windows(final=True):
            assert round(t / DT) not in placed
            placed[round(t / DT)] = (kf, odo.relative_sim(kf, T_wc))
        return odo, tracked, placed

    odo, tracked, placed = run(OdometryConfig())
    assert sorted(placed) == sorted(tracked) and len(tracked) > N // 2

    def positions(hung: dict) -> np.ndarray:
        return np.stack([(Sim3.from_pose(odo.keyframes[k].T_wc, odo.keyframes[k].unit) @ S).T_wc[:3, 3]
                         for k, S in (hung[i] for i in sorted(tracked))])

    kfs = sorted(odo.keyframes)
    S = umeyama(np.stack([odo.keyframes[k].T_wc[:3, 3] for k in kfs]),
                T[[round(odo.keyframes[k].t_s / DT) for k in kfs], :3, 3])
    truth = T[sorted(tracked), :3, 3]
    err = {name: float(np.sqrt(np.mean(np.sum((S.apply(positions(hung)) - truth) ** 2, axis=1))))
           for name, hung in (("tracked", tracked), ("placed again", placed))}
    check_accuracy(err["placed again"] < 0.93 * err["tracked"], err)
    _, tracked_off, placed_off = run(OdometryConfig(replace_windows=False))
    assert tracked_off and not placed_off


def test_bundle_adjustment_with_a_scale_anchor_refines_the_initial_pair():
    """The initial pair's bundle adjustment (one keyframe fixed, the scale kept by a range factor
    between the two) must refine the second keyframe: here its baseline direction starts 5
    degrees off (median reprojection error 0.33 px over 0.3 px noise) and the adjustment should
    bring it back near the noise floor, keeping the baseline's length."""
    poses, points, obs, truth = initial_pair_problem()
    before = np.median(reprojection_errors(poses, points, obs, K))
    refined, pts = bundle_adjust(poses, points, obs, K, {0}, scale_anchor=(0, 1))
    after = np.median(reprojection_errors(refined, pts, obs, K))
    t = refined[1][:3, 3]
    angle = np.degrees(np.arccos(t @ truth[:3, 3] / np.linalg.norm(t) / np.linalg.norm(truth[:3, 3])))
    np.testing.assert_array_equal(refined[0], poses[0])
    assert np.linalg.norm(t) == pytest.approx(np.linalg.norm(poses[1][:3, 3]), rel=1e-3)  # the anchor keeps the scale
    assert after < 0.6 * before and after < 0.2, (before, after)
    assert angle < 2.0, angle


def test_a_measured_rotation_holds_the_initial_pairs_turn():
    """The initial pair with its second keyframe also turned 1 degree off: a rotation term (the
    gyro's turn between the two, held at 0.01 degrees) brings the pair's relative rotation to
    the measured one, which the observations alone leave where the noisy points let it be."""
    poses, points, obs, truth = initial_pair_problem(seed=2)
    poses[1][:3, :3] = poses[1][:3, :3] @ so3_exp(np.radians([0.0, 1.0, 0.0]))
    off = {}
    for name, rotations in (("alone", ()), ("with the turn", [(0, 1, truth[:3, :3], np.radians(0.01))])):
        refined, _ = bundle_adjust(poses, points, obs, K, {0}, scale_anchor=(0, 1), rotations=rotations)
        off[name] = fs.rotation_deg(truth[:3, :3], refined[1][:3, :3])
    assert off["with the turn"] < 0.03 and off["with the turn"] < 0.2 * off["alone"], off


def test_bundle_adjustment_with_two_fixed_keyframes_refines_the_others():
    """The gauge by two fixed keyframes: a perturbed third and fourth keyframe and noisy points
    are refined to the observations (reprojection error at the noise floor)."""
    rng = np.random.default_rng(1)
    X = fs.cloud(200, seed=1)
    T = fs.smooth_trajectory(4, span=0.3)
    kf, lm, uv = [], [], []
    for k, Tk in enumerate(T):
        ids, p = fs.tracks(Tk, X, K, W, H, rng, noise_px=0.3)
        kf += [k] * len(ids)
        lm += ids.tolist()
        uv.append(p)
    obs = Observations(np.array(kf), np.array(lm), np.concatenate(uv))
    points = {int(j): X[j] + rng.normal(size=3) * 0.02 for j in np.unique(obs.lm)}
    poses = {k: T[k].copy() for k in range(4)}
    for k in (2, 3):
        poses[k][:3, :3] = poses[k][:3, :3] @ so3_exp(rng.normal(size=3) * 0.005)
        poses[k][:3, 3] += rng.normal(size=3) * 0.01
    refined, pts = bundle_adjust(poses, points, obs, K, {0, 1})
    err = reprojection_errors(refined, pts, obs, K)
    assert np.median(err) < 0.35, np.median(err)
    for k in (0, 1):
        np.testing.assert_array_equal(refined[k], poses[k])
    for k in (2, 3):
        assert np.linalg.norm(refined[k][:3, 3] - T[k][:3, 3]) < 0.006


def test_pure_rotation_gives_the_rotation_and_no_translation():
    """A camera turning on the spot (15 degrees of yaw, 4 of pitch over 30 windows) in front of
    points at 2-5 m: every window is placed by rotation alone (no essential matrix is forced
    through the degenerate motion), the rotation is right and no translation is invented."""
    X = fs.cloud(400, seed=4)
    T = fs.rotation_trajectory(30)
    results, odo = run_odometry(T, X, seed=4)
    statuses = {r.status for r in results}
    assert statuses <= {INIT, ROTATION}, statuses
    assert not odo.landmarks and not odo.keyframes
    for r, Tk in zip(results, T):
        assert fs.rotation_deg(T[0][:3, :3].T @ Tk[:3, :3], r.T_wc[:3, :3]) < 0.2
        # the unit would be the scene depth: positions stay at the origin
        assert np.linalg.norm(r.T_wc[:3, 3]) < 1e-3 * 3.5


def test_a_window_with_too_few_tracks_keeps_the_last_pose():
    """A pause (no events: no tracks, or fewer than ``min_tracks``) is no measurement: those
    windows are HELD at exactly the last pose, counted, and tracking goes on after the pause
    (the camera did not move meanwhile)."""
    X = fs.cloud(400, seed=11)
    T = fs.smooth_trajectory(N, span=1.0)
    results, odo = run_odometry(T[:20], X, seed=11)
    assert results[-1].status in MOVING
    last = odo.pose
    held = []
    ids, uv = fs.tracks(T[19], X, K, W, H)
    for i, (hi, huv) in enumerate([(ids[:0], uv[:0]), (ids[:5], uv[:5]), (ids[:14], uv[:14])]):
        held.append(odo.step(DT * (20 + i), hi, huv))
    assert [r.status for r in held] == [HELD] * 3
    for r in held:
        np.testing.assert_array_equal(r.T_wc, last)
        assert r.inliers == 0 and len(r.outliers) == 0
    assert odo.counts[HELD] == 3
    # the camera stood still during the pause: the trajectory resumes where it stopped
    resumed, _ = run_odometry(T[19:], X, seed=12, odo=odo, t0=DT * 23)
    assert all(r.status in MOVING for r in resumed), [r.status for r in resumed]
    est = np.concatenate([poses_of(results), poses_of(resumed)[1:]])
    k0 = first_keyframe([r.status for r in results])
    assert_ate_within(fs.ate(T[k0:], est[k0:], STAMPS[k0:]), 0.02)


def test_wrong_tracks_are_rejected_and_reported():
    """30% of the points' tracks jump to random pixel positions for five windows (tracks that
    slid onto other corners): nearly all those that were landmarks are reported in ``outliers``
    at once, hardly any right one is, the poses of those windows and the next stay those of the
    same run without wrong tracks, and the run goes on tracking. As the tracker would, every
    reported track is dropped: its point comes back under a new id."""
    X = fs.cloud(400, seed=11)
    T = fs.smooth_trajectory(N, span=1.0)
    corrupted = range(15, 20)
    wrong_points = np.random.default_rng(7).choice(len(X), int(0.3 * len(X)), replace=False)
    bad_rng = np.random.default_rng(8)
    clean, _ = run_odometry(T, X, seed=11)

    odo = Odometry(K)
    rng = np.random.default_rng(11 + 100)  # the same noise as the clean run
    track_id = np.arange(len(X))  # point -> its current track id
    next_id = len(X)
    results, caught, missed = [], 0, 0
    for k, Tk in enumerate(T):
        points, uv = fs.tracks(Tk, X, K, W, H, rng, noise_px=0.3)
        wrong = np.isin(points, wrong_points) & (k in corrupted)
        uv = uv.copy()
        uv[wrong] = bad_rng.uniform([0, 0], [W, H], (wrong.sum(), 2))
        ids = track_id[points]
        landmarks = set(odo.landmarks)
        r = odo.step(DT * k, ids, uv)
        results.append(r)
        assert r.status in MOVING or k < 5, (k, r.status)
        if k in corrupted:
            bad = {int(j) for j in ids[wrong]} & landmarks
            good = {int(j) for j in ids[~wrong]} & landmarks
            out = set(r.outliers.tolist())
            caught += len(bad & out)
            missed += len(bad - out)
            assert len(out & good) < 0.03 * len(good), (k, len(out & good), len(good))
            assert out <= landmarks  # only landmarks are judged
        for j in r.outliers:  # the tracker drops them; the corner is re-detected later as a new track
            track_id[track_id == j] = next_id
            next_id += 1
    assert caught + missed > 60  # the corruption did hit landmarks
    assert caught >= 0.9 * (caught + missed), (caught, missed)
    m = fs.ate(T, poses_of(clean), STAMPS)
    unit = m["path_length"] / m["scale"]  # the path length in the odometry's units
    diff = np.linalg.norm(poses_of(results)[:, :3, 3] - poses_of(clean)[:, :3, 3], axis=1)
    assert diff[15:25].max() < 0.02 * unit, diff[15:25] / unit
    assert max(fs.rotation_deg(results[k].T_wc[:3, :3], clean[k].T_wc[:3, :3]) for k in range(15, 25)) < 0.3
    # losing 30% of the landmarks at once costs accuracy later on (new tracks, new landmarks)
    check_accuracy(fs.ate(T, poses_of(results), STAMPS)["ate_rmse"] < 0.05 * m["path_length"],
                   f"ATE after the wrong tracks {fs.ate(T, poses_of(results), STAMPS)}")


# --- the tracker on event frames ---------------------------------------------------------------


def angle_deg(X: np.ndarray, T_a: np.ndarray, T_b: np.ndarray) -> float:
    """The angle at point ``X`` between the rays from two camera centres."""
    a, b = X - T_a[:3, 3], X - T_b[:3, 3]
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


def test_tracks_born_between_keyframes_are_triangulated_at_the_next():
    """Points come into view one by one between keyframes (their tracks start at a tracked
    window, which no keyframe saw): at the next keyframe each is triangulated from where its
    track began, and lands where the point is (within 3% of its distance, against the map's
    other landmarks)."""
    X = fs.cloud(500, seed=5)
    T = fs.smooth_trajectory(N, span=1.0)
    born = np.random.default_rng(5).integers(0, N // 2, len(X))
    born[:150] = 0  # enough points from the start for the initialisation
    rng = np.random.default_rng(105)
    odo = Odometry(K, OdometryConfig(keyframe_parallax_px=30.0))  # keyframes far apart: tracks are born between
    first_seen: dict[int, int] = {}
    fresh, placed = [], []
    for k, Tk in enumerate(T):
        ids, uv = fs.tracks(Tk, X, K, W, H, rng, noise_px=0.3)
        keep = born[ids] <= k
        ids, uv = ids[keep], uv[keep]
        for j in ids.tolist():
            first_seen.setdefault(j, k)
        previous = max(odo.keyframes, default=None)
        r = odo.step(DT * k, ids, uv)
        if r.new_keyframe is None or previous is None or r.status != KEYFRAME or not odo.initialized:
            continue
        t_prev = odo.keyframes[previous].t_s
        # born after the previous keyframe, seen from far enough apart for the angle a landmark needs
        between = [j for j in ids.tolist() if DT * first_seen[j] > t_prev + 1e-9
                   and angle_deg(X[j], T[first_seen[j]], Tk) > 1.25 * odo.config.first_seen_angle_deg]
        fresh += between
        placed += [j for j in between if j in odo.landmarks]
    assert len(fresh) > 30, len(fresh)
    assert len(placed) > 0.8 * len(fresh), (len(placed), len(fresh))
    # the map is up to a similarity: align its other landmarks with the truth, then judge these
    others = [j for j in odo.landmarks if j not in set(placed)]
    S = umeyama(np.stack([odo.landmarks[j] for j in others]), X[others])
    err = [np.linalg.norm(S.apply(odo.landmarks[j]) - X[j]) / np.linalg.norm(X[j] - T[first_seen[j]][:3, 3])
           for j in placed if j in odo.landmarks]
    check_accuracy(np.median(err) < 0.03, f"median point error {np.median(err):.3f} of the depth")


def test_a_keyframe_adjustment_that_rescales_the_map_is_undone():
    """A bundle adjustment that leaves the map three times bigger (what new landmarks that agree
    with a bad pose do to it) is undone: the keyframes keep their poses and the map its depth,
    the rejection is counted, and tracking goes on."""
    X = fs.cloud(400, seed=3)
    T = fs.smooth_trajectory(N, span=1.0)
    results, odo = run_odometry(T[:20], X, seed=3)
    assert odo.initialized
    real = odo._local_bundle

    def rescaling(n, **kw):
        moved = real(n, **kw)
        c = odo.keyframes[n].T_wc[:3, 3].copy()
        for j in odo.landmarks:
            odo.landmarks[j] = c + 3.0 * (odo.landmarks[j] - c)
        for k in odo._window(n):
            odo.keyframes[k].T_wc[:3, 3] = c + 3.0 * (odo.keyframes[k].T_wc[:3, 3] - c)
        return moved

    depth_before = odo._median_depth(max(odo.keyframes))
    odo._local_bundle = rescaling
    more, _ = run_odometry(T[20:], X, seed=4, odo=odo, t0=20 * DT)
    made = [r for r in more if r.status == KEYFRAME]
    assert made and odo.rejected_bundles == len(made)
    assert all(r.status in MOVING for r in more)
    assert 0.8 < odo._median_depth(max(odo.keyframes)) / depth_before < 1.25
    assert odo.summary()["rejected_bundles"] == len(made)


def test_after_a_lost_track_the_pose_moves_on_while_the_map_starts_again():
    """Every track is replaced at once mid-sweep (PnP has no landmark: LOST). While the new map
    waits for parallax its windows get their rotation, and their position moves on at the
    velocity of the last keyframes instead of stopping where tracking was lost."""
    X = fs.cloud(400, seed=9)
    T = fs.smooth_trajectory(N, span=1.0)
    lost_at = 20
    config = OdometryConfig(init_parallax_px=4.0, max_carry_s=0.3)  # a re-initialisation of a few windows
    rng = np.random.default_rng(109)
    odo = Odometry(K, config)
    results = []
    for k, Tk in enumerate(T):
        ids, uv = fs.tracks(Tk, X, K, W, H, rng, noise_px=0.3)
        results.append(odo.step(DT * k, ids + (10_000 if k >= lost_at else 0), uv))
    statuses = [r.status for r in results]
    assert statuses[lost_at] == LOST, statuses
    waiting = [k for k in range(lost_at + 1, N) if statuses[k] == ROTATION]
    assert len(waiting) >= 2, statuses
    before = [k for k in range(lost_at) if statuses[k] in MOVING]
    S = umeyama(np.stack([results[k].T_wc[:3, 3] for k in before]), np.stack([T[k][:3, 3] for k in before]))
    for k in waiting:
        moved = np.linalg.norm(T[k][:3, 3] - T[lost_at][:3, 3])
        err = np.linalg.norm(S.apply(results[k].T_wc[:3, 3]) - T[k][:3, 3])
        if DT * (k - lost_at) <= config.max_carry_s:
            check_accuracy(err < 0.35 * moved, f"window {k}: {err:.3f} m off after {moved:.3f} m")


def test_a_pnp_pose_that_runs_away_is_lost_not_tracked():
    """A window whose tracks put the camera 200 scene depths behind where it was 50 ms before
    (landmarks that no longer agree with the map: a runaway scale) is LOST, not tracked there:
    the map starts again from the predicted pose instead of taking that jump."""
    X = fs.cloud(400, seed=5)
    T = fs.smooth_trajectory(N, span=1.0)
    results, odo = run_odometry(T[:20], X, seed=5)
    assert results[-1].status in MOVING
    far = T[20].copy()
    far[:3, 3] -= 200.0 * 3.5 * far[:3, 2]  # backwards along the optical axis: the points shrink to the centre
    ids, uv = fs.tracks(far, X, K, W, H, np.random.default_rng(5), noise_px=0.0)
    r = odo.step(DT * 20, ids, uv)
    assert r.status == LOST
    assert np.linalg.norm(r.T_wc[:3, 3] - results[-1].T_wc[:3, 3]) < 1.0


def test_a_map_that_starts_again_leaves_the_old_maps_keyframes_where_they_were():
    """After LOST the tracks live on, so the new map's landmarks carry ids that the old map's
    keyframes saw. Its bundle adjustment holds those keyframes where they are (their
    observations tie the new map to the old one) instead of moving them with the new map."""
    X = fs.cloud(400, seed=6)
    T = fs.smooth_trajectory(N, span=1.0)
    results, odo = run_odometry(T[:20], X, seed=6)
    old = {k: kf.T_wc.copy() for k, kf in odo.keyframes.items()}
    assert len(old) >= 3 and results[-1].status in MOVING
    config = odo.config
    odo.config = replace(config, max_speed_depths=1e-9)  # window 20's true pose taken for a runaway one:
    ids, uv = fs.tracks(T[20], X, K, W, H, np.random.default_rng(6), noise_px=0.3)
    assert odo.step(DT * 20, ids, uv).status == LOST  # every landmark retired, the tracks live on
    odo.config = config
    rest, _ = run_odometry(T[21:], X, seed=16, odo=odo, t0=DT * 21)
    for k, T_wc in old.items():
        np.testing.assert_allclose(odo.keyframes[k].T_wc, T_wc, atol=1e-12, err_msg=f"keyframe {k}")
    statuses = [r.status for r in rest]
    started = first_keyframe(statuses)
    assert all(s in MOVING for s in statuses[started:]), statuses  # the new map keeps its landmarks
    shared = set(odo.landmarks) & {int(j) for k in old for j in odo.keyframes[k].ids}
    assert len(shared) >= 20  # the old keyframes saw the new map's points: they were in its adjustment


def test_a_map_that_starts_again_is_pulled_towards_the_worlds_unit_depth():
    """Every track lost at once (a jump, as where the looped demo starts over): the new map shares
    nothing with the old, so its scale is the last keyframes' median depth pulled halfway (in log)
    to the world's unit (``restart_pull``). Over many restarts, each some percent off, the scale
    then stays near the unit instead of walking away (on the looped demo it fell to a thousandth
    of the unit in 90 restarts). Here the world's unit is made 4x the map's depth before the jump."""
    X = fs.cloud(400, seed=6)
    T = fs.smooth_trajectory(N, span=1.0)
    depth = {}
    for pull in (0.0, 0.5):
        _, odo = run_odometry(T[:20], X, seed=6, odo=Odometry(K, OdometryConfig(restart_pull=pull)))
        last = np.median([odo._median_depth(k) for k in list(odo.keyframes)[-2:]])
        odo._unit_depth = 4.0 * last
        rng = np.random.default_rng(16)
        statuses = []
        for k in range(20, N):  # the same points under new track ids: no landmark is tracked
            ids, uv = fs.tracks(T[k], X, K, W, H, rng, noise_px=0.3)
            statuses.append(odo.step(DT * k, ids + 100_000, uv).status)
        assert statuses[0] == LOST and KEYFRAME in statuses[1:], statuses
        first_new = min(k for k, kf in odo.keyframes.items() if kf.t_s > DT * 20.5)
        depth[pull] = odo._median_depth(first_new) / last
    # the same start, scaled: halfway (in log) to a unit 4x away is 2x what the last depth gives
    assert depth[0.5] / depth[0.0] == pytest.approx(2.0, rel=0.05), depth


def test_initialisation_tries_recent_windows_when_the_reference_loses_its_tracks():
    """Tracks that die fast (40% of them each window, as on a fast camera) and a camera that
    turns in place before it moves: when the parallax comes, the reference shares too few tracks
    to start a map from (yet enough to be kept). The two-view start is then tried from the
    recent windows too (``init_candidates``): the map starts at once, where from the reference
    alone it waits for the reference to be given up, and with the true motion."""
    X = fs.cloud(600, seed=4)
    turn = [fs.pose(np.zeros(3), yaw=np.radians(0.5 * k)) for k in range(6)]
    move = [fs.pose([0.075 * k, 0.0, 0.02 * k], yaw=np.radians(3.0)) for k in range(1, N - 5)]
    T = np.stack(turn + move)
    rng = np.random.default_rng(104)
    alive = np.arange(len(X))  # each point's current track id (a new one when its track dies)
    windows = []
    for k in range(N):
        dies = rng.random(len(X)) < 0.4
        alive[dies] = len(X) * (k + 1) + np.flatnonzero(dies)
        ids, uv = fs.tracks(T[k], X, K, W, H, rng, noise_px=0.3)
        windows.append((alive[ids], uv))
    first = {}
    for candidates in (0, 3):
        odo = Odometry(K, OdometryConfig(init_candidates=candidates))
        results = [odo.step(DT * k, *windows[k]) for k in range(N)]
        first[candidates] = first_keyframe([r.status for r in results])
    assert first[3] <= 8 and first[3] + 2 <= first[0], first
    assert odo.counts[LOST] == 0
    a, b = sorted(odo.keyframes)[:2]  # the map's start: its motion is the truth's
    ka, kb = (int(round(odo.keyframes[k].t_s / DT)) for k in (a, b))
    assert kb == first[3] and ka < kb
    rel, truth = (np.linalg.inv(P[ka]) @ P[kb] for P in (poses_of(results), T))
    cos = rel[:3, 3] @ truth[:3, 3] / np.linalg.norm(rel[:3, 3]) / np.linalg.norm(truth[:3, 3])
    assert cos > np.cos(np.radians(5.0)) and fs.rotation_deg(rel[:3, :3], truth[:3, :3]) < 0.3


def two_views(X: np.ndarray, T_a: np.ndarray, T_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The pixels (0.3 px noise) of the points of ``X`` that both poses see."""
    rng = np.random.default_rng(1)
    ia, pa = fs.tracks(T_a, X, K, W, H, rng)
    ib, pb = fs.tracks(T_b, X, K, W, H, rng)
    _, a, b = np.intersect1d(ia, ib, return_indices=True)
    return pa[a], pb[b]


def test_the_homography_is_chosen_for_a_floor_and_never_for_a_cloud_of_points():
    """ORB-SLAM's model selection at initialisation: on a floor seen from a camera pitched down
    the homography's score share is over ``homography_share``, on points spread in depth under
    it. A homography whose decomposition leaves two motions close is not used (the essential
    matrix then initialises, as the odometry does on the floor); seen from straight above, the
    floor's decomposition is unambiguous and gives the motion."""
    import cv2

    from event3r_stream.mapping.odometry import _homography_share

    rng = np.random.default_rng(3)
    floor = np.c_[rng.uniform(-3, 3, 600), np.full(600, 1.5), rng.uniform(1.0, 6.0, 600)]
    T = fs.smooth_trajectory(N, span=1.0)
    down = np.eye(4)
    down[:3, :3] = so3_exp(np.array([-np.radians(35.0), 0.0, 0.0]))
    share = OdometryConfig().homography_share
    for X, pitched, planar in ((floor, down, True), (fs.cloud(400, seed=3), np.eye(4), False)):
        for k in (4, 8, 12):
            p0, p1 = two_views(X, T[0] @ pitched, T[k] @ pitched)
            E, _ = cv2.findEssentialMat(p0, p1, K, method=cv2.RANSAC, prob=0.999, threshold=1.0)
            Hm, mask = cv2.findHomography(p0, p1, cv2.RANSAC, 1.0)
            got = _homography_share(Hm, E[:3], K, p0, p1)
            assert (got > share) == planar, (planar, k, got)
            if planar:  # the floor's two decompositions both put it in front: ambiguous
                assert Odometry(K)._homography_motion(Hm, mask.reshape(-1) > 0, np.eye(4), _bearings(p0, K), _bearings(p1, K)) is None
    results, odo = run_odometry([Tk @ down for Tk in T], floor, seed=3)
    assert odo.initialized and odo.counts[LOST] == 0
    # looking straight down at it the decomposition is not ambiguous, and it is the motion
    floor = np.c_[rng.uniform(-3, 3, 3000), np.full(3000, 1.5), rng.uniform(-1.0, 6.0, 3000)]
    down[:3, :3] = so3_exp(np.array([-np.radians(80.0), 0.0, 0.0]))
    p0, p1 = two_views(floor, T[0] @ down, T[8] @ down)
    Hm, mask = cv2.findHomography(p0, p1, cv2.RANSAC, 1.0)
    R, t, inliers = Odometry(K)._homography_motion(Hm, mask.reshape(-1) > 0, np.eye(4), _bearings(p0, K), _bearings(p1, K))
    truth = np.linalg.inv(T[8] @ down) @ (T[0] @ down)
    assert fs.rotation_deg(R, truth[:3, :3]) < 0.5 and inliers.sum() > 0.9 * len(p0)
    assert np.degrees(np.arccos(t @ truth[:3, 3] / np.linalg.norm(truth[:3, 3]))) < 2.0


def test_tracker_follows_the_moving_pattern_with_stable_ids():
    """On the event frames of the room scene, corners are tracked from window to window: a track
    keeps its id and stays on the scene point it started on (within 1-2 pixels over 15
    windows, 35 pixels of motion); bucketing spreads the tracks over the image."""
    scene, windows = fs.room_event_scene()
    src = GeometricSource(fs.event_camera())
    tracker = FeatureTracker()
    start = None
    for k in range(15):
        tr = tracker.track(src.frame(windows[k]))
        assert len(np.unique(tr.ids)) == len(tr)
        if start is None:
            z, uv = fs.project(scene.truth[0], scene.X, scene.K)
            vis = np.flatnonzero((z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < scene.width) & (uv[:, 1] >= 0)
                                 & (uv[:, 1] < scene.height))
            d, j = cKDTree(uv[vis]).query(tr.pts)
            start = dict(zip(tr.ids.tolist(), vis[j]))
            offset = dict(zip(tr.ids.tolist(), tr.pts - uv[vis[j]]))
            assert np.median(d) < 1.5 and len(tr) > 100
            assert tr.new.all()
            cells = np.unique((tr.pts[:, 1] // 24).astype(int) * 100 + (tr.pts[:, 0] // 24).astype(int))
            assert len(cells) > 0.6 * (scene.width // 24) * (scene.height // 24)
    kept = [i for i in tr.ids.tolist() if i in start]
    assert len(kept) > 0.5 * len(start)
    _, uv = fs.project(scene.truth[14], scene.X[[start[i] for i in kept]], scene.K)
    pos = dict(zip(tr.ids.tolist(), tr.pts))
    drift = np.linalg.norm(np.stack([pos[i] - offset[i] for i in kept]) - uv, axis=1)
    assert np.median(drift) < 1.5 and np.percentile(drift, 90) < 2.5, np.percentile(drift, [50, 90])


def test_tracker_on_blank_frames_has_no_tracks_and_drop_removes_ids():
    """An all-zero frame (no events) and a constant one (no texture) give no track and raise
    nothing; ``drop`` removes exactly the ids named (unknown ids ignored)."""
    scene, windows = fs.room_event_scene()
    src = GeometricSource(fs.event_camera())
    tracker = FeatureTracker()
    tr = tracker.track(src.frame(windows[0]))
    assert len(tr) > 50
    gone = tr.ids[:10]
    tracker.drop(np.r_[gone, 10_000])
    assert not np.isin(gone, tracker.tracks().ids).any() and len(tracker.tracks()) == len(tr) - 10
    assert tracker.stats["dropped"] == 10
    for blank in (np.zeros((scene.height, scene.width), np.uint8), np.full((scene.height, scene.width), 128, np.uint8)):
        assert len(tracker.track(blank)) == 0
    assert len(tracker.track(src.frame(windows[1]))) > 50  # and it detects afresh afterwards


def sliding_texture(width: int = 346, height: int = 260, reach: int = 200, seed: int = 0):
    """A blurred random texture and its views ``view(shift)``: the camera panned by ``shift``
    pixels to the left, so that every point moves ``shift`` pixels to the right."""
    rng = np.random.default_rng(seed)
    big = cv2.GaussianBlur((rng.random((height, width + reach)) * 255).astype(np.uint8), (0, 0), 1.5)
    big = cv2.normalize(big, None, 0, 255, cv2.NORM_MINMAX)
    return lambda shift: np.ascontiguousarray(big[:, reach - int(shift):reach - int(shift) + width])


def kept_right(start, tracks, shift: float, tol: float = 0.5) -> tuple[int, int]:
    """Of the tracks ``start`` whose point stays in view after ``shift``, how many ``tracks`` still
    hold, and how many of those are within ``tol`` pixels of where the point went."""
    pos = dict(zip(tracks.ids.tolist(), tracks.pts))
    in_view = [(j, p) for j, p in zip(start.ids.tolist(), start.pts) if p[0] + shift < 340]
    kept = [(j, p) for j, p in in_view if j in pos]
    right = [j for j, p in kept if np.linalg.norm(pos[j] - p - [shift, 0]) < tol]
    return len(kept), len(right)


def test_a_fast_motion_lost_in_one_step_is_followed_through_sub_frames():
    """A 60 px motion between two frames is more than KLT takes in one step (almost every track
    is lost, and the few that pass the forward-backward check are on the wrong texture);
    followed through three frames in between (15 px a step) every track in view is kept, where
    the texture went (within 0.5 px)."""
    view = sliding_texture()
    one = FeatureTracker()
    start = one.track(view(0))
    kept, right = kept_right(start, one.track(view(60)), 60)
    assert right <= 0.05 * len(start), (kept, right)
    steps = FeatureTracker()
    start = steps.track(view(0))
    for shift in (15, 30, 45):
        steps.follow(view(shift))
    kept, right = kept_right(start, steps.track(view(60)), 60)
    in_view = int(np.sum(start.pts[:, 0] + 60 < 340))
    assert right >= 0.95 * in_view and steps.stats["followed"] == 3, (right, in_view)


def test_the_source_tracks_through_sub_frames_only_while_one_step_loses_the_tracks():
    """``GeometricSource.observe`` on windows whose frames come with sub-frames: a camera whose
    texture moves 60 px a window loses its tracks in one step, so from the next window on they
    are followed through the sub-frames and stay on the texture; one that moves 3 px a window
    keeps them in one step and keeps none of the sub-frames' (tried once, on the second window,
    with no tracks before it to judge by). ``prepare`` makes as many sub-frames as the window's
    events fill (0.4 events per pixel each, 4 at most), from the second window on."""
    view = sliding_texture(reach=900)
    cam = Camera.pinhole(250.0, 250.0, 172.5, 129.5, 346, 260)
    for speed, used in ((60, True), (3, False)):
        src = GeometricSource(cam)
        start = None
        for k in range(6):
            shift = speed * (k + 1)
            subs = np.stack([view(shift - speed + speed * j / 4) for j in range(1, 5)])
            src.observe(0.05 * k, WindowFrames(view(shift), subs))
            if k == 1:
                start = src.tracker.tracks()
        assert (src.tracker.stats["stepped"] > 0) == used, src.tracker.stats
        if used:
            kept, right = kept_right(start, src.tracker.tracks(), 4 * speed, tol=1.0)
            assert right >= 0.8 * kept > 0, (kept, right)
    rng = np.random.default_rng(1)
    for per_pixel, n in ((2.0, 4), (1.0, 2), (0.5, None)):
        m = int(per_pixel * cam.width * cam.height)
        t = np.sort(rng.integers(0, 50_000, m))
        ev = Events.from_arrays(rng.integers(0, cam.width, m), rng.integers(0, cam.height, m), t, np.ones(m),
                                cam.width, cam.height)
        src = GeometricSource(cam)
        assert src.prepare(EventWindow(ev, 0, 50_000, 0)).steps is None  # no window before to step from
        later = EventWindow(Events(ev.x, ev.y, ev.t + 50_000, ev.p, ev.width, ev.height), 50_000, 50_000, 1)
        steps = src.prepare(later).steps
        assert (steps is None) if n is None else steps.shape == (n, cam.height, cam.width), per_pixel


# --- the geometric source on event windows -----------------------------------------------------


def run_source(windows, frames=None, source: GeometricSource | None = None, cut: int | None = None):
    """``GeometricSource.frame`` + ``observe`` over the windows (``frames[k]`` replaces a frame;
    the tracker forgets every track before window ``cut``)."""
    src = GeometricSource(fs.event_camera()) if source is None else source
    frames = frames or {}
    results, images = [], []
    for k, w in enumerate(windows):
        if k == cut:
            src.tracker.reset()
        img = src.frame(w)
        img = frames.get(k, img)
        images.append(img)
        results.append(src.observe(w.t_ref_s, img))
    return results, images, src


def test_geometric_source_tracks_the_event_scene():
    """Event frames -> corners and KLT -> odometry on the room scene (walls at 1.5-4 m, a 1 m
    sweep): the source initialises, never loses track and, from its initialisation on, its
    trajectory is within 2% of the path length. Between keyframes it states a rigid relative
    pose (scale 1, 7 positive sigmas) that matches the truth's direction."""
    scene, windows = fs.room_event_scene()
    results, images, src = run_source(windows)
    statuses = [r.status for r in results]
    k0 = first_keyframe(statuses)
    assert k0 <= 15, statuses
    assert all(s in MOVING for s in statuses[k0:]), statuses
    assert src.odometry.counts[LOST] == 0 and src.odometry.counts[HELD] == 0
    assert all(img.dtype == np.uint8 and img.shape == (scene.height, scene.width) for img in images)
    assert_ate_within(fs.ate(scene.truth[k0:], poses_of(results)[k0:], STAMPS[k0:]), 0.02)
    kfs = sorted(src.odometry.keyframes)
    assert len(kfs) >= 4
    times = {round(scene.t_ref_s(k), 6): k for k in range(len(scene))}
    for a, b in zip(kfs, kfs[1:]):
        S, sig = src.factor(a, b)
        assert S.s == 1.0 and sig.shape == (7,) and np.all(sig > 0)
        wa = times[round(src.odometry.keyframes[a].t_s, 6)]
        wb = times[round(src.odometry.keyframes[b].t_s, 6)]
        rel = np.linalg.inv(scene.truth[wa]) @ scene.truth[wb]
        cos = S.t @ rel[:3, 3] / np.linalg.norm(S.t) / np.linalg.norm(rel[:3, 3])
        assert cos > np.cos(np.radians(15)), (a, b, np.degrees(np.arccos(cos)))
        assert fs.rotation_deg(S.R, rel[:3, :3]) < 0.3
    grid = fs.event_camera().fit(*fs.GRID_SIZE)
    uv, z, parallax, views = src.landmarks(kfs[-1], grid)
    assert len(z) > 30 and np.all(z > 0) and np.isfinite(src.median_depth(kfs[-1]))
    # each was triangulated from half a degree at least (a map's start); views of a room stay under 30
    assert parallax.shape == z.shape and np.all(parallax > np.radians(0.49)) and np.all(parallax < np.radians(30))
    assert views.shape == z.shape and np.all(views >= 1)  # the keyframe saw each of its own
    assert uv[:, 0].min() > -1 and uv[:, 0].max() < fs.GRID_SIZE[0] and uv[:, 1].max() < fs.GRID_SIZE[1]


def test_a_keyframe_takes_the_landmarks_that_its_neighbours_saw():
    """On the room scene, tracks die and corners are found again under new ids, so a keyframe's
    own tracks miss landmarks that the keyframes beside it saw on the same walls. With ``near``
    those that project into its view are added after its own (which come first, unchanged), at
    their projections; their depths are the walls' (the room's true depth at those pixels, in
    the map's scale) as closely as its own landmarks', and each is measured from the angle its
    own observers saw it from."""
    scene, windows = fs.room_event_scene()
    _, _, src = run_source(windows)
    odo = src.odometry
    kfs = sorted(odo.keyframes)
    k = kfs[len(kfs) // 2]
    ids, uv, X = odo.keyframe_landmarks(k)
    ids_n, uv_n, X_n = odo.keyframe_landmarks(k, near=3)
    n = len(ids)
    np.testing.assert_array_equal(ids_n[:n], ids)
    np.testing.assert_array_equal(uv_n[:n], uv)
    np.testing.assert_array_equal(X_n[:n], X)
    assert len(ids_n) >= n + 20 and not np.isin(ids_n[n:], ids).any()
    assert np.all(X_n[n:, 2] > 0)
    times = {round(scene.t_ref_s(w), 6): w for w in range(len(scene))}
    W, H = fs.EVENT_SIZE
    depth = synthetic.room_pointmap(scene.truth[times[round(odo.keyframes[k].t_s, 6)]], src.K, W, H, fs.ROOM)[..., 2]
    inside = (uv_n[:, 0] > -0.5) & (uv_n[:, 0] < W - 0.5) & (uv_n[:, 1] > -0.5) & (uv_n[:, 1] < H - 0.5)
    px = np.rint(uv_n[inside]).astype(int)
    log_error = np.log(X_n[inside, 2]) - np.log(depth[px[:, 1], px[:, 0]])
    own = inside[:n].sum()
    log_error -= np.median(log_error[:own])  # the monocular map's scale
    assert inside[n:].sum() >= 10
    assert np.median(np.abs(log_error[own:])) < max(2 * np.median(np.abs(log_error[:own])), 0.01)
    parallax, views = odo.parallax(k, ids_n)
    assert np.all(parallax[n:] > np.radians(0.49)) and np.all(parallax < np.radians(30))
    assert np.all(views[:n] >= 1) and np.all(views[n:] >= 1) and views.max() >= 3
    grid = fs.event_camera().fit(*fs.GRID_SIZE)
    _, z_grid, _, _ = src.landmarks(k, grid, near=3)
    assert len(z_grid) == inside.sum()  # the source crops to the image


def test_a_pause_with_no_events_holds_the_pose():
    """A pause: four windows without events. Their frames are all zero (the stream is not
    sparse, so no frame borrows the previous window's events), the tracker has nothing and the
    odometry HOLDs the last pose exactly; after the pause tracking resumes against the same map
    (the camera did not move: nothing to re-initialise)."""
    scene, windows, empty = fs.paused_scene()
    results, images, src = run_source(windows)
    statuses = [r.status for r in results]
    before = results[empty[0] - 1]
    assert before.status in MOVING
    for k in empty:
        assert not images[k].any(), k
        assert statuses[k] == HELD
        np.testing.assert_array_equal(results[k].T_wc, before.T_wc)
    assert src.odometry.counts[HELD] == len(empty)
    after = statuses[empty[-1] + 1:]
    assert all(s in MOVING for s in after[-8:]), after  # tracking again, one way or another
    # the scene did not change during the pause: tracking should pick up against the same map
    assert all(s in MOVING for s in after), after
    k0 = first_keyframe(statuses)
    assert_ate_within(fs.ate(scene.truth[k0:], poses_of(results)[k0:], STAMPS[k0:]), 0.02)


def _thinned(window: EventWindow, keep: int) -> EventWindow:
    """``window`` with every ``keep``-th event only."""
    return EventWindow(window.events[::keep], window.t0_us, window.dt_us, window.index)


def test_only_a_sparse_stream_frames_each_window_with_the_previous_ones_events():
    """The room scene holds 0.6-0.8 events per pixel a window: each frame is drawn from its own
    window's events alone, as a source that never borrows draws it. Thinned to a tenth (under
    ``borrow_below``) every frame after the first also shows the later half of the previous
    window's events (``borrow_share``): more pixels than its own, within those of the two frames
    that do not borrow, together; all of them with ``borrow_share = 1``."""
    _, windows = fs.room_event_scene()
    windows = windows[:6]
    lonely = GeometricConfig(borrow_below=0.0)

    def frames(ws, config=GeometricConfig()):
        src = GeometricSource(fs.event_camera(), config)
        return [src.frame(w) > 0 for w in ws]

    assert all(np.array_equal(a, b) for a, b in zip(frames(windows), frames(windows, lonely)))
    sparse = [_thinned(w, 10) for w in windows]
    own, borrowed = frames(sparse, lonely), frames(sparse)
    assert np.array_equal(own[0], borrowed[0])
    everything = frames(sparse, GeometricConfig(borrow_share=1.0))
    for k in range(1, len(sparse)):
        assert np.array_equal(everything[k], own[k] | own[k - 1]), k
        assert np.all(borrowed[k] >= own[k]) and np.all(borrowed[k] <= everything[k]), k
        assert everything[k].sum() > borrowed[k].sum() > 1.15 * own[k].sum(), k


def test_with_an_imu_a_sparse_streams_frames_are_turned_by_the_gyro():
    """With an IMU, the frames of a sparse stream (two windows' events) are turned by the gyro to
    the window's centre time (``sparse_imu_frame_kind = "compensated"``): under a fast turn they
    differ from uncompensated ones. A dense stream's frames stay ``imu_frame_kind``'s (counts), as
    without a gyro."""
    from event3r_stream.imu import ImuCalibration, ImuSamples

    _, windows = fs.room_event_scene()
    windows = windows[:4]

    def frames(ws, **config):
        src = GeometricSource(fs.event_camera(), GeometricConfig(**config), imu=ImuCalibration())
        out = []
        for w in ws:
            t = np.arange(w.t0_us, w.t_end_us, 1000, dtype=np.int64)
            turn = ImuSamples(t, np.tile([0.0, 0.0, 9.81], (len(t), 1)), np.tile([0.0, 2.0, 0.0], (len(t), 1)))
            out.append(src.frame(w, turn))
        return out

    sparse = [_thinned(w, 10) for w in windows]
    turned, plain = frames(sparse), frames(sparse, sparse_imu_frame_kind="count")
    assert all(not np.array_equal(a, b) for a, b in zip(turned[1:], plain[1:]))
    assert all(np.array_equal(a, b) for a, b in zip(frames(windows), frames(windows, sparse_imu_frame_kind="count")))
    no_gyro = GeometricSource(fs.event_camera())
    assert all(np.array_equal(a, no_gyro.frame(w)) for a, w in zip(frames(windows), windows))


def test_sparse_is_a_running_mean_with_hysteresis():
    """A stream is sparse once its running mean of events per pixel drops under ``below``, and
    dense again only once it passes ``hysteresis`` times that: windows that straddle the
    threshold do not flip the frames between borrowing and not. Empty windows (a pause) change
    nothing."""
    s = Sparse(below=0.2, pixels=1000)
    assert not s.update(500)  # 0.5 a pixel
    assert [s.update(100) for _ in range(8)][-1]  # 0.1: the mean falls under 0.2 within a few windows
    assert s.mean < 0.2
    straddling = [s.update(n) for n in (270, 190) * 6]
    assert all(straddling) and 0.2 < s.mean < 0.25
    assert s.update(0) and s.mean > 0.2  # a pause keeps the state and the mean
    while s.update(400):
        pass
    assert s.mean > 0.25 and not s.update(0)
    assert not Sparse(below=0.2, pixels=1000).update(0)  # nothing seen yet: not sparse


def test_a_textureless_window_is_counted_and_tracking_resumes():
    """A window whose frame is uniform (a constant image: no corner anywhere) and one where every
    pixel fired once (a flash) raise nothing: they are counted as HELD or LOST, and the source
    tracks again afterwards (re-detected corners, re-initialised odometry)."""
    scene, windows = fs.room_event_scene()
    flash_k, const_k = 20, 21
    W_, H_ = fs.EVENT_SIZE
    v, u = np.mgrid[0:H_, 0:W_]
    w = windows[flash_k]
    t = np.full(u.size, w.t0_us + w.dt_us // 2)
    from event3r_stream.events import Events
    from event3r_stream.windowing import EventWindow

    flash = EventWindow(Events.from_arrays(u.ravel(), v.ravel(), t, np.ones(u.size), W_, H_), w.t0_us, w.dt_us, w.index)
    windows = list(windows)
    windows[flash_k] = flash
    results, images, src = run_source(windows, frames={const_k: np.full((H_, W_), 90, np.uint8)})
    statuses = [r.status for r in results]
    assert statuses[flash_k] in (HELD, LOST) and statuses[const_k] in (HELD, LOST), statuses
    counts = src.odometry.counts
    assert counts[HELD] + counts[LOST] >= 2
    assert all(np.isfinite(r.T_wc).all() for r in results)
    after = statuses[const_k + 1:]
    assert TRACKED in after or KEYFRAME in after, after
    assert all(s in MOVING for s in after[-5:]), after


def looped_room(second_from: int = 8, first_from: int = 0, passes: int = 2):
    """The room sweep from its window ``first_from``, then the camera back at window
    ``second_from`` of it (a jump: the stream goes on in time) for the rest of the sweep, again
    until it has made ``passes`` passes. Returns the scene, the windows and the sweep's window
    each one shows."""
    scene, windows = fs.room_event_scene()
    out, view = list(windows[first_from:]), list(range(first_from, len(windows)))
    for n in range(1, passes):
        span = n * len(windows) * scene.dt_us
        out += [EventWindow(Events(w.events.x, w.events.y, w.events.t + span, w.events.p, w.events.width,
                                   w.events.height), w.t0_us + span, w.dt_us, n * len(windows) + i)
                for i, w in enumerate(windows[second_from:])]
        view += list(range(second_from, len(windows)))
    return scene, out, view


def same_views(results, view, first: int) -> np.ndarray:
    """The distance between each window's position after the first pass (its first ``first``
    windows) and the first pass's at the same view, where that one was measured from a map."""
    k0 = first_keyframe([r.status for r in results])
    pose = {view[i]: results[i].T_wc for i in range(k0, first)}
    later = [i for i in range(first, len(results)) if view[i] in pose and results[i].status in MOVING]
    return np.array([np.linalg.norm(results[i].T_wc[:3, 3] - pose[view[i]][:3, 3]) for i in later]), later


@pytest.mark.parametrize("relocalise", [True, False])
def test_a_jump_back_to_a_seen_view_is_relocalised_into_the_same_map(relocalise):
    """The camera jumps back to a view of the sweep and the tracks are cut there (the KLT of a
    random-dot room can follow a jump onto the wrong dots): tracking is lost, and the next window
    is matched by appearance to the keyframes that saw it and placed in the old map by PnP: the
    second pass's poses are the first pass's at the same views (within 3% of the path, in the
    odometry's own world, no alignment: each pass is within 2% of the truth), its tracks carry
    the old landmarks' ids, and no map is started again. Without relocalisation the same stream starts a new map instead, which
    the prediction places elsewhere."""
    scene, windows, view = looped_room()
    config = GeometricConfig(relocalise=replace(GeometricConfig().relocalise, enabled=relocalise))
    n = len(scene)
    results, _, src = run_source(windows, source=GeometricSource(fs.event_camera(), config), cut=n)
    odo = src.odometry
    assert odo.counts[LOST] >= 1
    jump = next(i for i in range(n, len(results)) if results[i].status == LOST)
    assert jump <= n + 1
    err, second = same_views(results, view, n)
    path = float(np.sum(np.linalg.norm(np.diff(poses_of(results[:n])[:, :3, 3], axis=0), axis=1)))
    if not relocalise:
        assert odo.counts[RELOCALISED] == 0 and np.median(err) > 0.05 * path
        return
    assert odo.counts[RELOCALISED] == 1 and odo.counts[LOST] == 1, odo.counts
    back = next(i for i in range(jump + 1, len(results)) if results[i].renamed is not None)
    assert back <= jump + 3 and results[back].status == KEYFRAME
    kf = odo.keyframes[results[back].keyframe]
    assert kf.relocalised_from is not None and kf.relocalised_from < odo.keyframes[results[jump - 1].keyframe].id
    assert second[0] <= back + 2 and len(second) == len(results) - second[0] and np.all(err < 0.03 * path), \
        (err / path).round(4)
    old_ids = set(np.concatenate([odo.keyframes[k].ids for k in odo.keyframes if odo.keyframes[k].t_s < n * DT]).tolist())
    assert len(set(results[back].renamed[1].tolist()) & old_ids) == len(results[back].renamed[1]) >= 15
    assert all(r.status in MOVING for r in results[back:]), [r.status for r in results[back:]]


def test_a_relocalisation_is_taken_once_two_windows_in_a_row_place_the_camera_alike():
    """After a loss, windows whose tracks matched landmarks of the map (``PlaceMatch``): the first
    placement is not taken alone; a second window placed 0.6 m away (a corridor's repeated texture
    matched wrongly) is not taken either; the third, placed where the second was, is (a keyframe
    whose tracks take the landmarks' ids), at that pose."""
    X = fs.cloud(400, seed=3)
    T = fs.smooth_trajectory(N, span=1.0)
    _, odo = run_odometry(T, X, 3)
    landmarks = dict(odo.landmarks)
    t = DT * N
    far = T[5].copy()
    far[:3, 3] += [0.6, 0.0, 0.0]
    for k, (T_w, taken) in enumerate(((T[5], False), (far, False), (far, True))):
        lm = np.array(sorted(landmarks))
        z, uv = fs.project(T_w, np.stack([landmarks[j] for j in lm]), K)
        vis = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
        lm, uv = lm[vis], uv[vis]
        ids = 100_000 + 1000 * k + np.arange(len(lm))  # tracks of their own, matched to the landmarks
        match = PlaceMatch(0, 1.0, np.arange(len(lm)), lm)
        result = odo.relocalise(t + DT * k, ids, uv, [match], PlacesConfig())
        assert (result is not None) == taken, k
        if result is None:
            assert odo.step(t + DT * k, ids, uv).status in (LOST, ROTATION, INIT)
    assert result.status == KEYFRAME and odo.counts[RELOCALISED] == 1
    assert np.linalg.norm(result.T_wc[:3, 3] - far[:3, 3]) < 0.01
    assert set(result.renamed[1].tolist()) <= set(landmarks)


def test_a_new_map_that_comes_back_to_an_old_one_is_moved_into_it():
    """The sweep from its middle, then the camera back at its start with the tracks cut: nothing
    there was seen, so a new map starts (at the prediction, in its own scale). When it reaches the
    first map's views its keyframe is recognised there and the whole young map is moved into the
    old world by one similarity (``merged``): from then on the windows are where the first pass
    put the same views (within 3.5% of the path)."""
    scene, windows, view = looped_room(second_from=0, first_from=16)
    first = len(scene) - 16
    results, _, src = run_source(windows, cut=first)
    odo = src.odometry
    assert odo.counts[MERGED] == 1 and odo.counts[RELOCALISED] == 0 and odo.counts[LOST] == 1, odo.counts
    merge = next(i for i, r in enumerate(results) if r.merged is not None)
    G, moved = results[merge].merged
    assert results[merge].new_keyframe in moved and len(moved) >= 2 and all(k >= odo.map_start for k in moved)
    assert 0.5 < G.s < 2 and view[merge] >= 16
    err, later = same_views(results, view, first)
    path = float(np.sum(np.linalg.norm(np.diff(poses_of(results[:first])[:, :3, 3], axis=0), axis=1)))
    after = np.array([i > merge for i in later])
    assert after.sum() >= 15 and np.all(err[after] < 0.035 * path), (err / path).round(4)
    p = results[merge - 1].T_wc[:3, 3]
    assert np.linalg.norm(G.s * G.R @ p + G.t - p) > 0.1 * path  # before, the young map was elsewhere


# --- noise scales learned from residuals -------------------------------------------------------


def test_source_weights_learn_the_noise_scale_from_chi_square_residuals():
    """Residuals drawn from the stated noise (chi-square, 7 dof) give a scale near 1; residuals
    ten times the stated sigma (chi-square times 100) a scale near 10; fewer residuals than
    ``min_factors`` keep the prior scale; the scale is clipped to ``bounds``."""
    rng = np.random.default_rng(0)
    w = SourceWeights(WeightsConfig(recent=20), prior={"network": 2.0})
    assert w.scale("geometric") == 1.0 and w.scale("network") == 2.0
    assert w.observe("network", list(rng.chisquare(7, 2))) == 2.0  # too few
    scales_1 = [SourceWeights().observe("s", list(rng.chisquare(7, 20))) for _ in range(50)]
    scales_10 = [SourceWeights().observe("s", list(100 * rng.chisquare(7, 20))) for _ in range(50)]
    assert 0.9 < np.median(scales_1) < 1.1 and min(scales_1) > 0.7 and max(scales_1) < 1.4
    assert 9.0 < np.median(scales_10) < 11.0 and min(scales_10) > 7.0 and max(scales_10) < 14.0
    # a robust statistic: a few huge residuals among right ones barely move it
    mixed = list(rng.chisquare(7, 17)) + [1e6, 1e6, 1e6]
    assert SourceWeights().observe("s", mixed) < 1.6
    # the recent ones replace the older, non-finite ones are ignored
    w = SourceWeights()
    w.observe("a", list(100 * rng.chisquare(7, 20)))
    assert w.observe("a", list(rng.chisquare(7, 20)) + [np.nan, np.inf]) < 1.5
    lo, hi = WeightsConfig().bounds
    assert SourceWeights().observe("a", [1e-12] * 5) == lo
    assert SourceWeights().observe("a", [1e12] * 5) == hi
    assert SourceWeights().observe("a", [chi2.median(7)] * 5) == pytest.approx(1.0)
    assert set(w.summary()) == {"a"}


def test_geometric_config_reads_nested_tables():
    """``[frontend]`` of the pipeline config: the source's own keys beside the fused loop's
    (``mode``), ``[frontend.tracker]``, ``[frontend.odometry]`` with its ``bundle`` table,
    ``[frontend.relocalise]`` and ``[frontend.inertial.noise]``; an integer is taken for a float."""
    cfg = FusedConfig.from_dict({"frontend": {
        "rot_sigma": 0.01, "mode": "geometric", "tracker": {"max_features": 123},
        "odometry": {"min_tracks": 9, "bundle": {"huber_k": 2}}, "relocalise": {"thumbnail": [16, 12]},
        "inertial": {"noise": {"rate_hz": 200}}}}).geometric
    assert cfg.rot_sigma == 0.01 and cfg.tracker.max_features == 123 and cfg.odometry.min_tracks == 9
    assert cfg.odometry.bundle.huber_k == 2.0 and cfg.inertial.noise.rate_hz == 200.0
    assert cfg.relocalise.thumbnail == (16, 12) and cfg.relocalise.enabled
    src = GeometricSource(fs.event_camera(), cfg)
    assert src.tracker.config.max_features == 123 and src.odometry.config.min_tracks == 9
    off = FusedConfig.from_dict({"frontend": {"relocalise": {"enabled": False}}}).geometric
    assert GeometricSource(fs.event_camera(), off).places is None


@pytest.mark.parametrize("frontend, message", [
    ({"events_per_pixl": 1.0}, r"\[frontend\]: unknown key\(s\) events_per_pixl \(known: .*events_per_pixel"),
    ({"odometry": {"windw": 6}}, r"\[frontend.odometry\]: unknown key\(s\) windw"),
    ({"odometry": {"window": "six"}}, r"\[frontend.odometry\] window: expected int, got a string 'six'"),
    ({"odometry": {"pnp_px": True}}, r"\[frontend.odometry\] pnp_px: expected float, got a boolean"),
    ({"odometry": {"bundle": 3}}, r"\[frontend.odometry.bundle\] must be a table, got an integer"),
    ({"inertial": {"noise": {"gyro": 1e-4}}}, r"\[frontend.inertial.noise\]: unknown key\(s\) gyro"),
])
def test_a_frontend_setting_that_is_not_one_is_refused_by_name(frontend, message):
    """A typo or a wrong type in ``[frontend]`` is an error naming the table and the key, never
    a setting silently left at its default."""
    with pytest.raises(ValueError, match=message):
        FusedConfig.from_dict({"frontend": frontend})


def test_places_match_a_shifted_frame_to_the_keyframe_tracks_it_shows():
    """``mapping.places.Places`` on a real event frame of the room: a window shifted by a few
    pixels (the same view) is retrieved and its tracks matched to the keyframe's at the same
    scene points, with few wrong matches; a blank frame retrieves nothing."""
    from event3r_stream.mapping.places import Places

    scene, windows = fs.room_event_scene()
    src = GeometricSource(fs.event_camera())
    frame = src.frame(windows[20])
    corners = cv2.goodFeaturesToTrack(frame, 200, 0.01, 6).reshape(-1, 2)
    places = Places()
    places.add(7, frame, np.arange(len(corners)) + 1000, corners)
    shift = np.array([5.0, 3.0])
    moved = np.zeros_like(frame)
    moved[3:, 5:] = frame[:-3, :-5]
    uv = corners + shift
    inside = (uv[:, 0] < frame.shape[1] - 20) & (uv[:, 1] < frame.shape[0] - 20)
    matches = places.match(moved, uv[inside])
    assert [m.keyframe for m in matches] == [7]
    m = matches[0]
    right = m.keyframe_ids - 1000 == np.flatnonzero(inside)[m.rows]
    assert len(m.rows) > 0.5 * inside.sum() and right.mean() > 0.95, (len(m.rows), inside.sum(), right.mean())
    assert places.match(np.zeros_like(frame), corners) == []
