"""Protocol abuse over real UDP (pymavlink ground stations): each case ends in a defined state, with
the protocol's answer where it has one, and a counter."""

import math
import time

import pytest

from mavlink_helpers import command, start_sitl, wait  # sets MAVLINK20 first
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as ML

from mavlink_bridge.bridge import ANSWER_BURST, ANSWER_RATE
from mavlink_bridge.mission_protocol import UPLOAD_RETRIES, UPLOAD_RETRY_S
from test_mavlink import _mission_items, _upload

INT32, REAL32 = ML.MAV_PARAM_TYPE_INT32, ML.MAV_PARAM_TYPE_REAL32


@pytest.fixture(scope="module")
def sitl(tmp_path_factory):
    server, gcs = start_sitl(tmp_path_factory.mktemp("abuse"))
    wait(gcs, "HEARTBEAT")
    api = mavutil.mavlink_connection(f"udpin:127.0.0.1:{server.config.api_port}", source_system=254,
                                     dialect="common")
    wait(api, "HEARTBEAT")
    yield server, gcs, api
    server.stop()
    gcs.close()
    api.close()


def drain(conn):
    while conn.recv_match(blocking=False) is not None:
        pass


def counter(server, name):
    return server.bridge.counters[name]


def downloaded_count(conn) -> int:
    conn.mav.mission_request_list_send(1, 1, ML.MAV_MISSION_TYPE_MISSION)
    return wait(conn, "MISSION_COUNT", timeout=3.0).count


def test_mission_claiming_65535_items_gets_no_space(sitl):
    server, gcs, _ = sitl
    drain(gcs)
    before = counter(server, "mission_count_too_large")
    gcs.mav.mission_count_send(1, 1, 65535, ML.MAV_MISSION_TYPE_MISSION)
    assert wait(gcs, "MISSION_ACK", timeout=3.0).type == ML.MAV_MISSION_NO_SPACE
    assert counter(server, "mission_count_too_large") == before + 1 and server.bridge.missions.upload is None


def test_mission_items_out_of_order_and_repeated_are_asked_for_again(sitl):
    server, gcs, _ = sitl
    items = _mission_items()
    drain(gcs)
    before = counter(server, "mission_item_out_of_sequence")
    gcs.mav.mission_count_send(1, 1, len(items), ML.MAV_MISSION_TYPE_MISSION)
    assert wait(gcs, "MISSION_REQUEST_INT", timeout=3.0).seq == 0
    gcs.mav.send(items[2])                                  # out of order: seq 0 is asked for again
    assert wait(gcs, "MISSION_REQUEST_INT", timeout=3.0).seq == 0
    gcs.mav.send(items[0])
    assert wait(gcs, "MISSION_REQUEST_INT", timeout=3.0).seq == 1
    gcs.mav.send(items[0])                                  # a repeat: seq 1 is asked for again
    assert wait(gcs, "MISSION_REQUEST_INT", timeout=3.0).seq == 1
    for item in items[1:]:
        gcs.mav.send(item)
        if item.seq < len(items) - 1:
            assert wait(gcs, "MISSION_REQUEST_INT", timeout=3.0).seq == item.seq + 1
    assert wait(gcs, "MISSION_ACK", timeout=3.0).type == ML.MAV_MISSION_ACCEPTED
    assert counter(server, "mission_item_out_of_sequence") == before + 2
    assert [it.seq for it in server.bridge.missions.items] == list(range(len(items)))
    assert downloaded_count(gcs) == len(items)


def test_upload_stopping_half_way_times_out_and_keeps_the_old_mission(sitl):
    server, gcs, _ = sitl
    items = _mission_items()
    assert _upload(gcs, items).type == ML.MAV_MISSION_ACCEPTED
    drain(gcs)
    before = counter(server, "mission_upload_timeouts")
    gcs.mav.mission_count_send(1, 1, 3, ML.MAV_MISSION_TYPE_MISSION)
    wait(gcs, "MISSION_REQUEST_INT", lambda m: m.seq == 0, timeout=3.0)
    gcs.mav.send(_mission_items()[0])                       # one item, then silence
    t0 = time.monotonic()
    ack = wait(gcs, "MISSION_ACK", timeout=UPLOAD_RETRY_S * (UPLOAD_RETRIES + 3))
    waited = time.monotonic() - t0
    assert ack.type == ML.MAV_MISSION_OPERATION_CANCELLED
    assert UPLOAD_RETRY_S * UPLOAD_RETRIES <= waited + 0.5, waited
    assert counter(server, "mission_upload_timeouts") == before + 1 and server.bridge.missions.upload is None
    assert downloaded_count(gcs) == len(items)              # the previous mission stands


def test_second_ground_station_cannot_take_over_an_upload(sitl):
    server, gcs, api = sitl
    items = _mission_items()[:2]
    drain(gcs), drain(api)
    before = counter(server, "mission_upload_busy")
    gcs.mav.mission_count_send(1, 1, len(items), ML.MAV_MISSION_TYPE_MISSION)
    wait(gcs, "MISSION_REQUEST_INT", lambda m: m.seq == 0, timeout=3.0)
    api.mav.mission_count_send(1, 1, 4, ML.MAV_MISSION_TYPE_MISSION)
    assert wait(api, "MISSION_ACK", timeout=3.0).type == ML.MAV_MISSION_DENIED
    api.mav.send(_mission_items()[0])                       # an item from the other station: denied too
    assert wait(api, "MISSION_ACK", timeout=3.0).type == ML.MAV_MISSION_DENIED
    for item in items:
        gcs.mav.send(item)
    assert wait(gcs, "MISSION_ACK", timeout=3.0).type == ML.MAV_MISSION_ACCEPTED
    assert counter(server, "mission_upload_busy") == before + 1
    assert downloaded_count(gcs) == len(items)


