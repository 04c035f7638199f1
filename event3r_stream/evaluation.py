"""Evaluation against ground truth: of a run's outputs, and of the two-view model on sequences.

- :func:`evaluate_run`: the files of ``event3r-stream run`` (trajectory.tum, keyframes.h5,
  map.ply) against a recording's ground-truth poses and depth: ATE/RPE (evo, Sim(3)), keyframe
  depth AbsRel / delta<1.25 (per-frame median scaling), reconstruction Accuracy / Completion /
  Normal Consistency of the map after the trajectory's Sim(3) alignment.
- :func:`evaluate_pairs`: Event3R on pairs of windows of a recording: view-1 depth AbsRel /
  delta<1.25 next to a constant-depth predictor on the same frames, and the two-view relative
  pose error (rotation, translation direction) of the pair's Sim(3); optionally the
  :func:`layout_test` (flipped, rotated, time-shuffled and empty input) on the same pairs.

Ground-truth depth is on the raw (distorted) sensor grid; it is resampled onto the undistorted
grid the predictions live on (:meth:`Camera.sample_raw`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from . import metrics, poses
from .camera import GridFit
from .errors import InputError
from .events import Events
from .io import Recording, outputs
from .voxel import Voxelizer
from .windowing import Windower

DEPTH_MATCH_S = 0.006  # a ground-truth depth map this close to a frame's time counts as its own


def nearest_depth(rec: Recording, t_s: float) -> int | None:
    """Index of the ground-truth depth map nearest ``t_s``, or None if none is close enough."""
    dt = rec.groundtruth.depth_t
    if dt is None or not len(dt):
        return None
    i = int(np.clip(np.searchsorted(dt, t_s), 1, len(dt) - 1)) if len(dt) > 1 else 0
    if len(dt) > 1 and abs(dt[i - 1] - t_s) < abs(dt[i] - t_s):
        i -= 1
    return i if abs(dt[i] - t_s) <= DEPTH_MATCH_S else None


def _require(rec: Recording, what: str) -> None:
    if what not in rec.groundtruth.kinds:
        raise InputError(rec.path, f"has no ground-truth {what}")


# --- runs ------------------------------------------------------------------------------------


def evaluate_run(run_dir: str | Path, rec: Recording, max_points: int = 20000, seed: int = 0) -> dict[str, Any]:
    """Metrics of a run's outputs against ``rec``'s ground truth (see the module docstring)."""
    run_dir = Path(run_dir)
    _require(rec, "poses")
    est = outputs.read_trajectory(run_dir / outputs.TRAJECTORY)
    if len(est) < 3:
        raise InputError(run_dir / outputs.TRAJECTORY, f"only {len(est)} poses: too few to align")
    ref = rec.groundtruth.poses
    result: dict[str, Any] = {"trajectory": metrics.trajectory_metrics(ref, est, max_diff=0.01)}
    kf = outputs.read_keyframes(run_dir / outputs.KEYFRAMES)
    camera = rec.camera
    sensor_grid = GridFit.cover(camera.width, camera.height, camera.width, camera.height)
    frames, const, pairs = [], [], []
    for k in range(len(kf.t)):
        i = nearest_depth(rec, float(kf.t[k]))
        if i is None:
            continue
        gt = camera.sample_raw(rec.groundtruth.load_depth(i), sensor_grid)
        valid = kf.conf[k] > 0
        frames.append(metrics.depth_metrics(kf.depth[k], gt, valid))
        const.append(metrics.constant_depth_metrics(gt, valid & (kf.depth[k] > 0)))
        pairs.append((kf.t[k], gt, kf.depth[k]))
    if frames:
        result["keyframe_depth"] = metrics.mean_metrics(frames)
        result["keyframe_depth_constant"] = metrics.mean_metrics(const)
    pts, _ = outputs.read_map(run_dir / outputs.MAP)
    if len(pts) and frames:
        result["reconstruction"] = _reconstruction(ref, est, pts, pairs, kf.K, max_points, seed)
    result["figures"] = {"trajectory": (ref, est), "depth": pairs[:4]}
    return result


def _reconstruction(ref, est, pts, pairs, K, max_points, seed) -> dict[str, float]:
    """Map vs ground-truth cloud (GT depth at the keyframes, GT poses), after Sim(3) alignment."""
    _, _, R, t, s = metrics.align(ref, est)
    pred = (s * (R @ pts.astype(np.float64).T)).T + t
    gt_clouds = []
    for t_s, gt, _ in pairs:
        T = poses.interpolate(ref, t_s)[0]
        v, u = np.nonzero(np.isfinite(gt) & (gt > 0))
        z = gt[v, u]
        cam = np.column_stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z])
        gt_clouds.append(cam @ T[:3, :3].T + T[:3, 3])
    gt_cloud = np.concatenate(gt_clouds)
    rng = np.random.default_rng(seed)
    pick = lambda a: a[rng.choice(len(a), min(len(a), max_points), replace=False)]  # noqa: E731
    return metrics.reconstruction_metrics(pick(pred), pick(gt_cloud))


# --- two-view model --------------------------------------------------------------------------


@dataclass(frozen=True)
class PairSpec:
    """Which window pairs of a sequence are evaluated, and whether the layout test runs on them."""

    gaps: tuple[int, ...] = (1, 2, 4)  # window index differences
    stride: int = 2  # first windows every this many windows
    min_events: int = 200
    layout: bool = False  # also the layout test on the pairs of the first gap (see layout_test)
    shuffle_seed: int = 0


@dataclass
class TruthWindow:
    """A window with ground-truth depth: its voxels (and those of its time-shuffled events)."""

    t_s: float
    vox: np.ndarray
    gt: np.ndarray  # depth on the model grid
    shuffled: np.ndarray | None = None


def shuffle_time(events: Events, rng: np.random.Generator) -> Events:
    """``events`` with their timestamps dealt out at random among them: every event keeps its pixel
    and polarity and the window its timestamps, only the time order is lost (the voxel grid's sum
    over bins is unchanged)."""
    perm = rng.permutation(len(events))
    return Events(events.x[perm], events.y[perm], events.t, events.p[perm], events.width, events.height)


def windows_with_truth(rec: Recording, vox: Voxelizer, min_events: int,
                       shuffle_seed: int | None = None) -> Iterator[TruthWindow]:
    """Every window with ground-truth depth; with ``shuffle_seed`` also its time-shuffled voxels."""
    for w in Windower(min_events=min_events).windows(rec.chunks()):
        i = nearest_depth(rec, w.t_ref_s)
        if i is not None:
            gt = rec.camera.sample_raw(rec.groundtruth.load_depth(i), vox.grid)
            shuffled = None
            if shuffle_seed is not None:
                rng = np.random.default_rng([shuffle_seed, w.index])
                shuffled = vox(shuffle_time(w.events, rng), w.t0_us, w.dt_us)
            yield TruthWindow(w.t_ref_s, vox(w.events, w.t0_us, w.dt_us), gt, shuffled)


def evaluate_pairs(predictor, rec: Recording, spec: PairSpec = PairSpec()) -> dict[str, Any]:
    """Two-view depth and relative-pose errors of ``predictor`` on ``rec`` (see module docstring),
    with ``spec.layout`` also the :func:`layout_test` on the pairs of the first gap."""
    from .mapping import geometry

    noise = geometry.PairNoise(min_conf=1.0)  # every pixel, weighted by confidence (as the pipeline)
    _require(rec, "depth")
    _require(rec, "poses")
    mc = predictor.config
    vox = Voxelizer(rec.camera, bins=mc.bins, size=(mc.width, mc.height))
    wins = list(windows_with_truth(rec, vox, spec.min_events, spec.shuffle_seed if spec.layout else None))
    if len(wins) < 2:
        raise InputError(rec.path, f"only {len(wins)} windows with ground-truth depth")
    T_w = poses.interpolate(rec.groundtruth.poses, [w.t_s for w in wins])
    pairs = [(a, a + gap) for a in range(0, len(wins), spec.stride) for gap in spec.gaps if a + gap < len(wins)]
    depth, const, rel, examples = [], [], [], []
    for a, b in pairs:
        p = predictor.predict(wins[a].vox, wins[b].vox).numpy()
        gt = wins[a].gt
        depth.append(metrics.depth_metrics(p["depth1"][0], gt))
        const.append(metrics.constant_depth_metrics(gt))
        ab = geometry.PairOutput(p["pts1"][0], p["conf1"][0], p["pts2_in_1"][0], p["conf2_in_1"][0])
        ba = geometry.PairOutput(p["pts2"][0], p["conf2"][0], p["pts1_in_2"][0], p["conf1_in_2"][0])
        T_12 = np.linalg.inv(T_w[a]) @ T_w[b]
        gap = b - a
        try:
            S = geometry.relative_sim3(ab, ba, noise).S
            T_pred = np.eye(4)
            T_pred[:3, :3], T_pred[:3, 3] = S.R, S.t
            still = metrics.relative_pose_errors(np.eye(4), T_12)["rot_deg"]  # predicting no rotation
            rel.append(metrics.relative_pose_errors(T_pred, T_12) | {"gap": gap, "rot_deg_identity": still})
        except ValueError:
            pass
        if gap == spec.gaps[0] and len(examples) < 3 and a % (4 * spec.stride) == 0:
            examples.append((wins[a].t_s, gt, p["depth1"][0]))
    out = {
        "pairs": len(depth),
        "depth": metrics.mean_metrics(depth),
        "depth_constant": metrics.mean_metrics(const),
        "figures": {"depth": examples},
    }
    if rel:
        out["relative_pose"] = {
            "rot_deg_median": float(np.median([r["rot_deg"] for r in rel])),
            # the error of predicting no rotation (the true angle): what "rot_deg" must beat
            "rot_deg_identity_median": float(np.median([r["rot_deg_identity"] for r in rel])),
            "trans_dir_deg_median": float(np.nanmedian([r["trans_dir_deg"] for r in rel])),
            "pairs": len(rel),
        }
    if spec.layout:  # four more predictions a pair: on the first gap's pairs only
        out["layout"] = layout_test(predictor, wins, [(a, b) for a, b in pairs if b - a == spec.gaps[0]])
    return out


# --- the layout test -------------------------------------------------------------------------

# image axes of a (T, H, W) voxel grid and of an (H, W) depth map turned by each transform
FLIPS = {"flip_v": (-2,), "rot180": (-2, -1)}
LAYOUT_INPUTS = ("upright", *FLIPS, "shuffled", "empty")


def layout_test(predictor, wins: list[TruthWindow], pairs: list[tuple[int, int]]) -> dict[str, float]:
    """View-1 depth of the same pairs under inputs that tell geometry from a learned layout.

    ``flip_v`` (both windows flipped upside down) and ``rot180`` (turned half a circle): the
    prediction is turned back before scoring, so a model that reads depth from the events keeps
    its AbsRel and one that paints the training scenes' layout loses it. ``shuffled``: each
    window's event timestamps dealt out at random among its events (:func:`shuffle_time`).
    ``empty``: all-zero voxels, so what remains is the layout the model paints with no events.
    For each, the mean over pairs of the median-scaled AbsRel (``abs_rel_<input>``) and of the
    per-frame Pearson correlation of log predicted and log true depth (``log_corr_<input>``),
    beside the constant-depth predictor's AbsRel on the same frames.
    """
    if wins[0].shuffled is None:
        raise ValueError("layout_test needs windows with their time-shuffled voxels (windows_with_truth shuffle_seed)")
    empty = predictor.predict(np.zeros_like(wins[0].vox), np.zeros_like(wins[0].vox)).numpy()["depth1"][0]
    scores: dict[str, list[dict[str, float]]] = {name: [] for name in LAYOUT_INPUTS}
    const = []
    for a, b in pairs:
        gt = wins[a].gt
        inputs = {"upright": (wins[a].vox, wins[b].vox, ()), "shuffled": (wins[a].shuffled, wins[b].shuffled, ())}
        inputs |= {name: (_turn(wins[a].vox, axes), _turn(wins[b].vox, axes), axes) for name, axes in FLIPS.items()}
        for name, (v1, v2, axes) in inputs.items():
            pred = _turn(predictor.predict(v1, v2).numpy()["depth1"][0], axes)  # a flip is its own inverse
            scores[name].append(_layout_score(pred, gt))
        scores["empty"].append(_layout_score(empty, gt))
        const.append(metrics.constant_depth_metrics(gt)["abs_rel"])
    out = {}
    for name, rows in scores.items():
        out[f"abs_rel_{name}"] = float(np.nanmean([r["abs_rel"] for r in rows]))
        corr = [r["log_corr"] for r in rows if np.isfinite(r["log_corr"])]
        out[f"log_corr_{name}"] = float(np.mean(corr)) if corr else float("nan")
    out["abs_rel_constant"] = float(np.nanmean(const))
    out["pairs"] = len(pairs)
    return out


def _turn(a: np.ndarray, axes: tuple[int, ...]) -> np.ndarray:
    return np.ascontiguousarray(np.flip(a, axes)) if axes else a


def _layout_score(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    return {"abs_rel": metrics.depth_metrics(pred, gt)["abs_rel"], "log_corr": metrics.log_depth_correlation(pred, gt)}


# --- reports ---------------------------------------------------------------------------------


def depth_figure(path: Path, examples: list[tuple[float, np.ndarray, np.ndarray]], title: str) -> None:
    """Ground truth beside prediction (median-scaled), jet colormap, one row per frame."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(examples), 2, figsize=(7, 2.6 * len(examples)), squeeze=False)
    for row, (t_s, gt, pred) in zip(axes, examples):
        ok = np.isfinite(gt) & (gt > 0) & (pred > 0)
        scale = np.median(gt[ok]) / np.median(pred[ok]) if ok.any() else 1.0
        lo, hi = (np.percentile(gt[ok], [2, 98]) if ok.any() else (0, 1))
        for ax, img, name in zip(row, (gt, np.where(pred > 0, pred * scale, np.nan)), ("ground truth", "prediction")):
            im = ax.imshow(img, cmap="jet", vmin=lo, vmax=hi)
            ax.set_title(f"{name}, t = {t_s:.3f} s", fontsize=9)
            ax.axis("off")
        fig.colorbar(im, ax=row.tolist(), shrink=0.8, label="depth (GT units)")
    fig.suptitle(title, fontsize=10)
    _save(fig, path)


