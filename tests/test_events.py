import numpy as np
import pytest

from event3r_stream.errors import InputError
from event3r_stream.events import Events


def test_from_arrays_converts_dtypes_and_polarity():
    ev = Events.from_arrays([1.0, 2.0, 3.0], [0, 1, 2], [10, 10, 12], [0, 1, 0], 4, 3)
    assert ev.x.dtype == np.uint16 and ev.t.dtype == np.int64 and ev.p.dtype == np.int8
    assert ev.p.tolist() == [-1, 1, -1]
    assert Events.from_arrays([0, 1], [0, 0], [0, 1], [True, False], 2, 1).p.tolist() == [1, -1]
    assert Events.from_arrays([0, 1], [0, 0], [0, 1], np.array([-1, 1], np.int8), 2, 1).p.tolist() == [-1, 1]


@pytest.mark.parametrize(
    "x, y, t, p, message, where",
    [
        ([0, 5], [0, 0], [0, 1], [1, 1], "x=5 outside the 4x3 sensor", "event 1"),
        ([0, 1], [0, -1], [0, 1], [1, 1], "y=-1 outside", "event 1"),
        ([0, 1], [0, 0], [0.0, np.nan], [1, 1], "t is not finite", "event 1"),
        ([np.nan, 1], [0, 0], [0, 1], [1, 1], "x is not finite", "event 0"),
        ([0, 1], [0, 0], [0, 1], [1, 2], "polarity 2", "event 1"),
        ([0, 1, 2], [0, 0, 0], [5, 7, 6], [1, 1, 1], "timestamps are not sorted", "event 2"),
    ],
)
def test_bad_events_name_the_event(x, y, t, p, message, where):
    with pytest.raises(InputError) as err:
        Events.from_arrays(x, y, t, p, 4, 3, source="f.txt", offset=0)
    assert message in str(err.value) and err.value.where == where and str(err.value).startswith("f.txt: ")


def test_offset_shifts_the_event_index():
    with pytest.raises(InputError, match="event 101"):
        Events.from_arrays([0, 9], [0, 0], [0, 1], [1, 1], 4, 3, offset=100)


def test_sort_on_request_warns_and_sorts_stably():
    with pytest.warns(UserWarning, match="not sorted"):
        ev = Events.from_arrays([0, 1, 2, 3], [0, 0, 0, 0], [5, 3, 5, 1], [1, 0, 1, 1], 4, 1, sort=True)
    assert ev.t.tolist() == [1, 3, 5, 5] and ev.x.tolist() == [3, 1, 0, 2]


def test_slice_time_is_half_open_and_a_view(events):
    t0, t1 = int(events.t[100]), int(events.t[200])
    part = events.slice_time(t0, t1)
    assert part.t.min() >= t0 and part.t.max() < t1
    assert len(part) == int(np.sum((events.t >= t0) & (events.t < t1)))
    assert np.shares_memory(part.t, events.t)


def test_concatenate_and_empty(events):
    joined = Events.concatenate([events[:10], events[10:]])
    assert np.array_equal(joined.t, events.t) and joined.sensor_size == events.sensor_size
    assert len(Events.empty(4, 3)) == 0
    with pytest.raises(ValueError):
        Events.concatenate([events, Events.empty(4, 3)])
