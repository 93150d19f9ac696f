"""The MAVLink bridge in a process of its own (``ServeConfig(bridge="process")``, ``serve --bridge
process``): a real pymavlink ground station over UDP, against the flight stack in this process."""

from __future__ import annotations

import os
import threading
import time

import pytest

from mavlink_helpers import command, sim_wait, start_sitl  # sets MAVLINK20 first
from pymavlink.dialects.v20 import common as ML

from flightstack.navigation import Commander, CommanderParams
from flightstack.vehicle.params import load_vehicle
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


def test_signing_works_in_the_bridge_process(tmp_path):
    """Signed-only with the bridge in its own process: the signing state crossed over (pickled)."""
    from mavlink_bridge.client import free_udp_ports, wait
    from pymavlink import mavutil
    from sitl.cli import main
    from sitl.serve import ServeConfig, SitlServer

    assert main(["keygen", str(tmp_path / "key.bin")]) == 0
    key = (tmp_path / "key.bin").read_bytes()
    gcs, gcs_local, api, api_local = free_udp_ports(4)
    server = SitlServer(load_vehicle(), ServeConfig(
        speed=4.0, gcs_port=gcs, gcs_local_port=gcs_local, api_port=api, api_local_port=api_local,
        tlog=str(tmp_path / "sitl.tlog"), signing_key=str(tmp_path / "key.bin"), signed_only=True, bridge="process"))
    server.start()
    try:
        unsigned = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs}", source_system=255, dialect="common")
        wait(unsigned, "HEARTBEAT")
        unsigned.mav.command_long_send(1, 1, ML.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        assert unsigned.recv_match(type="COMMAND_ACK", blocking=True, timeout=1.5) is None
        assert not server.commander.armed
        unsigned.close()
        signed = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs}", source_system=255, dialect="common")
        signed.setup_signing(key, sign_outgoing=True)
        assert wait(signed, "HEARTBEAT").get_signed()
        signed.mav.param_set_send(1, 1, b"MPC_XY_CRUISE", 1.25, ML.MAV_PARAM_TYPE_REAL32)
        echo = wait(signed, "PARAM_VALUE", lambda m: m.param_id == "MPC_XY_CRUISE", timeout=3.0)
        assert echo.get_signed() and echo.param_value == pytest.approx(1.25)
        assert server.commander.params.cruise_speed == pytest.approx(1.25)
        signed.close()
    finally:
        server.stop()
    assert server.bridge.counters["rx_rejected_unsigned"] >= 1


def test_a_late_answer_is_never_taken_for_the_next_call(monkeypatch):
    """A call that timed out leaves its answer in the pipe; the next call must get its own answer."""
    import multiprocessing
    from mavlink_bridge import process

    monkeypatch.setattr(process, "CALL_TIMEOUT_S", 0.2)
    client_end, server_end = multiprocessing.Pipe()

    def serve():
        first = server_end.recv()
        time.sleep(0.4)                                   # too late for its caller
        server_end.send((first.seq, True, "first"))
        second = server_end.recv()
        server_end.send((second.seq, True, "second"))

    server = threading.Thread(target=serve, daemon=True)
    server.start()
    client = process._CallClient(client_end)
    with pytest.raises(process.RemoteCallError):
        client.call(process._Call("commander", "arm"))
    time.sleep(0.3)                                       # the late answer is now queued
    assert client.call(process._Call("commander", "land")) == "second"
    server.join(timeout=2)
