"""Evaluation metrics as the paper reports them.

- Depth: AbsRel and delta<1.25 after per-frame median scaling (the DUSt3R / CUT3R monocular
  depth protocol); the per-frame Pearson correlation of log predicted and log true depth.
- Camera poses: ATE and RPE through evo on TUM rows, after Sim(3) alignment (monocular scale).
- Two-view relative pose: rotation error and translation-direction error in degrees.
- 3D reconstruction: Accuracy, Completion and Normal Consistency between point clouds.
"""

from __future__ import annotations

import copy

import numpy as np
from scipy.spatial import cKDTree

DELTA_THRESHOLD = 1.25
MIN_DEPTH = 1e-6  # predictions are clipped to this before scaling


def depth_metrics(
    pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None, median_scale: bool = True
) -> dict[str, float]:
    """AbsRel and delta<1.25 of one depth map over the pixels with finite, positive ``gt`` (and
    ``valid``). A non-positive or non-finite prediction there counts as a (large) error.

    With ``median_scale`` the prediction is first multiplied by ``median(gt) / median(pred)``.
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    ok = np.isfinite(gt) & (gt > 0)
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool)
    if not ok.any():
        return {"abs_rel": float("nan"), "delta1": float("nan"), "scale": float("nan"), "pixels": 0}
    p, g = np.nan_to_num(pred[ok], nan=MIN_DEPTH, posinf=MIN_DEPTH, neginf=MIN_DEPTH).clip(min=MIN_DEPTH), gt[ok]
    scale = float(np.median(g) / np.median(p)) if median_scale else 1.0
    p = p * scale
    ratio = np.maximum(p / g, g / p)
    return {
        "abs_rel": float(np.mean(np.abs(p - g) / g)),
        "delta1": float(np.mean(ratio < DELTA_THRESHOLD)),
        "scale": scale,
        "pixels": int(ok.sum()),
    }


def constant_depth_metrics(gt: np.ndarray, valid: np.ndarray | None = None) -> dict[str, float]:
    """The baseline every model is judged against: a constant prediction (median-scaled)."""
    return depth_metrics(np.ones_like(np.asarray(gt, dtype=np.float64)), gt, valid)


def log_depth_correlation(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None) -> float:
    """Pearson correlation of log predicted and log true depth over the pixels with finite, positive
    values of both (and ``valid``): 1 for any prediction proportional to the truth (or a power of
    it), near 0 for one unrelated to it; NaN when either map is constant there."""
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    ok = np.isfinite(gt) & (gt > 0) & np.isfinite(pred) & (pred > 0)
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool)
    if ok.sum() < 2:
        return float("nan")
    lp, lg = np.log(pred[ok]), np.log(gt[ok])
    lp, lg = lp - lp.mean(), lg - lg.mean()
    denom = np.sqrt((lp**2).sum() * (lg**2).sum())
    return float((lp * lg).sum() / denom) if denom > 0 else float("nan")


def mean_metrics(rows: list[dict[str, float]]) -> dict[str, float]:
    """Average each metric over frames (frames without valid pixels are left out)."""
    rows = [r for r in rows if r.get("pixels", 1)]
    if not rows:
        return {}
    return {k: float(np.mean([r[k] for r in rows])) for k in rows[0] if k != "pixels"} | {"frames": len(rows)}


def evo_trajectory(rows: np.ndarray):
    """An evo ``PoseTrajectory3D`` from ``(N, 8)`` TUM rows."""
    from evo.core.trajectory import PoseTrajectory3D

    rows = np.asarray(rows, dtype=np.float64)
    return PoseTrajectory3D(
        positions_xyz=rows[:, 1:4], orientations_quat_wxyz=rows[:, [7, 4, 5, 6]], timestamps=rows[:, 0]
    )


def align(ref_rows: np.ndarray, est_rows: np.ndarray, max_diff: float = 0.01, correct_scale: bool = True):
    """evo association and Sim(3) (or SE(3)) alignment of an estimate onto a reference.

    Returns ``(ref, aligned, R, t, s)``: the associated evo trajectories (the estimate aligned,
    a copy) and the alignment ``p -> s R p + t`` that maps estimate coordinates onto the reference.
    evo refuses a cross-covariance of rank under 2: positions on a line (a slider's ground
    truth, or an estimate that moved straight). The least-squares alignment is then still
    Umeyama's closed form (:func:`~event3r_stream.mapping.geometry.umeyama`), free only in the
    rotation about the line, which the positions cannot tell but the map placed with it shows:
    that rotation is taken from the cameras' orientations (:func:`_turn_about_line`). An
    estimate or a reference that stood still has none at all: the estimate is moved onto the
    reference's centroid instead (R = I, s = 1).
    """
    from evo.core import sync
    from evo.core.geometry import GeometryException

    from .mapping.geometry import umeyama

    ref, est = sync.associate_trajectories(evo_trajectory(ref_rows), evo_trajectory(est_rows), max_diff=max_diff)
    aligned = copy.deepcopy(est)
    try:
        R, t, s = aligned.align(ref, correct_scale=correct_scale)
    except GeometryException:
        try:
            S = umeyama(est.positions_xyz, ref.positions_xyz, with_scale=correct_scale)
            R, t, s = S.R, S.t, S.s
            R, t = _turn_about_line(ref, est, R, t)
        except ValueError:
            R, s = np.eye(3), 1.0
            t = ref.positions_xyz.mean(axis=0) - est.positions_xyz.mean(axis=0)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t
        aligned.scale(s)
        aligned.transform(T)
    return ref, aligned, R, t, float(s)


def _turn_about_line(ref, est, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The alignment ``p -> s R p + t`` of an estimate onto a reference on a line, turned about
    that line (through the reference's centroid) so that the aligned cameras' orientations
    agree best with the reference's (chordal least squares: the angle maximising
    ``tr(R_d(a)^T M)``, ``M`` the sum of the relative rotations)."""
    P = ref.positions_xyz
    c = P.mean(axis=0)
    d = np.linalg.svd(P - c)[2][0]  # the line's direction
    M = sum(Tr[:3, :3] @ (R @ Te[:3, :3]).T for Tr, Te in zip(ref.poses_se3, est.poses_se3))
    dx = np.array([[0.0, -d[2], d[1]], [d[2], 0.0, -d[0]], [-d[1], d[0], 0.0]])
    # R_d(a) = cos a (I - d d^T) + sin a [d]x + d d^T
    a = np.arctan2(np.sum(dx * M), np.trace(M) - d @ M @ d)
    turn = np.cos(a) * (np.eye(3) - np.outer(d, d)) + np.sin(a) * dx + np.outer(d, d)
    return turn @ R, turn @ (t - c) + c


