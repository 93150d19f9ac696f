"""A pymavlink ground station against an in-process SITL, on free loopback ports."""

from __future__ import annotations

import time

from mavlink_bridge.client import command, free_udp_ports, wait  # noqa: F401 (sets MAVLINK20 first)
from pymavlink import mavutil  # noqa: E402

from flightstack.vehicle.params import load_vehicle
from sitl.serve import ServeConfig, SitlServer


def start_sitl(tmp_path, speed: float = 4.0, allocator: str = "mbno", lockstep: bool = False,
               bridge: str = "thread", **config):
    """``config``: further ServeConfig fields (e.g. log_dir)."""
    gcs, gcs_local, api, api_local = free_udp_ports(4)
    cfg = ServeConfig(allocator=allocator, speed=speed, gcs_port=gcs, gcs_local_port=gcs_local, api_port=api,
                      api_local_port=api_local, tlog=str(tmp_path / "sitl.tlog"), lockstep=lockstep, bridge=bridge,
                      **config)
    server = SitlServer(load_vehicle(), cfg)
    server.start()
    gcs_conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs}", source_system=255, dialect="common")
    return server, gcs_conn


def sim_wait(server, seconds: float, timeout: float = 60.0) -> None:
    """Wait for ``seconds`` of simulated time."""
    end = server.tick * server.vehicle.dt + seconds
    deadline = time.monotonic() + timeout
    while server.tick * server.vehicle.dt < end:
        if time.monotonic() > deadline:
            raise AssertionError("simulation stalled")
        time.sleep(0.01)


def upload_mission(gcs, items):
    """Upload MISSION_ITEM_INTs as a ground station does: COUNT, then each item asked for; the ACK."""
    gcs.mav.mission_count_send(1, 1, len(items), 0)
    while True:
        msg = wait(gcs, ["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"])
        if msg.get_type() == "MISSION_ACK":
            return msg
        gcs.mav.send(items[msg.seq])


def latest(conn, msg_type, timeout: float = 3.0):
    """The newest message of a type: drain what is queued, then take the next one."""
    while conn.recv_match(type=msg_type, blocking=False) is not None:
        pass
    return wait(conn, msg_type, timeout=timeout)
