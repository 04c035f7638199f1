"""Training pairs from banks of simulated windows: voxel grids and ground-truth pointmaps.

:class:`PairDataset` forms pairs ``(i, j)`` of windows of one sequence whose centre times are at
most ``max_baseline_s`` apart and whose covisibility is at least ``min_overlap``, and returns per
sample the dict of ARCHITECTURE.md "Internal interfaces"::

    vox1, vox2      (T, H, W) float32
    pts1            (H, W, 3) view 1's points in view 1's frame
    pts2            (H, W, 3) view 2's points in view 1's frame
    valid1, valid2  (H, W) bool
    depth1, depth2  (H, W) float32, each in its own view's frame
    K               (3, 3) model-grid intrinsics
    T_12            (4, 4) view 2 camera -> view 1 camera

(``labeled=False`` gives ``vox1``, ``vox2`` only, for MBM pretraining.) Pointmaps are computed on
the fly from depth, ``K`` and the poses. Augmentations keep the geometry right: swapping the
views; a zoomed crop (a longer focal length: the crop resized back to the grid, ``K`` scaled and
shifted, the voxels scaled down by the crop's area as fewer sensor pixels feed each cell); a
horizontal flip (x negated: ``K``'s ``cx`` mirrored and the relative pose conjugated by
``diag(-1, 1, 1, 1)``); a gain on the event counts; polarity flip, time reversal (bins reversed,
polarity negated), and voxel-level event dropout and noise. There is no vertical flip: "lower in
the image is nearer" holds for an upright camera over a floor and is worth keeping. Without the
zoom, the default set (a few thousand windows) is memorised within a few thousand steps: the
held-out error rises while the training error falls.
"""

from __future__ import annotations

import os
import zlib
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import torch

from ..errors import InputError
from ..voxel import normalize_voxels
from .shards import Bank

GAIN_RANGE = (0.5, 2.0)  # event-count gain, drawn log-uniformly
_FLIP = np.diag([-1.0, 1.0, 1.0, 1.0])


@dataclass(frozen=True)
class ViewChange:
    """A geometric augmentation of a pair (the same for both views): a crop, then a mirror."""

    crop: tuple[int, int, int, int] | None  # y0, x0, height, width on the grid; None: no zoom
    flip_x: bool = False

    @staticmethod
    def draw(rng: np.random.Generator, height: int, width: int, max_zoom: float) -> "ViewChange":
        """Zoom in [1, max_zoom] half of the time, the mirror half of the time."""
        crop = None
        if max_zoom > 1.0 and rng.random() < 0.5:
            z = rng.uniform(1.0, max_zoom)
            h, w = max(2, round(height / z)), max(2, round(width / z))
            crop = (int(rng.integers(0, height - h + 1)), int(rng.integers(0, width - w + 1)), h, w)
        return ViewChange(crop, bool(rng.random() < 0.5))

    def grid(self, a: np.ndarray, mode: str) -> np.ndarray:
        """Apply to an array ``(..., H, W)``: ``bilinear`` for voxels (scaled by the crop's area),
        ``nearest`` for depth maps."""
        H, W = a.shape[-2:]
        if self.crop is not None:
            y0, x0, h, w = self.crop
            t = torch.from_numpy(np.ascontiguousarray(a[..., y0:y0 + h, x0:x0 + w], dtype=np.float32))
            t = t.reshape(1, -1, h, w)
            if mode == "bilinear":
                t = torch.nn.functional.interpolate(t, size=(H, W), mode="bilinear", align_corners=False)
                t = t * (h * w / (H * W))
            else:
                t = torch.nn.functional.interpolate(t, size=(H, W), mode="nearest-exact")
            a = t.reshape(*a.shape[:-2], H, W).numpy()
        return a[..., ::-1] if self.flip_x else a

    def intrinsics(self, K: np.ndarray, height: int, width: int) -> np.ndarray:
        """``K`` of the changed grid (pixel centres at integers)."""
        K = K.copy()
        if self.crop is not None:
            y0, x0, h, w = self.crop
            sx, sy = width / w, height / h
            K[0, 0], K[0, 2] = K[0, 0] * sx, (K[0, 2] - x0 + 0.5) * sx - 0.5
            K[1, 1], K[1, 2] = K[1, 1] * sy, (K[1, 2] - y0 + 0.5) * sy - 0.5
        if self.flip_x:
            K[0, 2] = width - 1 - K[0, 2]
        return K

    def pose(self, T_12: np.ndarray) -> np.ndarray:
        """The relative pose in the mirrored frames (a zoom leaves it as it is)."""
        return _FLIP @ T_12 @ _FLIP if self.flip_x else T_12


