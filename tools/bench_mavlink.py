#!/usr/bin/env python3
"""Telemetry rates on the wire and the 500 Hz tick's timing with the MAVLink bridge idle and busy.

    python tools/bench_mavlink.py [--seconds 10] [--allocator mbno]

Starts the SITL in-process in real time, connects pymavlink as a ground station, and measures
(1) the rate of every message type received over ``--seconds``; (2) flight-stack tick time p50/p99/max
and tick overruns while hovering, first with no client traffic, then with the client streaming
6-DoF offboard setpoints at 50 Hz and requesting the parameter list every second.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import numpy as np  # noqa: E402
from pymavlink.dialects.v20 import common as ML  # noqa: E402

from mavlink_helpers import command, start_sitl, wait  # noqa: E402


def tick_stats(server, since_tick):
    n = server.tick - since_tick
    ring = server.tick_compute
    idx = np.arange(since_tick, server.tick) & (ring.size - 1)
    t = ring[idx[-min(n, ring.size):]] * 1e3
    return {"ticks": int(n), "p50_ms": float(np.percentile(t, 50)), "p99_ms": float(np.percentile(t, 99)),
            "max_ms": float(t.max())}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--allocator", default="mbno")
    args = ap.parse_args()
    server, gcs = start_sitl(Path(tempfile.mkdtemp()), speed=1.0, allocator=args.allocator)
    try:
        wait(gcs, "HEARTBEAT")
        gcs.target_system, gcs.target_component = 1, 1
        counts: Counter = Counter()
        t0 = time.monotonic()
        while time.monotonic() - t0 < args.seconds:
            msg = gcs.recv_match(blocking=True, timeout=0.1)
            if msg is not None:
                counts[msg.get_type()] += 1
        print(f"telemetry on the wire over {args.seconds:g} s (Hz):")
        for name, n in sorted(counts.items()):
            print(f"  {name:<24} {n / args.seconds:6.1f}")
        command(gcs, ML.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        command(gcs, ML.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, 490.0)
        time.sleep(6.0)                                     # climb to 2 m, then hover
        over0, k0 = server.clock.overruns, server.tick
        time.sleep(args.seconds)
        idle = tick_stats(server, k0) | {"overruns": server.clock.overruns - over0}
        for _ in range(20):
            gcs.mav.set_position_target_local_ned_send(0, 1, 1, ML.MAV_FRAME_LOCAL_NED, 0b110111111000,
                                                       0, 0, -2.0, 0, 0, 0, 0, 0, 0, 0, 0)
            time.sleep(0.02)
        command(gcs, ML.MAV_CMD_DO_SET_MODE, 1, 6, 0)
        over0, k0 = server.clock.overruns, server.tick
        t0, last_list = time.monotonic(), 0.0
        while time.monotonic() - t0 < args.seconds:
            gcs.mav.set_position_target_local_ned_send(0, 1, 1, ML.MAV_FRAME_LOCAL_NED, 0b110111111000,
                                                       0, 0, -2.0, 0, 0, 0, 0, 0, 0, 0, 0)
            gcs.mav.set_attitude_target_send(0, 1, 1, 0b111, [1.0, 0.0, 0.0, 0.0], 0, 0, 0, 0.5)
            if time.monotonic() - last_list > 1.0:
                gcs.mav.param_request_list_send(1, 1)
                last_list = time.monotonic()
            while gcs.recv_match(blocking=False) is not None:
                pass
            time.sleep(0.02)
        busy = tick_stats(server, k0) | {"overruns": server.clock.overruns - over0}
        print(f"tick, bridge idle (hover, telemetry only): {idle}")
        print(f"tick, bridge busy (50 Hz 6-DoF offboard + parameter list every 1 s): {busy}")
        print(f"bridge counters: {dict(server.bridge.counters)}")
    finally:
        server.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
