"""SITL over MAVLink: real UDP round trips on loopback, with pymavlink as the ground station."""

import math
import time

import numpy as np
import pytest

from mavlink_helpers import command, latest, sim_wait, start_sitl, upload_mission as _upload, wait  # sets MAVLINK20 first
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as ML

from flightstack.model import frames
NAN = float("nan")
POS_ONLY = 0b110111111000          # ignore velocity, acceleration, yaw, yaw rate


def _armed(hb):
    return bool(hb.base_mode & ML.MAV_MODE_FLAG_SAFETY_ARMED)


def test_heartbeat_decodes_with_px4_mode_map(sitl):
    server, gcs = sitl
    hb = wait(gcs, "HEARTBEAT")
    assert hb.type == ML.MAV_TYPE_OCTOROTOR and hb.autopilot == ML.MAV_AUTOPILOT_PX4
    assert mavutil.mode_string_v10(hb) == "POSCTL" and not _armed(hb)
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1


def test_arm_and_disarm(sitl):
    server, gcs = sitl
    assert command(gcs, ML.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == ML.MAV_RESULT_ACCEPTED
    assert _armed(wait(gcs, "HEARTBEAT", _armed))
    assert command(gcs, ML.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == ML.MAV_RESULT_ACCEPTED
    assert not _armed(wait(gcs, "HEARTBEAT", lambda m: not _armed(m)))


def _stream(gcs, seconds, position_ned, q=None):
    """Stream 6-DoF setpoints at 50 Hz; returns the modes heartbeats reported meanwhile."""
    modes = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        hb = gcs.recv_match(type="HEARTBEAT", blocking=False)
        if hb is not None:
            modes.append(mavutil.mode_string_v10(hb))
        gcs.mav.set_position_target_local_ned_send(0, 1, 1, ML.MAV_FRAME_LOCAL_NED, POS_ONLY, *position_ned,
                                                   0, 0, 0, 0, 0, 0, 0, 0)
        if q is not None:
            gcs.mav.set_attitude_target_send(0, 1, 1, 0b111, q, 0, 0, 0, 0.5)
        time.sleep(0.02)
    return modes


def test_offboard_flight_to_a_full_pose(sitl):
    server, gcs = sitl
    target = (1.0, -0.5, -2.0)                             # NED: 1 m north, 0.5 m west, 2 m up
    from flightstack.model.equations import so3_exp
    R_target = so3_exp(np.array([0.4, 0.3, 0.2]))           # a tilted attitude in NED/FRD: roll, pitch, yaw mixed
    q = frames.rotation_to_quaternion(R_target)
    # PX4's rule: offboard is refused without a setpoint stream.
    assert command(gcs, ML.MAV_CMD_DO_SET_MODE, 1, 6, 0).result == ML.MAV_RESULT_DENIED
    _stream(gcs, 0.5, target, q)
    assert command(gcs, ML.MAV_CMD_DO_SET_MODE, 1, 6, 0).result == ML.MAV_RESULT_ACCEPTED
    assert command(gcs, ML.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == ML.MAV_RESULT_ACCEPTED
    modes = _stream(gcs, 4.0, target, q)                   # 16 s simulated at speed 4
    assert modes[-1] == "OFFBOARD"
    pos = latest(gcs, "LOCAL_POSITION_NED")
    assert abs(pos.x - target[0]) < 0.05 and abs(pos.y - target[1]) < 0.05 and abs(pos.z - target[2]) < 0.05
    att = latest(gcs, "ATTITUDE_QUATERNION")
    R = frames.quaternion_to_rotation([att.q1, att.q2, att.q3, att.q4])
    angle = math.acos(max(-1.0, min(1.0, (np.trace(R_target.T @ R) - 1) / 2)))
    assert angle < 0.05
    # Setpoints stop: after COM_OF_LOSS_T (1 s) the vehicle holds, after COM_OBL_LAND_T (5 s) it lands.
    texts = []
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and not any("landing" in t for t in texts):
        msg = gcs.recv_match(type="STATUSTEXT", blocking=True, timeout=0.2)
        if msg is not None:
            texts.append(msg.text)
    hold = next(i for i, t in enumerate(texts) if "lost, holding" in t)
    land = next(i for i, t in enumerate(texts) if "landing" in t)
    assert hold < land
    assert mavutil.mode_string_v10(latest(gcs, "HEARTBEAT")) == "LAND"


def _mission_items(home_lat=frames.HOME_LAT_DEG, home_lon=frames.HOME_LON_DEG):
    def ll(north, east):
        lat = home_lat + math.degrees(north / frames.EARTH_RADIUS_M)
        lon = home_lon + math.degrees(east / (frames.EARTH_RADIUS_M * math.cos(math.radians(home_lat))))
        return int(lat * 1e7), int(lon * 1e7)

    f = ML.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    items = [
        (ML.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, *ll(0, 0), 2.0),
        (ML.MAV_CMD_NAV_WAYPOINT, 0, 0, 0, 90.0, *ll(1.0, 0.0), 2.0),    # 1 m north, face east
        (31010, 0.0, -90.0, 0.0, 6.0, *ll(1.0, 1.0), 2.5),             # full pose: pitch up 90 deg (FRD -y)
        (ML.MAV_CMD_NAV_LAND, 0, 0, 0, NAN, *ll(1.0, 1.0), 0.0),
    ]
    return [ML.MAVLink_mission_item_int_message(1, 1, seq, f, cmd, 0, 1, p1, p2, p3, p4, x, y, z, 0)
            for seq, (cmd, p1, p2, p3, p4, x, y, z) in enumerate(items)]


def test_mission_upload_download_and_execution(sitl):
    server, gcs = sitl
    items = _mission_items()
    assert _upload(gcs, items).type == ML.MAV_MISSION_ACCEPTED
    gcs.mav.mission_request_list_send(1, 1, 0)
    count = wait(gcs, "MISSION_COUNT").count
    assert count == len(items)
    for seq in range(count):
        gcs.mav.mission_request_int_send(1, 1, seq, 0)
        got = wait(gcs, "MISSION_ITEM_INT", lambda m, s=seq: m.seq == s)
        sent = items[seq]
        for field in ("frame", "command", "x", "y", "z", "param1", "param2", "param3"):
            assert getattr(got, field) == pytest.approx(getattr(sent, field), nan_ok=True), (seq, field)
    gcs.mav.mission_ack_send(1, 1, ML.MAV_MISSION_ACCEPTED, 0)
    assert command(gcs, ML.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == ML.MAV_RESULT_ACCEPTED
    assert command(gcs, ML.MAV_CMD_MISSION_START, 0, len(items) - 1).result == ML.MAV_RESULT_ACCEPTED
    reached = set()
    deadline = time.monotonic() + 40
    while len(reached) < len(items) and time.monotonic() < deadline:
        msg = gcs.recv_match(type="MISSION_ITEM_REACHED", blocking=True, timeout=0.5)
        if msg is not None:
            reached.add(msg.seq)
    assert reached == {0, 1, 2, 3}          # the land item is reached on touchdown
    # Then the vehicle disarms itself.
    hb = wait(gcs, "HEARTBEAT", lambda m: not _armed(m), timeout=40)
    pos = latest(gcs, "LOCAL_POSITION_NED")
    assert abs(pos.x - 1.0) < 0.1 and abs(pos.y - 1.0) < 0.1 and abs(pos.z) < 0.05
    assert not _armed(hb)


def test_parameters_set_get_and_list(sitl):
    server, gcs = sitl
    gcs.mav.param_request_list_send(1, 1)
    names = set()
    first = wait(gcs, "PARAM_VALUE")
    names.add(first.param_id)
    while len(names) < first.param_count:
        names.add(wait(gcs, "PARAM_VALUE").param_id)
    assert {"CA_ALLOCATOR", "CTL_POS_P", "COM_OF_LOSS_T", "RHNO_MAX_ITER"} <= names
    assert all(len(n) <= 16 for n in names)
    gcs.mav.param_set_send(1, 1, b"MPC_XY_CRUISE", 2.0, ML.MAV_PARAM_TYPE_REAL32)
    v = wait(gcs, "PARAM_VALUE", lambda m: m.param_id == "MPC_XY_CRUISE")
    assert v.param_value == pytest.approx(2.0) and server.commander.params.cruise_speed == 2.0
    gcs.mav.param_request_read_send(1, 1, b"CTL_POS_P", -1)
    assert wait(gcs, "PARAM_VALUE", lambda m: m.param_id == "CTL_POS_P").param_value == pytest.approx(50.0)
    # Out of range: refused with a STATUSTEXT, the old value answered.
    gcs.mav.param_set_send(1, 1, b"CTL_POS_P", -5.0, ML.MAV_PARAM_TYPE_REAL32)
    assert "outside" in wait(gcs, "STATUSTEXT").text
    assert server.stack.controller.gains.position_p[0] == 50.0
    # Integers travel bytewise: switch the allocator to CiLQR in flight-ready state.
    import struct
    wire = struct.unpack("<f", struct.pack("<i", 1))[0]
    gcs.mav.param_set_send(1, 1, b"CA_ALLOCATOR", wire, ML.MAV_PARAM_TYPE_INT32)
    v = wait(gcs, "PARAM_VALUE", lambda m: m.param_id == "CA_ALLOCATOR", timeout=20)
    assert struct.unpack("<i", struct.pack("<f", v.param_value))[0] == 1
    sim_wait(server, 0.1)
    assert type(server.stack.reference_source).__name__ == "CiLQRPlanner"


def test_params_file_round_trip(sitl, tmp_path):
    server, gcs = sitl
    server.params.set("MIS_TAKEOFF_ALT", 3.5)
    path = tmp_path / "vehicle.params"
    server.params.save_qgc(path)
    server.params.set("MIS_TAKEOFF_ALT", 2.5)
    assert server.params.load_qgc(path) == []
    assert server.commander.params.takeoff_altitude == 3.5
    assert "\tMIS_TAKEOFF_ALT\t3.5\t9" in path.read_text()


def test_hostile_inputs_are_rejected_and_the_loop_keeps_ticking(sitl):
    server, gcs = sitl
    sock = gcs.port
    link = server.bridge.links[0]
    target = ("127.0.0.1", link.config.local_port)
    good = ML.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(gcs.mav)
    sock.sendto(b"\x00\xff garbage \xfd\x09" * 20, target)                   # garbage
    sock.sendto(good[: len(good) // 2], target)                               # truncated
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    sock.sendto(bytes(bad_crc), target)                                       # bad CRC
    gcs.mav.command_long_send(42, 1, ML.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)   # other system
    gcs.mav.set_position_target_local_ned_send(0, 1, 1, ML.MAV_FRAME_LOCAL_NED, POS_ONLY, NAN, 0, -2, 0, 0, 0, 0, 0, 0, 0, 0)
    gcs.mav.set_position_target_local_ned_send(0, 1, 1, ML.MAV_FRAME_LOCAL_NED, POS_ONLY, 5000.0, 0, -2, 0, 0, 0, 0, 0, 0, 0, 0)
    gcs.mav.set_attitude_target_send(0, 1, 1, 0b111, [0.0, 0.0, 0.0, 0.0], 0, 0, 0, 0.5)
    gcs.mav.set_attitude_target_send(0, 1, 1, 0b111, [NAN, 0.0, 0.0, 0.0], 0, 0, 0, 0.5)
    takeoff = command(gcs, ML.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN, 490.0)   # disarmed: wrong state
    assert takeoff.result == ML.MAV_RESULT_DENIED
    assert "disarmed" in wait(gcs, "STATUSTEXT").text
    assert command(gcs, 31337).result == ML.MAV_RESULT_UNSUPPORTED
    assert command(gcs, ML.MAV_CMD_COMPONENT_ARM_DISARM, NAN).result == ML.MAV_RESULT_DENIED
    tick_before = server.tick
    sim_wait(server, 0.5)
    c = server.bridge.counters
    assert c["rx_malformed"] >= 2 and c["rx_other_system"] >= 1 and c["setpoints_rejected"] >= 4
    assert server.tick > tick_before and not server.commander.armed
    # And in flight: a NaN setpoint never moves a motor out of bounds.
    assert command(gcs, ML.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == ML.MAV_RESULT_ACCEPTED
    assert command(gcs, ML.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN, NAN).result == ML.MAV_RESULT_ACCEPTED
    for _ in range(20):
        gcs.mav.set_position_target_local_ned_send(0, 1, 1, ML.MAV_FRAME_LOCAL_NED, POS_ONLY, NAN, NAN, NAN, 0, 0, 0, 0, 0, 0, 0, 0)
        snap = server.telemetry()
        u = snap.thrust_command
        assert np.all(u >= 0.0) and np.all(u <= server.vehicle.thrust_max) and np.all(np.isfinite(u))
        time.sleep(0.02)
    assert command(gcs, ML.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == ML.MAV_RESULT_DENIED   # flying


def test_requests_intervals_and_timesync(sitl):
    server, gcs = sitl
    assert command(gcs, ML.MAV_CMD_REQUEST_MESSAGE, ML.MAVLINK_MSG_ID_AUTOPILOT_VERSION).result == ML.MAV_RESULT_ACCEPTED
    ver = wait(gcs, "AUTOPILOT_VERSION")
    for cap in (ML.MAV_PROTOCOL_CAPABILITY_MISSION_INT, ML.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
                ML.MAV_PROTOCOL_CAPABILITY_MAVLINK2, ML.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET):
        assert ver.capabilities & cap
    assert command(gcs, ML.MAV_CMD_REQUEST_MESSAGE, ML.MAVLINK_MSG_ID_HOME_POSITION).result == ML.MAV_RESULT_ACCEPTED
    home = wait(gcs, "HOME_POSITION")
    assert home.latitude == int(frames.HOME_LAT_DEG * 1e7)
    assert command(gcs, ML.MAV_CMD_SET_MESSAGE_INTERVAL, ML.MAVLINK_MSG_ID_ATTITUDE, 20000).result == ML.MAV_RESULT_ACCEPTED
    latest(gcs, "ATTITUDE")
    t0, n = time.monotonic(), 0
    while time.monotonic() - t0 < 1.0:
        if gcs.recv_match(type="ATTITUDE", blocking=True, timeout=0.1) is not None:
            n += 1
    assert 40 <= n <= 60                     # 50 Hz on the wire
    gcs.mav.request_data_stream_send(1, 1, ML.MAV_DATA_STREAM_POSITION, 2, 1)
    gcs.mav.timesync_send(0, 123456789)
    ts = wait(gcs, "TIMESYNC", lambda m: m.ts1 == 123456789)
    assert ts.tc1 > 0


def test_clean_shutdown_writes_a_readable_tlog(tmp_path):
    server, gcs = start_sitl(tmp_path)
    wait(gcs, "HEARTBEAT")
    command(gcs, ML.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    server.stop()
    assert not server._loop_thread.is_alive() and not server.bridge._thread.is_alive()
    log = mavutil.mavlink_connection(str(tmp_path / "sitl.tlog"), dialect="common")
    types = set()
    while True:
        msg = log.recv_match()
        if msg is None:
            break
        types.add(msg.get_type())
    assert {"HEARTBEAT", "COMMAND_LONG", "COMMAND_ACK", "ATTITUDE", "LOCAL_POSITION_NED"} <= types
    gcs.close()


def test_takeoff_with_cilqr_in_lockstep(tmp_path):
    server, gcs = start_sitl(tmp_path, speed=4.0, allocator="cilqr", lockstep=True)
    try:
        wait(gcs, "HEARTBEAT")
        assert command(gcs, ML.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == ML.MAV_RESULT_ACCEPTED
        assert command(gcs, ML.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN, frames.HOME_ALT_M + 2.5).result == \
            ML.MAV_RESULT_ACCEPTED             # MIS_TAKEOFF_ALT: lower ones are raised to it (PX4)
        sim_wait(server, 7.0)
        pos = latest(gcs, "LOCAL_POSITION_NED")
        assert abs(pos.z + 2.5) < 0.05 and abs(pos.x) < 0.02 and abs(pos.y) < 0.02
        snap = server.telemetry()
        u = snap.thrust_command
        assert np.all(u >= 0) and np.all(u <= server.vehicle.thrust_max)
        # A snapshot is stamped with the tick it was taken at (every telemetry_every-th tick).
        assert snap.tick % server.config.telemetry_every == 0
        server.stop()                     # the counters are read at rest, not mid-handoff
        stats = server.stack.reference_source.stats
        # Lockstep: no plan is late. At lift-off a few plans miss the bound tolerance within the
        # iteration budget; those windows (and only those, plus the first) run MBNO.
        assert stats.late_plans == 0 and stats.plan_windows > 100
        assert stats.plan_windows + stats.fallback_windows + stats.unplanned_windows == stats.windows
        assert stats.fallback_windows == stats.failed_plans
    finally:
        server.stop()
        gcs.close()


def test_mission_clear_and_set_current(sitl):
    server, gcs = sitl
    assert _upload(gcs, _mission_items()).type == ML.MAV_MISSION_ACCEPTED
    gcs.mav.mission_set_current_send(1, 1, 2)
    assert wait(gcs, "MISSION_CURRENT", lambda m: m.seq == 2).total == 4
    gcs.mav.mission_set_current_send(1, 1, 9)                     # no such item: refused, said why
    assert "no mission item 9" in wait(gcs, "STATUSTEXT").text
    gcs.mav.mission_clear_all_send(1, 1, 0)
    assert wait(gcs, "MISSION_ACK").type == ML.MAV_MISSION_ACCEPTED
    gcs.mav.mission_request_list_send(1, 1, 0)
    assert wait(gcs, "MISSION_COUNT").count == 0
    # A mission with an unsupported command is refused whole.
    bad = [ML.MAVLink_mission_item_int_message(1, 1, 0, 6, ML.MAV_CMD_DO_SET_SERVO, 0, 1, 0, 0, 0, 0, 0, 0, 0, 0)]
    assert _upload(gcs, bad).type == ML.MAV_MISSION_UNSUPPORTED
    assert wait(gcs, "STATUSTEXT").text == "mission rejected: item 0 DO_SET_SERVO unsupported"
