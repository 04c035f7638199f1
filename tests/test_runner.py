"""The streaming runner end to end: a simulated sequence, a real Event3R (randomly initialised:
the plumbing is what is tested here; the shipped model's accuracy is in test_shipped_model.py,
the mapping loop's ATE with right pointmaps in test_mapping_pipeline.py), real gtsam, real zenoh
on loopback."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from threadpoolctl import threadpool_info

from event3r_stream.cli import main
from event3r_stream.assembly import build_runner
from event3r_stream.config import load_config
from event3r_stream.errors import InputError
from event3r_stream.io import open_recording, outputs
from event3r_stream.io.listener import RunListener
from event3r_stream.io.sources import replay
from event3r_stream.io.transport import open_session, zenoh_config
from event3r_stream.poses import tum_rows
from event3r_stream.runner import placed_rows, window_anchors
from event3r_stream.model import Predictor, build_model, load_model_config
from event3r_stream.sim.catalogue import lookup
from event3r_stream.sim.sequence import simulate_file
from event3r_stream.training.checkpoint import save_checkpoint
from zenoh_loopback import free_endpoint, wait_until

pytestmark = pytest.mark.slow
SUMMARY_FIELDS = {"events", "windows", "keyframes", "dropped_windows", "stream_s", "wall_s", "realtime_factor",
                  "finish_s"}


def port_open(endpoint: str) -> bool:
    host, port = endpoint.split("/")[1].rsplit(":", 1)
    with socket.socket() as s:
        return s.connect_ex((host, int(port))) == 0


@pytest.fixture(scope="module")
def sequence(tmp_path_factory) -> Path:
    """0.8 s of the demo scene at 240x180 (about 10 s to simulate here)."""
    path = tmp_path_factory.mktemp("seq") / "short.h5"
    simulate_file(lookup("demo", duration=0.8), path, progress=False)
    return path


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    """A randomly initialised tiny model, saved in the real checkpoint format."""
    torch.manual_seed(0)
    model = build_model(load_model_config("tiny"))
    path = tmp_path_factory.mktemp("ckpt") / "random.pt"
    save_checkpoint(path, {"model_config": model.config.to_dict(), "model": model.state_dict(), "step": 0,
                           "metrics": {}})
    return path


def test_run_writes_every_output_with_the_contract_fields(sequence, checkpoint, tmp_path):
    out = tmp_path / "run"
    assert main(["run", str(sequence), "--out", str(out), "--checkpoint", str(checkpoint), "--no-zenoh"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert SUMMARY_FIELDS <= summary.keys()
    # 16 windows on multiples of 50 ms; the stream ends inside the last one (skipped as partial)
    assert summary["windows"] == 15 and summary["dropped_windows"] == 0 and not summary["interrupted"]
    assert summary["skipped_windows"] == 1
    assert summary["realtime_factor"] == pytest.approx(summary["stream_s"] / summary["wall_s"], rel=1e-6)
    assert summary["finish_s"] > 0  # the last keyframe, the final refinement and the files, after the stream
    rows = outputs.read_trajectory(out / "trajectory.tum")
    assert len(rows) == summary["windows"]
    np.testing.assert_allclose(rows[:, 0], 0.025 + 0.05 * np.arange(15), atol=1e-6)  # centre-bin times
    np.testing.assert_allclose(np.linalg.norm(rows[:, 4:], axis=1), 1.0, atol=1e-6)
    with h5py.File(out / "keyframes.h5") as f:
        k = len(f["t"])
        assert k == summary["keyframes"] >= 1
        assert f["T_wc"].shape == (k, 4, 4) and f["K"].shape == (3, 3)
        assert f["depth"].shape == f["conf"].shape == (k, 180, 240)  # the sensor's resolution
    pts, conf = outputs.read_map(out / "map.ply")
    assert pts.shape == (len(conf), 3) and np.isfinite(pts).all()


def test_start_and_end_select_a_time_range(sequence, checkpoint, tmp_path):
    out = tmp_path / "part"
    assert main(["run", str(sequence), "--out", str(out), "--checkpoint", str(checkpoint), "--no-zenoh",
                 "--start", "0.2", "--end", "0.5"]) == 0
    rows = outputs.read_trajectory(out / "trajectory.tum")
    assert len(rows) == 6 and rows[0, 0] == pytest.approx(0.225)


def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, checkpoint):
    missing = tmp_path / "nope.h5"
    assert main(["run", str(missing), "--out", str(tmp_path / "o"), "--no-zenoh"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nope.h5" in err[0] and "no such file" in err[0]


def test_the_files_written_at_the_end_do_not_depend_on_when_the_run_flushed_before(sequence, checkpoint, tmp_path):
    """The end refines keyframes that no window reported moved (the final bundle adjustment, the
    stale keyframes densified again): the files flushed after every window and those flushed at
    the end alone hold the same trajectory and the same keyframe depth."""
    written = {}
    for name, every in (("each window", 1e-9), ("the end alone", 1e9)):
        config = tmp_path / f"flush_{every:g}.toml"
        config.write_text(f'extends = "default"\n[run]\nflush_s = {every}\n')
        out = tmp_path / name.replace(" ", "_")
        assert main(["run", str(sequence), "--out", str(out), "--checkpoint", str(checkpoint), "--no-zenoh",
                     "--config", str(config)]) == 0
        written[name] = (outputs.read_trajectory(out / "trajectory.tum"), outputs.read_keyframes(out / "keyframes.h5"))
    (rows_a, kf_a), (rows_b, kf_b) = written.values()
    np.testing.assert_array_equal(rows_a, rows_b)
    assert len(kf_a.t) >= 2
    np.testing.assert_array_equal(kf_a.depth, kf_b.depth)
    np.testing.assert_array_equal(kf_a.conf, kf_b.conf)


def test_sigterm_mid_run_leaves_valid_outputs(sequence, checkpoint, tmp_path):
    config = tmp_path / "fast_flush.toml"
    config.write_text('extends = "default"\n[run]\nflush_s = 0.2\n')
    out = tmp_path / "cut"
    cmd = [sys.executable, "-m", "event3r_stream", "run", str(sequence), "--out", str(out), "--checkpoint",
           str(checkpoint), "--no-zenoh", "--realtime", "--speed", "0.1", "--config", str(config)]  # 8 s
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def some_windows() -> bool:
        try:
            return len(outputs.read_trajectory(out / "trajectory.tum")) >= 2
        except (OSError, InputError):
            return False

    assert wait_until(lambda: some_windows() or proc.poll() is not None, timeout=90, step=0.05)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err  # 128 + SIGTERM, as shells expect
    assert err.strip() == "event3r-stream run: interrupted"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] and 2 <= summary["windows"] < 15
    assert len(outputs.read_trajectory(out / "trajectory.tum")) == summary["windows"]
    assert len(outputs.read_keyframes(out / "keyframes.h5").t) == summary["keyframes"]
    outputs.read_map(out / "map.ply")


def test_live_mode_fed_faster_than_inference_drops_oldest_windows_with_a_bounded_queue(
        sequence, checkpoint, tmp_path):
    cfg = load_config("pipeline", "default")
    cfg["run"] = {**cfg["run"], "queue_size": 2}
    predictor = Predictor.from_checkpoint(checkpoint, device="cpu")
    with open_recording(sequence) as rec:
        runner = build_runner(cfg, rec.camera, tmp_path / "live", live=True, predictor=predictor)
        queued = []
        runner.progress = lambda windows, stream_s: queued.append(len(runner.queue))
        # windows arrive every 50 ms / 6 = 8 ms; one window's inference alone takes over 25 ms here
        summary = runner.run(replay(rec, speed=6.0))
    assert summary["dropped_windows"] > 0
    assert summary["windows"] + summary["dropped_windows"] + summary["skipped_windows"] == 16
    assert max(queued) <= 2
    assert len(outputs.read_trajectory(tmp_path / "live" / "trajectory.tum")) == summary["windows"]


def test_encoding_ahead_on_its_own_thread_gives_the_poses_of_the_plain_loop(sequence, checkpoint, tmp_path):
    cfg = load_config("pipeline", "default")
    predictor = Predictor.from_checkpoint(checkpoint, device="cpu")
    with open_recording(sequence) as rec:
        runner = build_runner(cfg, rec.camera, tmp_path / "threads", live=False, predictor=predictor)
        summary = runner.run(rec.chunks(), rec.time_range()[1] + 1)
        fresh = build_runner(cfg, rec.camera, tmp_path / "plain", live=False, predictor=predictor)
        plain = fresh.recon  # the same loop, each window encoded just before its step
        poses = []
        for w in fresh.windower.windows(rec.chunks(), rec.time_range()[1] + 1):
            vox = fresh.voxelizer(w.events, w.t0_us, w.dt_us)
            poses.append(plain.step(vox, w.t_ref_s, w.index, encoded=plain.encode(vox, w)))
        finished = plain.finish()  # as the runner does at the end of its stream
    rows = outputs.read_trajectory(tmp_path / "threads" / "trajectory.tum")
    assert len(rows) == len(poses) == summary["windows"] == 15
    streamed = np.array([tum_rows([p.t_s], p.T_wc)[0] for p in poses])  # as written: on the final keyframes
    np.testing.assert_allclose(rows, placed_rows(streamed, window_anchors(poses, finished), plain.keyframe_poses()),
                               atol=1e-6)
    assert summary["tracking"] == plain.counts


def test_an_error_on_the_encoder_thread_ends_the_run_with_it_and_keeps_the_outputs(sequence, checkpoint, tmp_path):
    cfg = load_config("pipeline", "default")
    predictor = Predictor.from_checkpoint(checkpoint, device="cpu")
    with open_recording(sequence) as rec:
        runner = build_runner(cfg, rec.camera, tmp_path / "fail", live=False, predictor=predictor)
        encode, calls = runner.recon.encode, []

        def failing(vox, window, imu=None):
            calls.append(1)
            if len(calls) == 5:
                raise RuntimeError("encoder broke on window 5")
            return encode(vox, window, imu)

        runner.recon.encode = failing
        with pytest.raises(RuntimeError, match="window 5"):
            runner.run(rec.chunks(), rec.time_range()[1] + 1)
    assert len(outputs.read_trajectory(tmp_path / "fail" / "trajectory.tum")) == 4  # the windows before it


def run_with_network_encode(sequence, checkpoint, out: Path, encode_as):
    """A default run whose network encodes a keyframe's voxels by ``encode_as(encode, vox)``;
    returns the runner (its error, if any, raised)."""
    predictor = Predictor.from_checkpoint(checkpoint, device="cpu")
    with open_recording(sequence) as rec:
        runner = build_runner(load_config("pipeline", "default"), rec.camera, out, live=False, predictor=predictor)
        encode = runner.recon.net.encode
        runner.recon.net.encode = lambda vox: encode_as(encode, vox)
        runner.run(rec.chunks(), rec.time_range()[1] + 1)
    return runner


def test_keyframes_are_densified_beside_the_loop_and_the_last_one_reaches_the_files(sequence, checkpoint, tmp_path):
    threads = []

    def recorded(encode, vox):
        threads.append(threading.current_thread().name)
        return encode(vox)

    runner = run_with_network_encode(sequence, checkpoint, tmp_path / "run", recorded)
    keyframes = sorted(runner.recon.keyframes)
    assert len(keyframes) >= 2 and len(threads) == len(keyframes)
    assert all(name.startswith("keyframe-densify") for name in threads)  # not the loop's (main) thread
    with h5py.File(tmp_path / "run" / outputs.KEYFRAMES) as f:
        assert len(f["t"]) == len(keyframes)  # the last keyframe too, densified after the stream ended
        assert (f["depth"][-1] > 0).any()


def test_an_error_on_the_densifying_thread_ends_the_run_with_it_and_keeps_the_outputs(sequence, checkpoint, tmp_path):
    calls = []

    def failing(encode, vox):
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("network broke on the second keyframe")
        return encode(vox)

    with pytest.raises(RuntimeError, match="second keyframe"):
        run_with_network_encode(sequence, checkpoint, tmp_path / "fail", failing)
    rows = outputs.read_trajectory(tmp_path / "fail" / "trajectory.tum")
    assert 0 < len(rows) < 15  # the windows up to the keyframe after the failing one
    with h5py.File(tmp_path / "fail" / outputs.KEYFRAMES) as f:
        assert len(f["t"]) == 1  # the first keyframe, densified before the failure


def test_numpy_blas_runs_on_one_thread_during_a_run_only(sequence, checkpoint, tmp_path):
    cfg = load_config("pipeline", "default")
    predictor = Predictor.from_checkpoint(checkpoint, device="cpu")
    blas_threads = lambda: {p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"}  # noqa: E731
    before = blas_threads()
    with open_recording(sequence) as rec:
        runner = build_runner(cfg, rec.camera, tmp_path / "blas", live=False, predictor=predictor)
        seen = []
        runner.progress = lambda windows, stream_s: seen.append(blas_threads())
        runner.run(replay(rec, 0, 300_000))
    assert seen and all(s == {1} for s in seen)
    assert blas_threads() == before


def test_late_subscriber_gets_the_whole_map_and_trajectory_over_zenoh(sequence, checkpoint, tmp_path):
    ep = free_endpoint()
    out = tmp_path / "z"
    argv = ["run", str(sequence), "--out", str(out), "--checkpoint", str(checkpoint), "--realtime",
            "--speed", "0.3", "--zenoh-listen", ep, "--run", "t1"]
    result = {}
    worker = threading.Thread(target=lambda: result.setdefault("rc", main(argv)))
    worker.start()
    assert wait_until(lambda: port_open(ep), timeout=60)
    session = open_session(zenoh_config(connect=[ep]))
    try:
        listener = RunListener(session, "t1")
        assert wait_until(lambda: listener.sync(timeout=0.5) and listener.stats()["trajectory"] >= 4, timeout=60)
        joined = listener.stats()
        assert joined["map_points"] > 0
        worker.join(timeout=120)
        assert result["rc"] == 0
        # the run ends by re-sending the poses the optimisation moved, after its last map delta: the
        # listener has them once it heard the end and applied everything (a large delta takes a while)
        assert wait_until(lambda: listener.finished and listener.wait_idle() and len(listener.trajectory()) == 15,
                          timeout=10)
        np.testing.assert_allclose(listener.trajectory(), outputs.read_trajectory(out / "trajectory.tum"), atol=1e-6)
        # deltas go out every [run] delta_every windows and once more at the end: the listener's
        # map is the one written, to the last window (15 windows: not a multiple of 4)
        pts, conf = outputs.read_map(out / "map.ply")
        assert wait_until(lambda: listener.wait_idle() and len(listener.map().points) == len(pts), timeout=10)
        got = listener.map()
        order, expected = np.lexsort(got.points.T), np.lexsort(pts.T)
        np.testing.assert_array_equal(got.points[order], pts[expected])
        np.testing.assert_array_equal(got.conf[order], conf[expected])
        listener.close()
    finally:
        session.close()


def test_live_reconstructs_events_published_over_zenoh_end_to_end(sequence, checkpoint, tmp_path):
    ep = free_endpoint()
    out = tmp_path / "live"
    argv = ["live", "--run", "lv", "--calibration", str(sequence), "--out", str(out), "--checkpoint", str(checkpoint),
            "--zenoh-listen", ep, "--wait", "60"]
    result = {}
    worker = threading.Thread(target=lambda: result.setdefault("rc", main(argv)))
    worker.start()
    assert wait_until(lambda: port_open(ep), timeout=60)
    assert main(["publish-events", str(sequence), "--run", "lv", "--zenoh-connect", ep, "--speed", "1",
                 "--wait-subscriber", "30"]) == 0
    worker.join(timeout=120)
    assert result["rc"] == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["live"] and not summary["interrupted"]
    # every window of the 0.8 s stream is reconstructed, dropped (counted) or skipped as partial
    assert summary["windows"] + summary["dropped_windows"] + summary["skipped_windows"] == 16
    assert summary["windows"] >= 5  # at least what the full window queue (4) held when the stream ended, and more
    rows = outputs.read_trajectory(out / "trajectory.tum")
    assert len(rows) == summary["windows"]
    np.testing.assert_allclose(np.linalg.norm(rows[:, 4:], axis=1), 1.0, atol=1e-6)


def test_warm_up_loads_the_compiled_kernels_and_steps_the_loop(checkpoint):
    # a fresh process: in this one earlier tests have long loaded the kernels
    code = (
        "import sys\n"
        "from event3r_stream.assembly import warm_up\n"
        "from event3r_stream.config import load_config\n"
        "from event3r_stream.mapping import fusion\n"
        "from event3r_stream.model import Predictor\n"
        "from event3r_stream import voxel\n"
        "kernels = lambda: (len(voxel._splat.signatures), len(fusion._find_or_reserve.signatures))\n"
        "before = kernels()\n"
        "counts = warm_up(load_config('pipeline', 'default'), Predictor.from_checkpoint(sys.argv[1], device='cpu'))\n"
        "print(before, kernels(), sum(counts[k] for k in ('keyframe', 'tracked', 'predicted', 'reset')))\n"
    )
    out = subprocess.run([sys.executable, "-c", code, str(checkpoint)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["(0,", "0)", "(1,", "1)", "3"]  # neither kernel before, both after; 3 windows


def test_viewer_recording_is_written_when_asked(sequence, checkpoint, tmp_path):
    pytest.importorskip("rerun", reason="the viewer extra (rerun-sdk) is not installed")
    rrd = tmp_path / "run.rrd"
    assert main(["run", str(sequence), "--out", str(tmp_path / "v"), "--checkpoint", str(checkpoint), "--no-zenoh",
                 "--end", "0.3", "--viewer", str(rrd)]) == 0
    data = rrd.read_bytes()
    assert data[:4] == b"RRF2" and len(data) > 10_000  # rerun's file magic, poses and a map logged


def test_the_windows_of_a_culled_keyframe_are_written_where_they_were_on_the_next_one():
    """A window anchored on keyframe 1 (graph poses with scales of their own) is moved onto
    keyframe 2 when 1 is culled (``WindowPose.culled``): its written pose is the same as before
    the cull, and it follows keyframe 2 when the optimisation moves that one. A revision made at
    the stream's end (the window placed again) comes after all of that."""
    from event3r_stream.mapping.sim3 import Sim3, so3_exp
    from event3r_stream.pipeline import TRACKED, WindowPose
    from event3r_stream.poses import matrices, tum_rows
    from event3r_stream.runner import placed_rows, window_anchors

    rng = np.random.default_rng(3)
    poses = {k: Sim3(so3_exp(rng.normal(size=3) * 0.3), rng.normal(size=3), s) for k, s in ((1, 0.8), (2, 1.3))}
    T_kc = Sim3(so3_exp(rng.normal(size=3) * 0.1), rng.normal(size=3) * 0.2, 1.0).T_wc
    anchored = WindowPose(0, 0.05, np.eye(4), 1, 1.0, TRACKED, anchor=(1, T_kc))
    rows = tum_rows([0.05, 0.10], np.stack([np.eye(4), np.eye(4)]))
    before = placed_rows(rows[:1], window_anchors([anchored]), poses)
    cull = WindowPose(1, 0.10, np.eye(4), 2, 1.0, TRACKED, culled=((1, 2, poses[2].inverse() @ poses[1]),))
    anchors = window_anchors([anchored, cull])
    assert anchors[0][0] == 2
    after = placed_rows(rows, anchors, {2: poses[2]})
    np.testing.assert_allclose(after[0], before[0], atol=1e-9)
    moved = Sim3(so3_exp([0.0, 0.0, 0.2]), np.array([0.5, 0.0, 0.0]), 1.0) @ poses[2]
    np.testing.assert_allclose(placed_rows(rows, anchors, {2: moved})[0, 1:4],
                               (moved @ poses[2].inverse() @ Sim3.from_pose(matrices(before[:1])[0])).t, atol=1e-9)
    # the stream's end placed the window again: that anchor is applied last
    T_again = Sim3(so3_exp([0.0, 0.1, 0.0]), np.array([0.0, 0.3, 0.0]), 1.0).T_wc
    final = window_anchors([anchored, cull], finish_revised=((0, 2, T_again),))
    assert final[0][0] == 2 and np.array_equal(final[0][1], T_again)
    np.testing.assert_allclose(matrices(placed_rows(rows, final, {2: poses[2]})[:1])[0], (poses[2] @ Sim3(
        T_again[:3, :3], T_again[:3, 3], 1.0)).T_wc, atol=1e-9)