def trajectory_figure(path: Path, ref: np.ndarray, est: np.ndarray, title: str) -> None:
    """Top and side views of the estimate (Sim(3)-aligned to the ground truth) and the truth."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    r, e, _, _, _ = metrics.align(ref, est)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, (i, j, name) in zip(axes, ((0, 1, "top (x-y)"), (0, 2, "side (x-z)"))):
        ax.plot(r.positions_xyz[:, i], r.positions_xyz[:, j], "k-", label="ground truth")
        ax.plot(e.positions_xyz[:, i], e.positions_xyz[:, j], "r-", label="estimate (Sim(3) aligned)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(name)
        ax.legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    _save(fig, path)


def _save(fig, path: Path) -> None:
    import matplotlib.pyplot as plt

    from .io.files import atomic_path

    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")
    plt.close(fig)


def _table(title: str, values: dict[str, Any]) -> list[str]:
    rows = [f"### {title}", "", "| metric | value |", "| --- | --- |"]
    rows += [f"| {k} | {v:.4g} |" if isinstance(v, float) else f"| {k} | {v} |" for k, v in values.items()]
    return rows + [""]


def write_report(out_dir: str | Path, title: str, results: dict[str, dict[str, Any]]) -> Path:
    """``report.md``, ``report.json`` and pictures for named results of :func:`evaluate_run` or
    :func:`evaluate_pairs`; returns the Markdown file's path."""
    import json

    from .io.files import write_bytes_atomic

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    lines = [f"# {title}", ""]
    plain: dict[str, Any] = {}
    for name, res in results.items():
        figures = res.get("figures", {})
        plain[name] = {k: v for k, v in res.items() if k != "figures"}
        lines += [f"## {name}", ""]
        for key, value in plain[name].items():
            if isinstance(value, dict):
                lines += _table(key.replace("_", " "), value)
            else:
                lines += [f"- {key}: {value}", ""]
        if figures.get("trajectory") is not None:
            trajectory_figure(out / f"{name}_trajectory.png", *figures["trajectory"], f"{name}: trajectory")
            lines += [f"![trajectory]({name}_trajectory.png)", ""]
        if figures.get("depth"):
            depth_figure(out / f"{name}_depth.png", figures["depth"], f"{name}: depth")
            lines += [f"![depth]({name}_depth.png)", ""]
    write_bytes_atomic(out / "report.json", (json.dumps(plain, indent=2) + "\n").encode())
    write_bytes_atomic(out / "report.md", "\n".join(lines).encode())
    return out / "report.md"
