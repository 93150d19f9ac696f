#!/usr/bin/env python3
"""Soak: serve the vehicle (CiLQR by default) to a pymavlink client for a chosen time, and report the
resident memory curve after warm-up, tick overruns and the tlog's completeness.

    python tools/soak.py [--duration 1800] [--warmup 60] [--sample 10] [--allocator cilqr] [--json FILE]

The client arms, takes off and then, every ``--leg`` seconds, sends a DO_REPOSITION between two
points 2 m apart; it heartbeats at 1 Hz and reads a parameter every 5 s (each read must be answered).
Memory: VmRSS of this process (vehicle and client share it; the client's share is a few MB and
flat), sampled every ``--sample`` seconds; growth is the last sample minus the first one after
warm-up, and the slope a least-squares fit. The tlog is complete when pymavlink reads one record
per packet the bridge counted, with no bad data and no timestamp going back.
Targets (issue 15, 30 min): growth < 5 MB, 0 overruns, a complete tlog. Exit 1 if one is missed.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MAVLINK20", "1")

import numpy as np  # noqa: E402
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as ML  # noqa: E402

from flightstack.vehicle.params import load_vehicle  # noqa: E402
from flightstack.model import frames  # noqa: E402
from mavlink_bridge.client import command, free_udp_ports, wait  # noqa: E402
from sitl.serve import ServeConfig, SitlServer  # noqa: E402

MAX_GROWTH_MB = 5.0
PARAM_READ_EVERY_S = 5.0
HEARTBEAT_EVERY_S = 1.0
LEG_POINTS = ((0.0, 0.0, 2.0), (2.0, 0.0, 2.0))   # ENU [m]


def rss_mb() -> float:
    """Resident set size of this process [MB] (VmRSS)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return math.nan


def reposition(conn, east: float, north: float, up: float) -> bool:
    """DO_REPOSITION to a local ENU point; whether it was accepted (within 1 s)."""
    lat, lon, alt_amsl = frames.local_to_global(np.array([east, north, up]))
    conn.mav.command_int_send(1, 1, ML.MAV_FRAME_GLOBAL, ML.MAV_CMD_DO_REPOSITION, 0, 0, -1, 0, 0, math.nan,
                              int(lat * 1e7), int(lon * 1e7), alt_amsl)
    try:
        ack = wait(conn, "COMMAND_ACK", lambda m: m.command == ML.MAV_CMD_DO_REPOSITION, timeout=1.0)
    except AssertionError:
        return False
    return ack.result == ML.MAV_RESULT_ACCEPTED


def tlog_check(path: Path, expected: int) -> dict:
    log = mavutil.mavlink_connection(str(path), dialect="common")
    count, bad, backwards, last = 0, 0, 0, 0.0
    while (msg := log.recv_match()) is not None:
        count += 1
        bad += msg.get_type() == "BAD_DATA"
        backwards += msg._timestamp < last
        last = msg._timestamp
    return {"records": count, "expected": expected, "bad_data": bad, "timestamps_back": backwards,
            "complete": count == expected and bad == 0 and backwards == 0}


def soak(duration: float, warmup: float, sample: float, allocator: str, leg: float, out_dir: Path) -> dict:
    gcs, gcs_local, api, api_local = free_udp_ports(4)
    tlog = out_dir / "soak.tlog"
    server = SitlServer(load_vehicle(), ServeConfig(allocator=allocator, gcs_port=gcs, gcs_local_port=gcs_local,
                                                     api_port=api, api_local_port=api_local, tlog=str(tlog)))
    server.start()
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs}", source_system=255, dialect="common")
    samples, reads, unanswered, legs_refused = [], 0, 0, 0
    try:
        wait(conn, "HEARTBEAT", timeout=60)
        command(conn, ML.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        command(conn, ML.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)
        t0 = time.monotonic()
        next_beat = next_read = next_sample = next_leg = t0
        leg_index = 0
        overruns_at_warmup = None
        while (now := time.monotonic()) - t0 < duration:
            if now >= next_beat:
                conn.mav.heartbeat_send(ML.MAV_TYPE_GCS, ML.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                next_beat += HEARTBEAT_EVERY_S
            if now >= next_leg and now - t0 > 10.0:          # after the take-off
                legs_refused += not reposition(conn, *LEG_POINTS[leg_index % 2])
                leg_index += 1
                next_leg = now + leg
            if now >= next_read:
                reads += 1
                conn.mav.param_request_read_send(1, 1, b"MPC_XY_CRUISE", -1)
                try:
                    wait(conn, "PARAM_VALUE", lambda m: m.param_id == "MPC_XY_CRUISE", timeout=1.0)
                except AssertionError:
                    unanswered += 1
                next_read += PARAM_READ_EVERY_S
            if now >= next_sample:
                if overruns_at_warmup is None and now - t0 >= warmup:
                    overruns_at_warmup = server.clock.overruns
                samples.append((round(now - t0, 1), round(rss_mb(), 2)))
                next_sample += sample
            conn.recv_match(blocking=True, timeout=0.05)      # keep the socket drained
    finally:
        server.stop()
        conn.close()
    c = server.bridge.counters
    after = [(t, m) for t, m in samples if t >= warmup]
    growth = after[-1][1] - after[0][1] if len(after) > 1 else math.nan
    slope = float(np.polyfit([t for t, _ in after], [m for _, m in after], 1)[0]) * 60 if len(after) > 2 else math.nan
    snap = server.telemetry()
    return {
        "duration_s": duration, "warmup_s": warmup, "allocator": allocator,
        "rss_mb": samples, "rss_growth_after_warmup_mb": round(growth, 2), "rss_slope_mb_per_min": round(slope, 3),
        "overruns_total": server.clock.overruns,
        "overruns_after_warmup": server.clock.overruns - (overruns_at_warmup or 0),
        "ticks": server.tick, "param_reads": reads, "param_reads_unanswered": unanswered,
        "legs": leg_index, "legs_refused": legs_refused, "final_position_enu_m": [round(float(v), 3) for v in snap.position] if snap else None,
        "tlog": tlog_check(tlog, server.bridge.tlog.packets) | {"bridge_packets": c["tx_packets"] + c["rx_datagrams"]},
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=1800.0, help="wall seconds to serve")
    ap.add_argument("--warmup", type=float, default=60.0, help="seconds before memory is compared")
    ap.add_argument("--sample", type=float, default=10.0, help="seconds between memory samples")
    ap.add_argument("--leg", type=float, default=15.0, help="seconds between repositions")
    ap.add_argument("--allocator", choices=("mbno", "cilqr"), default="cilqr")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    for name in ("duration", "warmup", "sample", "leg"):
        value = getattr(args, name)
        if not (math.isfinite(value) and value > 0) and not (name == "warmup" and value == 0):
            ap.error(f"--{name} must be finite and > 0, got {value}")
    if args.warmup >= args.duration:
        ap.error("--warmup must be shorter than --duration")
    with tempfile.TemporaryDirectory() as tmp:
        report = soak(args.duration, args.warmup, args.sample, args.allocator, args.leg, Path(tmp))
    text = json.dumps(report, indent=1)
    print(text)
    if args.json:
        Path(args.json).write_text(text)
    ok = (report["rss_growth_after_warmup_mb"] < MAX_GROWTH_MB and report["overruns_after_warmup"] == 0
          and report["tlog"]["complete"] and report["param_reads_unanswered"] == 0 and report["legs_refused"] == 0)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
