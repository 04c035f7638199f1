"""The streaming runner: source -> windows -> voxels -> reconstruction -> files and zenoh.

Three threads, joined by bounded queues:

1. the source reads event chunks and cuts windows into the window queue;
2. the encoder voxelizes each window and prepares what depends on no keyframe (the network-only
   loop, :class:`~event3r_stream.pipeline.Reconstruction`: the network's encoding; the fused loop,
   :class:`~event3r_stream.fused.FusedReconstruction`: the event frame, its keyframes being
   encoded when chosen), handing it on through a one-slot queue;
3. the main thread runs the reconstruction (tracking or pairs, poses, keyframes, fusion) and
   feeds the sinks.

So the next window is prepared while the current one is tracked and mapped: on a CPU that work
lands on a second core (torch is held to one thread by ``[model] threads``; BENCHMARKS.md).

- Offline (``live=False``) the source waits when the window queue is full: no window is dropped.
- Live (``live=True``) the source never waits: when inference falls behind and the window queue
  is full, the **oldest** queued window is dropped (keeping latency bounded and the newest data),
  counted in ``dropped_windows`` and published in the status.

Outputs are rewritten atomically every ``flush_s`` seconds and at the end; Ctrl-C or SIGTERM
stops the run after the current window and still writes every file for what was processed.

The realtime factor is the stream's seconds over the wall seconds it took to process its
windows: whether the run keeps up with a live camera. The work after the last window (its
keyframe's pointmap, the final refinement, the output files) waits for no input and is
reported beside it (``finish_s``).

While a run lasts, numpy's BLAS is held to one thread: the mapping side only does small linear
algebra (3x3 SVDs, few-thousand-point fits), and OpenBLAS worker threads that busy-wait between
calls take the cores from torch's threads (measured: 113 -> 59 ms per tracked window, 2 cores).
"""

from __future__ import annotations

import collections
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np
from threadpoolctl import threadpool_limits

from . import interrupts
from .camera import GridFit
from .events import Events
from .imu import ImuCalibration, ImuSamples
from .io import outputs
from .pipeline import KEYFRAME, WindowPose
from .mapping.geometry import in_image
from .mapping.sim3 import Sim3
from .poses import matrices, tum_rows
from .voxel import Voxelizer
from .windowing import EventWindow, Windower


STATUS_WINDOWS = 1000  # the heartbeat's latency percentiles are over this many latest windows


class WindowQueue:
    """A bounded hand-over of windows between the source thread and the consumer."""

    def __init__(self, size: int, drop_oldest: bool):
        self._items: collections.deque = collections.deque()
        self._size = max(1, size)
        self._drop = drop_oldest
        self._cv = threading.Condition()
        self.dropped = 0
        self.closed = False

    def put(self, item: Any, stop: threading.Event) -> None:
        """Queue ``item``; offline waits for room (until ``stop``), live drops the oldest."""
        with self._cv:
            while len(self._items) >= self._size and not self._drop and not stop.is_set():
                self._cv.wait(0.1)
            if len(self._items) >= self._size and self._drop:
                self._items.popleft()
                self.dropped += 1
            self._items.append(item)
            self._cv.notify_all()

    def close(self) -> None:
        """No more items will come."""
        with self._cv:
            self.closed = True
            self._cv.notify_all()

    def get(self) -> Any | None:
        """The next item, or None once closed and empty."""
        with self._cv:
            while not self._items and not self.closed:
                self._cv.wait(0.1)
            item = self._items.popleft() if self._items else None
            self._cv.notify_all()
            return item

    def __len__(self) -> int:
        return len(self._items)


@dataclass(frozen=True)
class RunSettings:
    """How a run is paced and written (``[window]``, ``[live]``, ``[output]`` of the pipeline config)."""

    live: bool = False
    queue_size: int = 4
    flush_s: float = 5.0
    delta_every: int = 4  # publish map deltas every this many windows (and at the end)


class ImuInput:
    """The IMU that goes with an event source: its calibration, and its samples handed out up
    to a time, each once (a recording's array here; a live source gives its own ``until``)."""

    def __init__(self, calibration: ImuCalibration, until: Callable[[int], ImuSamples]):
        self.calibration = calibration
        self.until = until

    @classmethod
    def from_samples(cls, samples: ImuSamples, calibration: ImuCalibration) -> "ImuInput":
        """Over all of a recording's samples (in the events' time base)."""
        start = [int(samples.t[0]) if len(samples) else 0]

        def until(t_us: int) -> ImuSamples:
            part = samples.window(start[0], t_us)
            start[0] = max(start[0], t_us)
            return part

        return cls(calibration, until)


