"""A DV network stream server for tests: dv-processing's NetworkWriter on loopback serving a
recording's events (paced at real time with --speed), then exiting (the stream ends).

    python tests/dv_stream_server.py PORT RECORDING [--speed S] [--chunk-us US]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import dv_processing as dv

from event3r_stream.io import open_recording
from event3r_stream.io.sources import replay


def store(events) -> dv.EventStore:
    out = dv.EventStore()
    for t, x, y, p in zip(events.t.tolist(), events.x.tolist(), events.y.tolist(), (events.p > 0).tolist()):
        out.push_back(t, x, y, p)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("port", type=int)
    ap.add_argument("recording")
    ap.add_argument("--speed", type=float, default=0.0, help="1 = real time; 0 = as fast as possible")
    ap.add_argument("--wait-client", type=float, default=120.0)
    args = ap.parse_args()
    with open_recording(args.recording) as rec:
        stream = dv.io.Stream.EventStream(0, "events", "DVXplorer_test", rec.sensor_size)
        writer = dv.io.NetworkWriter("127.0.0.1", args.port, stream)
        print("listening", flush=True)
        deadline = time.monotonic() + args.wait_client
        while writer.getClientCount() == 0:
            if time.monotonic() > deadline:
                sys.exit("no client")
            time.sleep(0.01)
        sent = 0
        for chunk in replay(rec, speed=args.speed or None, max_events=20_000):
            writer.writeEvents(store(chunk))
            sent += len(chunk)
        while writer.getQueuedPacketCount():
            time.sleep(0.01)
        time.sleep(0.3)  # the last packets leave the socket
        print(f"sent {sent}", flush=True)
    os._exit(0)  # the writer's destructor waits for its clients to leave: the stream ends by the process ending


if __name__ == "__main__":
    main()
