"""HDF5 and numpy readers on files built here with the real layouts; detection; bad input."""

import h5py
import hdf5plugin
import numpy as np
import pytest
from conftest import random_events

from event3r_stream.camera import Camera
from event3r_stream.errors import InputError
from event3r_stream.events import Events
from event3r_stream.io import open_recording
from event3r_stream.io.project_h5 import ProjectH5Writer, write_project_h5
from event3r_stream.poses import matrices


def read_all(rec, **kw) -> Events:
    return Events.concatenate(list(rec.chunks(**kw)))


def same(a: Events, b: Events) -> bool:
    return all(np.array_equal(getattr(a, f), getattr(b, f)) for f in "xytp") and a.sensor_size == b.sensor_size


CAM = Camera(np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]]), 64, 48, np.array([-0.1, 0.01, 0, 0, 0]))


# --- project HDF5 --------------------------------------------------------------------------

def test_project_roundtrip_with_groundtruth_and_seek(tmp_path):
    ev = random_events(20_000, t0=1_234_567)
    poses = np.column_stack([np.arange(5.0), np.ones((5, 3)), np.tile([0, 0, 0, 1.0], (5, 1))])
    depth = np.random.default_rng(0).random((2, 48, 64)).astype(np.float32)
    path = write_project_h5(tmp_path / "a.h5", ev, CAM, poses=poses, depth=depth, depth_t=[0.5, 1.5])
    with open_recording(path) as rec:
        assert rec.format == "project-h5" and rec.sensor_size == (64, 48) and rec.event_count() == len(ev)
        assert np.allclose(rec.camera.dist, CAM.dist) and rec.camera.model == "radtan"
        assert same(read_all(rec, max_events=3000), ev)
        assert all(len(c) <= 3000 for c in rec.chunks(max_events=3000))
        t0, t1 = int(ev.t[5000]) + 1, int(ev.t[15000])
        assert same(read_all(rec, t_start=t0, t_end=t1), ev.slice_time(t0, t1))
        assert rec.time_range() == (int(ev.t[0]), int(ev.t[-1]))
        assert np.array_equal(rec.groundtruth.poses, poses) and rec.groundtruth.kinds == ["poses", "depth"]
        assert np.array_equal(rec.groundtruth.load_depth(1), depth[1])


def test_project_writer_streams_chunks_and_checks_order(tmp_path):
    ev = random_events(5000)
    with ProjectH5Writer(tmp_path / "b.h5", CAM) as w:
        for a in range(0, 5000, 777):
            w.append(ev[a : a + 777])
        with pytest.raises(InputError, match="before the previous chunk"):
            w.append(ev[:10])
    with open_recording(tmp_path / "b.h5") as rec:
        assert same(read_all(rec), ev)
        # the millisecond index points at the first event of every millisecond
        ms = rec._ms
        k = np.arange(len(ms) - 1)
        first = np.searchsorted(ev.t, rec._ms_base + 1000 * k)
        assert np.array_equal(ms[:-1], first)


def test_project_writer_is_atomic(tmp_path):
    target = tmp_path / "c.h5"
    with pytest.raises(RuntimeError):
        with ProjectH5Writer(target, CAM) as w:
            w.append(random_events(100))
            raise RuntimeError("boom")
    assert not target.exists() and not list(tmp_path.iterdir())


def test_project_truncated_file(tmp_path):
    path = write_project_h5(tmp_path / "t.h5", random_events(50_000), CAM)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError) as err:
        rec = open_recording(path, "project-h5")
        read_all(rec)
    assert str(path) in str(err.value)


def test_project_missing_dataset(tmp_path):
    path = write_project_h5(tmp_path / "m.h5", random_events(100), CAM)
    with h5py.File(path, "a") as f:
        del f["events/p"]
    with pytest.raises(InputError, match="missing dataset") as err:
        open_recording(path)
    assert err.value.where == "/events/p"


def test_empty_and_not_hdf5(tmp_path):
    (tmp_path / "e.h5").write_bytes(b"")
    with pytest.raises(InputError, match="empty"):
        open_recording(tmp_path / "e.h5", "project-h5")
    (tmp_path / "n.h5").write_bytes(b"not an hdf5 file at all" * 10)
    with pytest.raises(InputError, match="cannot open as HDF5"):
        open_recording(tmp_path / "n.h5", "project-h5")


def test_project_with_no_events(tmp_path):
    path = write_project_h5(tmp_path / "z.h5", Events.empty(64, 48), CAM)
    with open_recording(path) as rec:
        assert rec.event_count() == 0 and list(rec.chunks()) == []
        with pytest.raises(InputError, match="no events"):
            rec.time_range()


# --- MVSEC ---------------------------------------------------------------------------------

