"""Every mission item PX4 flies, in one mission flown in SITL (speed 4) over pymavlink, checked in
the telemetry the vehicle streams (LOCAL_POSITION_NED, ATTITUDE, MISSION_CURRENT, MISSION_ITEM_REACHED).

Independent answers: the speed asked by DO_CHANGE_SPEED, the ROI heading as atan2 of the NED offset
written in this file, the loiter and delay times in simulated seconds, DO_JUMP's repeat count.
"""

from __future__ import annotations

import math
import time

import pytest

from mavlink_helpers import command, sim_wait, start_sitl, upload_mission, wait  # sets MAVLINK20 first
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as ML

from flightstack.model import frames

NAN = float("nan")
ALT = 2.5                     # m above home (MIS_TAKEOFF_ALT)
FAST = 1.5                    # m/s set by DO_CHANGE_SPEED (the cruise speed is 1.0)
WP1, WP2 = (2.0, 0.0), (2.0, 3.0)             # north, east [m]
ROI = (5.0, 7.0)                # 3 m north, 4 m east of WP2 (unequal: a swapped atan2 shows)
LOITER_S, DELAY_S, REPEAT = 2.0, 0.5, 1
TELEMETRY_HZ = 50.0


def _ll(north: float, east: float) -> tuple[int, int]:
    lat = frames.HOME_LAT_DEG + math.degrees(north / frames.EARTH_RADIUS_M)
    lon = frames.HOME_LON_DEG + math.degrees(east / (frames.EARTH_RADIUS_M * math.cos(math.radians(frames.HOME_LAT_DEG))))
    return round(lat * 1e7), round(lon * 1e7)


def _items():
    rel, mission = ML.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, ML.MAV_FRAME_MISSION
    rows = [
        (rel, ML.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, *_ll(0, 0), ALT),                   # 0
        (rel, ML.MAV_CMD_NAV_WAYPOINT, 0, 0, 0, NAN, *_ll(*WP1), ALT),                  # 1
        (mission, ML.MAV_CMD_DO_CHANGE_SPEED, 1, FAST, -1, 0, 0, 0, NAN),               # 2 (as MAVSDK sends it)
        (rel, ML.MAV_CMD_NAV_WAYPOINT, 0, 0.2, 0, NAN, *_ll(*WP2), ALT),                # 3 acceptance 0.2 m
        (rel, ML.MAV_CMD_DO_SET_ROI_LOCATION, 0, 0, 0, 0, *_ll(*ROI), 0.0),             # 4
        (rel, ML.MAV_CMD_NAV_LOITER_TIME, LOITER_S, 0, 0, 0, *_ll(*WP2), ALT),          # 5
        (mission, ML.MAV_CMD_DO_SET_ROI_NONE, 0, 0, 0, 0, 0, 0, 0),                     # 6
        (mission, ML.MAV_CMD_NAV_DELAY, DELAY_S, -1, -1, -1, 0, 0, 0),                  # 7
        (mission, ML.MAV_CMD_DO_JUMP, 5, REPEAT, 0, 0, 0, 0, 0),                        # 8
        (rel, ML.MAV_CMD_NAV_LOITER_UNLIM, 0, 0, 0, NAN, *_ll(*WP2), ALT),              # 9
        (rel, ML.MAV_CMD_NAV_LAND, 0, 0, 0, NAN, *_ll(*WP2), 0.0),                      # 10
    ]
    return [ML.MAVLink_mission_item_int_message(1, 1, seq, f, cmd, 0, 1, p1, p2, p3, p4, x, y, z, 0)
            for seq, (f, cmd, p1, p2, p3, p4, x, y, z) in enumerate(rows)]