class Runner:
    """Joins a source of event chunks to the reconstruction and the sinks."""

    def __init__(
        self,
        recon: Any,
        voxelizer: Voxelizer,
        windower: Windower,
        out_dir: str | Path,
        settings: RunSettings = RunSettings(),
        publisher: Any | None = None,
        progress: Callable[[int, float], None] | None = None,
        viewer: Any | None = None,
        imu: ImuInput | None = None,
    ):
        """``publisher`` is an :class:`event3r_stream.io.transport.RunPublisher` (or None),
        ``viewer`` an :class:`event3r_stream.io.viewer.RerunRecording` (or None);
        ``progress(windows, stream_s)`` is called after every window; ``imu``: the source's IMU,
        its samples up to each window's end handed to the reconstruction with the window."""
        self.recon = recon
        self.imu = imu
        self.voxelizer = voxelizer
        self.windower = windower
        self.out = Path(out_dir)
        self.settings = settings
        self.publisher = publisher
        self.progress = progress
        self.viewer = viewer
        self.sensor = voxelizer.camera
        self.rows: list[np.ndarray] = []
        self.poses: list[WindowPose] = []  # as streamed; the files place them on the final keyframes
        self._finish_revised: tuple[tuple[int, int, np.ndarray], ...] = ()  # windows the end placed again
        self._final_rows: np.ndarray | None = None  # the trajectory once the end placed (and smoothed) it
        self.latency_ms: list[float] = []  # window queued -> its pose out
        self.compute_ms: list[float] = []  # voxelization + encoding + reconstruction step
        self.lock = threading.Lock()  # guards the reconstruction against zenoh's query threads
        self.queue = WindowQueue(settings.queue_size, drop_oldest=settings.live)
        self.encoded = WindowQueue(1, drop_oldest=False)  # encoder -> main thread
        self.stop = threading.Event()
        self.events = 0
        self.stream_s = 0.0
        self.interrupted = False
        self._source_error: BaseException | None = None  # from the source or the encoder thread
        self._map_since = 0
        self._depth_cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._t_first: float | None = None
        self._wall0 = 0.0
        self._processed_s: float | None = None  # wall seconds to the last window's pose (once the stream ended)
        if publisher is not None:
            publisher.serve(map_provider=self._map_snapshot, trajectory_provider=self._trajectory_rows)

    # --- threads ---------------------------------------------------------------------------

    def _produce(self, chunks: Iterable[Events], t_end_us: int | None) -> None:
        try:
            for window in self.windower.windows(chunks, t_end_us):
                if self.stop.is_set():
                    break
                self.queue.put((window, time.perf_counter()), self.stop)
        except BaseException as exc:  # noqa: BLE001 - handed to the consumer thread
            self._source_error = exc
        finally:
            self.queue.close()

    def _encode(self) -> None:
        try:
            while (item := self.queue.get()) is not None and not self.stop.is_set():
                window, queued_at = item
                t0 = time.perf_counter()
                vox = self.voxelizer(window.events, window.t0_us, window.dt_us)
                imu = None if self.imu is None else self.imu.until(window.t_end_us)
                enc = self.recon.encode(vox, window, imu)
                self.encoded.put((window, queued_at, vox, enc, time.perf_counter() - t0), self.stop)
        except BaseException as exc:  # noqa: BLE001 - handed to the consumer thread
            self._source_error = self._source_error or exc
        finally:
            self.encoded.close()

    def run(self, chunks: Iterable[Events], t_end_us: int | None = None) -> dict[str, Any]:
        """Process the whole source (or until interrupted); returns the summary written.

        ``t_end_us``: where the source is known to end (a window ending there is complete)."""
        self.out.mkdir(parents=True, exist_ok=True)
        self._wall0 = time.perf_counter()
        source = threading.Thread(target=self._produce, args=(chunks, t_end_us), name="event-source", daemon=True)
        source.start()
        threading.Thread(target=self._encode, name="window-encoder", daemon=True).start()
        last_flush = time.perf_counter()
        blas = threadpool_limits(limits=1, user_api="blas")
        try:
            while (item := self.encoded.get()) is not None:
                self._process(*item)
                interrupts.check()  # a Ctrl-C whose KeyboardInterrupt was dropped (interrupts module)
                if time.perf_counter() - last_flush > self.settings.flush_s:
                    self.flush()
                    last_flush = time.perf_counter()
            interrupts.check()
            if self._source_error is not None:
                raise self._source_error
        except KeyboardInterrupt:
            self.interrupted = True
            raise
        finally:
            self._processed_s = time.perf_counter() - self._wall0
            with interrupts.deferred():  # a second Ctrl-C exits once the files and the final status are out
                blas.restore_original_limits()
                self.stop.set()
                with self.lock:  # the reconstruction's deferred work (the last keyframe's pointmap) in
                    self._finish_revised = self.recon.finish()
                    self._depth_cache.clear()  # the end refines keyframes that no window reported moved
                    self._final_rows = self.recon.smoothed(self._anchored_rows())
                summary = self.flush()
                if self.publisher is not None:
                    self._publish_delta()  # the map's last changes (deltas go out every delta_every windows)
                    self._publish_placed()
                    # the counts of the files (a signal may have come between a window's pose and its status)
                    self.publisher.status(self.counts(recent=STATUS_WINDOWS))
                    failed = sys.exc_info()[0] is not None
                    self.publisher.close("interrupted" if self.interrupted else "failed" if failed else "finished")
                if self.viewer is not None:
                    self.viewer.close()
        return summary

    # --- per window ------------------------------------------------------------------------

    def _process(self, window: EventWindow, queued_at: float, vox: np.ndarray, enc: Any, encode_s: float) -> None:
        t0 = time.perf_counter()
        with self.lock:
            pose = self.recon.step(vox, window.t_ref_s, window.index, encoded=enc)
            for kf in pose.moved:  # their stored depth may have been refined
                self._depth_cache.pop(kf, None)
            self.rows.append(tum_rows([pose.t_s], pose.T_wc)[0])
            self.poses.append(pose)
        self.events += len(window.events)
        if self._t_first is None:
            self._t_first = window.t0_us * 1e-6
        self.stream_s = window.t_end_us * 1e-6 - self._t_first
        now = time.perf_counter()
        self.latency_ms.append((now - queued_at) * 1e3)
        self.compute_ms.append((now - t0 + encode_s) * 1e3)
        if self.publisher is not None:
            self._publish(pose)
        if self.viewer is not None:
            self._view(pose)
        if self.progress is not None:
            self.progress(len(self.rows), self.stream_s)

    def _publish(self, pose: WindowPose) -> None:
        pub = self.publisher
        pub.pose(pose.t_s, pose.T_wc, pose.keyframe, pose.quality)
        if pose.status == KEYFRAME or pose.moved:
            with self.lock:
                states = {k[0]: k for k in self.recon.keyframe_states()}
            for kf in {pose.keyframe, *pose.moved} & states.keys():
                _, t_s, S, depth, conf = states[kf]
                pub.keyframe(kf, t_s, S.T_wc, self.recon.K, depth, conf)
        if len(self.rows) % self.settings.delta_every == 0:
            self._publish_delta()
        pub.status(self.counts(recent=STATUS_WINDOWS))

    def _view(self, pose: WindowPose) -> None:
        self.viewer.pose(pose.t_s, pose.T_wc)
        if (pose.status == KEYFRAME or pose.moved) and self.recon.fmap is not None:
            self.viewer.map(*self.recon.fmap.downsampled(2 * self.recon.fmap.config.voxel_size))

    def _publish_placed(self, timeout_s: float = 5.0) -> None:
        """The windows whose written pose differs from the one streamed (optimisation moved their
        keyframe since), published again so that listeners end with the trajectory of the files;
        paced on the publisher's queue, which drops the oldest when full."""
        with self.lock:
            placed, streamed = self._anchored_rows(), np.array(self.rows, dtype=np.float64).reshape(-1, 8)
        changed = np.flatnonzero(np.abs(placed - streamed).max(axis=1) > 0) if len(placed) else []
        deadline = time.monotonic() + timeout_s
        for i in changed:
            while self.publisher.pending() > 64 and time.monotonic() < deadline:
                time.sleep(0.001)
            self.publisher.pose(placed[i, 0], matrices(placed[i:i + 1])[0], self.poses[i].keyframe, self.poses[i].quality)

    def _publish_delta(self) -> None:
        with self.lock:
            if self.recon.fmap is None or self.recon.fmap.version == self._map_since:
                return
            d = self.recon.fmap.delta(self._map_since)
            self._map_since = d.version
            # a full delta skips a version so that listeners re-fetch the whole map
            version = self.publisher.map_version + (2 if d.full else 1)
            self.publisher.map_delta(d.keys.astype(np.uint64), d.points, d.conf,
                                     d.removed.astype(np.uint64), version=version)

    def _map_snapshot(self) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
        with self.lock:
            ids, pts, conf = self.recon.map_points()
            return self.publisher.map_version, ids.astype(np.uint64), pts, conf

    def _trajectory_rows(self) -> np.ndarray:
        with self.lock:
            return self._anchored_rows()

    def _anchored_rows(self) -> np.ndarray:
        """The trajectory, each anchored window placed on its keyframe's current optimised pose,
        or the final one once the stream ended (caller holds the lock)."""
        if self._final_rows is not None:
            return self._final_rows
        rows = np.array(self.rows, dtype=np.float64).reshape(-1, 8)
        anchors = window_anchors(self.poses, self._finish_revised)
        return placed_rows(rows, anchors, self.recon.keyframe_poses()) if anchors else rows

    # --- outputs ---------------------------------------------------------------------------

    def counts(self, recent: int | None = None) -> dict[str, Any]:
        """What the status heartbeat and the summary report; the latency and compute percentiles
        over the last ``recent`` windows (the heartbeat's, so that its cost does not grow with
        the run) or all of them."""
        total = time.perf_counter() - self._wall0
        wall = total if self._processed_s is None else self._processed_s
        lat = np.array(self.latency_ms[-recent:] if recent else self.latency_ms) if self.latency_ms else np.zeros(1)
        comp = np.array(self.compute_ms[-recent:] if recent else self.compute_ms) if self.compute_ms else np.zeros(1)
        return {
            "events": int(self.events),
            "windows": len(self.rows),
            "keyframes": 0 if self.recon.fmap is None else len(self.recon.fmap.keyframes),
            "dropped_windows": int(self.queue.dropped),
            "map_points": 0 if self.recon.fmap is None else len(self.recon.fmap),
            "stream_s": float(self.stream_s),
            "wall_s": float(wall),
            "realtime_factor": float(self.stream_s / wall) if wall > 0 else 0.0,
            "finish_s": float(total - wall),
            "latency_ms_p50": float(np.percentile(lat, 50)),
            "latency_ms_p95": float(np.percentile(lat, 95)),
            "compute_ms_p50": float(np.percentile(comp, 50)),
            "compute_ms_p95": float(np.percentile(comp, 95)),
        }

    def flush(self) -> dict[str, Any]:
        """Write every output file atomically for what was processed so far."""
        with self.lock:
            rows = self._anchored_rows()
            states = self.recon.keyframe_states()
            _, pts, conf = self.recon.map_points()
            current = self.recon.current
        outputs.write_trajectory(self.out / outputs.TRAJECTORY, rows)
        outputs.write_keyframes(self.out / outputs.KEYFRAMES, self._keyframe_arrays(states, current))
        outputs.write_map(self.out / outputs.MAP, pts, conf)
        summary = {
            **self.counts(),
            "skipped_windows": int(self.windower.stats.skipped),
            "tracking": dict(self.recon.counts),
            "frontend": self.recon.summary(),
            "interrupted": self.interrupted,
            "live": self.settings.live,
        }
        outputs.write_summary(self.out / outputs.SUMMARY, summary)
        return summary

    def _keyframe_arrays(self, states: list, current: int) -> outputs.KeyframeArrays:
        """Keyframes at the sensor's resolution on the undistorted grid (the contract)."""
        sensor_K = self.sensor.K
        W, H = self.sensor.width, self.sensor.height
        t, T, depth, conf = [], [], [], []
        for kf, t_s, S, d, c in states:
            cached = self._depth_cache.get(kf)
            if cached is None or kf == current:
                z = d / S.s  # depth in the keyframe's own frame: independent of later pose changes
                cached = resample_measured(z, c, self.voxelizer.grid, W, H)
                if kf != current:
                    self._depth_cache[kf] = cached
            t.append(t_s)
            T.append(S.T_wc)
            depth.append(cached[0] * S.s)
            conf.append(cached[1])
        empty = np.zeros((0, H, W), np.float32)
        return outputs.KeyframeArrays(
            np.array(t, dtype=np.float64), np.array(T).reshape(-1, 4, 4), sensor_K,
            np.array(depth, np.float32) if depth else empty, np.array(conf, np.float32) if conf else empty,
        )


