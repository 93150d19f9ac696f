"""Start-up of a served vehicle (sitl/boot.py): on the link before its kernels are loaded, saying so
as PX4 does while it boots (HEARTBEAT MAV_STATE_BOOT, arming DENIED with a reason), armable after."""

import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from mavlink_bridge.client import command, free_udp_ports, wait  # noqa: F401 (sets MAVLINK20 first)
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as ML

from flightstack.messages import TelemetrySnapshot
from flightstack.navigation.commander import Commander
from mavlink_bridge.params import decode_value, encode_value
from mavlink_bridge.streams import heartbeat
from repo import REPO

ROOT = REPO
#: The issue's target for a cold start's first HEARTBEAT [s] (docs/startup.md).
FIRST_HEARTBEAT_TARGET_S = 10.0


def _snapshot(booting: bool, armed: bool = False) -> TelemetrySnapshot:
    z = np.zeros(3)
    return TelemetrySnapshot(0, 0.0, z, z, np.eye(3), z, np.zeros(8), np.zeros(8), armed, "POSCTL", True, 0, 0,
                             "mbno", 0.0, booting=booting)


def test_heartbeat_says_boot_until_the_loop_runs_with_its_kernels():
    assert heartbeat(None).system_status == ML.MAV_STATE_BOOT               # before the first tick
    assert heartbeat(_snapshot(booting=True)).system_status == ML.MAV_STATE_BOOT
    assert heartbeat(_snapshot(booting=False)).system_status == ML.MAV_STATE_STANDBY
    assert heartbeat(_snapshot(booting=False, armed=True)).system_status == ML.MAV_STATE_ACTIVE


def test_commander_denies_arming_with_the_boot_reason_first():
    from flightstack.messages import StateEstimate

    commander = Commander(0.002)
    commander.update(0, StateEstimate(0, np.zeros(3), np.zeros(3), np.eye(3), np.zeros(3), np.zeros(8)))
    commander.set_booting("booting, loop+mbno kernels, 12 s")
    refused = commander.arm(True)
    assert not refused.accepted and refused.reason == "Arming denied: booting, loop+mbno kernels, 12 s"
    commander.set_booting(None)
    assert commander.arm(True).accepted


def _param_set(gcs, name: str, value: int) -> tuple[int, list[str]]:
    """PARAM_SET of an INT32: the value the vehicle answers with, and the STATUSTEXTs said before it."""
    gcs.mav.param_set_send(1, 1, name.encode(), encode_value(ML.MAV_PARAM_TYPE_INT32, value), ML.MAV_PARAM_TYPE_INT32)
    texts = []
    while (reply := wait(gcs, ["PARAM_VALUE", "STATUSTEXT"])).get_type() != "PARAM_VALUE" or reply.param_id != name:
        if reply.get_type() == "STATUSTEXT":
            texts.append(reply.text)
    return int(decode_value(reply.param_type, reply.param_value)), texts


def _statustext(gcs, prefix: str, timeout: float = 5.0) -> str:
    return wait(gcs, "STATUSTEXT", lambda m: m.text.startswith(prefix), timeout).text


