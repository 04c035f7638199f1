"""Simulate a whole sequence into the project HDF5 format: events, calibration, poses, depth, IMU."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ..imu import ImuNoise
from ..io.project_h5 import ProjectH5Writer
from .catalogue import SequenceSpec, build
from .esim import EventSimulator
from .imu import simulate_imu
from .render import Renderer

CHUNK_S = 0.02
DEPTH_HZ = 100.0
POSE_HZ = 500.0


def simulate_file(spec: SequenceSpec, out: str | Path, device: str | torch.device = "cpu",
                  compile: bool = False, progress: bool = True, imu: ImuNoise | None = ImuNoise()) -> dict:
    """Write ``spec`` to ``out`` (atomic); returns counts. Ctrl-C leaves the part simulated so far.

    ``imu``: the noise of the IMU written beside the events (its own random stream from the
    spec's seed: the events are the same with or without it); None writes no IMU.
    """
    seq = build(spec)
    renderer = Renderer(seq.scene, seq.camera, device, compile=compile)
    sim = EventSimulator(renderer, seq.trajectory, seq.config, seed=spec.seed)
    n_chunks = int(np.ceil(spec.duration / CHUNK_S - 1e-9))
    edges = np.minimum(np.arange(n_chunks + 1) * CHUNK_S, spec.duration)
    depth_t = np.arange(0.0, spec.duration + 1e-9, 1.0 / DEPTH_HZ)
    events_total = 0
    with ProjectH5Writer(out, seq.camera) as writer:
        writer.set_poses(seq.trajectory.tum(np.arange(0.0, spec.duration + 1e-9, 1.0 / POSE_HZ)))
        imu_samples = 0
        if imu is not None:
            samples, bias = simulate_imu(seq.trajectory, imu, spec.seed)
            writer.set_imu(samples, bias=bias)
            imu_samples = len(samples)
        sim.start(0.0)
        bar = tqdm(total=n_chunks, desc=f"simulate {spec.name}", unit="chunk", disable=not progress)
        next_depth = 0
        for a, b in zip(edges[:-1], edges[1:]):
            events = sim.run(float(a), float(b))
            writer.append(events)
            events_total += len(events)
            stop = int(np.searchsorted(depth_t, b, side="right"))
            if stop > next_depth:
                frames = renderer.render(seq.trajectory.poses(depth_t[next_depth:stop]), intensity=False)
                for t_s, d in zip(depth_t[next_depth:stop], frames.depth.cpu().numpy()):
                    writer.add_depth(float(t_s), d)
                next_depth = stop
            bar.set_postfix(events=events_total)
            bar.update(1)
        bar.close()
    return {"events": events_total, "samples": sim.samples, "depth_maps": next_depth, "imu_samples": imu_samples,
            "path": str(out)}