def window_anchors(poses: list[WindowPose], finish_revised: tuple[tuple[int, int, np.ndarray], ...] = ()
                   ) -> dict[int, tuple[int, np.ndarray]]:
    """Row -> ``(keyframe, T_kc)`` of a run's window poses in order (their anchors, the
    revisions later windows made of earlier ones, and the windows of a culled keyframe moved
    onto the keyframe after it), then the revisions made at the stream's end (``finish_revised``,
    as :attr:`WindowPose.revised`)."""
    row_of = {p.index: i for i, p in enumerate(poses)}
    anchors: dict[int, tuple[int, np.ndarray]] = {}
    rows_on: dict[int, list[int]] = {}  # keyframe -> the rows anchored on it (some since re-anchored)

    def anchor(row: int, kf: int, T_kc: np.ndarray) -> None:
        anchors[row] = (kf, T_kc)
        rows_on.setdefault(kf, []).append(row)

    def revise(revised: tuple[tuple[int, int, np.ndarray], ...]) -> None:
        for index, kf, T_kc in revised:
            if index in row_of:
                anchor(row_of[index], kf, T_kc)

    for i, p in enumerate(poses):
        if p.anchor is not None:
            anchor(i, *p.anchor)
        revise(p.revised)
        for k, n, S_nk in p.culled:
            for row in rows_on.pop(k, []):
                if anchors[row][0] == k:
                    T_kc = anchors[row][1]
                    anchor(row, n, (S_nk @ Sim3(T_kc[:3, :3], T_kc[:3, 3], 1.0)).T_wc)
    revise(finish_revised)
    return anchors