def _arm(gcs) -> None:
    """Arm once the vehicle streams its state (a snapshot exists, so the commander has an
    estimate); a refusal fails with the vehicle's reason."""
    wait(gcs, "LOCAL_POSITION_NED")
    ack = command(gcs, ML.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    reason = "" if ack.result == ML.MAV_RESULT_ACCEPTED else wait(gcs, "STATUSTEXT").text
    assert ack.result == ML.MAV_RESULT_ACCEPTED, reason


class Recorder:
    """Pumps the ground station's messages, noting each with the simulated time it arrived at."""

    def __init__(self, server, gcs) -> None:
        self.server, self.gcs = server, gcs
        self.reached: list[tuple[int, float]] = []       # (seq, sim s)
        self.latest: dict[str, object] = {}
        self.states: list[tuple[int, int]] = []          # MISSION_CURRENT (seq, mission_state) changes
        self.speed_by_item: dict[int, float] = {}        # peak horizontal speed while item seq was current
        self.yaw_by_item: dict[int, float] = {}          # last ATTITUDE.yaw while item seq was current

    def sim_time(self) -> float:
        return self.server.tick * self.server.vehicle.dt

    def vehicle_time(self) -> float:
        """The vehicle's time as its telemetry says (time_boot_ms of the latest LOCAL_POSITION_NED):
        what was sent just before a MISSION_ITEM_REACHED, free of this process's receive latency."""
        return self.latest["LOCAL_POSITION_NED"].time_boot_ms / 1000.0

    def pump(self, until, timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not until():
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out waiting for {what}; reached {self.reached}")
            msg = self.gcs.recv_match(blocking=True, timeout=0.1)
            if msg is None:
                continue
            kind = msg.get_type()
            self.latest[kind] = msg
            if kind == "MISSION_ITEM_REACHED":
                self.reached.append((msg.seq, self.vehicle_time()))
            elif kind == "MISSION_CURRENT" and (not self.states or self.states[-1] != (msg.seq, msg.mission_state)):
                self.states.append((msg.seq, msg.mission_state))
            elif kind == "LOCAL_POSITION_NED" and self.states:
                seq = self.states[-1][0]
                self.speed_by_item[seq] = max(self.speed_by_item.get(seq, 0.0), math.hypot(msg.vx, msg.vy))
            elif kind == "ATTITUDE" and self.states:
                self.yaw_by_item[self.states[-1][0]] = msg.yaw

    def reached_seqs(self) -> list[int]:
        return [seq for seq, _ in self.reached]

    def time_of(self, seq: int, nth: int = 0) -> float:
        return [t for s, t in self.reached if s == seq][nth]


def test_every_new_mission_item_flown_in_sitl(tmp_path):
    server, gcs = start_sitl(tmp_path, speed=4.0)
    try:
        wait(gcs, "HEARTBEAT")
        gcs.target_system, gcs.target_component = 1, 1
        for name in ("LOCAL_POSITION_NED", "ATTITUDE"):
            command(gcs, ML.MAV_CMD_SET_MESSAGE_INTERVAL, getattr(ML, f"MAVLINK_MSG_ID_{name}"), 1e6 / TELEMETRY_HZ)
        items = _items()
        assert upload_mission(gcs, items).type == ML.MAV_MISSION_ACCEPTED
        rec = Recorder(server, gcs)
        _arm(gcs)
        assert command(gcs, ML.MAV_CMD_MISSION_START, 0, 0).result == ML.MAV_RESULT_ACCEPTED

        # Pause on the way to item 3 (DO_PAUSE_CONTINUE 0): AUTO.LOITER, MISSION_STATE_PAUSED, held still.
        rec.pump(lambda: rec.states and rec.states[-1][0] == 3, 30, "item 3")
        sim_pause_after = rec.sim_time() + 0.5
        rec.pump(lambda: rec.sim_time() > sim_pause_after, 10, "half a second into the leg")
        assert command(gcs, ML.MAV_CMD_DO_PAUSE_CONTINUE, 0).result == ML.MAV_RESULT_ACCEPTED
        rec.pump(lambda: rec.states[-1] == (3, ML.MISSION_STATE_PAUSED), 5, "MISSION_STATE_PAUSED")
        assert mavutil.mode_string_v10(wait(gcs, "HEARTBEAT")) == "LOITER"
        settle = rec.sim_time() + 0.5
        rec.pump(lambda: rec.sim_time() > settle, 10, "settling")
        held = rec.latest["LOCAL_POSITION_NED"]
        later = rec.sim_time() + 1.0
        rec.pump(lambda: rec.sim_time() > later, 10, "holding")
        now = rec.latest["LOCAL_POSITION_NED"]
        assert math.dist((held.x, held.y, held.z), (now.x, now.y, now.z)) < 0.02
        assert 0.0 < now.y < WP2[1] - 0.5                    # paused part way, not at either end
        # MISSION_START (param1 0, what ground stations send) continues the current item.
        assert command(gcs, ML.MAV_CMD_MISSION_START, 0, 0).result == ML.MAV_RESULT_ACCEPTED
        rec.pump(lambda: rec.states[-1] == (3, ML.MISSION_STATE_ACTIVE), 5, "MISSION_STATE_ACTIVE")

        # The rest flies to the unlimited loiter (item 9), where the vehicle stays until moved on.
        rec.pump(lambda: rec.states[-1][0] == 9, 60, "item 9")
        stay = rec.sim_time() + 2.0
        rec.pump(lambda: rec.sim_time() > stay, 10, "loitering")
        assert 9 not in rec.reached_seqs() and rec.states[-1] == (9, ML.MISSION_STATE_ACTIVE)
        gcs.mav.mission_set_current_send(1, 1, 10)
        rec.pump(lambda: rec.states[-1] == (10, ML.MISSION_STATE_COMPLETE), 40, "MISSION_STATE_COMPLETE")
        rec.pump(lambda: not server.commander.armed, 20, "auto-disarm")
    finally:
        server.stop()
        gcs.close()

    print("peak speed item 1/3:", rec.speed_by_item[1], rec.speed_by_item[3], "reached:", rec.reached,
          "yaw 5/7:", rec.yaw_by_item[5], rec.yaw_by_item[7])
    loop = [5, 6, 7, 8]
    assert rec.reached_seqs() == [0, 1, 2, 3, 4] + loop * (1 + REPEAT) + [10]
    # DO_CHANGE_SPEED: the leg after it peaks at the speed asked, the one before at the cruise speed.
    assert rec.speed_by_item[3] == pytest.approx(FAST, rel=0.05)
    assert rec.speed_by_item[1] == pytest.approx(1.0, rel=0.05)
    # Loiter time and delay, in the vehicle's seconds between the reached items (slack: one
    # telemetry period at speed 4 and a bridge iteration).
    slack = 0.15
    for nth in range(1 + REPEAT):
        assert rec.time_of(5, nth) - rec.time_of(4 if nth == 0 else 8, nth - 1 if nth else 0) == \
            pytest.approx(LOITER_S, abs=slack)
        assert rec.time_of(7, nth) - rec.time_of(6, nth) == pytest.approx(DELAY_S, abs=slack)
    # The vehicle ends on the ground at the landing point.
    pos = rec.latest["LOCAL_POSITION_NED"]
    assert abs(pos.x - WP2[0]) < 0.1 and abs(pos.y - WP2[1]) < 0.1 and abs(pos.z) < 0.05
    # ROI: after DO_SET_ROI_LOCATION the vehicle faces it (NED heading atan2(east, north) of the
    # offset) through the loiter, and keeps that heading after DO_SET_ROI_NONE (nothing turns it).
    heading = math.atan2(ROI[1] - WP2[1], ROI[0] - WP2[0])
    assert rec.yaw_by_item[5] == pytest.approx(heading, abs=0.02)
    assert rec.yaw_by_item[7] == pytest.approx(heading, abs=0.02)
    assert abs(heading - math.pi / 2) > 0.5                 # not the heading it took off with (east)


def test_takeoff_below_home_plus_mis_takeoff_alt_is_raised_with_a_warning(tmp_path):
    """PX4's Takeoff::set_takeoff_position: param7 = 2 m AMSL (below home) climbs to home +
    MIS_TAKEOFF_ALT, with the warning PX4 prints; the minimum is read back over MAVLink."""
    server, gcs = start_sitl(tmp_path, speed=4.0)
    try:
        wait(gcs, "HEARTBEAT")
        gcs.target_system, gcs.target_component = 1, 1
        gcs.mav.param_request_read_send(1, 1, b"MIS_TAKEOFF_ALT", -1)
        minimum = wait(gcs, "PARAM_VALUE", lambda m: m.param_id == "MIS_TAKEOFF_ALT").param_value
        _arm(gcs)
        assert 2.0 < frames.HOME_ALT_M + minimum
        ack = command(gcs, ML.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN, 2.0)
        assert ack.result == ML.MAV_RESULT_ACCEPTED
        text = wait(gcs, "STATUSTEXT", lambda m: "takeoff" in m.text)
        assert text.text == f"Using minimum takeoff altitude: {minimum:.2f} m"
        assert text.severity == ML.MAV_SEVERITY_WARNING
        wait(gcs, "HEARTBEAT", lambda m: mavutil.mode_string_v10(m) == "LOITER", timeout=30)
        sim_wait(server, 1.0)                                 # settled at the leg's end
        while gcs.recv_match(type="LOCAL_POSITION_NED", blocking=False) is not None:
            pass                                              # what queued while waiting is old
        pos = wait(gcs, "LOCAL_POSITION_NED")
        assert pos.z == pytest.approx(-minimum, abs=0.05)
    finally:
        server.stop()
        gcs.close()


@pytest.mark.parametrize("row, result, text", [
    ((ML.MAV_FRAME_MISSION, ML.MAV_CMD_DO_JUMP, NAN, 1, 0, 0, 0, 0, 0), ML.MAV_MISSION_UNSUPPORTED,
     "mission rejected: item 1: DO_JUMP to nan x1.0"),
    ((ML.MAV_FRAME_MISSION, ML.MAV_CMD_DO_JUMP, 7, 1, 0, 0, 0, 0, 0), ML.MAV_MISSION_DENIED,
     "Mission rejected: item 1 jump to 7 x1"),
    ((ML.MAV_FRAME_MISSION, ML.MAV_CMD_NAV_DELAY, -1, 12, 30, 0, 0, 0, 0), ML.MAV_MISSION_UNSUPPORTED,
     "mission rejected: item 1: NAV_DELAY until a time of day unsupported"),
    ((ML.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, ML.MAV_CMD_NAV_LOITER_TIME, float("inf"), 0, 0, 0, 0, 0, 2.0),
     ML.MAV_MISSION_UNSUPPORTED, "mission rejected: item 1: loiter time inf s"),
    ((ML.MAV_FRAME_MISSION, ML.MAV_CMD_DO_SET_CAM_TRIGG_DIST, 1, 0, 0, 0, 0, 0, 0), ML.MAV_MISSION_UNSUPPORTED,
     "mission rejected: item 1 DO_SET_CAM_TRIGG_DIST unsupported"),
])
def test_bad_mission_items_are_refused_naming_the_item_and_counted(tmp_path, row, result, text):
    server, gcs = start_sitl(tmp_path, speed=4.0)
    try:
        wait(gcs, "HEARTBEAT")
        first = _items()[0]                                   # NAV_TAKEOFF, seq 0
        f, cmd, p1, p2, p3, p4, x, y, z = row
        bad = ML.MAVLink_mission_item_int_message(1, 1, 1, f, cmd, 0, 1, p1, p2, p3, p4, x, y, z, 0)
        assert upload_mission(gcs, [first, bad]).type == result
        assert wait(gcs, "STATUSTEXT").text == text[:50]
        assert server.bridge.counters["missions_rejected"] == 1
        tick = server.tick
        wait(gcs, "HEARTBEAT")
        assert server.tick > tick and server.commander.mission == []
    finally:
        server.stop()
        gcs.close()