class _ShardReader:
    """Lazy, per-process HDF5 handles (safe with DataLoader workers, which fork or spawn)."""

    def __init__(self, paths: list[Path]):
        self.paths = paths
        self._files: dict[int, h5py.File] = {}
        self._pid = os.getpid()

    def group(self, shard: int, name: str) -> h5py.Group:
        if os.getpid() != self._pid:
            self._files, self._pid = {}, os.getpid()
        f = self._files.get(shard)
        if f is None:
            f = self._files[shard] = h5py.File(self.paths[shard], "r")
        return f[name]

    def __getstate__(self) -> dict:
        return {"paths": self.paths, "_files": {}, "_pid": -1}


class PairDataset(torch.utils.data.Dataset):
    """Pairs of windows within simulated sequences, from shards (``make-dataset``) or banks."""

    def __init__(
        self,
        source: str | Path | list[Bank],
        labeled: bool = True,
        augment: bool = True,
        min_overlap: float = 0.3,
        max_baseline_s: float = 1.0,
        min_events: int = 200,
        normalize: str = "none",
        split: str = "all",
        holdout_fraction: float = 0.05,
        seed: int = 0,
        sequence_fraction: float = 1.0,
        max_zoom: float = 1.5,
    ):
        """``source``: a ``make-dataset`` folder, one shard file, or a list of in-memory banks.

        ``split`` is ``all``, ``train`` or ``holdout`` (a fixed ``holdout_fraction`` of the
        sequences, chosen by name). ``normalize`` is the Voxelizer's (``none`` or ``nonzero``).
        ``sequence_fraction`` keeps that share of the (split's) sequences, chosen by another hash
        of the name: the label-efficiency experiments fine-tune on 10% of the labeled pairs.
        ``max_zoom``: the largest zoom of the crop augmentation (1 turns it off).
        """
        if split not in ("all", "train", "holdout"):
            raise ValueError(f"split must be all, train or holdout, got {split!r}")
        if normalize not in ("none", "nonzero"):
            raise ValueError(f"normalize must be none or nonzero, got {normalize!r}")
        self.labeled, self.augment, self.normalize, self.seed = labeled, augment, normalize, seed
        self.max_zoom = float(max_zoom)
        self.epoch = 0
        self._banks: list[Bank] | None = None
        self._reader: _ShardReader | None = None
        entries = []  # (bank or shard index, group name, meta)
        if isinstance(source, (list, tuple)):
            self._banks = list(source)
            entries = [(k, b.name, b) for k, b in enumerate(self._banks)]
        else:
            paths = _shard_paths(Path(source))
            self._reader = _ShardReader(paths)
            for k, path in enumerate(paths):
                try:
                    with h5py.File(path, "r") as f:
                        for name, g in f.items():
                            entries.append((k, name, _Meta(g["t"][()], g["events"][()], g["overlap"][()],
                                                           g["T_wc"][()], g["K"][()])))
                except (OSError, KeyError) as exc:
                    raise InputError(path, f"not a readable bank shard ({exc})") from None
        if split != "all":
            entries = [e for e in entries if _holdout(e[1], holdout_fraction) == (split == "holdout")]
        if sequence_fraction < 1.0:  # the first share of the sequences in a fixed hashed order
            keep = int(np.ceil(sequence_fraction * len(entries)))
            entries = sorted(entries, key=lambda e: zlib.crc32(("subset:" + e[1]).encode()))[:keep]
        pairs, self._meta = [], []
        for k, name, meta in entries:
            s = len(self._meta)
            self._meta.append((k, name, np.asarray(meta.T_wc), np.asarray(meta.K, dtype=np.float64)))
            ok_events = np.asarray(meta.events) >= min_events
            t = np.asarray(meta.t)
            for i in range(len(t)):
                for j in range(i + 1, len(t)):
                    if (ok_events[i] and ok_events[j] and t[j] - t[i] <= max_baseline_s + 1e-9
                            and float(meta.overlap[i, j]) >= min_overlap):
                        pairs.append((s, i, j))
        self.pairs = np.array(pairs, dtype=np.int64).reshape(-1, 3)
        self._parallax: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.pairs)

    def set_epoch(self, epoch: int) -> None:
        """Change the augmentation draws (they are a function of seed, epoch and index)."""
        self.epoch = int(epoch)

    def baselines(self) -> np.ndarray:
        """Translation between the two views of every pair (metres), for reporting the spread."""
        out = np.empty(len(self.pairs))
        for n, (s, i, j) in enumerate(self.pairs):
            T = self._meta[s][2]
            out[n] = np.linalg.norm(T[i, :3, 3] - T[j, :3, 3])
        return out

    def parallax(self) -> np.ndarray:
        """Baseline over scene depth of every pair (translation between the views over the median
        depth of the first view): how visible the translation is, for weighting the draws.
        Computed once (it reads every depth map)."""
        if self._parallax is not None:
            return self._parallax
        depth: dict[tuple[int, int], float] = {}
        out = np.empty(len(self.pairs))
        for n, (s, i, j) in enumerate(self.pairs):
            if (s, i) not in depth:
                d = self._window(s, i, "depth").astype(np.float32)
                depth[(s, i)] = float(np.median(d[d > 0])) if (d > 0).any() else np.inf
            T = self._meta[s][2]
            out[n] = np.linalg.norm(T[i, :3, 3] - T[j, :3, 3]) / depth[(s, i)]
        self._parallax = out
        return out

    def _window(self, s: int, i: int, what: str) -> np.ndarray:
        k, name = self._meta[s][:2]
        if self._banks is not None:
            return getattr(self._banks[k], what)[i]
        return self._reader.group(k, name)[what][i]

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        s, i, j = (int(v) for v in self.pairs[index])
        rng = np.random.default_rng([self.seed, self.epoch, index])
        if self.augment and rng.random() < 0.5:
            i, j = j, i
        vox1 = self._window(s, i, "vox").astype(np.float32)
        vox2 = self._window(s, j, "vox").astype(np.float32)
        H, W = vox1.shape[-2:]
        change = ViewChange.draw(rng, H, W, self.max_zoom) if self.augment else ViewChange(None)
        if self.augment:
            sign = -1.0 if rng.random() < 0.5 else 1.0  # polarity flip
            if rng.random() < 0.5:  # time reversal: bins reversed, polarity negated
                vox1, vox2, sign = vox1[::-1], vox2[::-1], -sign
            gain = sign * float(np.exp(rng.uniform(*np.log(GAIN_RANGE))))
            vox1 = _dropout_noise(change.grid(vox1, "bilinear") * gain, rng)
            vox2 = _dropout_noise(change.grid(vox2, "bilinear") * gain, rng)
        if self.normalize == "nonzero":
            vox1, vox2 = normalize_voxels(vox1), normalize_voxels(vox2)
        out = {"vox1": torch.from_numpy(np.ascontiguousarray(vox1, dtype=np.float32)),
               "vox2": torch.from_numpy(np.ascontiguousarray(vox2, dtype=np.float32))}
        if not self.labeled:
            return out
        T_wc, K = self._meta[s][2], self._meta[s][3]
        d1 = change.grid(self._window(s, i, "depth").astype(np.float32), "nearest")
        d2 = change.grid(self._window(s, j, "depth").astype(np.float32), "nearest")
        T_12 = change.pose(np.linalg.inv(T_wc[i]) @ T_wc[j])
        out.update(pair_geometry(d1, d2, change.intrinsics(K, H, W), T_12))
        return out


