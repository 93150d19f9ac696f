"""The MAVLink bridge in a process of its own (``ServeConfig(bridge="process")``, ``serve --bridge
process``): a real pymavlink ground station over UDP, against the flight stack in this process."""

from __future__ import annotations

import os
import threading
import time

import pytest

from mavlink_helpers import command, sim_wait, start_sitl  # sets MAVLINK20 first
from pymavlink.dialects.v20 import common as ML

from flightstack.commander import Commander, CommanderParams
from flightstack.vehicle import load_vehicle
from mavlink_bridge.bridge import LinkConfig
from mavlink_bridge.params import ParamTable
from mavlink_bridge.process import BridgeProcess


def _param(gcs, name: str, timeout: float = 5.0):
    gcs.mav.param_request_read_send(1, 1, name.encode(), -1)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        msg = gcs.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
        if msg is not None and msg.param_id == name:
            return msg
    raise AssertionError(f"no PARAM_VALUE for {name}")


@pytest.fixture
def served(tmp_path):
    server, gcs = start_sitl(tmp_path, bridge="process")
    yield server, gcs
    server.stop()


def test_bridge_runs_in_another_process(served):
    server, gcs = served
    assert gcs.wait_heartbeat(timeout=10) is not None
    assert server.bridge.pid != os.getpid()
    assert "mavlink-bridge" not in {t.name for t in threading.enumerate()}


def test_commands_reach_the_commander_of_this_process(served):
    server, gcs = served
    gcs.wait_heartbeat(timeout=10)
    assert command(gcs, ML.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == ML.MAV_RESULT_ACCEPTED
    assert command(gcs, ML.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, float("nan"), 0, 0, float("nan")).result \
        == ML.MAV_RESULT_ACCEPTED
    sim_wait(server, 4.0)
    assert server.commander.armed
    assert server.telemetry().position[2] > 1.5          # it flew: the command ran here
    # The commander's news crossed back: the arming STATUSTEXT reached the ground station.
    texts = []
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and "Armed" not in texts:
        msg = gcs.recv_match(type="STATUSTEXT", blocking=True, timeout=0.5)
        if msg is not None:
            texts.append(msg.text)
    assert "Armed" in texts


def test_parameters_are_applied_and_refused_in_this_process(served):
    server, gcs = served
    gcs.wait_heartbeat(timeout=10)
    gcs.mav.param_set_send(1, 1, b"MPC_XY_CRUISE", 1.5, ML.MAV_PARAM_TYPE_REAL32)
    deadline = time.monotonic() + 5
    while server.commander.params.cruise_speed != 1.5 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert server.commander.params.cruise_speed == 1.5            # apply() ran in this process
    assert _param(gcs, "MPC_XY_CRUISE").param_value == pytest.approx(1.5)
    # Out of range: refused, the old value answered, nothing applied.
    gcs.mav.param_set_send(1, 1, b"MPC_XY_CRUISE", 99.0, ML.MAV_PARAM_TYPE_REAL32)
    assert _param(gcs, "MPC_XY_CRUISE").param_value == pytest.approx(1.5)
    assert server.commander.params.cruise_speed == 1.5
    # Changed here by other means: the bridge's copy follows within a feed period or two.
    server.params.set("MPC_LAND_SPEED", 0.5)
    time.sleep(1.5)
    assert _param(gcs, "MPC_LAND_SPEED").param_value == pytest.approx(0.5)


def test_stop_ends_the_process_with_its_counters(served):
    server, gcs = served
    gcs.wait_heartbeat(timeout=10)
    _param(gcs, "MAV_SYS_ID")
    server.stop()
    assert server.bridge.process.returncode == 0
    assert server.bridge.counters["tx_packets"] > 0
    assert server.bridge.counters["rx_messages"] >= 1
    assert server.bridge.perf.summary("bridge_work")["count"] > 0


def test_a_bridge_that_cannot_bind_raises_oserror():
    commander = Commander(load_vehicle().dt, CommanderParams())
    with pytest.raises(OSError):
        BridgeProcess(commander, ParamTable(), lambda: None, [LinkConfig("gcs", 0, 14550, "127.0.0.1", "256.1.1.1")])
