"""A pymavlink ground station against an in-process SITL, on free loopback ports."""

from __future__ import annotations

import os
import socket
import time

os.environ.setdefault("MAVLINK20", "1")       # pymavlink speaks MAVLink 2, as PX4 and QGC do

from pymavlink import mavutil  # noqa: E402

from flightstack.vehicle import load_vehicle
from sitl.serve import ServeConfig, SitlServer


def free_ports(count: int) -> list[int]:
    socks, ports = [], []
    for _ in range(count):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        socks.append(s)
        ports.append(s.getsockname()[1])
    for s in socks:
        s.close()
    return ports


def start_sitl(tmp_path, speed: float = 4.0, allocator: str = "mbno"):
    gcs, gcs_local, api, api_local = free_ports(4)
    cfg = ServeConfig(allocator=allocator, speed=speed, gcs_port=gcs, gcs_local_port=gcs_local, api_port=api,
                      api_local_port=api_local, tlog=str(tmp_path / "sitl.tlog"))
    server = SitlServer(load_vehicle(), cfg)
    server.start()
    gcs_conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs}", source_system=255, dialect="common")
    return server, gcs_conn


def wait(conn, msg_type: str, condition=lambda m: True, timeout: float = 10.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        msg = conn.recv_match(type=msg_type, blocking=True, timeout=0.2)
        if msg is not None and condition(msg):
            return msg
    raise AssertionError(f"no {msg_type} meeting the condition within {timeout} s")


def command(conn, cmd: int, *params, timeout: float = 5.0):
    p = list(params) + [0.0] * (7 - len(params))
    conn.mav.command_long_send(1, 1, cmd, 0, *p)
    return wait(conn, "COMMAND_ACK", lambda m: m.command == cmd, timeout)


def sim_wait(server, seconds: float, timeout: float = 60.0) -> None:
    """Wait for ``seconds`` of simulated time."""
    end = server.tick * server.vehicle.dt + seconds
    deadline = time.monotonic() + timeout
    while server.tick * server.vehicle.dt < end:
        if time.monotonic() > deadline:
            raise AssertionError("simulation stalled")
        time.sleep(0.01)
