"""``event3r-stream info FILE``: what a recording holds (sensor, duration, events, rate, ground truth)."""

from __future__ import annotations

import argparse
import json
from typing import Any

from ..io import Recording, open_recording

HELP = "print a recording's sensor size, duration, event count, event rate, time range and ground truth"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", help="event file or folder (any supported format; see docs/formats.md)")
    p.add_argument("--format", help="read as this format instead of detecting it")
    p.add_argument("--sort", action="store_true", help="accept unsorted timestamps (sorts in memory)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")


def describe(rec: Recording) -> dict[str, Any]:
    """The facts ``info`` prints, as a dict (times in microseconds and seconds)."""
    n = rec.event_count()
    w, h = rec.sensor_size
    out: dict[str, Any] = {"file": str(rec.path), "format": rec.format, "width": w, "height": h, "events": n}
    if n:
        t0, t1 = rec.time_range()
        duration = (t1 - t0) * 1e-6
        out.update(t_first_us=t0, t_last_us=t1, duration_s=duration,
                   event_rate_per_s=n / duration if duration > 0 else None)
    cam = rec.camera
    out["calibration"] = None if cam is None else {
        "model": cam.model, "fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy, "dist": cam.dist.tolist(),
        "guessed": bool(getattr(rec, "camera_guessed", False))}
    out["rectify_map"] = rec.rectify_map is not None
    gt = rec.groundtruth
    out["groundtruth"] = {
        "poses": 0 if gt.poses is None else len(gt.poses),
        "depth": 0 if "depth" not in gt.kinds else len(gt.depth_t),  # type: ignore[arg-type]
    }
    return out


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
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    with open_recording(args.file, args.format, sort=args.sort) as rec:
        d = describe(rec)
    print(json.dumps(d) if args.json else format_text(d))
    return 0
