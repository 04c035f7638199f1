import numpy as np
import pytest
from conftest import random_events

from event3r_stream.events import Events
from event3r_stream.windowing import Windower


def chunked(ev, size):
    return [ev[a : a + size] for a in range(0, len(ev), size)]


@pytest.mark.parametrize("dt, stride", [(50_000, 50_000), (50_000, 20_000), (20_000, 50_000)])
@pytest.mark.parametrize("chunk", [97, 5000, 100_000])
def test_windows_are_exact_whatever_the_chunking(dt, stride, chunk):
    ev = random_events(20_000, span_us=1_000_000, seed=3)
    w = Windower(dt, stride)
    out = list(w.windows(chunked(ev, chunk)))
    origin = int(ev.t[0])
    for win in out:
        assert win.t0_us == origin + win.index * stride and win.dt_us == dt
        assert np.array_equal(win.events.t, ev.slice_time(win.t0_us, win.t0_us + dt).t)
    # every complete window is there exactly once, in order
    complete = [k for k in range(1000) if origin + k * stride + dt <= int(ev.t[-1]) + 1]
    assert [win.index for win in out] == complete
    assert w.stats.windows == len(out) and w.stats.partial == sum(
        1 for k in range(1000) if origin + k * stride <= ev.t[-1] < origin + k * stride + dt - 1)


def test_window_straddling_a_chunk_boundary():
    ev = random_events(1000, span_us=100_000, seed=1)
    cut = int(np.searchsorted(ev.t, ev.t[0] + 25_000))  # inside window 0 (50 ms)
    (win, *_) = Windower(50_000).windows([ev[:cut], ev[cut:]])
    assert win.index == 0 and len(win.events) == int(np.sum(ev.t < ev.t[0] + 50_000))


def test_gaps_and_sparse_windows_are_skipped_and_counted():
    t = np.concatenate([np.arange(0, 100_000, 10), [150_000], np.arange(5_000_000, 5_100_001, 10)])
    ev = Events.from_arrays(np.zeros(len(t)), np.zeros(len(t)), t, np.ones(len(t)), 4, 4)
    w = Windower(50_000, min_events=10)
    out = list(w.windows(chunked(ev, 3000)))
    assert [win.index for win in out] == [0, 1, 100, 101]
    assert w.stats.sparse == 1  # the window holding the lone event at 150 ms
    assert w.stats.empty == 97 and w.stats.partial == 1 and w.stats.skipped == 99  # windows 2, 4..99
    assert out[2].t_ref_us == 5_025_000 and out[2].t_ref_s == pytest.approx(5.025)


def test_partial_trailing_window_on_request():
    ev = random_events(100, span_us=120_000)
    assert [x.index for x in Windower(50_000).windows([ev])] == [0, 1]
    assert [x.index for x in Windower(50_000, partial=True).windows([ev])] == [0, 1, 2]
    full = list(Windower(50_000).windows([ev], t_end_us=int(ev.t[0]) + 150_000))
    assert [x.index for x in full] == [0, 1, 2]


def test_origin_and_validation():
    ev = random_events(100, span_us=100_000, t0=1000)
    out = list(Windower(10_000, origin_us=0).windows([ev]))
    assert all(w.t0_us % 10_000 == 0 for w in out)
    with pytest.raises(ValueError):
        Windower(0)
