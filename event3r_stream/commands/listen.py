"""``event3r-stream listen --run NAME --out DIR``: rebuild a run's map and trajectory from zenoh.

Joins late by querying ``event3r/<run>/map`` and ``/trajectory``, then follows the map deltas
and poses; writes ``DIR/map.ply`` and ``DIR/trajectory.tum`` atomically every ``--save-every``
seconds and once more on exit (Ctrl-C, SIGTERM, ``--duration``, ``--until-finished``); tells how
the run ended (its last status: finished, failed or interrupted) when it said so.
Ctrl-C and SIGTERM only set a flag that the follow loop polls (:mod:`event3r_stream.interrupts`):
an exception raised at an arbitrary point could leave the listener's lock held and hang the final
save. An interrupted ``listen`` still saves, then exits like every command (130 for SIGINT, 143
for SIGTERM); a second signal exits at once, after a save under way.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from tqdm import tqdm

from .. import interrupts
from ..io import outputs
from ..io.listener import RunListener
from ..io.transport import CLIENT, add_zenoh_arguments, open_session, session_config

HELP = "subscribe to a run over zenoh and rebuild its map (PLY) and trajectory (TUM)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="folder for map.ply and trajectory.tum")
    p.add_argument("--save-every", type=float, default=5.0, metavar="S", help="rewrite the files every S seconds")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    p.add_argument("--until-finished", action="store_true",
                   help="stop when the run finishes (its status says so or its liveliness token goes away)")
    p.add_argument("--join-timeout", type=float, default=3.0, metavar="S",
                   help="how long to wait for the map and trajectory queryables when joining")
    add_zenoh_arguments(p, role=CLIENT)


def run(args: argparse.Namespace) -> int:
    with interrupts.handled(raise_interrupt=False):
        return _listen(args)


def _listen(args: argparse.Namespace) -> int:
    session = open_session(session_config(args))
    listener = RunListener(session, args.run, fetch_timeout_s=args.join_timeout)
    saver = _Saver(args.out, listener)
    started = time.monotonic()
    try:
        joined = listener.sync(timeout=args.join_timeout)
        st = listener.stats()
        if joined:
            print(f"joined run {args.run!r}: map of {st['map_points']} points (version {st['map_version']}), "
                  f"{st['trajectory']} poses")
        else:
            print(f"run {args.run!r} does not answer on {listener.keys.map} yet; waiting for it")
        _follow(args, listener, saver, started)
        if interrupts.wait(0):
            print("stopping")
    finally:
        listener.wait_idle(2.0)
        with interrupts.deferred():
            saver.save()
        st = listener.stats()
        status = listener.status
        listener.close()
        session.close()
    print(f"wrote {saver.map_path} ({st['map_points']} points, map version {st['map_version']}) and "
          f"{saver.trajectory_path} ({st['trajectory']} poses); received {st['poses']} poses, "
          f"{st['keyframes']} keyframes, {st['deltas']} map deltas; {st['map_gaps']} map gaps "
          f"({st['map_fetches']} map fetches), {st['malformed']} malformed payloads skipped")
    if status is not None and status.state != "running":
        print(f"run {args.run!r} ended: {status.state} ({status.windows} windows)")
    interrupts.check()  # interrupted: exit as such, now that the files are saved
    return 0


def _follow(args: argparse.Namespace, listener: RunListener, saver: _Saver, started: float) -> None:
    last_save = time.monotonic()
    with tqdm(desc=f"listen {args.run}", unit=" poses", dynamic_ncols=True, disable=None) as bar:
        while not interrupts.wait(0.2):
            st = listener.stats()
            bar.update(st["poses"] - bar.n)
            bar.set_postfix(map=st["map_points"], kf=len(listener.keyframes), gaps=st["map_gaps"], refresh=False)
            now = time.monotonic()
            if now - last_save >= args.save_every:
                saver.save()
                last_save = now
            if args.duration is not None and now - started >= args.duration:
                return
            if args.until_finished and listener.finished:
                time.sleep(0.3)  # the last deltas may still be on their way
                return


class _Saver:
    """Writes map.ply and trajectory.tum when they changed since the last write."""

    def __init__(self, out: Path, listener: RunListener):
        self.map_path = out / outputs.MAP
        self.trajectory_path = out / outputs.TRAJECTORY
        self._listener = listener
        self._written: tuple | None = None

    def save(self) -> None:
        st = self._listener.stats()
        state = (st["map_version"], st["map_fetches"], st["poses"], st["trajectory_fetches"])
        if state == self._written:
            return
        snap = self._listener.map()
        rows = self._listener.trajectory()
        outputs.write_map(self.map_path, snap.points, snap.conf)
        outputs.write_trajectory(self.trajectory_path, rows)
        self._written = state
