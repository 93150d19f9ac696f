#!/usr/bin/env python3
"""Fly the paper's maneuver on a served SITL vehicle over MAVLink, with pymavlink.

    python -m sitl serve &                       # the vehicle (add --allocator cilqr for the paper's method)
    python tools/fly_paper_mission.py [--connect udpin:127.0.0.1:14550] [--duration 60]

Connects as a ground station, uploads a mission (take off to 3 m; one full-pose leg to (1, 1, 2) m
ENU while turning once about the body y axis; land), arms, starts it, prints progress, and waits
until the vehicle has landed and disarmed. The full-pose leg is a MAV_CMD_USER_1 (31010) item
(see mavlink_bridge/mission.py): rotation vector (0, -360, 0) deg in FRD, i.e. one turn about FLU +y.
Frame conversion: ENU (x, y, z) = (1, 1, 2) is NED (north, east, down) = (1, 1, -2).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from mavlink_bridge import client  # noqa: E402  (sets MAVLINK20 before pymavlink loads)
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as ML  # noqa: E402

HOME_LAT, HOME_LON, EARTH_R = 47.397742, 8.545594, 6378137.0


def latlon(north: float, east: float) -> tuple[int, int]:
    lat = HOME_LAT + math.degrees(north / EARTH_R)
    lon = HOME_LON + math.degrees(east / (EARTH_R * math.cos(math.radians(HOME_LAT))))
    return int(round(lat * 1e7)), int(round(lon * 1e7))


def mission(duration: float) -> list:
    f = ML.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    rows = [
        (ML.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, *latlon(0, 0), 3.0),
        (31010, 0.0, -360.0, 0.0, duration, *latlon(1.0, 1.0), 2.0),     # the paper's leg
        (ML.MAV_CMD_NAV_LAND, 0, 0, 0, math.nan, *latlon(1.0, 1.0), 0.0),
    ]
    return [ML.MAVLink_mission_item_int_message(1, 1, seq, f, cmd, 0, 1, p1, p2, p3, p4, x, y, z, 0)
            for seq, (cmd, p1, p2, p3, p4, x, y, z) in enumerate(rows)]


def command(conn, cmd, *params):
    ack = client.command(conn, cmd, *params, target=(conn.target_system, conn.target_component))
    if ack.result != ML.MAV_RESULT_ACCEPTED:
        text = conn.recv_match(type="STATUSTEXT", blocking=True, timeout=1.0)
        raise SystemExit(f"error: command {cmd} refused (result {ack.result}): {text.text if text else ''}")


def wait(conn, types, condition=lambda m: True, timeout=10.0):
    try:
        return client.wait(conn, types, condition, timeout)
    except AssertionError:
        raise SystemExit(f"error: no {types} within {timeout:g} s (is `python -m sitl serve` running?)") from None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--connect", default="udpin:127.0.0.1:14550", help="pymavlink connection string")
    ap.add_argument("--duration", type=float, default=60.0, help="seconds for the full-pose leg (paper: 60)")
    ap.add_argument("--timeout", type=float, default=600.0, help="wall seconds to wait for the landing")
    args = ap.parse_args()
    conn = mavutil.mavlink_connection(args.connect, source_system=255, dialect="common")
    hb = wait(conn, "HEARTBEAT", lambda m: m.get_srcComponent() == 1, timeout=15)
    conn.target_system, conn.target_component = hb.get_srcSystem(), hb.get_srcComponent()
    print(f"connected to system {conn.target_system}, mode {mavutil.mode_string_v10(hb)}")
    items = mission(args.duration)
    conn.mav.mission_count_send(conn.target_system, conn.target_component, len(items), 0)
    while True:
        msg = wait(conn, ["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"])
        if msg.get_type() == "MISSION_ACK":
            if msg.type != ML.MAV_MISSION_ACCEPTED:
                raise SystemExit(f"error: mission refused ({msg.type})")
            break
        conn.mav.send(items[msg.seq])
    print(f"uploaded {len(items)} items: takeoff to 3 m, full-pose leg to (1, 1, 2) m with one turn about y, land")
    if hb.system_status == ML.MAV_STATE_BOOT:
        # A first run compiles the flight kernels while the vehicle is already on the link; it refuses
        # arming until then (docs/startup.md).
        print("vehicle booting (its kernels load; a first run compiles them): waiting until it is ready to arm")
        wait(conn, "HEARTBEAT", lambda m: m.get_srcComponent() == 1 and m.system_status == ML.MAV_STATE_STANDBY,
             timeout=args.timeout)
    command(conn, ML.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    command(conn, ML.MAV_CMD_MISSION_START, 0, len(items) - 1)
    print("armed, mission started")
    deadline = time.monotonic() + args.timeout
    last_print = 0.0
    armed = True
    while time.monotonic() < deadline and armed:
        msg = conn.recv_match(type=["LOCAL_POSITION_NED", "ATTITUDE", "MISSION_ITEM_REACHED", "HEARTBEAT",
                                    "STATUSTEXT"], blocking=True, timeout=0.5)
        if msg is None:
            continue
        kind = msg.get_type()
        if kind == "MISSION_ITEM_REACHED":
            print(f"  reached item {msg.seq}")
        elif kind == "STATUSTEXT":
            print(f"  vehicle: {msg.text}")
        elif kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
            armed = bool(msg.base_mode & ML.MAV_MODE_FLAG_SAFETY_ARMED)
        elif kind == "LOCAL_POSITION_NED" and time.monotonic() - last_print > 1.0:
            last_print = time.monotonic()
            att = conn.messages.get("ATTITUDE")
            pitch = math.degrees(att.pitch) if att else float("nan")
            print(f"  NED ({msg.x:+.2f}, {msg.y:+.2f}, {msg.z:+.2f}) m, pitch {pitch:+6.1f} deg")
    if armed:
        raise SystemExit("error: the vehicle did not land in time")
    print("landed and disarmed: done")
    return 0


if __name__ == "__main__":
    sys.exit(main())