def trajectory_metrics(
    ref_rows: np.ndarray, est_rows: np.ndarray, max_diff: float = 0.01, correct_scale: bool = True
) -> dict[str, float]:
    """ATE (translation RMSE) and RPE (consecutive frames) of TUM rows, evo-aligned in Sim(3).

    ``max_diff`` is the largest timestamp difference (seconds) for associating poses.
    ``ate_standing_still`` is the ATE of the trivial estimate, a camera that never moved, at the
    same stamps (the reference's spread about its centroid: where any alignment puts a constant
    pose at best), the trajectory's counterpart of the constant-depth predictor.
    """
    from evo.core import metrics

    ref, aligned, _, _, scale = align(ref_rows, est_rows, max_diff, correct_scale)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, aligned))
    xyz = ref.positions_xyz
    out = {
        "ate_rmse": float(ape.get_statistic(metrics.StatisticsType.rmse)),
        "ate_mean": float(ape.get_statistic(metrics.StatisticsType.mean)),
        "scale": scale,
        "matched": int(ref.num_poses),
        "path_length": float(ref.path_length),
        "ate_standing_still": float(np.sqrt(np.mean(np.sum((xyz - xyz.mean(axis=0)) ** 2, axis=1)))),
    }
    if ref.num_poses > 1:
        for name, relation in (("rpe_trans_rmse", metrics.PoseRelation.translation_part),
                               ("rpe_rot_deg_rmse", metrics.PoseRelation.rotation_angle_deg)):
            rpe = metrics.RPE(relation, delta=1, delta_unit=metrics.Unit.frames)
            rpe.process_data((ref, aligned))
            out[name] = float(rpe.get_statistic(metrics.StatisticsType.rmse))
    return out


def relative_pose_errors(T_pred: np.ndarray, T_gt: np.ndarray) -> dict[str, float]:
    """Rotation error and translation-direction error (degrees) of a relative pose 4x4.

    The translation direction is scale-free, as a two-view prediction's scale is arbitrary.
    """
    R = T_pred[:3, :3] @ T_gt[:3, :3].T
    rot = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)))
    a, b = T_pred[:3, 3], T_gt[:3, 3]
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    trans = np.degrees(np.arccos(np.clip(a @ b / (na * nb), -1.0, 1.0))) if na > 0 and nb > 0 else float("nan")
    return {"rot_deg": float(rot), "trans_dir_deg": float(trans)}


def estimate_normals(points: np.ndarray, k: int = 10) -> np.ndarray:
    """Unit normals by PCA over each point's ``k`` nearest neighbours (sign arbitrary)."""
    k = min(k, len(points))
    _, idx = cKDTree(points).query(points, k=k)
    nb = points[idx] - points[idx].mean(axis=1, keepdims=True)
    _, _, vt = np.linalg.svd(np.einsum("nki,nkj->nij", nb, nb))
    return vt[:, -1, :]


def reconstruction_metrics(pred: np.ndarray, gt: np.ndarray, k_normals: int = 10) -> dict[str, float]:
    """Accuracy (mean pred->gt distance), Completion (mean gt->pred distance) and Normal
    Consistency (mean |cos| between normals of nearest neighbours, both directions).

    Both clouds must already be in one frame and scale (align the trajectory first).
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    d_acc, i_acc = cKDTree(gt).query(pred)
    d_comp, i_comp = cKDTree(pred).query(gt)
    n_pred, n_gt = estimate_normals(pred, k_normals), estimate_normals(gt, k_normals)
    nc_acc = np.abs(np.sum(n_pred * n_gt[i_acc], axis=1))
    nc_comp = np.abs(np.sum(n_gt * n_pred[i_comp], axis=1))
    return {
        "accuracy": float(d_acc.mean()),
        "completion": float(d_comp.mean()),
        "normal_consistency": float((nc_acc.mean() + nc_comp.mean()) / 2),
    }
