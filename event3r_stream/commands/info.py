"""``event3r-stream info FILE``: what a recording holds (sensor, duration, events, rate, ground truth)."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from tqdm import tqdm

from ..io import Recording, open_recording
from ..io.imu_options import add_imu_arguments, apply_imu_options
from ..io.rosbag import RosbagRecording, add_topic_arguments, topic_options

HELP = "print a recording's sensor size, duration, event count, event rate, time range, ground truth and IMU"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", help="event file or folder (any supported format; see docs/formats.md)")
    p.add_argument("--format", help="read as this format instead of detecting it")
    p.add_argument("--sort", action="store_true", help="accept unsorted timestamps (sorts in memory)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.add_argument("--quick", action="store_true",
                   help="trust the file's index instead of reading (and so checking) every event")
    add_topic_arguments(p)
    add_imu_arguments(p)


def scan(rec: Recording, progress: bool = False) -> tuple[int, int | None, int | None]:
    """Read every event once (validating it): count, first and last timestamp."""
    n, t0, t1 = 0, None, None
    with tqdm(unit="ev", unit_scale=True, disable=None if progress else True, file=sys.stderr, desc="read") as bar:
        for chunk in rec.chunks():
            if len(chunk):
                t0 = int(chunk.t[0]) if t0 is None else t0
                t1 = int(chunk.t[-1])
                n += len(chunk)
                bar.update(len(chunk))
    return n, t0, t1


def describe(rec: Recording, full: bool = True, progress: bool = False) -> dict[str, Any]:
    """The facts ``info`` prints, as a dict (times in microseconds and seconds). ``full`` reads
    every event (so bad data is found); otherwise counts and times come from the index."""
    if full:
        n, t0, t1 = scan(rec, progress)
    else:
        n = rec.event_count()
        t0, t1 = rec.time_range() if n else (None, None)
    w, h = rec.sensor_size
    out: dict[str, Any] = {"file": str(rec.path), "format": rec.format, "width": w, "height": h, "events": n}
    if n:
        duration = (t1 - t0) * 1e-6
        out.update(t_first_us=t0, t_last_us=t1, duration_s=duration,
                   event_rate_per_s=n / duration if duration > 0 else None)
    cam = rec.camera
    out["calibration"] = None if cam is None else {
        "model": cam.model, "fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy, "dist": cam.dist.tolist(),
        "guessed": rec.camera_guessed}
    out["rectify_map"] = rec.rectify_map is not None
    gt = rec.groundtruth
    out["groundtruth"] = {
        "poses": 0 if gt.poses is None else len(gt.poses),
        "depth": 0 if "depth" not in gt.kinds else len(gt.depth_t),  # type: ignore[arg-type]
    }
    out["imu"] = describe_imu(rec)
    if isinstance(rec, RosbagRecording):
        out["topics"] = [{"topic": t.name, "type": t.msgtype, "messages": t.count, "read_as": t.use}
                         for t in rec.topics]
    return out


def describe_imu(rec: Recording) -> dict[str, Any] | None:
    """IMU samples (count, rate, span in the events' time base) and calibration; None without IMU."""
    imu = rec.imu()
    if imu is None:
        return None
    cal = rec.imu_calibration
    out: dict[str, Any] = {"samples": len(imu), "rate_hz": imu.rate_hz, "span_s": imu.span_us * 1e-6,
                           "time_offset_us": cal.time_offset_us, "T_cam_imu": cal.T_cam_imu.tolist(),
                           "calibration_default": cal.is_default}
    if len(imu):
        out.update(t_first_us=int(imu.t[0]), t_last_us=int(imu.t[-1]))
    return out


def _imu_line(imu: dict[str, Any] | None) -> str:
    if imu is None:
        return "imu:          none"
    if not imu["samples"]:
        return "imu:          0 samples"
    cal = "identity, offset 0 (default)" if imu["calibration_default"] else \
        f"T_cam_imu from the file or flags, offset {imu['time_offset_us']} us"
    return (f"imu:          {imu['samples']:,} samples, {imu['rate_hz']:.1f} Hz, {imu['span_s']:.6f} s "
            f"({imu['t_first_us'] * 1e-6:.6f} .. {imu['t_last_us'] * 1e-6:.6f} s); calibration: {cal}")


def format_text(d: dict[str, Any]) -> str:
    lines = [f"file:         {d['file']}", f"format:       {d['format']}",
             f"sensor:       {d['width']}x{d['height']}", f"events:       {d['events']:,}"]
    if d["events"]:
        rate = d["event_rate_per_s"]
        lines += [f"time range:   {d['t_first_us'] * 1e-6:.6f} .. {d['t_last_us'] * 1e-6:.6f} s "
                  f"({d['t_first_us']} .. {d['t_last_us']} us)",
                  f"duration:     {d['duration_s']:.6f} s",
                  f"event rate:   {rate / 1e6:.3f} M events/s" if rate else "event rate:   n/a (one timestamp)"]
    cal = d["calibration"]
    lines.append("calibration:  none" if cal is None else
                 f"calibration:  {cal['model']} fx={cal['fx']:.2f} fy={cal['fy']:.2f} cx={cal['cx']:.2f} "
                 f"cy={cal['cy']:.2f}" + (" (placeholder: the source had none)" if cal["guessed"] else ""))
    lines.append(f"rectify map:  {'yes' if d['rectify_map'] else 'no'}")
    gt = d["groundtruth"]
    kinds = [f"{gt['poses']} poses"] * bool(gt["poses"]) + [f"{gt['depth']} depth maps"] * bool(gt["depth"])
    lines.append(f"ground truth: {', '.join(kinds) if kinds else 'none'}")
    lines.append(_imu_line(d["imu"]))
    if "topics" in d:
        lines.append("topics:")
        lines += [f"  {t['topic']}  {t['type']}  {t['messages']} messages  "
                  f"{'read as ' + t['read_as'] if t['read_as'] else 'not read'}" for t in d["topics"]]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    with open_recording(args.file, args.format, sort=args.sort, **topic_options(args)) as rec:
        d = describe(apply_imu_options(rec, args), full=not args.quick, progress=True)
    print(json.dumps(d) if args.json else format_text(d))
    return 0
