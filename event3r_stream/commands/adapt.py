"""``event3r-stream adapt RECORDING --out CKPT``: fine-tune the model on a user's own recording.

No ground truth is read: the geometric front end runs over the recording (or ``[--start,
--end)``) and its keyframes' landmarks and relative poses are the targets
(:mod:`event3r_stream.training.adapt`). The training state lives in ``CKPT``'s folder
``NAME.adapt/`` (targets, ``last.pt``, ``log.csv``, ``curves.png``); ``--resume`` continues it
without running the front end again. ``CKPT`` gets a ``.sha256`` and an entry in the
``manifest.json`` beside it; ``run --checkpoint CKPT`` uses it.
"""

from __future__ import annotations

import argparse
import datetime
import sys
from pathlib import Path

from ..errors import InputError
from ..io.imu_options import add_imu_arguments, apply_imu_options
from ..io.rosbag import add_topic_arguments, topic_options

HELP = "fine-tune the model on a recording without ground truth (targets from the geometric front end)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", help="event recording (any supported format; see docs/formats.md)")
    p.add_argument("--out", type=Path, required=True, metavar="CKPT.pt", help="the adapted weights")
    p.add_argument("--checkpoint", type=Path, metavar="BASE", help="weights to start from (default: the shipped ones)")
    p.add_argument("--minutes", type=float, help="fine-tuning budget in minutes, front end not counted (default 5)")
    p.add_argument("--steps", type=int, help="fine-tuning budget in steps (default: none)")
    p.add_argument("--start", type=float, metavar="S", help="first second to learn from (input time base)")
    p.add_argument("--end", type=float, metavar="S", help="last second to learn from (input time base)")
    p.add_argument("--resume", action="store_true", help="continue the training state in CKPT's NAME.adapt/ folder")
    p.add_argument("--format", help="read INPUT as this format instead of detecting it")
    p.add_argument("--config", default="default", metavar="NAME|FILE", help="pipeline config (windows, front end)")
    p.add_argument("--train-config", default="adapt", metavar="NAME|FILE", help="train config (default adapt)")
    p.add_argument("--device", default="auto", help="torch device for fine-tuning: auto, cpu, cuda")
    p.add_argument("--threads", type=int, metavar="N", help="torch CPU threads")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_topic_arguments(p)
    add_imu_arguments(p)


def run(args: argparse.Namespace) -> int:
    import dataclasses

    import torch

    from ..assembly import check_config
    from ..config import load_config
    from ..model.checkpoint import file_sha256, load_checkpoint, shipped_checkpoint
    from ..model.config import ModelConfig
    from ..model.event3r import Event3R
    from ..model.predictor import pick_device
    from ..training.adapt import TARGETS, KeyframeTargets, adapt_model
    from ..training.config import load_train_config

    if args.out.suffix != ".pt":
        raise InputError(args.out, "--out must name a .pt file")
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = check_config(load_config("pipeline", args.config), str(args.config))
    train = load_train_config(args.train_config)
    loop = {k: v for k, v in {"minutes": args.minutes, "steps": args.steps}.items() if v is not None}
    train = dataclasses.replace(train, loop=dataclasses.replace(train.loop, **loop))
    if not train.loop.steps and not train.loop.minutes:
        raise InputError("--steps/--minutes", "no budget: give a step or a time budget")
    base = args.checkpoint or shipped_checkpoint()
    data = load_checkpoint(base)
    model = Event3R(ModelConfig.from_dict(data["model_config"]))
    model.load_state_dict(data["model"])
    work = args.out.with_suffix(".adapt")
    targets_path = work / TARGETS
    if args.resume:
        if not targets_path.is_file():
            raise InputError(targets_path, "no training state to resume (run adapt without --resume first)")
        targets, source = KeyframeTargets.load(targets_path)
        if source["recording"] != Path(args.input).name:
            raise InputError(work, f"holds the adaptation to {source['recording']}, not {Path(args.input).name}")
    else:
        targets, source = _front_end(args, cfg, model)
        work.mkdir(parents=True, exist_ok=True)
        targets.save(targets_path, source)
    info = {"adapted_on": source, "base": {"checkpoint": str(base), "sha256": file_sha256(base)},
            "date": datetime.datetime.now(datetime.timezone.utc).date().isoformat(),
            "recipe": f"event3r-stream adapt (train config {args.train_config})"}
    figures = adapt_model(model, targets, train, work, args.out, resume=args.resume, device=pick_device(args.device),
                          progress=not args.no_progress, info=info, where=str(args.input))
    before, after = figures["landmark_fit"]["before"], figures["landmark_fit"]["after"]
    on = figures["adapted_on"]
    print(f"adapted on {on['keyframes']} keyframes, {on['pairs']} pairs, {on['landmarks']} landmarks: "
          f"{figures['steps']['adapt']} steps in {figures['minutes']['adapt']:.1f} min")
    print(f"landmark depth AbsRel {before['landmark_abs_rel']:.3f} -> {after['landmark_abs_rel']:.3f}, "
          f"3D regression {before['regr']:.3f} -> {after['regr']:.3f} (on the pairs it learned from)")
    print(f"weights: {args.out} (run --checkpoint {args.out})")
    return 0


def _front_end(args: argparse.Namespace, cfg: dict, model) -> tuple:
    """The targets of the recording's span (no ground truth read) and what they were made from."""
    from tqdm import tqdm

    from ..camera import Camera
    from ..io import open_recording
    from ..io.sources import replay
    from ..model.predictor import Predictor
    from ..training.adapt import collect_targets
    from ._pipeline import recording_imu, time_span

    with open_recording(args.input, args.format, **topic_options(args)) as rec:
        apply_imu_options(rec, args)
        camera = rec.camera or Camera.default_for(*rec.sensor_size)
        t0, t1 = time_span(rec, cfg, args.start, args.end)
        t_first = max(t0, rec.time_range()[0])
        with tqdm(total=max(t1 - t_first, 0) * 1e-6, unit="s", desc="front end", file=sys.stderr,
                  disable=True if args.no_progress else None,
                  bar_format="{l_bar}{bar}| {n:.1f}/{total_fmt} s [{elapsed}<{remaining}]") as bar:

            def progress(t_s: float) -> None:
                bar.n = min(t_s - t_first * 1e-6, bar.total)
                bar.update(0)

            targets = collect_targets(cfg, camera, Predictor(model, device="cpu"), replay(rec, t0, t1),
                                      rectify_map=getattr(rec, "rectify_map", None), imu=recording_imu(rec),
                                      origin_us=t0, t_end_us=t1, progress=progress)
    source = {"recording": Path(args.input).name, "start_s": t0 * 1e-6, "end_s": t1 * 1e-6,
              "ground_truth_read": False}
    return targets, source
