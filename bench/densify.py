"""Keyframe depth cost: ``densify.correct_depth`` and ``landmark_depth`` per keyframe, with the
Gaussian filter they use (OpenCV's) against scipy.ndimage's (the same kernel) in one run.

A synthetic keyframe on the pipeline's 128x96 depth grid: a smooth depth, a network's depth with
its own error, and ``--landmarks`` landmarks at random pixels with log-depth errors. Each
function is timed ``--repeats`` times with each filter (the median kept), one thread, process
CPU time; the outputs of the two filters are compared (they must agree).

    .venv/bin/python bench/densify.py [--landmarks N] [--repeats R]
"""

from __future__ import annotations

import argparse
from unittest import mock

import cv2
import numpy as np
from _timing import median_cpu_s
from scipy.ndimage import gaussian_filter

from event3r_stream.mapping import densify

W, H = 128, 96


def keyframe(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(network depth, landmark pixels, depths, log-depth errors)`` of a synthetic keyframe."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:H, 0:W]
    truth = 2.0 + 1.5 * np.sin(u / 30.0) + v / 60.0
    net = 0.4 * truth * np.exp(0.2 * rng.normal(size=truth.shape))
    uv = np.stack([rng.uniform(0, W - 1, n), rng.uniform(0, H - 1, n)], axis=1)
    iu, iv = np.rint(uv).astype(int).T
    z = truth[iv, iu] * np.exp(0.05 * rng.normal(size=n))
    return net, uv, z, rng.uniform(0.05, 0.3, n)


def scipy_blur(image: np.ndarray, sigma_px: float) -> np.ndarray:
    return gaussian_filter(image, sigma_px, mode="constant")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--landmarks", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=50)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    net, uv, z, sigma = keyframe(args.landmarks)
    calls = {"correct_depth": lambda: densify.correct_depth(net, uv, z, sigma=sigma),
             "landmark_depth": lambda: densify.landmark_depth((H, W), uv, z, sigma=sigma)}
    print(f"keyframe depth on a {W}x{H} grid, {args.landmarks} landmarks, one thread (median of {args.repeats}):")
    for name, call in calls.items():
        ours = call()
        ours_s = median_cpu_s(call, args.repeats)
        with mock.patch.object(densify, "_blur", scipy_blur):
            ref = call()
            ref_s = median_cpu_s(call, args.repeats)
        same = np.allclose(ours.depth, ref.depth, rtol=1e-9, equal_nan=True)
        print(f"  {name}: {ours_s * 1e3:.2f} ms with OpenCV's filter, {ref_s * 1e3:.2f} ms with scipy's "
              f"({ours_s / ref_s:.2f}x), the same depth: {same}")
        if not same:
            raise SystemExit(f"{name}: the two filters disagree")


if __name__ == "__main__":
    main()
