"""How far the geometric source's tracks drift from the truth as they age, with and without frames
that borrow the previous window's events.

For each sequence, ``GeometricSource`` (default ``[frontend]``, no IMU) runs ``frame`` and
``observe`` over every 50 ms window, as the pipeline does, once with the default frames and once
with ``borrow_below = 1``: a stream under 1 event per pixel a window (running mean) frames each
window with the previous one's events, as every such window did before 2026-12-24. Each live track is scored in every later window against the true position of its
first pixel: the ground-truth depth there (the depth map nearest its first window; corners whose
3x3 depths differ by more than 5 % are left out: the truth is ambiguous at depth edges),
back-projected, moved by the ground-truth poses and projected. Reported per sequence and age
(windows since the track began): the tracks scored and their median error (px).

    .venv/bin/python bench/track_drift.py [--data data/val] [--demo data/demo.h5] [--only NAME ...]
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from event3r_stream import poses  # noqa: E402
from event3r_stream.frontend.geometric import GeometricConfig, GeometricSource  # noqa: E402
from event3r_stream.io import open_recording  # noqa: E402
from event3r_stream.windowing import Windower  # noqa: E402
from frame_tracking import true_positions  # noqa: E402

SEQUENCES = ("val_lowlight_room", "val_office_rolled", "val_street_slider", "val_office_handheld",
             "val_tabletop_closeup", "val_gallery_pauses")
AGES = (1, 2, 5, 12)
EDGE = 0.05  # a corner whose 3x3 depths spread by more than this share is at a depth edge
FRAMES = {"default": GeometricConfig(), "borrow_below 1": replace(GeometricConfig(), borrow_below=1.0)}


def drift(path: Path, config: GeometricConfig) -> dict[int, list[float]]:
    """Errors (px) of every scored track, by age in windows."""
    rec = open_recording(path)
    cam, gt = rec.camera, rec.groundtruth
    grid = cam.fit(cam.width, cam.height)
    source = GeometricSource(cam, config)
    births: dict[int, tuple[int, np.ndarray, float, np.ndarray] | None] = {}
    depths: dict[int, np.ndarray] = {}
    errors: dict[int, list[float]] = {}
    for n, w in enumerate(Windower(dt_us=50_000).windows(rec.chunks())):
        source.observe(w.t_ref_s, source.frame(w))
        tracks = source.tracker.tracks()
        T = poses.interpolate(gt.poses, np.array([w.t_ref_s]))[0]
        for j, p in zip(tracks.ids.tolist(), tracks.pts.astype(np.float64)):
            if j not in births:
                births[j] = _birth(n, p, T, gt, w.t_ref_s, cam, grid, depths)
                continue
            b = births[j]
            if b is not None:
                q = true_positions(b[1][None], np.array([b[2]]), cam.K, b[3], T)[0]
                if np.all(np.isfinite(q)):
                    errors.setdefault(n - b[0], []).append(float(np.linalg.norm(q - p)))
    return errors


def _birth(n, p, T, gt, t_s, cam, grid, depths):
    """``(window, pixel, true depth, pose)`` of a new track, None where its depth is ambiguous."""
    i = int(np.argmin(np.abs(gt.depth_t - t_s)))
    if i not in depths:
        depths[i] = cam.sample_raw(gt.load_depth(i), grid)
    d = depths[i]
    u, v = int(round(p[0])), int(round(p[1]))
    patch = d[max(v - 1, 0):v + 2, max(u - 1, 0):u + 2]
    if patch.size == 0 or not np.all(np.isfinite(patch) & (patch > 0)) or np.ptp(patch) > EDGE * np.median(patch):
        return None
    return n, p.copy(), float(d[v, u]), T


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("data/val"))
    ap.add_argument("--demo", type=Path, default=Path("data/demo.h5"))
    ap.add_argument("--only", nargs="*", help="sequence names (default: a set of the sparser ones and the demo)")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    names = args.only or (*SEQUENCES, "demo")
    paths = [args.demo if s == "demo" else args.data / f"{s}.h5" for s in names]
    paths = [p for p in paths if p.exists()]
    t0 = time.perf_counter()
    print("| sequence | frames |" + "".join(f" age {a}: tracks | median px |" for a in AGES))
    print("|" + "---|" * (2 + 2 * len(AGES)))
    for path in paths:
        for label, config in FRAMES.items():
            errors = drift(path, config)
            cells = "".join(f" {len(errors.get(a, []))} | {np.median(errors[a]):.2f} |" if errors.get(a)
                            else " 0 | - |" for a in AGES)
            print(f"| {path.stem} | {label} |{cells}", flush=True)
    print(f"\n{time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
