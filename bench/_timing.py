"""Timing shared by the benchmarks (imported by them; run alone it does nothing)."""

from __future__ import annotations

import statistics
import time
from typing import Callable


def median_cpu_s(fn: Callable[[], object], repeats: int) -> float:
    """Median process-CPU seconds of ``repeats`` calls of ``fn`` (the one-core figure on a shared machine)."""
    times = []
    for _ in range(repeats):
        c0 = time.process_time()
        fn()
        times.append(time.process_time() - c0)
    return statistics.median(times)