def write_mvsec(folder, ev):
    rows = np.column_stack([ev.x, ev.y, 1.5e9 + ev.t * 1e-6, ev.p]).astype(np.float64)
    data = folder / "indoor_flying1_data.hdf5"
    with h5py.File(data, "w") as f:
        f["davis/left/events"] = rows
    T = np.tile(np.eye(4), (3, 1, 1))
    T[:, 0, 3] = [0.0, 0.1, 0.2]
    T[2, :3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]  # 90 degrees about z
    with h5py.File(folder / "indoor_flying1_gt.hdf5", "w") as f:
        g = f.create_group("davis/left")
        g["pose"], g["pose_ts"] = T, 1.5e9 + np.array([0.0, 0.5, 1.0])
        g["depth_image_raw"] = np.full((2, 260, 346), 3.0, np.float32)
        g["depth_image_raw_ts"] = 1.5e9 + np.array([0.1, 0.2])
    return data, T, rows


def test_mvsec_events_and_groundtruth(tmp_path):
    ev = random_events(5000, 346, 260)
    data, T, rows = write_mvsec(tmp_path, ev)
    with open_recording(data) as rec:
        assert rec.format == "mvsec" and rec.sensor_size == (346, 260) and rec.camera is None
        got = read_all(rec, max_events=999)
        assert np.array_equal(got.t, np.rint(rows[:, 2] * 1e6).astype(np.int64)) and np.array_equal(got.x, ev.x)
        poses = rec.groundtruth.poses
        assert poses.shape == (3, 8) and np.allclose(matrices(poses), T)
        assert np.allclose(poses[2, 4:], [0, 0, np.sqrt(0.5), np.sqrt(0.5)])  # qx qy qz qw
        assert rec.groundtruth.load_depth(1).shape == (260, 346)
        t0 = int(got.t[1000])
        assert same(read_all(rec, t_start=t0), got.slice_time(t0, None))


# --- DSEC ----------------------------------------------------------------------------------

