"""Shared fixtures: small random event streams and the real recordings in shared/data/real."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from event3r_stream.events import Events

REPO = Path(__file__).resolve().parents[1]


def real_data_dir() -> Path | None:
    """``$EVENT3R_REAL_DATA``, else ``<repo>/../shared/data/real``, else ``/work/shared/data/real``."""
    candidates = [os.environ.get("EVENT3R_REAL_DATA"), REPO.parent / "shared/data/real", "/work/shared/data/real"]
    for c in candidates:
        if c and Path(c).is_dir():
            return Path(c)
    return None


@pytest.fixture
def real_data() -> Path:
    """The folder of real sensor recordings; the test is skipped when it is absent."""
    found = real_data_dir()
    if found is None:
        pytest.skip("real recordings not found (set EVENT3R_REAL_DATA or provide ../shared/data/real)")
    return found


def random_events(n: int = 10_000, width: int = 64, height: int = 48, t0: int = 0, span_us: int = 1_000_000,
                  seed: int = 0) -> Events:
    """``n`` uniformly scattered events, sorted, over ``[t0, t0 + span_us)``."""
    rng = np.random.default_rng(seed)
    t = np.sort(rng.integers(t0, t0 + span_us, n))
    return Events.from_arrays(rng.integers(0, width, n), rng.integers(0, height, n), t,
                              rng.integers(0, 2, n), width, height)


@pytest.fixture
def events() -> Events:
    return random_events()
