"""A picture of one simulated sequence: an event frame, its depth map and the trajectory."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_sequence(h5_path: str | Path, out_png: str | Path, t_s: float | None = None, window_s: float = 0.03) -> Path:
    """Save a three-panel figure of a project HDF5 file with ground truth (atomically)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..io.files import atomic_path
    from ..io.project_h5 import ProjectH5Recording

    rec = ProjectH5Recording(h5_path)
    try:
        t0, t1 = rec.time_range()
        gt = rec.groundtruth
        t_mid = 0.5 * (t0 + t1) / 1e6 if t_s is None else t_s
        a = int((t_mid - window_s / 2) * 1e6)
        w, h = rec.sensor_size
        frame = np.zeros((h, w))
        for ev in rec.chunks(a, a + int(window_s * 1e6)):
            np.add.at(frame, (ev.y.astype(int), ev.x.astype(int)), ev.p)
        k = int(np.argmin(np.abs(gt.depth_t - t_mid)))
        depth = np.asarray(gt.load_depth(k))
        poses = gt.poses
    finally:
        rec.close()
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    lim = max(1.0, np.percentile(np.abs(frame), 99))
    axes[0].imshow(frame, cmap="bwr", vmin=-lim, vmax=lim)
    axes[0].set_title(f"events, {window_s * 1e3:.0f} ms at t = {t_mid:.2f} s (red ON, blue OFF)")
    shown = np.where(depth > 0, depth, np.nan)
    im = axes[1].imshow(shown, cmap="jet")
    fig.colorbar(im, ax=axes[1], label="z-depth [m] (white: sky)")
    axes[1].set_title(f"ground-truth depth at t = {gt.depth_t[k]:.2f} s")
    axes[2].plot(poses[:, 1], poses[:, 2], "k-", lw=1)
    i = int(np.argmin(np.abs(poses[:, 0] - t_mid)))
    axes[2].plot(poses[i, 1], poses[i, 2], "ro", label="event frame")
    axes[2].plot(poses[0, 1], poses[0, 2], "g^", label="start")
    axes[2].set_aspect("equal", adjustable="datalim")
    axes[2].set_xlabel("x [m]")
    axes[2].set_ylabel("y [m]")
    axes[2].legend()
    axes[2].set_title("camera trajectory (top view)")
    for ax in axes[:2]:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    out_png = Path(out_png)
    with atomic_path(out_png) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)
    return out_png
