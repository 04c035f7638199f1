"""Which event frame tracks best: corners and KLT on each kind of frame, scored by the true flow.

For each sequence (the validation set and the demo, first ``--seconds`` of each) and each frame
configuration (kind, blur, splat): 50 ms windows; Shi-Tomasi corners (400, quality 0.01,
distance 5) on window i's frame, pyramidal KLT (21x21, 3 levels) into window i+gap (gaps 1 and
2) with a forward-backward check (1 px). Each surviving track is scored against the true
position of its corner in window i+gap: the ground-truth depth map nearest window i's centre
time (z-depth on the raw sensor grid, resampled onto the undistorted grid), back-projected with
``K``, moved by the ground-truth poses interpolated at the two centre times and projected with
``K``. Corners whose 3x3 neighbourhood of depths disagrees by more than 0.5 px of true flow
(depth edges: the truth is ambiguous there) are left out and counted. "compensated" frames take
the ground-truth angular velocity over each window (the stand-in for a gyro or the current
motion estimate).

Beside them, the pipeline's own frames (``GeometricSource.frame``: counts of at most 1 event per
pixel, nearest the window's centre; on a very sparse stream with the previous window's events
too, so that at gap 1 the two frames share events).

Reported per sequence and configuration and gap: corners per pair, tracks surviving the FB
check, median endpoint error (px), share within 1 px, and good tracks (within 1 px) per pair.

    .venv/bin/python bench/frame_tracking.py [--data data/val] [--demo data/demo.h5] [--seconds 2]
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from event3r_stream import poses  # noqa: E402
from event3r_stream.eventframe import EventFrames, angular_velocity  # noqa: E402
from event3r_stream.frontend.geometric import GeometricSource  # noqa: E402
from event3r_stream.io import open_recording  # noqa: E402
from event3r_stream.windowing import Windower  # noqa: E402

SEQUENCES = ("val_office_handheld", "val_corridor_fast", "val_hall_shake", "val_lowlight_room",
             "val_square_rotation", "val_street_slider", "val_hdr_window", "val_tabletop_closeup",
             "val_gallery_pauses")
CONFIGS: dict[str, dict] = {
    "count s0": dict(kind="count", sigma=0.0),
    "count s0.5": dict(kind="count", sigma=0.5),
    "count s1": dict(kind="count", sigma=1.0),
    "count s2": dict(kind="count", sigma=2.0),
    "count s1 nearest": dict(kind="count", sigma=1.0, splat="nearest"),
    "time_surface s0 tau=dt/4": dict(kind="time_surface", sigma=0.0, tau_us=12_500),
    "time_surface s1 tau=dt/4": dict(kind="time_surface", sigma=1.0, tau_us=12_500),
    "time_surface s1 tau=dt/2": dict(kind="time_surface", sigma=1.0, tau_us=25_000),
    "time_surface s1 tau=dt": dict(kind="time_surface", sigma=1.0, tau_us=50_000),
    "compensated s0": dict(kind="compensated", sigma=0.0),
    "compensated s0 nearest": dict(kind="compensated", sigma=0.0, splat="nearest"),
    "compensated s0.5": dict(kind="compensated", sigma=0.5),
    "compensated s1": dict(kind="compensated", sigma=1.0),
    "compensated s2": dict(kind="compensated", sigma=2.0),
}
# the pipeline's own frames (GeometricSource.frame): counts, at most 1 event per pixel; a very sparse
# stream's frames take the previous window's events too, so that consecutive frames share events
PIPELINE = "pipeline frame (count s0.5, borrows when sparse)"
NAMES = (*CONFIGS, PIPELINE)
GAPS = (1, 2)
CORNERS = dict(maxCorners=400, qualityLevel=0.01, minDistance=5)
LK = dict(winSize=(21, 21), maxLevel=2,  # 3 pyramid levels
          criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
FB_PX = 1.0
AMBIGUOUS_PX = 0.5


@dataclass
class Window:
    t_ref_s: float
    T_wc: np.ndarray
    depth: np.ndarray  # (H, W) z-depth on the undistorted grid, 0 = nothing (sky), NaN = unseen
    frames: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass
class Score:
    pairs: int = 0
    corners: int = 0
    survivors: int = 0
    ambiguous: int = 0
    errors: list = field(default_factory=list)

    def add(self, corners: int, survivors: int, ambiguous: int, err: np.ndarray) -> None:
        self.pairs += 1
        self.corners += corners
        self.survivors += survivors
        self.ambiguous += ambiguous
        self.errors.append(err)

    def summary(self) -> dict[str, float]:
        err = np.concatenate(self.errors) if self.errors else np.zeros(0)
        n = max(self.pairs, 1)
        return {"corners": self.corners / n, "tracks": self.survivors / n,
                "survive": self.survivors / max(self.corners, 1),
                "epe": float(np.median(err)) if err.size else float("nan"),
                "within1": float(np.mean(err <= 1.0)) if err.size else float("nan"),
                "good": float(np.sum(err <= 1.0)) / n, "ambiguous": self.ambiguous / max(self.survivors, 1)}


def true_positions(q: np.ndarray, depth: np.ndarray, K: np.ndarray, T_i: np.ndarray, T_j: np.ndarray) -> np.ndarray:
    """Pixels ``q (N,2)`` of view i with z-depths ``depth (N,)`` (0: at infinity) -> their pixels in
    view j (NaN behind the camera). Poses are camera-to-world."""
    ray = np.column_stack([(q[:, 0] - K[0, 2]) / K[0, 0], (q[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(q))])
    T_ji = np.linalg.inv(T_j) @ T_i
    R, t = T_ji[:3, :3], T_ji[:3, 3]
    far = depth <= 0
    X = ray @ R.T + np.where(far[:, None], 0.0, t[None, :] / np.where(far, 1.0, depth)[:, None])  # X_j / depth
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.column_stack([K[0, 0] * X[:, 0] / X[:, 2] + K[0, 2], K[1, 1] * X[:, 1] / X[:, 2] + K[1, 2]])
    uv[X[:, 2] <= 1e-6] = np.nan
    return uv


def score_pair(a: Window, b: Window, name: str, K: np.ndarray, score: Score) -> None:
    img_a, img_b = a.frames[name], b.frames[name]
    p0 = cv2.goodFeaturesToTrack(img_a, **CORNERS)
    if p0 is None:
        score.add(0, 0, 0, np.zeros(0))
        return
    p1, st, _ = cv2.calcOpticalFlowPyrLK(img_a, img_b, p0, None, **LK)
    pb, st_b, _ = cv2.calcOpticalFlowPyrLK(img_b, img_a, p1, None, **LK)
    q0, q1 = p0.reshape(-1, 2).astype(np.float64), p1.reshape(-1, 2).astype(np.float64)
    ok = (st.ravel() == 1) & (st_b.ravel() == 1) & (np.linalg.norm(pb.reshape(-1, 2) - q0, axis=1) < FB_PX)
    q0, q1 = q0[ok], q1[ok]
    H, W = a.depth.shape
    iu, iv = np.rint(q0[:, 0]).astype(int), np.rint(q0[:, 1]).astype(int)
    # the true position under each of the 3x3 depths around the corner: ambiguous where they differ
    cand = []
    for dv in (-1, 0, 1):
        for du in (-1, 0, 1):
            d = a.depth[np.clip(iv + dv, 0, H - 1), np.clip(iu + du, 0, W - 1)]
            cand.append(true_positions(q0, np.nan_to_num(d, nan=np.nan), K, a.T_wc, b.T_wc))
    cand = np.stack(cand)  # (9, N, 2)
    centre = cand[4]
    valid = np.all(np.isfinite(cand), axis=(0, 2))
    dist = np.linalg.norm(np.nan_to_num(cand - centre[None], nan=np.inf), axis=2)
    spread = dist.max(axis=0) if len(q0) else np.zeros(0)
    keep = valid & (spread <= AMBIGUOUS_PX)
    err = np.linalg.norm(q1[keep] - centre[keep], axis=1)
    score.add(len(p0), int(ok.sum()), int((~keep).sum()), err)


def load_windows(path: Path, seconds: float) -> tuple[list[Window], np.ndarray, float, int]:
    """Every 50 ms window of the first ``seconds``: frames of every configuration, pose, depth."""
    rec = open_recording(path)
    cam, gt = rec.camera, rec.groundtruth
    makers = {name: EventFrames(cam, **cfg) for name, cfg in CONFIGS.items()}
    source = GeometricSource(cam)
    grid = cam.fit(cam.width, cam.height)  # the sensor's own size: the undistorted grid, same K
    t_first, t_last = rec.time_range()
    t_end = min(t_last + 1, t_first + int(seconds * 1e6))
    out, cost, events = [], 0.0, 0
    for w in Windower(dt_us=50_000).windows(rec.chunks(t_first, t_end)):
        t0s, t1s = w.t0_us * 1e-6, w.t_end_us * 1e-6
        R0, R1 = poses.interpolate(gt.poses, np.array([t0s, t1s]))[:, :3, :3]
        omega = angular_velocity(R0, R1, t1s - t0s)
        i = int(np.argmin(np.abs(gt.depth_t - w.t_ref_s)))
        win = Window(w.t_ref_s, poses.interpolate(gt.poses, np.array([w.t_ref_s]))[0],
                     cam.sample_raw(gt.load_depth(i), grid))
        c0 = time.process_time()
        for name, fr in makers.items():
            win.frames[name] = fr(w.events, w.t0_us, w.dt_us, omega)
        win.frames[PIPELINE] = source.frame(w)
        cost += time.process_time() - c0
        events += len(w.events)
        out.append(win)
    return out, cam.K, cost / max(len(out) * len(makers), 1), events // max(len(out), 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("data/val"))
    ap.add_argument("--demo", type=Path, default=Path("data/demo.h5"))
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--only", nargs="*", help="sequence names (default: all found)")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    names = args.only or SEQUENCES
    paths = [args.data / f"{s}.h5" for s in names if (args.data / f"{s}.h5").exists()]
    if args.demo.exists() and (not args.only or "demo" in args.only):
        paths.append(args.demo)
    results: dict[tuple[str, str, int], dict[str, float]] = {}
    totals = {(name, g): Score() for name in NAMES for g in GAPS}
    t_start = time.perf_counter()
    for path in paths:
        seq = path.stem
        wins, K, frame_s, per_window = load_windows(path, args.seconds)
        for name in NAMES:
            for g in GAPS:
                sc = Score()
                for i in range(len(wins) - g):
                    score_pair(wins[i], wins[i + g], name, K, sc)
                results[(seq, name, g)] = sc.summary()
                tot = totals[(name, g)]
                tot.pairs += sc.pairs
                tot.corners += sc.corners
                tot.survivors += sc.survivors
                tot.ambiguous += sc.ambiguous
                tot.errors.extend(sc.errors)
        print(f"# {seq}: {len(wins)} windows, {per_window / 1e3:.0f} k events each, "
              f"{frame_s * 1e3:.2f} ms per frame (mean of the configurations), "
              f"{time.perf_counter() - t_start:.0f} s so far", flush=True)
    seqs = [p.stem for p in paths]
    # the per-sequence table shows each kind in its best configuration (most good tracks at gap 1, pooled)
    best = {}
    for name in CONFIGS:
        kind = CONFIGS[name]["kind"]
        if kind not in best or totals[(name, 1)].summary()["good"] > totals[(best[kind], 1)].summary()["good"]:
            best[kind] = name
    main_rows = [*best.values(), PIPELINE]

    print("\n## Per sequence, each kind in its best configuration\n")
    head = "| sequence | kind |" + "".join(
        f" gap {g}: tracks (FB ok, % of corners) | gap {g}: median EPE px | gap {g}: <= 1 px |" for g in GAPS)
    print(head)
    print("|" + "---|" * (2 + 3 * len(GAPS)))
    for seq in seqs:
        for name in main_rows:
            cells = ""
            for g in GAPS:
                r = results[(seq, name, g)]
                cells += (f" {r['tracks']:.0f} ({100 * r['survive']:.0f}%) | {r['epe']:.2f} |"
                          f" {100 * r['within1']:.0f}% |")
            print(f"| {seq} | {name} |{cells}")

    print("\n## Every configuration, all sequences pooled (good = tracks within 1 px, per pair)\n")
    print("| configuration |" + "".join(f" gap {g}: tracks | EPE px | <= 1 px | good |" for g in GAPS)
          + " ambiguous depth |")
    print("|" + "---|" * (2 + 4 * len(GAPS)))
    for name in NAMES:
        cells = ""
        for g in GAPS:
            r = totals[(name, g)].summary()
            cells += f" {r['tracks']:.0f} | {r['epe']:.2f} | {100 * r['within1']:.0f}% | {r['good']:.0f} |"
        amb = totals[(name, 1)].summary()["ambiguous"]
        print(f"| {name} |{cells} {100 * amb:.0f}% |")
    print(f"\n{len(seqs)} sequences, {time.perf_counter() - t_start:.0f} s")


if __name__ == "__main__":
    main()
