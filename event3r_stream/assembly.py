"""Assembling the pipeline for one sensor: the model, the reconstruction loop the config asks
for, the windower and the runner (what the commands and the benchmarks both build).

``[frontend] mode`` picks the loop: ``"network"`` is Event3R tracking every window against its
keyframes (:class:`~event3r_stream.pipeline.Reconstruction`); ``"geometric"`` and ``"both"``
track with the geometric front end, with Event3R's factors and pointmaps in the same graph for
``"both"`` (:class:`~event3r_stream.fused.FusedReconstruction`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from . import interrupts
from .camera import Camera
from .config import check_table, load_config, subtable
from .errors import InputError
from .events import Events
from .frontend.geometric import GeometricSource
from .frontend.network import NetworkSource
from .fused import FusedConfig, FusedReconstruction
from .imu import ImuCalibration
from .mapping.fusion import FusionConfig, FusionMap
from .mapping.geometry import depth_to_pointmap
from .mapping.sim3 import Sim3
from .pipeline import Reconstruction, TrackingConfig
from .runner import ImuInput, Runner, RunSettings
from .voxel import Voxelizer
from .windowing import EventWindow, Windower


PLAIN_TABLES = ("window", "model", "run")  # read as dicts; the other tables become settings dataclasses


def check_config(cfg: dict[str, Any], source: str) -> dict[str, Any]:
    """``cfg`` (a pipeline config from ``source``) when every table and key in it is one the
    pipeline reads, with a value of the right type; else InputError naming ``source``, the table
    and the key: a typo is never a setting silently left at its default."""
    shipped = load_config("pipeline", "default")
    try:
        unknown = sorted(set(cfg) - set(shipped))
        if unknown:
            raise ValueError(f"unknown table(s) {', '.join(unknown)} (known: {', '.join(sorted(shipped))})")
        for name in PLAIN_TABLES:
            check_table(subtable(cfg, name), shipped[name], name)
        FusedConfig.from_dict(cfg)
        TrackingConfig.from_dict(cfg)
    except ValueError as exc:
        raise InputError(source, str(exc)) from None
    return cfg


def load_model(cfg: dict[str, Any]):
    """The predictor named by ``[model]`` (the shipped checkpoint unless a path is given)."""
    import torch

    from .model.checkpoint import shipped_checkpoint
    from .model.predictor import Predictor

    model = cfg.get("model", {})
    threads = int(model.get("threads", 0))
    if threads > 0:
        torch.set_num_threads(threads)
    name = str(model.get("checkpoint", "default"))
    path = shipped_checkpoint() if name == "default" else Path(name)
    return Predictor.from_checkpoint(path, device=model.get("device", "auto"))


def build_reconstruction(cfg: dict[str, Any], camera: Camera, predictor, rectify_map=None,
                         imu: ImuCalibration | None = None) -> tuple[Voxelizer, Reconstruction | FusedReconstruction]:
    """The voxelizer at the model's grid for ``camera`` and the loop that ``[frontend] mode`` names,
    its keyframe pointmaps on that grid; ``imu``: the calibration of the source's IMU, if it has one
    (the geometric front end uses it; the network-only loop does not)."""
    mc = predictor.config
    vox = Voxelizer(camera, bins=mc.bins, size=(mc.width, mc.height), rectify_map=rectify_map)
    size = (mc.width, mc.height)
    fused = FusedConfig.from_dict(cfg)
    if fused.mode == "network":
        return vox, Reconstruction(predictor, vox.grid_camera.K, size, TrackingConfig.from_dict(cfg))
    tracking = cfg.get("tracking", {})
    network = None if fused.mode == "geometric" else NetworkSource(
        predictor, float(tracking.get("min_conf", 1.0)), int(tracking.get("fit_stride", 2)))
    geometric = GeometricSource(camera, fused.geometric, rectify_map, imu=imu)
    return vox, FusedReconstruction(geometric, network, vox.grid_camera.K, size, vox.grid, fused)


def warm_up(cfg: dict[str, Any], predictor, windows: int = 3) -> dict[str, int]:
    """Pay the one-time costs (loading the compiled voxelizer, frame and fusion kernels, the first
    forward passes, the first pose-graph update; about half a second here) on a few synthetic
    windows of a throwaway reconstruction, so that a live stream's first windows do not queue up
    behind them and get dropped (``live``), nor count in a run's realtime factor (``run``,
    ``demo``). Returns that reconstruction's counts. A signal that comes meanwhile acts at its
    end (:func:`interrupts.deferred`): cut half-way, the loading of a compiled kernel leaves
    llvmlite objects whose teardown prints tracebacks at exit."""
    with interrupts.deferred():
        return _warm_up(cfg, predictor, windows)


def _warm_up(cfg: dict[str, Any], predictor, windows: int) -> dict[str, int]:
    mc = predictor.config
    vox, recon = build_reconstruction(cfg, Camera.default_for(mc.width, mc.height), predictor)
    rng = np.random.default_rng(0)
    dt, n = 50_000, 4000
    for k in range(windows):
        t = np.sort(rng.integers(k * dt, (k + 1) * dt, n))
        events = Events.from_arrays(rng.integers(0, mc.width, n), rng.integers(0, mc.height, n), t,
                                    rng.choice([-1, 1], n), mc.width, mc.height)
        window = EventWindow(events, k * dt, dt, k)
        grid = vox(events, k * dt, dt)
        prepared = recon.encode(grid, window)
        recon.step(grid, window.t_ref_s, k, encoded=prepared)
    if recon.fmap is None:  # noise makes no keyframe for the geometric front end: warm fusion and pairs apart
        _warm_fusion(recon)
        if getattr(recon, "net", None) is not None:  # the fused loop encodes keyframes only
            encoded = predictor.encode(grid)
            predictor.predict_encoded(encoded, encoded)
    return recon.counts


def _warm_fusion(recon: Reconstruction | FusedReconstruction) -> None:
    """Load the fusion map's compiled kernels on a throwaway map of a plane."""
    W, H = recon.size
    pts = depth_to_pointmap(np.full((H, W), 2.0, np.float32), recon.K)
    FusionMap(FusionConfig(voxel_size=0.05, min_conf=1.0)).add_keyframe(0, pts, np.ones((H, W), np.float32), Sim3.identity())