def placed_rows(rows: np.ndarray, anchors: dict[int, tuple[int, np.ndarray]], keyframe_poses: dict[int, Sim3]
                ) -> np.ndarray:
    """TUM ``rows`` with each anchored row placed on its keyframe's pose in ``keyframe_poses``."""
    rows = np.array(rows, dtype=np.float64).reshape(-1, 8)
    for row, (kf, T_kc) in anchors.items():
        if kf in keyframe_poses:
            S = keyframe_poses[kf] @ Sim3(T_kc[:3, :3], T_kc[:3, 3], 1.0)
            rows[row] = tum_rows([rows[row, 0]], S.T_wc)[0]
    return rows


def resample_measured(depth: np.ndarray, conf: np.ndarray, grid: GridFit, width: int, height: int
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Depth and confidence resampled to the sensor from the grid pixels that measure (conf > 0):
    a sensor pixel mostly between unmeasured ones gets depth and confidence 0, so that a sparse
    (landmark) depth map is not blended with the zeros around it."""
    measured = (np.asarray(conf) > 0).astype(np.float32)
    share = resample_to_sensor(measured, grid, width, height)
    ok = share > 0.5
    safe = np.where(ok, share, 1.0)
    z = np.where(ok, resample_to_sensor(np.nan_to_num(depth) * measured, grid, width, height) / safe, 0.0)
    c = np.where(ok, resample_to_sensor(np.asarray(conf) * measured, grid, width, height) / safe, 0.0)
    return z.astype(np.float32), c.astype(np.float32)


def resample_to_sensor(image: np.ndarray, grid: GridFit, width: int, height: int) -> np.ndarray:
    """A model-grid image sampled at every pixel of the undistorted ``width x height`` sensor
    image (bilinear; 0 where the grid's centre crop does not cover the sensor)."""
    from scipy.ndimage import map_coordinates

    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    gu, gv = grid.apply(u, v)
    out = map_coordinates(np.asarray(image, dtype=np.float32), [gv, gu], order=1, mode="constant", cval=0.0)
    inside = in_image(np.stack([gu, gv], axis=-1), grid.width, grid.height)
    return np.where(inside, out, 0.0).astype(np.float32)

