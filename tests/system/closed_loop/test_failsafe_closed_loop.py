"""Offboard-loss failsafe in closed loop (flight stack + plant, lockstep ticks): the hold comes
COM_OF_LOSS_T after the last setpoint and the landing COM_OBL_LAND_T after the hold, both counted in
simulated ticks, and during the hold the vehicle stays within 5 cm of where it was told to be."""

import numpy as np
import pytest

from flightstack.navigation import Commander, CommanderParams, NavMode
from flightstack.runtime import FlightStack, LockstepClock
from flightstack.vehicle.params import load_vehicle
from sitl.loop import SimulationLoop
from sitl.plant import Plant, PlantState

SETPOINT_EVERY = 10            # ticks (50 Hz, as an offboard client streams)
HOLD_TOLERANCE_M = 0.05


def fly_and_lose_offboard(loss_timeout: float, hold_then_land: float) -> dict:
    vehicle = load_vehicle()
    n = vehicle.rotor_count
    commander = Commander(vehicle.dt, CommanderParams(offboard_loss_timeout=loss_timeout,
                                                      offboard_hold_then_land=hold_then_land))
    plant = Plant(vehicle, PlantState(np.zeros(3), np.zeros(3), np.eye(3), np.zeros(3), np.zeros(n)), ground=True)
    loop = SimulationLoop(FlightStack(vehicle, commander), plant, LockstepClock(vehicle.dt), lambda *a: None)

    def run_until(condition, limit: int, setpoint=None) -> int:
        for i in range(limit):
            if condition():
                return i
            if setpoint is not None and loop.tick % SETPOINT_EVERY == 0:
                assert commander.offboard_setpoint(setpoint).accepted
            loop.step()
        raise AssertionError("condition not reached")

    loop.run(10)
    assert commander.arm().accepted and commander.takeoff(2.0).accepted
    run_until(lambda: commander.mode == NavMode.LOITER, 20_000)
    target = plant.state.position + np.array([0.3, -0.2, 0.5])
    run_until(lambda: loop.tick % SETPOINT_EVERY == 0, SETPOINT_EVERY + 1)
    for _ in range(3):
        assert commander.offboard_setpoint(target).accepted
        loop.run(SETPOINT_EVERY)
    assert commander.set_mode(NavMode.OFFBOARD).accepted
    end = loop.tick + int(4.0 / vehicle.dt)                              # settle on the target
    run_until(lambda: loop.tick >= end - 1 and loop.tick % SETPOINT_EVERY == 0, 10_000, setpoint=target)
    assert commander.offboard_setpoint(target).accepted                 # the last setpoint
    last_setpoint = loop.tick
    assert np.linalg.norm(plant.state.position - target) < HOLD_TOLERANCE_M
    run_until(lambda: commander.mode != NavMode.OFFBOARD, 20_000)
    assert commander.mode == NavMode.LOITER
    deviation = 0.0
    hold_start = loop.tick
    while commander.mode == NavMode.LOITER and loop.tick - hold_start < 20_000:
        deviation = max(deviation, float(np.linalg.norm(plant.state.position - target)))
        loop.step()
    assert commander.mode == NavMode.LAND
    return {"to_hold": hold_start - last_setpoint, "hold": loop.tick - hold_start, "deviation": deviation,
            "dt": vehicle.dt}


@pytest.mark.parametrize("loss_timeout, hold_then_land", [(0.5, 1.0), (1.2, 2.5)])
def test_hold_and_land_times_in_ticks_follow_the_parameters(loss_timeout, hold_then_land):
    r = fly_and_lose_offboard(loss_timeout, hold_then_land)
    assert r["to_hold"] == pytest.approx(loss_timeout / r["dt"], abs=2), r
    assert r["hold"] == pytest.approx(hold_then_land / r["dt"], abs=2), r
    assert r["deviation"] < HOLD_TOLERANCE_M, r