def build_runner(
    cfg: dict[str, Any],
    camera: Camera,
    out_dir: Path,
    *,
    live: bool,
    rectify_map=None,
    publisher=None,
    predictor=None,
    progress=None,
    origin_us: int | None = None,
    viewer_path: Path | None = None,
    imu: ImuInput | None = None,
) -> Runner:
    """The runner for one sensor: voxelizer at the model's grid, windower, reconstruction.

    Windows start at ``origin_us + k * stride`` (default: the first event's time). ``imu``: the
    source's IMU, used by the geometric front end (``[frontend.inertial] enabled``)."""
    predictor = predictor if predictor is not None else load_model(cfg)
    vox, recon = build_reconstruction(cfg, camera, predictor, rectify_map, None if imu is None else imu.calibration)
    if not isinstance(recon, FusedReconstruction) or recon.geo.odometry.inertial is None:
        imu = None
    w = cfg.get("window", {})
    windower = Windower(dt_us=int(round(w.get("dt_ms", 50.0) * 1000)),
                        stride_us=int(round(w.get("stride_ms", w.get("dt_ms", 50.0)) * 1000)),
                        min_events=int(w.get("min_events", 1)), origin_us=origin_us)
    run = cfg.get("run", {})
    settings = RunSettings(live=live, queue_size=int(run.get("queue_size", 4)),
                           flush_s=float(run.get("flush_s", 5.0)), delta_every=int(run.get("delta_every", 4)))
    viewer = None
    if viewer_path is not None:
        from .io.viewer import RerunRecording

        viewer = RerunRecording(viewer_path, vox.grid_camera.K, recon.size)
    return Runner(recon, vox, windower, out_dir, settings, publisher=publisher, progress=progress, viewer=viewer,
                  imu=imu)
