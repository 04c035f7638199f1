"""Simulator throughput: rendered frames/s and simulated events/s at 346x260, training pairs/s.

Prints ratios against a reference measured in the same run (a plain numpy pass over the same
number of pixels), medians of repeats, so figures stay comparable on a busy machine.
Run: ``.venv/bin/python bench/sim.py [--compile]``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from event3r_stream.sim.catalogue import SequenceSpec, build, random_spec
from event3r_stream.sim.dataset import PairDataset
from event3r_stream.sim.esim import EventSimulator
from event3r_stream.sim.render import Renderer
from event3r_stream.sim.shards import simulate_bank, write_shard

REPEATS = 3


def _median_time(fn, repeats: int = REPEATS) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def reference_seconds(pixels: int) -> float:
    """A fixed numpy workload (20 elementwise passes over ``pixels`` floats): the machine's speed."""
    a = np.random.default_rng(0).random(pixels, dtype=np.float32)

    def work():
        b = a
        for _ in range(20):
            b = b * 1.0001 + 0.5
    return _median_time(work)


def render_fps(spec: SequenceSpec, compile: bool, frames: int = 32) -> float:
    seq = build(spec)
    r = Renderer(seq.scene, seq.camera, compile=compile)
    T = seq.trajectory.poses(np.linspace(0.5, 0.6, frames))
    r.render(T[:8])  # warm up (and compile)
    return frames / _median_time(lambda: r.render(T))


def events_per_second(spec: SequenceSpec, compile: bool, span: float = 0.05) -> tuple[float, float]:
    """Simulated events per wall second and wall seconds per sensor second."""
    seq = build(spec)
    sim = EventSimulator(Renderer(seq.scene, seq.camera, compile=compile), seq.trajectory, seq.config, seed=0)
    sim.start(0.5)
    sim.run(0.5, 0.5 + 0.01)
    t = time.perf_counter()
    ev = sim.run(0.51, 0.51 + span)
    wall = time.perf_counter() - t
    return len(ev) / wall, wall / span


def pairs_per_second(root: Path, batch: int = 8, batches: int = 20) -> float:
    """Training pairs per second a DataLoader (main process) delivers from shards under ``root``."""
    ds = PairDataset(root, min_overlap=0.1, min_events=0)
    loader = torch.utils.data.DataLoader(ds, batch_size=batch, shuffle=True, num_workers=0)
    it = iter(loader)
    next(it)
    t = time.perf_counter()
    n = 0
    for _ in range(batches):
        try:
            n += len(next(it)["vox1"])
        except StopIteration:
            it = iter(loader)
    return n / (time.perf_counter() - t)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--compile", action="store_true", help="torch.compile the renderer kernels")
    args = parser.parse_args()
    torch.set_num_threads(1)
    ref = reference_seconds(346 * 260 * 32)
    print(f"reference: 20 numpy passes over 32 frames of 346x260 take {ref * 1e3:.1f} ms")
    spec = SequenceSpec("bench", scene="room", motion="handheld", seed=3, duration=2.0, sensor=(346, 260))
    fps = render_fps(spec, args.compile)
    print(f"render 346x260 (intensity + depth, 1 thread): {fps:.1f} frames/s; one frame costs "
          f"{(1 / fps) / (ref / 32):.1f}x the reference's 20 passes over one frame")
    eps, slow = events_per_second(spec, args.compile)
    print(f"ESIM 346x260 hand-held room: {eps:,.0f} events/s, {slow:.1f} s of wall time per second of sensor time")
    start = time.perf_counter()
    bank = simulate_bank(random_spec(11, 1.0), windows=6, stride_s=0.1, compile=args.compile)
    per_window = (time.perf_counter() - start) / len(bank)
    print(f"training windows (random sequence, native sensor -> 128x96): {1 / per_window:.2f} windows/s per core, "
          f"{per_window:.2f} s each; 20 minutes on 2 cores ~ {int(2400 / per_window)} windows")
    with tempfile.TemporaryDirectory() as tmp:
        write_shard(Path(tmp) / "shard_00000.h5", [bank])
        pps = pairs_per_second(Path(tmp))
        step = training_step_seconds(Path(tmp))
    print(f"training pairs from shards (batch 8, augmented, 1 process): {pps:,.0f} pairs/s "
          f"= {pps / 8:,.1f} batches of 8 per second")
    print(f"one tiny training step (batch 8, fwd + bwd + AdamW, 1 thread): {step:.2f} s = {8 / step:.1f} pairs/s; "
          f"data ready at {pps / (8 / step):.1f}x the rate training consumes it (floor 3x)")


def training_step_seconds(root: Path, steps: int = 6) -> float:
    """Median wall time of one fine-tuning step of the tiny model on batches from ``root``."""
    from event3r_stream.model import build_model, load_model_config
    from event3r_stream.training.losses import conf_regr3d_loss

    model = build_model(load_model_config("tiny"))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    loader = torch.utils.data.DataLoader(PairDataset(root, min_overlap=0.1, min_events=0), batch_size=8, shuffle=True)
    batch = next(iter(loader))

    def step() -> None:
        out1, out2 = model(batch["vox1"], batch["vox2"])
        loss, _ = conf_regr3d_loss(out1, out2, batch, 0.2)
        opt.zero_grad()
        loss.backward()
        opt.step()

    step()  # warm-up
    return _median_time(step, steps)


if __name__ == "__main__":
    main()
