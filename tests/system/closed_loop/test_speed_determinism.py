"""A served lockstep flight is the same at speed 1 and speed 4: every tick's position and thrust
command are bitwise equal (the wall clock paces the ticks but never enters the flight software).

Commands over UDP arrive between ticks at wall-clock moments, so which tick they take effect at
differs from run to run (and CiLQR's plan windows then start at another phase of the flight). To
compare the flight software and not the arrival times, the take-off is commanded from the loop
thread at fixed ticks; the vehicle is served as usual meanwhile (bridge, telemetry, a client)."""

import numpy as np
import pytest

from mavlink_helpers import free_udp_ports, sim_wait, wait  # sets MAVLINK20 first
from pymavlink import mavutil

from flightstack.vehicle.params import load_vehicle
from sitl.serve import ServeConfig, SitlServer

ARM_TICK, TAKEOFF_TICK = 250, 500
FLIGHT_TICKS = 1500                     # 3 s


def served_takeoff(tmp_path, speed: float, allocator: str) -> tuple[np.ndarray, np.ndarray]:
    tmp_path.mkdir()
    gcs_port, gcs_local, api, api_local = free_udp_ports(4)
    server = SitlServer(load_vehicle(), ServeConfig(
        allocator=allocator, speed=speed, gcs_port=gcs_port, gcs_local_port=gcs_local, api_port=api,
        api_local_port=api_local, tlog=str(tmp_path / "sitl.tlog"), lockstep=True))
    positions, thrusts = [], []
    on_tick = server._on_tick
    commands = {ARM_TICK: server.commander.arm, TAKEOFF_TICK: lambda: server.commander.takeoff(None)}

    def record(tick, out, compute):
        positions.append(server.plant.state.position.copy())
        thrusts.append(out.command.thrust.copy())
        if tick in commands:
            assert commands[tick]().accepted
        on_tick(tick, out, compute)

    server._on_tick = record           # before the loop starts (it binds the handler then)
    server.start()
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs_port}", source_system=255, dialect="common")
    try:
        wait(gcs, "HEARTBEAT")
        sim_wait(server, (TAKEOFF_TICK + FLIGHT_TICKS) * server.vehicle.dt + 0.1, timeout=120.0)
    finally:
        server.stop()
        gcs.close()
    end = TAKEOFF_TICK + FLIGHT_TICKS
    return np.array(positions[:end]), np.array(thrusts[:end])


@pytest.mark.parametrize("allocator", ["mbno", "cilqr"])
def test_lockstep_flight_is_the_same_at_speed_1_and_4(tmp_path, allocator):
    p1, u1 = served_takeoff(tmp_path / "x1", 1.0, allocator)
    p4, u4 = served_takeoff(tmp_path / "x4", 4.0, allocator)
    assert len(p1) == len(p4) == TAKEOFF_TICK + FLIGHT_TICKS
    assert p1[-1][2] > 0.5                       # it flew
    assert np.array_equal(p1, p4), np.abs(p1 - p4).max()
    assert np.array_equal(u1, u4), np.abs(u1 - u4).max()