@pytest.mark.parametrize("name, value, param_type, why", [
    ("NO_SUCH_PARAM", 1.0, REAL32, "unknown"),
    ("MPC_XY_CRUISE", math.nan, REAL32, "finite"),
    ("MPC_XY_CRUISE", math.inf, REAL32, "finite"),
    ("MPC_XY_CRUISE", 1e6, REAL32, "outside"),
    ("MPC_XY_CRUISE", 2.0, INT32, "type"),                  # a REAL32 parameter sent as INT32
    ("CA_ALLOCATOR", 1.0, REAL32, "type"),                  # an INT32 parameter sent as REAL32
])
def test_bad_param_set_is_rejected_answered_and_counted(sitl, name, value, param_type, why):
    server, gcs, _ = sitl
    drain(gcs)
    known = name in server.params.names()
    old = server.params.get(name).value if known else None
    before = counter(server, "param_set_rejected")
    gcs.mav.param_set_send(1, 1, name.encode(), value, param_type)
    text = wait(gcs, "STATUSTEXT", lambda m: name in m.text, timeout=3.0)
    assert why in text.text
    if known:                                               # PX4 answers with the unchanged value
        echo = wait(gcs, "PARAM_VALUE", lambda m: m.param_id == name, timeout=3.0)
        assert server.params.get(name).value == old
        assert echo.param_type == server.params.get(name).type
    assert counter(server, "param_set_rejected") == before + 1


def test_command_flood_is_bounded_and_answered_after(sitl):
    server, gcs, _ = sitl
    drain(gcs)
    suppressed = counter(server, "tx_answers_suppressed")
    flood = 1000
    t0 = time.monotonic()
    for _ in range(flood):
        gcs.mav.command_long_send(1, 1, ML.MAV_CMD_REQUEST_MESSAGE, 0, ML.MAVLINK_MSG_ID_HEARTBEAT, 0, 0, 0, 0, 0, 0)
    acks = 0
    end = time.monotonic() + 1.0
    while time.monotonic() < end:
        if gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.1) is not None:
            acks += 1
    elapsed = time.monotonic() - t0
    assert acks <= ANSWER_BURST + ANSWER_RATE * elapsed + 1, (acks, elapsed)
    assert counter(server, "tx_answers_suppressed") > suppressed or counter(server, "rx_dropped_budget") > 0
    t1 = time.monotonic()
    ack = command(gcs, ML.MAV_CMD_REQUEST_MESSAGE, ML.MAVLINK_MSG_ID_AUTOPILOT_VERSION, timeout=1.0)
    assert ack.result == ML.MAV_RESULT_ACCEPTED and time.monotonic() - t1 < 1.0


def test_two_ground_stations_conflicting_commands_last_one_wins(sitl):
    """Both are answered; the state is the last accepted command's (as PX4: no arbitration)."""
    server, gcs, api = sitl
    drain(gcs), drain(api)
    assert command(gcs, ML.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == ML.MAV_RESULT_ACCEPTED
    assert command(api, ML.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == ML.MAV_RESULT_ACCEPTED
    assert not server.commander.armed
    assert command(api, ML.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == ML.MAV_RESULT_ACCEPTED
    assert command(gcs, ML.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan).result \
        == ML.MAV_RESULT_ACCEPTED
    deadline = time.monotonic() + 30.0
    while server.commander.landed and time.monotonic() < deadline:     # airborne first
        time.sleep(0.05)
    land = command(api, ML.MAV_CMD_NAV_LAND)
    assert land.result == ML.MAV_RESULT_ACCEPTED
    assert "LAND" in server.commander.mode.name          # the last command's state...
    wait(gcs, "HEARTBEAT", lambda m: not m.base_mode & ML.MAV_MODE_FLAG_SAFETY_ARMED, timeout=60.0)  # ...to its end


def test_ground_station_vanishing_mid_mission_the_mission_completes(tmp_path):
    server, gcs = start_sitl(tmp_path, speed=4.0)
    try:
        wait(gcs, "HEARTBEAT")
        server.bridge.link_loss_s = 1.0                     # COM_DL_LOSS_T, short for the test
        items = _mission_items()
        assert _upload(gcs, items).type == ML.MAV_MISSION_ACCEPTED
        assert command(gcs, ML.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == ML.MAV_RESULT_ACCEPTED
        assert command(gcs, ML.MAV_CMD_MISSION_START, 0, len(items) - 1).result == ML.MAV_RESULT_ACCEPTED
        gcs.close()                                          # the ground station is gone
        deadline = time.monotonic() + 60.0
        while server.bridge.counters["link_lost"] == 0 and time.monotonic() < deadline:
            time.sleep(0.1)
        assert server.bridge.counters["link_lost"] == 1
        while server.commander.armed and time.monotonic() < deadline:
            time.sleep(0.2)
        snap = server.telemetry()
        assert not server.commander.armed, "mission not completed without the ground station"
        assert abs(snap.position[0] - 1.0) < 0.1 and abs(snap.position[1] - 1.0) < 0.1 and snap.position[2] < 0.05
    finally:
        server.stop()
