"""ROS 1 and ROS 2 bags written here with rosbags' own writers: read back event for event, topics
chosen by flag or found, the pipeline on a bag against the same sequence in HDF5, bad bags."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import random_events

from event3r_stream.camera import Camera
from event3r_stream.cli import main
from event3r_stream.errors import InputError
from event3r_stream.events import Events
from event3r_stream.imu import ImuSamples
from event3r_stream.io import open_recording, outputs
from event3r_stream.io.rosbag import (CAMERA_INFO, EVENT_ARRAYS, IMU, _camera_info, _imu, encode_event_array,
                                      typestore, write_bag)
from event3r_stream.sim.catalogue import lookup
from event3r_stream.sim.sequence import simulate_file

rosbag1 = pytest.importorskip("rosbags.rosbag1", reason="ROS bags need the ros extra")
rosbag2 = pytest.importorskip("rosbags.rosbag2")

CAM = Camera(np.array([[200.0, 0, 119.5], [0, 201.0, 89.5], [0, 0, 1]]), 240, 180, np.array([-0.2, 0.05, 1e-3, -2e-3, 0.01]))
BAGS = [(1, "sqlite3"), (2, "sqlite3"), (2, "mcap")]  # ROS 1 .bag; ROS 2 folders of both storages


def bag_name(ros: int, storage: str) -> str:
    return "seq.bag" if ros == 1 else f"seq_{storage}"


def same(a: Events, b: Events) -> bool:
    return a.sensor_size == b.sensor_size and all(np.array_equal(getattr(a, f), getattr(b, f)) for f in "xytp")


def read_all(rec, **kw) -> Events:
    return Events.concatenate(list(rec.chunks(**kw)))


def motion(n: int, t0_s: float) -> tuple[np.ndarray, ImuSamples]:
    """TUM poses and IMU samples of a short move, at 200 Hz and 1 kHz (the IMU random around g)."""
    t = t0_s + np.arange(n) / 200
    angle = 0.3 * (t - t0_s)
    q = np.column_stack([np.zeros((n, 2)), np.sin(angle / 2), np.cos(angle / 2)])
    poses = np.column_stack([t, 0.1 * (t - t0_s), np.zeros(n), 0.02 * np.sin(t), q])
    t_imu = np.round((t0_s + np.arange(5 * n) / 1000) * 1e6).astype(np.int64)
    rng = np.random.default_rng(1)
    return poses, ImuSamples(t_imu, rng.normal([0, 0, 9.81], 0.1, (5 * n, 3)), rng.normal(0, 0.1, (5 * n, 3)))


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> tuple[Events, np.ndarray, ImuSamples, dict[tuple[int, str], Path]]:
    """60k events over 1.5 s (from t = 1000 s), poses, IMU, and a bag of each kind holding them all."""
    ev = random_events(60_000, 240, 180, t0=1_000_000_000, span_us=1_500_000)
    poses, imu = motion(300, 1000.0)
    folder = tmp_path_factory.mktemp("bags")
    bags = {(ros, st): write_bag(folder / bag_name(ros, st), [ev[:25_000], ev[25_000:]], ros, camera=CAM,
                                 poses=poses, imu=imu, storage=st, message_us=7_000)
            for ros, st in BAGS}
    return ev, poses, imu, bags


def test_event_arrays_are_byte_for_byte_what_rosbags_serializes():
    """The numpy encoder (and so the decoder's layout, which reads its output back) is the layout
    rosbags' generic serializer writes from message objects, ROS 1 and CDR, 0 to 5 events."""
    for ros in (1, 2):
        store = typestore(ros)
        T = store.types
        for n in range(6):
            ev = random_events(n, 240, 180, t0=5_000_000, seed=n)
            stamp = int(ev.t[-1]) if n else 0
            time = T["builtin_interfaces/msg/Time"]
            objs = [T["dvs_msgs/msg/Event"](x=int(x), y=int(y), ts=time(sec=int(t) // 10**6, nanosec=int(t) % 10**6 * 1000),
                                             polarity=bool(p > 0)) for x, y, t, p in zip(ev.x, ev.y, ev.t, ev.p)]
            header = T["std_msgs/msg/Header"](stamp=time(sec=stamp // 10**6, nanosec=stamp % 10**6 * 1000),
                                              frame_id="camera", **({"seq": 0} if ros == 1 else {}))
            msg = T[EVENT_ARRAYS[0]](header=header, height=180, width=240, events=objs)
            ref = store.serialize_ros1(msg, EVENT_ARRAYS[0]) if ros == 1 else store.serialize_cdr(msg, EVENT_ARRAYS[0])
            assert encode_event_array(ev, ros) == bytes(ref), (ros, n)


@pytest.mark.parametrize("ros,storage", BAGS)
def test_bag_reads_back_event_for_event_with_calibration_poses_and_imu(recorded, ros, storage):
    ev, poses, imu, bags = recorded
    with open_recording(bags[ros, storage]) as rec:
        assert rec.format == "rosbag" and rec.sensor_size == (240, 180)
        assert same(read_all(rec, max_events=7_777), ev)
        assert all(len(c) <= 7_777 for c in rec.chunks(max_events=7_777))
        assert rec.event_count() == len(ev) and rec.time_range() == (int(ev.t[0]), int(ev.t[-1]))
        t0, t1 = int(ev.t[10_000]), int(ev.t[40_000])
        assert same(read_all(rec, t_start=t0, t_end=t1), ev.slice_time(t0, t1))
        assert np.array_equal(rec.camera.K, CAM.K) and np.array_equal(rec.camera.dist, CAM.dist)
        assert rec.camera.model == "radtan" and (rec.camera.width, rec.camera.height) == (240, 180)
        np.testing.assert_allclose(rec.groundtruth.poses, poses, rtol=0, atol=1e-9)
        got = rec.imu()
        assert np.array_equal(got.t, imu.t) and np.array_equal(got.acc, imu.acc) and np.array_equal(got.gyro, imu.gyro)
        uses = {t.name: t.use for t in rec.topics}
        assert uses == {"/dvs/events": "events", "/dvs/imu": "IMU", "/dvs/camera_info": "calibration",
                        "/dvs/pose": "ground truth"}


@pytest.mark.parametrize("ros", [1, 2])
def test_prophesee_arrays_equidistant_camera_and_a_bare_storage_file(tmp_path, ros):
    ev = random_events(3_000, 64, 48, t0=2_000_000)
    fisheye = Camera(np.array([[40.0, 0, 31.5], [0, 40.0, 23.5], [0, 0, 1]]), 64, 48,
                     np.array([0.1, -0.02, 0.003, -0.001, 0]), "equidistant")
    bag = write_bag(tmp_path / ("p.bag" if ros == 1 else "p"), [ev], ros, camera=fisheye, events_type=EVENT_ARRAYS[1],
                    storage="mcap", topics={"events_topic": "/prophesee/cd_events"})
    path = bag if ros == 1 else bag / "p.mcap"  # ROS 2: the storage file alone also opens
    with open_recording(path) as rec:
        assert same(read_all(rec), ev) and rec.camera.model == "equidistant"
        assert np.array_equal(rec.camera.dist, fisheye.dist) and rec.groundtruth.poses is None


def bag_with_two_cameras(tmp_path: Path) -> Path:
    """A ROS 1 bag with /left/* and /right/* topics (events and camera info of each)."""
    store = typestore(1)
    ev = random_events(500, 240, 180, t0=1_000_000)
    path = tmp_path / "stereo.bag"
    with rosbag1.Writer(path) as w:
        for side in ("left", "right"):
            events = w.add_connection(f"/{side}/events", EVENT_ARRAYS[0], typestore=store)
            info = w.add_connection(f"/{side}/camera_info", CAMERA_INFO, typestore=store)
            w.write(info, 1, bytes(store.serialize_ros1(_camera_info(store, CAM, 1), CAMERA_INFO)))
            w.write(events, 2, encode_event_array(ev, 1))
    return path


def test_several_topics_of_a_kind_need_a_flag_and_the_namespace_picks_the_calibration(tmp_path):
    path = bag_with_two_cameras(tmp_path)
    with pytest.raises(InputError, match=r"several dvs_msgs/msg/EventArray .*/left/events, /right/events.*--events-topic"):
        open_recording(path)
    with open_recording(path, events_topic="/right/events") as rec:
        uses = {t.name: t.use for t in rec.topics}
        assert uses["/right/camera_info"] == "calibration" and uses["/left/camera_info"] is None
        assert rec.camera is not None and rec.event_count() == 500


def test_missing_or_wrong_event_topic_is_one_line_naming_the_topics_exit_2(recorded, tmp_path, capsys):
    bag = recorded[3][1, "sqlite3"]
    cases = {
        "missing": (["--events-topic", "/davis/events"], "no topic '/davis/events'"),
        "wrong type": (["--events-topic", "/dvs/imu"], "topic /dvs/imu holds sensor_msgs/msg/Imu, not dvs_msgs"),
    }
    for args, problem in cases.values():
        assert main(["info", str(bag), *args]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and str(bag) in err[0] and problem in err[0]
        assert "/dvs/events (dvs_msgs/msg/EventArray)" in err[0] and "/dvs/pose (geometry_msgs/msg/PoseStamped)" in err[0]
    write_bag(tmp_path / "none", [], 2, camera=CAM)
    with open_recording(tmp_path / "none") as rec:  # an event topic without messages: sized by the camera info
        assert rec.sensor_size == (240, 180) and rec.event_count() == 0
        with pytest.raises(InputError, match="holds no events"):
            rec.time_range()


def test_no_event_topic_and_an_option_another_format_does_not_take(tmp_path):
    _, imu = motion(20, 0.0)
    store = typestore(2)
    path = tmp_path / "imu_only"
    with rosbag2.Writer(path, version=9) as w:
        c = w.add_connection("/imu", IMU, typestore=store)
        w.write(c, 1, bytes(store.serialize_cdr(_imu(store, 1, imu.acc[0], imu.gyro[0], 2), IMU)))
    with pytest.raises(InputError, match=r"no event topic .*; the bag has: /imu \(sensor_msgs/msg/Imu\)"):
        open_recording(path)
    npy = tmp_path / "x.npy"
    np.save(npy, np.zeros(3, dtype=[("t", "<i8"), ("x", "<u2"), ("y", "<u2"), ("p", "i1")]))
    with pytest.raises(InputError, match="the numpy format takes no events_topic option"):
        open_recording(npy, events_topic="/dvs/events")


def test_malformed_messages_are_one_line_errors(tmp_path):
    store = typestore(1)
    ev = random_events(100, 240, 180, t0=1_000_000)
    good = encode_event_array(ev, 1)
    for name, raw, problem in [
        ("short", good[:-5], "100 events need 1300 bytes, the message holds 1295"),
        ("header", good[:10], "truncated in its header"),
        ("frame", good[:12] + b"\xff\xff\xff\x7f" + good[16:], "frame id longer than the message"),
        ("outside", good[:-13] + b"\xff\x7f" + good[-11:], "x=32767 outside the 240x180 sensor"),
        ("nsec", good[:-5] + b"\xff\xff\xff\xff" + good[-1:], "nanoseconds"),
    ]:
        path = tmp_path / f"{name}.bag"
        with rosbag1.Writer(path) as w:
            c = w.add_connection("/dvs/events", EVENT_ARRAYS[0], typestore=store)
            w.write(c, 1, raw)
        with pytest.raises(InputError, match=problem) as info:
            read_all(open_recording(path))
        assert str(path) in str(info.value) and "\n" not in str(info.value)
    cut = tmp_path / "cut.bag"
    write_bag(cut, [ev], 1)
    cut.write_bytes(cut.read_bytes()[:3000])
    with pytest.raises(InputError, match="cut.bag"):
        read_all(open_recording(cut))


def test_info_lists_topics_and_convert_writes_the_project_file(recorded, tmp_path, capsys):
    ev, poses, _, bags = recorded
    assert main(["info", str(bags[2, "mcap"]), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["format"] == "rosbag" and d["events"] == len(ev) and d["groundtruth"]["poses"] == len(poses)
    by_topic = {t["topic"]: t for t in d["topics"]}
    assert by_topic["/dvs/imu"]["messages"] == 1500 and by_topic["/dvs/imu"]["type"] == "sensor_msgs/msg/Imu"
    assert by_topic["/dvs/events"]["read_as"] == "events"
    out = tmp_path / "seq.h5"
    assert main(["convert", str(bags[1, "sqlite3"]), str(out), "--quiet"]) == 0
    with open_recording(out) as rec:
        assert same(read_all(rec), ev) and np.allclose(rec.camera.K, CAM.K) and not rec.camera_guessed
        np.testing.assert_allclose(rec.groundtruth.poses, poses, atol=1e-9)


@pytest.fixture(scope="module")
def simulated(tmp_path_factory) -> tuple[Path, Path]:
    """0.6 s of the demo scene as the project HDF5 file and as a ROS 1 bag of the same content
    (events, camera info, poses, IMU)."""
    folder = tmp_path_factory.mktemp("sim")
    h5 = folder / "demo.h5"
    simulate_file(lookup("demo", duration=0.6), h5, progress=False)
    with open_recording(h5) as rec:
        bag = write_bag(folder / "demo.bag", rec.chunks(max_events=50_000), 1, camera=rec.camera,
                        poses=rec.groundtruth.poses, imu=rec.imu_raw())
    return h5, bag


@pytest.mark.slow
def test_run_and_eval_on_the_bag_match_the_hdf5(simulated, tmp_path, capsys):
    h5, bag = simulated
    trajectories, ates = [], []
    for name, path in (("h5", h5), ("bag", bag)):
        out = tmp_path / name
        assert main(["run", str(path), "--out", str(out), "--no-zenoh"]) == 0
        trajectories.append(outputs.read_trajectory(out / "trajectory.tum"))
        capsys.readouterr()
        assert main(["eval", str(out), "--gt", str(path), "--out", str(tmp_path / f"{name}_eval")]) == 0
        ates.append(json.loads(capsys.readouterr().out.split("\nreport:")[0])["trajectory"])
    assert len(trajectories[0]) >= 5
    np.testing.assert_array_equal(trajectories[1], trajectories[0])  # the same events, to the bit
    # the ground truth is the same to 1e-16 s (the bag stamps integer nanoseconds, the HDF5 file
    # float seconds); window centres fall midway between 500 Hz poses, so that last bit can flip
    # which neighbour a pose is matched with: the metrics agree to a few tenths of a percent, and
    # the rotation RPE, a fifth of a degree per window with the gyro's prior, to a hundredth of a
    # degree (one neighbour swapped moved it by 0.005)
    assert ates[1]["matched"] == ates[0]["matched"]
    for key in ("ate_rmse", "scale", "rpe_trans_rmse", "rpe_rot_deg_rmse"):
        assert ates[1][key] == pytest.approx(ates[0][key], rel=0.02, abs=0.01 if key == "rpe_rot_deg_rmse" else 0), key


def test_events_are_decoded_in_bounded_blocks(recorded, monkeypatch):
    """Memory stays bounded: blocks hold at most BLOCK_EVENTS plus one message, whatever the bag's size."""
    import event3r_stream.io.rosbag as rosbag

    ev, _, _, bags = recorded
    monkeypatch.setattr(rosbag, "BLOCK_EVENTS", 1_000)
    per_message = 7_000 * len(ev) // 1_500_000 * 2  # 7 ms arrays of a uniform stream, with margin
    with open_recording(bags[2, "mcap"]) as rec:
        sizes = [len(cols[0]) for cols in rec._blocks()]
    assert sum(sizes) == len(ev) and len(sizes) > 10 and max(sizes) <= 1_000 + per_message