def test_arming_denied_with_a_reason_while_booting_and_accepted_after(tmp_path, monkeypatch):
    """The loop's kernels are held back (the boot's warm-up waits for an event): over UDP the vehicle
    says BOOT, refuses arming (DENIED + the reason) and a CA_ALLOCATOR switch to CiLQR (the value
    stays, the reason is said); once the kernels are in it says STANDBY and arms."""
    import sitl.boot
    from sitl.serve import ServeConfig, SitlServer
    from flightstack.vehicle.params import load_vehicle

    release = threading.Event()
    real_pieces = sitl.boot.warm_up_pieces

    def held_pieces(vehicle, allocators=None):
        return [("held", lambda: release.wait(60.0))] + real_pieces(vehicle, allocators)

    monkeypatch.setattr(sitl.boot, "warm_up_pieces", held_pieces)
    gcs_port, gcs_local, api, api_local = free_udp_ports(4)
    server = SitlServer(load_vehicle(), ServeConfig(speed=4.0, gcs_port=gcs_port, gcs_local_port=gcs_local, api_port=api,
                                                    api_local_port=api_local, tlog=str(tmp_path / "boot.tlog")))
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs_port}", source_system=255, dialect="common")
    try:
        server.start(background=True)
        hb = wait(gcs, "HEARTBEAT", lambda m: m.get_srcSystem() == 1)
        assert hb.system_status == ML.MAV_STATE_BOOT
        ack = command(gcs, ML.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert ack.result == ML.MAV_RESULT_DENIED
        assert _statustext(gcs, "Arming denied: booting").startswith("Arming denied: booting")
        value, texts = _param_set(gcs, "CA_ALLOCATOR", 1)
        assert value == 0                                                    # refused: still MBNO
        assert any(text.startswith("CA_ALLOCATOR: cilqr not ready") for text in texts), texts
        assert server.allocator == "mbno"
        assert server.tick == 0 and not server.commander.armed               # no loop yet, nothing armed
        release.set()
        wait(gcs, "HEARTBEAT", lambda m: m.system_status == ML.MAV_STATE_STANDBY, timeout=120.0)
        assert server.boot.armable and server.tick > 0
        ack = command(gcs, ML.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert ack.result == ML.MAV_RESULT_ACCEPTED
        wait(gcs, "HEARTBEAT", lambda m: m.system_status == ML.MAV_STATE_ACTIVE)
        assert server.boot.times["armable"] <= server.boot.elapsed()
    finally:
        release.set()
        server.stop()
        gcs.close()


def _count_compiles(code: str, cache_dir: str) -> list[str]:
    """Run ``code`` in a fresh interpreter with an empty numba cache; the names of what it compiled."""
    script = ("from flightstack.jit import CompileWatch\nnames = []\nwith CompileWatch(names.append):\n"
              + "".join(f"    {row}\n" for row in code.splitlines()) + "print('COMPILED', ','.join(names))\n")
    out = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=300,
                         env=dict(os.environ, NUMBA_CACHE_DIR=cache_dir))
    assert out.returncode == 0, out.stderr
    line = next(row for row in out.stdout.splitlines() if row.startswith("COMPILED"))
    return [name for name in line.split(" ", 1)[1].split(",") if name]


def test_import_and_server_construction_compile_no_flight_kernel(tmp_path):
    """Importing the server (and the planner with it) and building it compile nothing: the bridge
    can be on the link before any kernel is compiled."""
    code = ("import sitl.serve\nfrom flightstack.vehicle.params import load_vehicle\n"
            "s = sitl.serve.SitlServer(load_vehicle(), sitl.serve.ServeConfig(gcs_local_port=0, api_local_port=0, "
            "tlog=None))\ns.bridge.stop()")
    compiled = _count_compiles(code, str(tmp_path))
    assert compiled == [], compiled


@pytest.mark.slow
def test_cold_serve_sends_a_boot_heartbeat_within_the_target_and_denies_arming():
    """``python -m sitl serve`` with an empty numba cache: the first HEARTBEAT (MAV_STATE_BOOT) within
    the target, arming denied with the boot's reason, the cache directory filling meanwhile."""
    gcs_port, gcs_local, api, api_local = free_udp_ports(4)
    with tempfile.TemporaryDirectory() as cache:
        gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs_port}", source_system=255, dialect="common")
        t0 = time.monotonic()
        proc = subprocess.Popen([sys.executable, "-m", "sitl", "serve", "--quiet", "--gcs-port", str(gcs_port),
                                 "--gcs-local-port", str(gcs_local), "--api-port", str(api), "--api-local-port",
                                 str(api_local), "--tlog", str(Path(cache) / "cold.tlog"), "--log-dir", ""],
                                cwd=ROOT, env=dict(os.environ, NUMBA_CACHE_DIR=cache),
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            hb = wait(gcs, "HEARTBEAT", lambda m: m.get_srcSystem() == 1, timeout=60.0)
            first = time.monotonic() - t0
            assert hb.system_status == ML.MAV_STATE_BOOT
            assert first < FIRST_HEARTBEAT_TARGET_S, f"first HEARTBEAT after {first:.1f} s"
            gcs.target_system, gcs.target_component = 1, 1
            ack = command(gcs, ML.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            assert ack.result == ML.MAV_RESULT_DENIED
            assert _statustext(gcs, "Arming denied: booting")
            # Meanwhile the kernels compile into the (empty) cache directory.
            deadline = time.monotonic() + 60.0
            while not list(Path(cache).rglob("*.nbi")) and time.monotonic() < deadline:
                time.sleep(0.5)
            assert list(Path(cache).rglob("*.nbi"))
        finally:
            proc.terminate()
            proc.wait(timeout=30)
            gcs.close()


@pytest.mark.slow
def test_cilqr_switch_accepted_once_the_background_boot_has_loaded_it(tmp_path):
    """A vehicle booting in the background (the console's ``sitl serve``) says when CiLQR is ready
    and then takes CA_ALLOCATOR = cilqr: the planner flies the vehicle's next ticks."""
    from flightstack.planning.planner import CiLQRPlanner
    from flightstack.vehicle.params import load_vehicle
    from sitl.serve import ServeConfig, SitlServer

    gcs_port, gcs_local, api, api_local = free_udp_ports(4)
    server = SitlServer(load_vehicle(), ServeConfig(gcs_port=gcs_port, gcs_local_port=gcs_local, api_port=api,
                                                    api_local_port=api_local, tlog=str(tmp_path / "boot.tlog")))
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs_port}", source_system=255, dialect="common")
    try:
        server.start(background=True)
        assert server.boot.wait(1800.0), server.boot.status()
        assert server.boot.errors == [] and server.boot.pending() == []
        assert "ready cilqr" in server.boot.times and server.boot.times["armable"] <= server.boot.times["ready cilqr"]
        wait(gcs, "HEARTBEAT", lambda m: m.get_srcSystem() == 1 and m.system_status == ML.MAV_STATE_STANDBY)
        value, _ = _param_set(gcs, "CA_ALLOCATOR", 1)
        assert value == 1 and server.allocator == "cilqr"
        tick = server.tick
        deadline = time.monotonic() + 10.0
        while server.tick < tick + 10 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert isinstance(server.stack.reference_source, CiLQRPlanner)
    finally:
        server.stop()
        gcs.close()
