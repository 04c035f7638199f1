"""Long fuzzing run over every reader and decoder (the corpus and oracle of tests/fuzz_corpus.py).

Cases go round-robin over the targets (every registered file format, the run's output files,
every zenoh message type, PLY), each a seed with 1 to 4 random mutations. Prints cases per second
per target and every distinct failure (another exception than a one-line InputError, an invalid
output, a case over the time or memory bound) with the mutations that caused it.

    .venv/bin/python bench/fuzz.py --minutes 10 [--seed S] [--only NAME ...]
"""

from __future__ import annotations

import argparse
import random
import sys
import tempfile
import time
import traceback
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import fuzz_corpus as fc  # noqa: E402


def failure_signature(exc: BaseException) -> str:
    """Exception type and the innermost project frame: one line per distinct bug."""
    frames = [f for f in traceback.extract_tb(exc.__traceback__) if "/tests/" not in f.filename]
    where = f"{Path(frames[-1].filename).name}:{frames[-1].lineno}" if frames else "?"
    return f"{type(exc).__name__} at {where}: {str(exc)[:60]!r}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=0, help="random seed of the mutations")
    ap.add_argument("--only", nargs="*", help="target names to run (default: all)")
    ap.add_argument("--last-case", type=Path, default=Path("fuzz-last-case.txt"),
                    help="file holding the case in progress: the reproducer when a hang in native code "
                    "ends the process (default %(default)s; removed at the end)")
    args = ap.parse_args()
    rng = random.Random(args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        runs = {}
        for seed in fc.SEEDS + fc.OUTPUT_SEEDS:
            try:
                case = fc.SeedCase(seed, fc.build_seed(seed, root / "seeds"), root / "work")
            except FileNotFoundError as exc:
                print(f"skipped {seed.name}: {exc}")
                continue
            runs[seed.name] = lambda ops, c=case: c.run(rng.choice(c.seed.targets), ops, bool(rng.getrandbits(1)))
        for name, (data, check, repair) in fc.payload_seeds().items():
            runs[name] = lambda ops, d=data, c=check, r=repair: fc.payload_case(d, c, ops, r if rng.getrandbits(1) else None)
        if args.only:
            runs = {k: v for k, v in runs.items() if k in args.only}
        cases, errors, spent = Counter(), Counter(), Counter()
        failures: dict[str, tuple[str, list]] = {}
        end = time.monotonic() + 60 * args.minutes
        while time.monotonic() < end:
            for name, run in runs.items():
                ops = fc.draw_ops(rng.randint, rng.randint(1, 4))
                args.last_case.write_text(f"{name} {ops!r}\n")
                t0 = time.perf_counter()
                try:
                    errors[name] += run(ops) == "error"
                except (Exception, fc.CaseTimeout) as exc:
                    sig = failure_signature(exc)
                    if sig not in failures:
                        failures[sig] = (name, ops)
                        print(f"FAILURE {name}: {sig}\n  ops={ops!r}", flush=True)
                spent[name] += time.perf_counter() - t0
                cases[name] += 1
    args.last_case.unlink(missing_ok=True)
    total = sum(cases.values())
    print(f"\n{args.minutes:g} min, {total} cases, {total / (60 * args.minutes):.1f} cases/s, "
          f"{len(failures)} distinct failures")
    print(f"{'target':24s} {'cases':>7s} {'cases/s':>8s} {'InputError':>10s}")
    for name in runs:
        print(f"{name:24s} {cases[name]:7d} {cases[name] / max(spent[name], 1e-9):8.1f} {errors[name]:10d}")
    for sig, (name, ops) in failures.items():
        print(f"failure in {name}: {sig}")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
