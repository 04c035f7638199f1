"""Self-supervised fine-tuning on one recording (``event3r-stream adapt``): no ground truth read.

The targets come from the geometric front end run over the recording (``[frontend] mode =
"geometric"``, the pipeline's own windows, voxels and IMU handling): for every odometry keyframe
its window's voxels and the landmarks it saw (grid pixels, camera-frame points after the
odometry's bundle adjustment). A pair of keyframes ``(a, b)`` of one map (no tracking loss
between them) at a keyframe-like baseline (``min_gap_s``-``max_gap_s``) is one training sample:

* view 1: ``a``'s landmarks as a sparse pointmap in ``a``'s frame (sparse depth);
* view 2: ``b``'s landmarks at ``b``'s pixels, expressed in ``a``'s frame through the odometry's
  relative pose (the relative pose, as DUSt3R's view-2 pointmap carries it).

Monocular scale is arbitrary: the loss is the fine-tuning stage's (DUSt3R's confidence-weighted
3D regression, both views normalised by their own mean point distance, plus the scale-invariant
log-depth term of ``configs/train/adapt.toml``) over the landmark pixels only. Training runs
through :class:`~.trainer.Trainer` (budget in steps or minutes, ``last.pt`` to resume, log and
curves).
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np
import torch
from torch.utils.data import Dataset

from ..assembly import build_reconstruction
from ..camera import Camera
from ..errors import InputError
from ..events import Events
from ..metrics import depth_metrics
from ..runner import ImuInput
from ..windowing import Windower
from .losses import conf_regr3d_loss

TARGETS = "targets.npz"
RECENT_WINDOWS = 64  # voxels kept of the latest windows: the odometry's first keyframe is its
                     # initialisation's reference window, up to about 20 windows back


@dataclass(frozen=True)
class PairRule:
    """Which keyframe pairs become samples."""

    min_gap_s: float = 0.2  # keyframe-like baselines, as the pipeline pairs keyframes
    max_gap_s: float = 1.0
    min_points: int = 20  # landmarks on the model grid, in each view


@dataclass
class KeyframeTargets:
    """Every keyframe the front end made: ``t (K,)``, ``T_wc (K,4,4)`` (world units), ``vox
    (K,T,H,W)`` float16, ``map_id (K,)`` (a tracking loss starts a new map), and the landmarks
    concatenated: ``uv (N,2)`` int grid pixels, ``X (N,3)`` camera-frame points (world units),
    ``offsets (K+1,)`` (keyframe k's are ``offsets[k]:offsets[k+1]``)."""

    t: np.ndarray
    T_wc: np.ndarray
    vox: np.ndarray
    map_id: np.ndarray
    uv: np.ndarray
    X: np.ndarray
    offsets: np.ndarray

    def points(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        a, b = self.offsets[k], self.offsets[k + 1]
        return self.uv[a:b], self.X[a:b]

    def pairs(self, rule: PairRule = PairRule()) -> np.ndarray:
        """``(P, 2)`` keyframe index pairs ``a < b`` of one map at the rule's baselines."""
        counts = np.diff(self.offsets)
        out = [(a, b) for a in range(len(self.t)) for b in range(a + 1, len(self.t))
               if self.map_id[a] == self.map_id[b] and rule.min_gap_s <= self.t[b] - self.t[a] <= rule.max_gap_s
               and counts[a] >= rule.min_points and counts[b] >= rule.min_points]
        return np.array(out, dtype=np.int64).reshape(-1, 2)

    def save(self, path: Path, source: dict[str, Any]) -> None:
        """Write the targets with ``source`` (what they were made from, as JSON-able values)."""
        import json

        from ..io.files import atomic_path

        with atomic_path(path) as tmp, open(tmp, "wb") as fh:
            np.savez(fh, source=np.array(json.dumps(source, sort_keys=True)),
                     **{k: getattr(self, k) for k in self.__dataclass_fields__})

    @classmethod
    def load(cls, path: Path) -> tuple["KeyframeTargets", dict[str, Any]]:
        import json

        with np.load(path, allow_pickle=False) as f:
            return cls(**{k: f[k] for k in cls.__dataclass_fields__}), json.loads(str(f["source"]))


def collect_targets(
    cfg: dict[str, Any], camera: Camera, predictor, chunks: Iterable[Events], *, rectify_map=None,
    imu: ImuInput | None = None, origin_us: int | None = None, t_end_us: int | None = None,
    progress: Callable[[float], None] | None = None,
) -> KeyframeTargets:
    """Run the geometric front end over ``chunks`` (as ``run`` windows and voxelizes them) and
    read its keyframes and landmarks at the end (after the last bundle adjustment).

    ``predictor``: the model to adapt (only its grid and bins are used here); ``progress(t_s)``
    after every window."""
    cfg = {**cfg, "frontend": {**cfg.get("frontend", {}), "mode": "geometric"}}
    vox, recon = build_reconstruction(cfg, camera, predictor, rectify_map, None if imu is None else imu.calibration)
    odo = recon.geo.odometry
    if odo.inertial is None:
        imu = None
    w = cfg.get("window", {})
    windower = Windower(dt_us=int(round(w.get("dt_ms", 50.0) * 1000)),
                        stride_us=int(round(w.get("stride_ms", w.get("dt_ms", 50.0)) * 1000)),
                        min_events=int(w.get("min_events", 1)), origin_us=origin_us)
    recent: collections.OrderedDict[int, np.ndarray] = collections.OrderedDict()
    kept: dict[int, tuple[np.ndarray, int]] = {}  # keyframe id -> (voxels, map)
    missed: set[int] = set()  # keyframes made of a window older than the recent ones (none seen so far)
    for window in windower.windows(chunks, t_end_us):
        grid = vox(window.events, window.t0_us, window.dt_us)
        prepared = recon.encode(grid, window, None if imu is None else imu.until(window.t_end_us))
        recon.step(grid, window.t_ref_s, window.index, encoded=prepared)
        recent[_key(window.t_ref_s)] = grid.astype(np.float16)
        while len(recent) > RECENT_WINDOWS:
            recent.popitem(last=False)
        for k in odo.keyframes.keys() - kept.keys() - missed:
            found = recent.get(_key(odo.keyframes[k].t_s))
            if found is None:
                missed.add(k)
            else:
                kept[k] = (found, odo.counts["lost"])
        if progress is not None:
            progress(window.t_end_us * 1e-6)
    return _targets(recon, kept, predictor.config.bins)


def _key(t_s: float) -> int:
    return int(round(t_s * 1e6))


def _targets(recon, kept: dict[int, tuple[np.ndarray, int]], bins: int) -> KeyframeTargets:
    """The kept keyframes' poses and landmarks as they are now, landmarks on the model grid (in
    front of the camera, inside the grid)."""
    odo, grid = recon.geo.odometry, recon.grid
    W, H = recon.size
    ids = sorted(kept)
    uvs, Xs, offsets = [], [], [0]
    for k in ids:
        _, uv, X = odo.keyframe_landmarks(k)
        X = X * odo.keyframes[k].unit  # world units: the relative poses' unit
        gu, gv = grid.apply(uv[:, 0], uv[:, 1]) if len(uv) else (np.zeros(0), np.zeros(0))
        u, v = np.rint(gu).astype(np.int64), np.rint(gv).astype(np.int64)
        ok = (u >= 0) & (u < W) & (v >= 0) & (v < H) & (X[:, 2] > 0) & np.isfinite(X).all(axis=1)
        uvs.append(np.stack([u[ok], v[ok]], axis=1))
        Xs.append(X[ok])
        offsets.append(offsets[-1] + int(ok.sum()))
    return KeyframeTargets(
        t=np.array([odo.keyframes[k].t_s for k in ids], np.float64),
        T_wc=np.array([odo.keyframes[k].T_wc for k in ids], np.float64).reshape(-1, 4, 4),
        vox=np.stack([kept[k][0] for k in ids]) if ids else np.zeros((0, bins, H, W), np.float16),
        map_id=np.array([kept[k][1] for k in ids], np.int64),
        uv=np.concatenate(uvs) if uvs else np.zeros((0, 2), np.int64),
        X=np.concatenate(Xs).astype(np.float32) if Xs else np.zeros((0, 3), np.float32),
        offsets=np.array(offsets, np.int64),
    )


class LandmarkPairs(Dataset):
    """Training samples from keyframe pairs (the trainer's batch layout): voxels of both views,
    sparse pointmaps ``pts1``/``pts2`` in view 1's frame with their masks, depths, ``T_12``."""

    def __init__(self, targets: KeyframeTargets, pairs: np.ndarray):
        self.targets, self.pairs = targets, np.asarray(pairs, np.int64).reshape(-1, 2)
        self.H, self.W = targets.vox.shape[-2:]

    def __len__(self) -> int:
        return len(self.pairs)

    def _sparse(self, k: int, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Keyframe ``k``'s landmarks at its pixels: the points moved by ``(R, t)``, mask, own depth."""
        uv, X = self.targets.points(k)
        pts = np.zeros((self.H, self.W, 3), np.float32)
        depth = np.zeros((self.H, self.W), np.float32)
        valid = np.zeros((self.H, self.W), bool)
        pts[uv[:, 1], uv[:, 0]] = X @ R.T.astype(np.float32) + t.astype(np.float32)
        depth[uv[:, 1], uv[:, 0]] = X[:, 2]
        valid[uv[:, 1], uv[:, 0]] = True
        return pts, valid, depth

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        a, b = (int(v) for v in self.pairs[index])
        T = self.targets.T_wc
        T_ab = np.linalg.inv(T[a]) @ T[b]
        pts1, valid1, depth1 = self._sparse(a, np.eye(3), np.zeros(3))
        pts2, valid2, depth2 = self._sparse(b, T_ab[:3, :3], T_ab[:3, 3])
        arrays = {"vox1": self.targets.vox[a].astype(np.float32), "vox2": self.targets.vox[b].astype(np.float32),
                  "pts1": pts1, "pts2": pts2, "valid1": valid1, "valid2": valid2, "depth1": depth1,
                  "depth2": depth2, "T_12": T_ab.astype(np.float32)}
        return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in arrays.items()}


@torch.no_grad()
def landmark_fit(model, dataset: LandmarkPairs, batch_size: int = 8) -> dict[str, float]:
    """The model on every pair of ``dataset``, eval mode: the mean 3D regression loss (no
    confidence weighting) and view 1's median-scaled depth AbsRel at the landmarks."""
    model.eval()
    regr, rel = [], []
    for start in range(0, len(dataset), batch_size):
        items = [dataset[i] for i in range(start, min(start + batch_size, len(dataset)))]
        batch = {k: torch.stack([it[k] for it in items]) for k in items[0]}
        device = next(model.parameters()).device
        batch = {k: v.to(device) for k, v in batch.items()}
        out1, out2 = model(batch["vox1"], batch["vox2"])
        _, logs = conf_regr3d_loss(out1, out2, batch)
        regr.append(float(logs["regr"]) / 2 * len(items))  # mean over the two views
        pred = out1["pts3d"][..., 2].float().cpu().numpy()
        for p, g, v in zip(pred, batch["depth1"].cpu().numpy(), batch["valid1"].cpu().numpy()):
            rel.append(depth_metrics(p, g, v)["abs_rel"])
    n = max(len(dataset), 1)
    return {"regr": sum(regr) / n, "landmark_abs_rel": float(np.nanmean(rel)) if rel else math.nan}


def check_targets(targets: KeyframeTargets, pairs: np.ndarray, where: str, rule: PairRule) -> None:
    """An InputError naming ``where`` when the front end gave nothing to train on."""
    if len(targets.t) < 2:
        raise InputError(where, f"the geometric front end made {len(targets.t)} keyframe(s): too few to adapt on "
                                "(a longer span with camera translation is needed)")
    if not len(pairs):
        raise InputError(where, f"no keyframe pair {rule.min_gap_s}-{rule.max_gap_s} s apart with "
                                f"{rule.min_points} landmarks each among {len(targets.t)} keyframes")


def adapt_model(
    model, targets: KeyframeTargets, cfg, work: Path, out: Path, *, resume: bool = False,
    device: torch.device | None = None, progress: bool = True, rule: PairRule = PairRule(),
    info: dict[str, Any] | None = None, where: str = "adapt",
) -> dict[str, Any]:
    """Fine-tune ``model`` (an Event3R with the base weights) on ``targets`` under the train
    config ``cfg`` in the run folder ``work`` (``resume``: from its ``last.pt``), then write the
    weights to ``out`` (``.sha256`` beside it) with an entry in the ``manifest.json`` beside it:
    ``info``, steps, minutes and the landmark fit before and after. Returns that entry's figures."""
    import dataclasses

    from .checkpoint import record_in_manifest, save_checkpoint, weights_only
    from .trainer import LAST, Trainer

    pairs = targets.pairs(rule)
    check_targets(targets, pairs, where, rule)
    dataset = LandmarkPairs(targets, pairs)
    cfg = dataclasses.replace(cfg, loop=dataclasses.replace(cfg.loop, batch_size=min(cfg.loop.batch_size, len(dataset))))
    trainer = Trainer(model, cfg, dataset, None, work, device=device, progress=progress)
    before = landmark_fit(trainer.model, dataset)
    if resume:
        try:
            trainer.resume(work / LAST)
        except ValueError as exc:
            raise InputError(work / LAST, str(exc)) from None
    trainer.fit()
    trainer.close()
    after = landmark_fit(trainer.model, dataset)
    state = {**weights_only(trainer.state(full=False)), "metrics": after}
    digest = save_checkpoint(out, state)
    info = dict(info or {})
    figures = {"steps": {"adapt": trainer.step}, "minutes": {"adapt": round(trainer.elapsed / 60, 3)},
               "landmark_fit": {"before": before, "after": after},
               "adapted_on": {**info.pop("adapted_on", {}), "keyframes": len(targets.t), "pairs": len(pairs),
                              "landmarks": len(targets.X)}}
    record_in_manifest(out, digest, state, {**info, **figures})
    return figures