def write_dsec(folder, ev, t_offset):
    folder.mkdir(parents=True)
    rel = ev.t - t_offset
    blosc = hdf5plugin.Blosc(cname="zstd", clevel=1, shuffle=hdf5plugin.Blosc.SHUFFLE)
    with h5py.File(folder / "events.h5", "w") as f:
        for name, a in (("x", ev.x), ("y", ev.y), ("t", rel.astype(np.uint32)), ("p", (ev.p > 0).astype(np.uint8))):
            f.create_dataset(f"events/{name}", data=a, chunks=True, **blosc)
        f["t_offset"] = np.int64(t_offset)
        f["ms_to_idx"] = np.searchsorted(rel, 1000 * np.arange(rel[-1] // 1000 + 1)).astype(np.uint64)
    lut = np.random.default_rng(1).uniform(0, 639, (480, 640, 2)).astype(np.float32)
    with h5py.File(folder / "rectify_map.h5", "w") as f:
        f["rectify_map"] = lut
    return folder / "events.h5", lut


def test_dsec_blosc_offset_index_and_rectify_map(tmp_path):
    ev = random_events(30_000, 640, 480, t0=50_000_000, span_us=400_000)
    path, lut = write_dsec(tmp_path / "zurich_city_00_a/events/left", ev, t_offset=49_990_000)
    with h5py.File(path) as f:
        assert "32001" in f["events/x"]._filters  # the Blosc filter id
    with open_recording(path) as rec:
        assert rec.format == "dsec" and rec.sensor_size == (640, 480)
        assert same(read_all(rec), ev)
        t0, t1 = 50_100_500, 50_200_250
        assert same(read_all(rec, t_start=t0, t_end=t1, max_events=1000), ev.slice_time(t0, t1))
        assert np.array_equal(rec.rectify_map, lut)


def test_dsec_calibration_yaml(tmp_path):
    ev = random_events(100, 640, 480, t0=1000)
    path, _ = write_dsec(tmp_path / "seq/events/left", ev, 0)
    (tmp_path / "seq/calibration").mkdir()
    (tmp_path / "seq/calibration/cam_to_cam.yaml").write_text(
        "intrinsics:\n  cam0:\n    camera_matrix: [555.0, 556.0, 320.0, 240.0]\n"
        "    distortion_coeffs: [-0.1, 0.05, 0.001, 0.002]\n    distortion_model: radtan\n"
        "    resolution: [640, 480]\n  camRect0:\n    camera_matrix: [560.0, 560.0, 322.0, 238.0]\n"
        "    resolution: [640, 480]\n")
    with open_recording(path) as rec:
        assert rec.camera.fx == 560.0 and not rec.camera.is_distorted  # rectified, with the map


# --- TUM-VIE -------------------------------------------------------------------------------

def test_tumvie_events_mocap_and_calibration(tmp_path):
    ev = random_events(8000, 1280, 720, t0=10_000)
    path = tmp_path / "mocap-desk-events_left.h5"
    with h5py.File(path, "w") as f:
        for name in "xyt":
            f[f"events/{name}"] = getattr(ev, name)
        f["events/p"] = (ev.p > 0).astype(np.uint8)
    (tmp_path / "mocap_data.txt").write_text(
        "# timestamp[us] tx ty tz qx qy qz qw\n1000000 0.1 0.2 0.3 0 0 0 1\n2000000 0.2 0.2 0.3 0 0 0.7071068 0.7071068\n")
    intr = [{"camera_type": "kb4", "intrinsics": {"fx": 1000 + i, "fy": 1000.0, "cx": 640.0, "cy": 360.0,
                                                  "k1": 0.01, "k2": 0.0, "k3": 0.0, "k4": 0.0}} for i in range(4)]
    import json

    (tmp_path / "camera-calibrationA.json").write_text(json.dumps(
        {"value0": {"intrinsics": intr, "resolution": [[1024, 1024]] * 2 + [[1280, 720]] * 2}}))
    with open_recording(path) as rec:
        assert rec.format == "tum-vie" and rec.sensor_size == (1280, 720)
        assert rec.camera.model == "equidistant" and rec.camera.fx == 1002
        assert same(read_all(rec), ev)
        assert rec.groundtruth.poses[:, 0].tolist() == [1.0, 2.0]
        t0 = int(ev.t[4000])
        assert same(read_all(rec, t_start=t0), ev.slice_time(t0, None))


# --- numpy ---------------------------------------------------------------------------------

def test_npy_structured_and_npz(tmp_path):
    ev = random_events(3000)
    arr = np.zeros(len(ev), dtype=[("t", "<i8"), ("x", "<i2"), ("y", "<i2"), ("p", "u1")])
    for f in "txy":
        arr[f] = getattr(ev, f)
    arr["p"] = ev.p > 0
    np.save(tmp_path / "a.npy", arr)
    with open_recording(tmp_path / "a.npy") as rec:
        assert rec.format == "numpy" and same(read_all(rec), Events(ev.x, ev.y, ev.t, ev.p, *rec.sensor_size))
        assert rec.sensor_size == (int(ev.x.max()) + 1, int(ev.y.max()) + 1)  # inferred
    np.savez(tmp_path / "b.npz", t=ev.t * 1e-6, x=ev.x, y=ev.y, p=ev.p, width=64, height=48)
    with open_recording(tmp_path / "b.npz") as rec:
        assert rec.sensor_size == (64, 48) and same(read_all(rec), ev)
        assert isinstance(rec._cols["x"], np.memmap)  # uncompressed members stream from disk
    np.savez_compressed(tmp_path / "c.npz", t=ev.t, x=ev.x, y=ev.y, p=ev.p, sensor_size=[64, 48])
    with open_recording(tmp_path / "c.npz") as rec:
        assert same(read_all(rec), ev)
    np.save(tmp_path / "plain.npy", np.zeros((10, 4)))
    with pytest.raises(InputError, match="structured array with fields t, x, y, p"):
        open_recording(tmp_path / "plain.npy")


# --- detection and bad input ---------------------------------------------------------------

def test_missing_file_and_unknown_format(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        open_recording(tmp_path / "nope.h5")
    (tmp_path / "x.bin").write_bytes(b"\x00\x01garbage")
    with pytest.raises(InputError, match="unknown event format"):
        open_recording(tmp_path / "x.bin")
    with pytest.raises(InputError, match="unknown format 'zzz'"):
        open_recording(tmp_path / "x.bin", "zzz")


def test_detection_by_content_not_name(tmp_path):
    path = write_project_h5(tmp_path / "misnamed_data.hdf5", random_events(10), CAM)
    assert open_recording(path).format == "project-h5"


def test_unsorted_error_or_sort_on_request(tmp_path):
    ev = random_events(2000)
    t = ev.t.copy()
    t[1500], t[1501] = t[1501] + 5, t[1500]  # a local swap
    bad = tmp_path / "u.npz"
    np.savez(bad, t=t, x=ev.x, y=ev.y, p=ev.p, width=64, height=48)
    with pytest.raises(InputError, match="not sorted") as err:
        read_all(open_recording(bad))
    assert err.value.where == "event 1501"
    with pytest.raises(InputError, match="not sorted") as err:  # across chunk boundaries too
        read_all(open_recording(bad), max_events=1501)
    with pytest.warns(UserWarning, match="not sorted"):
        rec = open_recording(bad, sort=True)
    got = read_all(rec)
    assert np.all(np.diff(got.t) >= 0) and len(got) == len(ev)


def test_out_of_sensor_and_nan(tmp_path):
    ev = random_events(100)
    x = ev.x.astype(np.int64)
    x[42] = 64
    np.savez(tmp_path / "o.npz", t=ev.t, x=x, y=ev.y, p=ev.p, width=64, height=48)
    with pytest.raises(InputError, match="x=64 outside the 64x48 sensor") as err:
        read_all(open_recording(tmp_path / "o.npz"))
    assert err.value.where == "event 42"
    t = ev.t * 1e-6
    t[7] = np.nan
    np.savez(tmp_path / "nan.npz", t=t, x=ev.x, y=ev.y, p=ev.p, width=64, height=48)
    with pytest.raises(InputError, match="t is not finite") as err:
        read_all(open_recording(tmp_path / "nan.npz"))
    assert err.value.where == "event 7"