def pair_geometry(depth1: np.ndarray, depth2: np.ndarray, K: np.ndarray, T_12: np.ndarray) -> dict[str, torch.Tensor]:
    """Ground truth of a pair: pointmaps of both views in view 1's frame, masks, K, T_12."""
    pts1 = backproject(depth1, K)
    pts2 = backproject(depth2, K) @ T_12[:3, :3].T.astype(np.float32) + T_12[:3, 3].astype(np.float32)
    valid1, valid2 = depth1 > 0, depth2 > 0
    pts2[~valid2] = 0
    return {
        "pts1": torch.from_numpy(pts1), "pts2": torch.from_numpy(np.ascontiguousarray(pts2, dtype=np.float32)),
        "valid1": torch.from_numpy(valid1), "valid2": torch.from_numpy(valid2),
        "depth1": torch.from_numpy(np.ascontiguousarray(depth1)),
        "depth2": torch.from_numpy(np.ascontiguousarray(depth2)),
        "K": torch.from_numpy(K.astype(np.float32)), "T_12": torch.from_numpy(T_12.astype(np.float32)),
    }


def backproject(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """``(H, W, 3)`` camera-frame points of a z-depth map (0 where depth is 0)."""
    H, W = depth.shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float32)
    x = (u - np.float32(K[0, 2])) / np.float32(K[0, 0])
    y = (v - np.float32(K[1, 2])) / np.float32(K[1, 1])
    return np.stack([x * depth, y * depth, depth], axis=-1).astype(np.float32)


def _dropout_noise(vox: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Drop a random fraction (0-20%) of voxel cells and add sparse noise (0-0.5% of cells)."""
    drop = rng.uniform(0.0, 0.2)
    out = vox * (rng.random(vox.shape, dtype=np.float32) >= drop)
    noise = rng.uniform(0.0, 0.005)
    hit = rng.random(vox.shape, dtype=np.float32) < noise
    return out + hit * rng.choice(np.array([-1.0, 1.0], dtype=np.float32), vox.shape)


class _Meta:
    def __init__(self, t, events, overlap, T_wc, K):
        self.t, self.events, self.overlap, self.T_wc, self.K = t, events, overlap, T_wc, K


def _holdout(name: str, fraction: float) -> bool:
    return (zlib.crc32(name.encode()) % 10000) < fraction * 10000


def _shard_paths(source: Path) -> list[Path]:
    if source.is_file():
        return [source]
    if not source.is_dir():
        raise InputError(source, "no such shard file or dataset folder")
    paths = sorted(source.glob("shard_*.h5"))
    if not paths:
        raise InputError(source, "holds no shard_*.h5 files (make them with event3r-stream make-dataset)")
    return paths
