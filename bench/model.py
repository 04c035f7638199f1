"""Forward latency and peak memory of the Event3R configs on this CPU.

For ``tiny`` and ``base`` at their default resolutions, batch 1 and 8: milliseconds per pair for
one order (``model(v1, v2)``) and for both orders (``Predictor.predict``, what the runner calls),
and the peak resident memory the forward adds. Then ``tiny``'s training step (batch 8, forward,
backward and AdamW, random flips and swaps; fine-tuning with and without the MBM terms) and the
steps that fit in 60 minutes at that rate. Each case runs in a fresh subprocess (clean peak
memory, its own thread count). Times are medians of repeated runs and are also printed as a
ratio to a fixed reference workload (a 256^3 matmul loop) measured in the same subprocess, so
figures from a busy machine can be compared. Floor: ``tiny``, one pair in both orders, at most
50 ms.

    python bench/model.py [--repeats N] [--quick]
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time

FLOOR_MS = 50.0


def reference_ms() -> float:
    import torch

    a = torch.randn(256, 256)
    for _ in range(5):
        a @ a
    t = time.perf_counter()
    for _ in range(50):
        a @ a
    return (time.perf_counter() - t) * 1e3


def measure(name: str, batch: int, threads: int, repeats: int) -> dict:
    """One case, in this process (called in a subprocess by :func:`main`)."""
    import torch

    from event3r_stream.model import Predictor, build_model, load_model_config

    torch.set_num_threads(threads)
    torch.set_flush_denormal(True)
    cfg = load_model_config(name)
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    predictor = Predictor(model, device="cpu")
    v1 = torch.randn(batch, cfg.bins, cfg.height, cfg.width)
    v2 = torch.randn(batch, cfg.bins, cfg.height, cfg.width)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss

    def timed(fn) -> float:
        fn()  # warm-up
        runs = []
        for _ in range(repeats):
            t = time.perf_counter()
            fn()
            runs.append((time.perf_counter() - t) * 1e3)
        return statistics.median(runs)

    with torch.inference_mode():
        one = timed(lambda: model(v1, v2))
    both = timed(lambda: predictor.predict(v1, v2))
    peak_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 1024
    ref = statistics.median(reference_ms() for _ in range(3))
    return {"model": name, "batch": batch, "threads": threads, "res": f"{cfg.width}x{cfg.height}",
            "params_M": sum(p.numel() for p in model.parameters()) / 1e6,
            "one_order_ms_per_pair": one / batch, "both_orders_ms_per_pair": both / batch,
            "forward_peak_MB": peak_mb, "reference_ms": ref}


def measure_training(mbm: int, threads: int, repeats: int) -> dict:
    """Seconds per fine-tuning step of ``tiny`` at batch 8 on random voxels and a plane's pointmaps."""
    import dataclasses

    import torch

    from event3r_stream.model import build_model, load_model_config
    from event3r_stream.training.config import load_train_config
    from event3r_stream.training.trainer import Trainer

    torch.set_num_threads(threads)
    cfg = load_model_config("tiny")
    train = load_train_config("finetune")
    train = dataclasses.replace(train, pairing=dataclasses.replace(train.pairing, mbm=bool(mbm)))
    B, H, W = 8, cfg.height, cfg.width
    z = torch.full((B, H, W), 2.0)
    ys, xs = torch.meshgrid(torch.arange(H) - H / 2, torch.arange(W) - W / 2, indexing="ij")
    pts = torch.stack([xs / 100 * z, ys / 100 * z, z], -1)
    batch = {"vox1": torch.randn(B, cfg.bins, H, W), "vox2": torch.randn(B, cfg.bins, H, W), "pts1": pts,
             "pts2": pts.clone(), "valid1": torch.ones(B, H, W, dtype=torch.bool),
             "valid2": torch.ones(B, H, W, dtype=torch.bool), "depth1": z, "depth2": z.clone(),
             "K": torch.eye(3).expand(B, 3, 3).clone(), "T_12": torch.eye(4).expand(B, 4, 4).clone()}
    torch.manual_seed(0)
    trainer = Trainer(build_model(cfg), train, [batch], None, "/nonexistent", progress=False)
    runs = []
    for i in range(repeats + 2):
        t = time.perf_counter()
        trainer.train_step(trainer.prepare(batch), 0.5)
        if i >= 2:
            runs.append(time.perf_counter() - t)
    ref = statistics.median(reference_ms() for _ in range(3))
    return {"mbm": mbm, "threads": threads, "step_s": statistics.median(runs), "reference_ms": ref}


def run_case(*case: object) -> dict:
    cmd = [sys.executable, __file__, "--case", *[str(c) for c in case]]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=15, help="timed runs per case for tiny (base: a third)")
    p.add_argument("--quick", action="store_true", help="tiny only")
    p.add_argument("--case", nargs="+", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.case:
        if args.case[0] == "train":
            print(json.dumps(measure_training(*map(int, args.case[1:]))))
        else:
            name, batch, threads, repeats = args.case
            print(json.dumps(measure(name, int(batch), int(threads), int(repeats))))
        return 0
    cases = [("tiny", b, t, args.repeats) for b in (1, 8) for t in (1, 2)]
    if not args.quick:
        cases += [("base", b, 2, max(2, args.repeats // 3)) for b in (1, 8)]
    print(f"{'model':<6} {'res':>8} {'batch':>5} {'thr':>3} {'params':>8} {'1 order':>10} {'2 orders':>10}"
          f" {'x ref':>6} {'peak MB':>8}")
    ok = True
    for case in cases:
        r = run_case(*case)
        ratio = r["both_orders_ms_per_pair"] / r["reference_ms"]
        print(f"{r['model']:<6} {r['res']:>8} {r['batch']:>5} {r['threads']:>3} {r['params_M']:>7.2f}M"
              f" {r['one_order_ms_per_pair']:>8.1f}ms {r['both_orders_ms_per_pair']:>8.1f}ms {ratio:>6.1f}"
              f" {r['forward_peak_MB']:>8.0f}", flush=True)
        if r["model"] == "tiny" and r["batch"] == 1:
            ok &= r["both_orders_ms_per_pair"] <= FLOOR_MS
    print(f"(ms per pair, median; 'x ref': both-orders time / a 256^3 matmul x50 loop; "
          f"floor: tiny batch 1 both orders <= {FLOOR_MS:.0f} ms: {'met' if ok else 'NOT met'})")
    print(f"\n{'tiny training step, batch 8':<30} {'thr':>3} {'s/step':>7} {'x ref':>6} {'steps/60 min':>13}")
    for mbm in (0, 1):
        for threads in (1, 2):
            r = run_case("train", mbm, threads, max(3, args.repeats // 3))
            label = "fine-tune + MBM terms" if mbm else "fine-tune (3D loss only)"
            print(f"{label:<30} {threads:>3} {r['step_s']:>7.3f} {r['step_s'] * 1e3 / r['reference_ms']:>6.1f}"
                  f" {int(3600 / r['step_s']):>13}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
