"""MAVSDK (the native v4 binding) as a client of the SITL, over real UDP on the API link.

MAVSDK expects PX4 SITL to send to it on the API port (14540 in PX4; a free one here) and listens
there (``udpin://``). Everything MAVSDK reports is checked against the simulator's own state
(the plant, not our MAVLink encoding of it), and the mission's speed against the speed asked.
"""

from __future__ import annotations

import asyncio
import math
import time

import numpy as np
import pytest

from mavlink_helpers import free_udp_ports  # sets MAVLINK20 first
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync, ActionError
from mavsdk.asyncio.plugins.mission import MissionAsync, MissionItem, MissionPlan
from mavsdk.asyncio.plugins.offboard import OffboardAsync, PositionNedYaw
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

from flightstack.vehicle.params import load_vehicle
from flightstack.model import frames
from sitl.serve import ServeConfig, SitlServer

SPEED = 4.0                  # simulated seconds per wall second (MAVSDK's timeouts are wall time)
TAKEOFF_ALT = 2.5            # m, MIS_TAKEOFF_ALT's default: MAVSDK's takeoff sends no altitude
OFFBOARD_TARGET_NED = (1.0, 0.0, -2.5)
MISSION_SPEED = 0.8          # m/s, MissionItem.speed_m_s -> DO_CHANGE_SPEED after the first waypoint


def _latlon(north: float, east: float) -> tuple[float, float]:
    lat = frames.HOME_LAT_DEG + math.degrees(north / frames.EARTH_RADIUS_M)
    lon = frames.HOME_LON_DEG + math.degrees(east / (frames.EARTH_RADIUS_M * math.cos(math.radians(frames.HOME_LAT_DEG))))
    return lat, lon


PHASES: list[tuple[str, float]] = []      # (what, wall s), printed with -s


async def _until(predicate, timeout: float, what: str) -> None:
    start = deadline = time.monotonic()
    deadline += timeout
    while not await predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.05)
    PHASES.append((what, time.monotonic() - start))


def _true_ned(server) -> np.ndarray:
    """The plant's position as NED [m] from home (the simulator's truth)."""
    return frames.enu_to_ned(server.telemetry().position)


async def _fly(server, api_port: int) -> dict:
    results: dict = {}
    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as sdk:
        await sdk.add_any_connection(f"udpin://127.0.0.1:{api_port}")
        system = await sdk.first_autopilot(timeout_s=10.0)
        assert system is not None, "MAVSDK found no autopilot"
        telemetry, action = TelemetryAsync(system), ActionAsync(system)
        offboard, mission = OffboardAsync(system), MissionAsync(system)

        async def healthy():
            return await telemetry.health_all_ok()
        await _until(healthy, 15, "health_all_ok")

        await action.arm()
        await action.takeoff()

        async def at_takeoff_altitude():
            return abs(-_true_ned(server)[2] - TAKEOFF_ALT) < 0.05 and server.commander.mode.value == "AUTO.LOITER"
        await _until(at_takeoff_altitude, 20, "takeoff altitude")
        results["in_air"] = await anext(telemetry.subscribe_in_air())

        # Offboard: a position setpoint, streamed before and after starting (as PX4 needs).
        target = PositionNedYaw(*OFFBOARD_TARGET_NED, 0.0)
        await offboard.set_position_ned(target)
        await offboard.start()
        streaming = True

        async def stream():
            while streaming:
                await offboard.set_position_ned(target)
                await asyncio.sleep(0.05)
        streamer = asyncio.create_task(stream())

        async def at_offboard_target():
            return np.linalg.norm(_true_ned(server) - OFFBOARD_TARGET_NED) < 0.05
        await _until(at_offboard_target, 20, "offboard target")
        results["offboard_mode"] = server.commander.mode.value
        streaming = False
        await streamer
        await offboard.stop()

        # A mission with a speed: MAVSDK uploads WAYPOINT, DO_CHANGE_SPEED, WAYPOINT, WAYPOINT.
        items = [MissionItem(*_latlon(1.0, 0.0), TAKEOFF_ALT, speed_m_s=MISSION_SPEED, is_fly_through=False),
                 MissionItem(*_latlon(1.0, 2.0), TAKEOFF_ALT, is_fly_through=False),
                 MissionItem(*_latlon(0.0, 2.0), TAKEOFF_ALT, is_fly_through=False)]
        await mission.upload_mission(MissionPlan(items))
        results["uploaded"] = [it.command for it in server.bridge.missions.items]
        progress: list = []

        async def watch_progress():
            async for p in mission.subscribe_mission_progress():
                progress.append((p.current, p.total))
        watcher = asyncio.create_task(watch_progress())
        speeds: list[float] = []

        async def sample_speed():
            while True:
                v = server.telemetry().velocity
                speeds.append((server.commander.mission_current, float(np.linalg.norm(v[:2]))))
                await asyncio.sleep(0.02)
        sampler = asyncio.create_task(sample_speed())
        await mission.start_mission()

        async def finished():
            return await mission.is_mission_finished()
        await _until(finished, 40, "is_mission_finished")
        await asyncio.sleep(0.3)
        sampler.cancel()
        watcher.cancel()
        results["progress"] = progress
        results["speeds"] = speeds
        results["mission_end_ned"] = _true_ned(server)

        await action.land()

        async def landed():
            return server.commander.landed
        await _until(landed, 20, "landing")
        try:
            await action.disarm()               # PX4 may have auto-disarmed already (COM_DISARM_LAND)
        except ActionError as exc:              # then MAVSDK says so; armed is checked below
            results["disarm_error"] = str(exc)

        async def disarmed():
            return not await anext(telemetry.subscribe_armed())
        await _until(disarmed, 10, "disarmed")
        results["armed_after"] = server.commander.armed
    return results


def test_mavsdk_flies_takeoff_offboard_mission_with_speed_land(tmp_path):
    gcs, gcs_local, api, api_local = free_udp_ports(4)
    cfg = ServeConfig(speed=SPEED, gcs_port=gcs, gcs_local_port=gcs_local, api_port=api, api_local_port=api_local,
                      tlog=str(tmp_path / "sitl.tlog"))
    server = SitlServer(load_vehicle(), cfg)
    server.start()
    t0 = time.monotonic()
    try:
        r = asyncio.run(asyncio.wait_for(_fly(server, api), timeout=150))
    finally:
        server.stop()
    print(PHASES, r.get("disarm_error"), f"sim/wall {server.tick * server.vehicle.dt / (time.monotonic() - t0):.2f}")
    assert r["in_air"] and r["offboard_mode"] == "OFFBOARD"
    # MAVSDK puts DO_CHANGE_SPEED after the waypoint that has the speed.
    assert r["uploaded"] == [16, 178, 16, 16]
    # MAVSDK's progress ends at total (its items, not the MAVLink items) and is_mission_finished.
    assert r["progress"][-1] == (3, 3)
    # The legs after DO_CHANGE_SPEED peak at the mission speed (rest-to-rest legs peak at it).
    after_speed = [s for seq, s in r["speeds"] if seq >= 2]
    assert max(after_speed) == pytest.approx(MISSION_SPEED, rel=0.1)
    north, east, down = r["mission_end_ned"]
    assert abs(north) < 0.1 and abs(east - 2.0) < 0.1 and abs(down + TAKEOFF_ALT) < 0.1
    assert not r["armed_after"]
