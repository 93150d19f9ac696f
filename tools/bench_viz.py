#!/usr/bin/env python3
"""Thread CPU time the live 3D view (sitl/viz.py, ``sitl serve --viz``) spends per frame, with
synthetic snapshots and no viewer connected (docs/viz.md):

    python tools/bench_viz.py [--batch 10] [--frames 500]

It is Python work under the GIL, beside the loop thread: this is its share of a core at 25 Hz.
"""

from __future__ import annotations

import argparse
import socket
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flightstack.messages import TelemetrySnapshot  # noqa: E402
from flightstack.vehicle.params import load_vehicle  # noqa: E402
from sitl import viz  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=10, help="frames per send (LiveView's batch)")
    ap.add_argument("--frames", type=int, default=500)
    args = ap.parse_args(argv)
    vehicle = load_vehicle()
    rng = np.random.default_rng(0)
    tick = [0]

    def telemetry() -> TelemetrySnapshot:
        tick[0] += 5
        return TelemetrySnapshot(tick[0], tick[0] * vehicle.dt, rng.random(3), np.zeros(3), np.eye(3), np.zeros(3),
                                 rng.random(8) * 20, rng.random(8) * 20, True, "OFFBOARD", False, 0, 0, "mbno", 0.0,
                                 ref_position=np.zeros(3), ref_attitude=np.eye(3), allocation_source=0)

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    view = viz.LiveView(vehicle, telemetry, grpc_port=port, web_viewer=False, batch=args.batch)
    view.start()
    view._stop.set()                       # driven here, frame by frame, instead of by its thread
    view._thread.join()
    cpu = []
    for i in range(args.frames):
        t0 = time.thread_time()
        view.read_once()
        if len(view._snapshots) >= args.batch:
            view.flush()
        cpu.append(time.thread_time() - t0)
    view.stop()
    ms = np.array(cpu) * 1e3
    print(f"batch {args.batch}: {ms.mean():.3f} ms of thread CPU per frame on average ({args.frames} frames); "
          f"per send p99 {np.percentile(ms, 99):.2f} ms, max {ms.max():.2f} ms; "
          f"at {viz.LIVE_RATE_HZ:g} Hz: {ms.mean() * viz.LIVE_RATE_HZ / 10:.1f} % of a core")
    return 0


if __name__ == "__main__":
    sys.exit(main())
