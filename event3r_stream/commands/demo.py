"""``event3r-stream demo``: a self-contained run on a small built-in synthetic recording.

For now it writes the synthetic recording in the project format, prints ``info`` on it and
saves a picture of the voxel grid of one window; the full reconstruction pipeline replaces it.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from ..camera import Camera
from ..events import Events
from ..io import open_recording
from ..io.files import atomic_path
from ..io.project_h5 import write_project_h5
from ..voxel import Voxelizer
from ..windowing import Windower
from .info import describe, format_text

HELP = "run the demo on a built-in synthetic recording (writes to --out, default out/demo)"
SIZE = (346, 260)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    p.add_argument("--seconds", type=float, default=1.0, help="length of the synthetic recording")


def synthetic_recording(seconds: float = 1.0, seed: int = 0) -> tuple[Events, Camera, np.ndarray]:
    """Bright vertical bars sweeping across a DAVIS346-sized sensor (edges fire events), a mild
    radtan camera, and a camera trajectory translating along x, as TUM rows."""
    rng = np.random.default_rng(seed)
    w, h = SIZE
    cam = Camera(np.array([[250.0, 0, 172.5], [0, 250.0, 129.5], [0, 0, 1]]), w, h,
                 np.array([-0.05, 0.01, 0, 0, 0]))
    parts = []
    for x0, speed, width in ((-40.0, 300.0, 25), (-150.0, 420.0, 12), (-260.0, 520.0, 40)):
        for edge, pol in ((0, 1), (width, -1)):
            cols = np.arange(w)
            t_cross = (cols - x0 - edge) / speed
            keep = (t_cross >= 0) & (t_cross < seconds)
            cc, yy = np.meshgrid(cols[keep], np.arange(h), indexing="ij")
            tt = np.repeat(t_cross[keep], h) + rng.normal(0, 2e-4, cc.size)
            parts.append(np.stack([cc.ravel(), yy.ravel(), tt, np.full(cc.size, pol)], 1))
    noise = int(2000 * seconds)
    parts.append(np.stack([rng.integers(0, w, noise), rng.integers(0, h, noise),
                           rng.uniform(0, seconds, noise), rng.choice([-1, 1], noise)], 1))
    ev = np.concatenate(parts)
    ev = ev[(ev[:, 2] >= 0) & (ev[:, 2] < seconds)]
    ev = ev[np.argsort(ev[:, 2], kind="stable")]
    events = Events.from_arrays(ev[:, 0], ev[:, 1], np.rint(ev[:, 2] * 1e6), ev[:, 3], w, h, source="synthetic")
    t = np.arange(0, seconds, 0.01)
    poses = np.column_stack([t, 0.5 * t, np.zeros_like(t), np.zeros_like(t),
                             np.zeros_like(t), np.zeros_like(t), np.zeros_like(t), np.ones_like(t)])
    return events, cam, poses


def save_voxel_picture(grid: np.ndarray, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    T = grid.shape[0]
    lim = float(np.abs(grid).max()) or 1.0
    fig, axes = plt.subplots(1, T, figsize=(3 * T, 2.6), constrained_layout=True)
    for n, ax in enumerate(axes):
        im = ax.imshow(grid[n], cmap="RdBu_r", vmin=-lim, vmax=lim)
        ax.set_title(f"bin {n}" + (" (reference)" if n == (T - 1) // 2 else ""), fontsize=9)
        ax.axis("off")
    fig.colorbar(im, ax=axes, shrink=0.8, label="signed events")
    fig.suptitle(title, fontsize=10)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    events, cam, poses = synthetic_recording(args.seconds)
    h5 = write_project_h5(out / "synthetic.h5", events, cam, poses=poses)
    with open_recording(h5) as rec:
        print(format_text(describe(rec)))
        windower = Windower()
        window = max(windower.windows(rec.chunks()), key=lambda w: len(w.events))  # the busiest
        vox = Voxelizer(rec.camera, bins=5, size=(128, 96))
        grid = vox(window.events, window.t0_us, window.dt_us)
    png = out / "voxels.png"
    save_voxel_picture(grid, png, f"window {window.index}: {len(window.events):,} events, "
                                  f"t_ref = {window.t_ref_s:.3f} s, 128x96, T = 5")
    print(f"wrote {h5} and {png}")
    return 0
