"""The visual-inertial start's scale, try by try: the linear solve's against the search's.

Runs the pipeline (``event3r-stream run``, the given config, zenoh off) on each recording and,
at every try of the start that reaches the scale search (``Odometry._search_scale``, wrapped
here to be measured; after a search that could not tell, the next waits, ``search_backoff_s``),
prints the linear solve's scale and the search's, each as a share of the
true scale of the visual map at that moment (the Sim(3) alignment of the keyframe positions the
try was given onto the ground truth: 1.000 is exact), with their standard errors, the tilt the
search gave gravity's direction and the search's time. The start takes a try's scale where
the search's standard error is under ``search_scale_error`` (else the linear one's under
``max_scale_error``) and the next try agrees.

    .venv/bin/python bench/vi_search.py data/val/val_lowlight_room.h5 [...] [--config C]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from event3r_stream.cli import main as cli
from event3r_stream.io import open_recording
from event3r_stream.mapping.geometry import umeyama
from event3r_stream.mapping.odometry import Odometry
from event3r_stream.poses import interpolate


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def tries(path: Path, config: Path | None) -> list[str]:
    """Table rows of one recording's searched tries."""
    with open_recording(path) as rec:
        gt = rec.groundtruth.poses
    rows: list[str] = []
    search = Odometry._search_scale

    def measured(self: Odometry, init, frames):
        t0 = time.perf_counter()
        found = search(self, init, frames)
        ms = 1e3 * (time.perf_counter() - t0)
        keyframes = [k for _, _, k in frames if k is not None]
        centres = np.stack([self.keyframes[k].T_wc[:3, 3] for k in keyframes])
        truth = umeyama(centres, interpolate(gt, np.array([self.keyframes[k].t_s for k in keyframes]))[:, :3, 3]).s
        cell = "-" if found is None else (f"{found.scale / truth:.3f} ({found.scale_sigma:.3f}) | "
                                          f"{_angle_deg(found.R @ init.R.T):.1f}")
        if found is None:
            cell += " | -"
        rows.append(f"| {path.stem} | {frames[-1][0]:.2f} | {len(keyframes)} | "
                    f"{init.scale / truth:.3f} ({init.scale_sigma:.3f}) | {cell} | {ms:.0f} |")
        return found

    Odometry._search_scale = measured
    try:
        with tempfile.TemporaryDirectory() as out:
            args = ["run", str(path), "--out", out, "--no-zenoh"] + (["--config", str(config)] if config else [])
            cli(args)
    finally:
        Odometry._search_scale = search
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recordings", nargs="+", type=Path)
    ap.add_argument("--config", type=Path, default=None)
    args = ap.parse_args()
    table = ["| recording | try (s) | keyframes | linear / true (std. error) | search / true (std. error) "
             "| tilt (deg) | search (ms) |", "|---|---|---|---|---|---|---|"]
    for path in args.recordings:
        table += tries(path, args.config)
    print("\n".join(table))


if __name__ == "__main__":
    main()
