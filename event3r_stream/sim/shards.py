"""Banks of simulated training windows, and their HDF5 shards (``make-dataset``).

A *bank* is one random sequence reduced to what training needs: ``N`` windows of 50 ms, each
as a voxel grid at the model resolution (events simulated at the sensor's native resolution,
then mapped onto the model grid by :class:`~event3r_stream.voxel.Voxelizer`, exactly as real
recordings are), the z-depth rendered on the model grid at the window's centre-bin time, the
pose ``T_wc`` at that time, the model-grid intrinsics ``K``, event counts, and the covisibility
of every pair of windows. Windows are simulated independently, each from references drawn inside
the threshold band (the state of a sensor that has been moving), so gaps between windows cost
nothing.

Shard layout (``DIR/shard_00000.h5``, ...; ``DIR/manifest.json`` lists finished shards)::

    /<sequence name>/vox       (N, T, H, W) float16
    /<sequence name>/depth     (N, H, W) float16, metres, 0 = no surface
    /<sequence name>/T_wc      (N, 4, 4) float64
    /<sequence name>/t         (N,) float64, centre-bin times in seconds
    /<sequence name>/K         (3, 3) float64
    /<sequence name>/events    (N,) int64, events per window
    /<sequence name>/overlap   (N, N) float16, covisibility of window pairs
    attribute spec: the SequenceSpec as JSON
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import torch

from ..io.files import atomic_path, write_bytes_atomic
from ..voxel import Voxelizer
from .catalogue import SequenceSpec, build, random_spec
from .esim import EventSimulator
from .render import Renderer

MODEL_SIZE = (128, 96)
WINDOW_S = 0.05
BINS = 5
FORMAT = "event3r-stream-bank/1"


@dataclass
class Bank:
    """The windows of one sequence (arrays in memory; see the module docstring for shapes)."""

    name: str
    vox: np.ndarray
    depth: np.ndarray
    T_wc: np.ndarray
    t: np.ndarray
    K: np.ndarray
    events: np.ndarray
    overlap: np.ndarray
    spec: str = "{}"

    def __len__(self) -> int:
        return len(self.t)


def simulate_bank(spec: SequenceSpec, windows: int = 16, stride_s: float = 0.1, size: tuple[int, int] = MODEL_SIZE,
                  bins: int = BINS, window_s: float = WINDOW_S, device: str | torch.device = "cpu",
                  compile: bool = False) -> Bank:
    """Simulate ``windows`` windows of ``spec`` every ``stride_s`` seconds (centres from 0.1 s on)."""
    seq = build(spec)
    renderer = Renderer(seq.scene, seq.camera, device, compile=compile)
    vox = Voxelizer(seq.camera, bins, size)
    grid_cam = vox.grid_camera
    depth_renderer = Renderer(seq.scene, grid_cam, device, textures=renderer.textures, compile=compile)
    sim = EventSimulator(renderer, seq.trajectory, seq.config, seed=spec.seed)
    centres = 0.1 + stride_s * np.arange(windows)
    centres = centres[centres + window_s / 2 <= spec.duration]
    grids, counts = [], []
    for tc in centres:
        t0 = tc - window_s / 2
        sim.start(t0, random_state=True)
        events = sim.run(t0, t0 + window_s)
        grids.append(vox(events, int(round(t0 * 1e6)), int(round(window_s * 1e6))))
        counts.append(len(events))
    T_wc = seq.trajectory.poses(centres)
    depth = depth_renderer.render(T_wc, intensity=False).depth.cpu().numpy()
    return Bank(spec.name, np.stack(grids).astype(np.float16), depth.astype(np.float16), T_wc, centres,
                grid_cam.K.copy(), np.array(counts, dtype=np.int64), covisibility(depth, T_wc, grid_cam.K),
                spec.to_json())


def covisibility(depth: np.ndarray, T_wc: np.ndarray, K: np.ndarray, stride: int = 4, tol: float = 0.1) -> np.ndarray:
    """``(N, N)`` fraction of window i's surface (sampled every ``stride`` pixels) seen unoccluded
    by window j, symmetrized by the minimum."""
    N, H, W = depth.shape
    v, u = np.mgrid[0:H:stride, 0:W:stride]
    z = depth[:, v, u].reshape(N, -1).astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, dtype=np.float64)], -1)
    pts = rays.reshape(1, -1, 3) * z[..., None]  # (N, P, 3) camera frames
    world = np.einsum("nij,npj->npi", T_wc[:, :3, :3], pts) + T_wc[:, None, :3, 3]
    out = np.zeros((N, N))
    valid = z > 0
    for j in range(N):
        R, t = T_wc[j, :3, :3], T_wc[j, :3, 3]
        cam = np.einsum("ji,npj->npi", R, world - t)  # (N, P, 3) in camera j
        zc = cam[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uj = np.rint(K[0, 0] * cam[..., 0] / zc + K[0, 2]).astype(np.int64)
            vj = np.rint(K[1, 1] * cam[..., 1] / zc + K[1, 2]).astype(np.int64)
        inside = valid & (zc > 0) & (uj >= 0) & (uj < W) & (vj >= 0) & (vj < H)
        dj = np.where(inside, depth[j][vj.clip(0, H - 1), uj.clip(0, W - 1)], 0).astype(np.float64)
        seen = inside & (np.abs(dj - zc) < tol * zc)
        out[:, j] = seen.sum(1) / np.maximum(valid.sum(1), 1)
    return np.minimum(out, out.T).astype(np.float16)


# --- shards ---------------------------------------------------------------------------------


def write_shard(path: str | Path, banks: list[Bank]) -> None:
    """Write banks into one shard file (atomic)."""
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        f.attrs["format"] = FORMAT
        for bank in banks:
            g = f.create_group(bank.name)
            n = len(bank)
            g.create_dataset("vox", data=bank.vox, chunks=(1, *bank.vox.shape[1:]))
            g.create_dataset("depth", data=bank.depth, chunks=(1, *bank.depth.shape[1:]))
            for key in ("T_wc", "t", "K", "events", "overlap"):
                g.create_dataset(key, data=getattr(bank, key))
            g.attrs["spec"] = bank.spec
            g.attrs["windows"] = n


def read_shard(path: str | Path) -> list[Bank]:
    """All banks of a shard, fully in memory."""
    with h5py.File(path, "r") as f:
        return [Bank(name, *(g[k][()] for k in ("vox", "depth", "T_wc", "t", "K", "events", "overlap")),
                     spec=str(g.attrs.get("spec", "{}"))) for name, g in f.items()]


def shard_seeds(seed: int, shard: int, per_shard: int) -> list[int]:
    """Sequence seeds of a shard: a function of the dataset seed and the shard index only."""
    return [int(s) for s in np.random.SeedSequence([seed, shard]).generate_state(per_shard)]


def _make_shard(job: tuple) -> dict:
    path, seed, shard, per_shard, windows, stride, duration, compile, upright = job
    torch.set_num_threads(1)
    start = time.perf_counter()
    banks = []
    for i, s in enumerate(shard_seeds(seed, shard, per_shard)):
        spec = random_spec(s, duration, upright=upright)
        bank = simulate_bank(spec, windows, stride, compile=compile)
        bank.name = f"seq_{shard:05d}_{i:02d}"
        banks.append(bank)
    write_shard(path, banks)
    return {"file": Path(path).name, "shard": shard, "sequences": len(banks),
            "windows": int(sum(len(b) for b in banks)), "seconds": round(time.perf_counter() - start, 2)}


def make_dataset(out: str | Path, sequences: int, seed: int = 0, per_shard: int = 4, windows: int = 16,
                 stride_s: float = 0.1, jobs: int = 2, compile: bool = False, progress: bool = True,
                 upright: bool = False) -> dict:
    """Simulate ``sequences`` random sequences into shards under ``out``; resumes finished shards.

    ``upright``: the earlier draws (an upright camera, objects on the floor) instead of a camera
    rolled over the whole circle and pitched up and down (:func:`~.catalogue.random_spec`)."""
    from concurrent.futures import ProcessPoolExecutor
    import multiprocessing as mp

    from tqdm import tqdm

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    duration = 0.1 + stride_s * windows + WINDOW_S
    manifest_path = out / "manifest.json"
    manifest = json.loads(manifest_path.read_text()) if manifest_path.exists() else {}
    params = {"format": FORMAT, "seed": seed, "per_shard": per_shard, "windows": windows, "stride_s": stride_s,
              "window_s": WINDOW_S, "bins": BINS, "size": list(MODEL_SIZE),
              "orientation": "upright" if upright else "free"}
    if "params" in manifest:  # folders made before the orientation was drawn hold upright sequences
        manifest["params"].setdefault("orientation", "upright")
    if manifest and manifest.get("params") != params:
        from ..errors import InputError

        raise InputError(manifest_path, f"made with other settings {manifest.get('params')}; use another --out")
    done = {s["shard"]: s for s in manifest.get("shards", []) if (out / s["file"]).exists()}
    n_shards = int(np.ceil(sequences / per_shard))
    todo = [(out / f"shard_{k:05d}.h5", seed, k, per_shard, windows, stride_s, duration, compile, upright)
            for k in range(n_shards) if k not in done]
    bar = tqdm(total=n_shards * per_shard, initial=len(done) * per_shard, unit="seq", desc="make-dataset",
               disable=not progress)

    def save() -> None:
        shards = sorted(done.values(), key=lambda s: s["shard"])
        body = {"params": params, "shards": shards, "sequences": sum(s["sequences"] for s in shards),
                "windows": sum(s["windows"] for s in shards)}
        write_bytes_atomic(manifest_path, json.dumps(body, indent=1).encode())

    if jobs <= 1:
        results = map(_make_shard, todo)
        pool = None
    else:
        pool = ProcessPoolExecutor(jobs, mp_context=mp.get_context("spawn"))
        results = pool.map(_make_shard, todo)
    try:
        for info in results:
            done[info["shard"]] = info
            save()
            bar.update(info["sequences"])
    finally:
        bar.close()
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    save()
    return json.loads(manifest_path.read_text())
