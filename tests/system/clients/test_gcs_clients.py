"""Real ground stations against the served vehicle over UDP: MAVProxy headless (a subprocess, driven
through its module API) and the message sequence QGroundControl sends on connect, replayed with
pymavlink. Their own code decides what they print and fetch; we only read it."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from mavlink_bridge.client import free_udp_ports
from pymavlink import mavutil  # noqa: E402 (after client: MAVLink 2)

from flightstack.vehicle.params import load_vehicle
from sitl.serve import ServeConfig, SitlServer
from repo import TESTS

pytest.importorskip("MAVProxy")

ML = mavutil.mavlink
MISSION_FILE = TESTS / "data" / "mission_qgc_wpl110.txt"
#: DO_SET_MODE's param2, param3 for AUTO.MISSION (PX4's main and sub mode). MAVProxy's `mode MISSION`
#: fails against any PX4 ("required argument is not a float": its mode table gives pymavlink's
#: set_mode_px4 a tuple), so a MAVProxy user sends the command itself.
MISSION_MODE = f"{mavutil.PX4_CUSTOM_MAIN_MODE_AUTO} {mavutil.PX4_CUSTOM_SUB_MODE_AUTO_MISSION}"


def _server(speed: float = 4.0) -> SitlServer:
    gcs, gcs_local, api, api_local = free_udp_ports(4)
    server = SitlServer(load_vehicle(), ServeConfig(speed=speed, gcs_port=gcs, gcs_local_port=gcs_local,
                                                    api_port=api, api_local_port=api_local))
    server.start()
    return server


class MavProxy:
    """mavproxy.py --non-interactive on the server's GCS port; its output, time-stamped from start."""

    def __init__(self, server: SitlServer, workdir: Path, commands: str = "", modules: str = "param,wp,ftp,fence") -> None:
        self.lines: list[tuple[float, str]] = []
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")]),
                   MAVPROXY_DRIVER_COMMANDS=commands)
        mavproxy = Path(sys.executable).with_name("mavproxy.py")
        self.start = time.monotonic()
        self.proc = subprocess.Popen(
            [sys.executable, str(mavproxy), f"--master=udpin:127.0.0.1:{server.config.gcs_port}", "--non-interactive",
             f"--default-modules={modules}", "--cmd=module load mavproxy_driver"],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=workdir, env=env)
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append((time.monotonic() - self.start, line.rstrip()))

    def wait_for(self, text: str, timeout: float) -> float:
        """Seconds from start until a line containing ``text``; AssertionError with the output if none."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for t, line in list(self.lines):
                if text in line:
                    return t
            time.sleep(0.05)
        raise AssertionError(f"MAVProxy printed no {text!r} within {timeout} s:\n" + self.output())

    def output(self) -> str:
        return "\n".join(f"{t:6.2f} {line}" for t, line in self.lines)

    def close(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def test_mavproxy_fetches_the_parameters_at_once_and_sees_no_fence_breach(tmp_path):
    """MAVProxy tries FTP first; the NAK makes it fall back to PARAM_REQUEST_LIST at once (without it:
    13 s, its FTP timeout). SYS_STATUS's geofence bit is healthy, so no "fence breach"."""
    server = _server()
    proxy = MavProxy(server, tmp_path)
    try:
        detected = proxy.wait_for("Detected vehicle", 60)
        received = proxy.wait_for(f"Received {len(server.params)} parameters", 60)
        assert received - detected < 5.0, proxy.output()
        assert server.bridge.counters["ftp_requests"] >= 1           # it did ask over FTP first
        time.sleep(2.0)
        assert not any("fence breach" in line for _, line in proxy.lines), proxy.output()
        assert not any("FTP: request timed out" in line for _, line in proxy.lines), proxy.output()
    finally:
        proxy.close()
        server.stop()


def test_mavproxy_loads_a_qgc_wpl_mission_with_wp_load_and_it_is_flown(tmp_path):
    server = _server(speed=4.0)
    proxy = MavProxy(server, tmp_path, commands=f"wp load {MISSION_FILE}; sleep 3; arm throttle; long DO_SET_MODE 1 {MISSION_MODE}",
                     modules="param,wp,ftp,mode,arm,cmdlong")
    try:
        proxy.wait_for("Sent all", 60)
        commander = server.commander
        deadline = time.monotonic() + 150
        seen, flew = set(), False
        while time.monotonic() < deadline:
            if commander.armed:
                seen.add(commander.mission_current)
            flew |= commander.armed and not commander.landed
            if flew and commander.landed and not commander.armed:
                break
            time.sleep(0.05)
        count = len(commander.mission)
        assert count >= 4, proxy.output()
        assert flew, proxy.output()
        assert max(seen) == count - 1, (seen, proxy.output())            # mission current advanced to the end
        assert commander.landed and not commander.armed, proxy.output()     # landed and auto-disarmed
        # Landed at the last item: 47.397787 N, 8.545660 E vs home 47.397742 N, 8.545594 E (flat earth).
        north = math.radians(47.397787 - 47.397742) * 6378137.0
        east = math.radians(8.545660 - 8.545594) * 6378137.0 * math.cos(math.radians(47.397742))
        last = server.telemetry()
        assert abs(last.position[0] - east) < 0.3 and abs(last.position[1] - north) < 0.3, last.position
        assert last.position[2] < 0.05
    finally:
        proxy.close()
        server.stop()
