"""The planner flies what the shaper will do: a served-like stack (commander + CiLQR in lockstep, no UDP)
whose planned stage references equal the shaped references the loop then tracked."""

import numpy as np
from flightstack.allocation.stage import AllocatorStage
from flightstack.navigation import Commander, NavMode
from flightstack.model.equations import so3_exp
from flightstack.messages import AllocationSource
from flightstack.planning.planner import CiLQRPlanner, PlannerSettings
from flightstack.runtime import FlightStack
from sitl.plant import Plant, PlantState


def test_the_planner_predicts_with_the_shaped_references(vehicle):
    """A served-like stack (commander + CiLQR in lockstep, no UDP): after an offboard step the
    stage rows of the OCP solved for a window equal the references the loop then tracked."""
    hc, h = 20, 300
    window = 330                                  # 13.2 s: 1.2 s after the step at 12 s
    n = vehicle.rotor_count
    commander = Commander(vehicle.dt)
    planner = CiLQRPlanner(vehicle, commander, PlannerSettings(snapshot_windows=(window,)))
    stack = FlightStack(vehicle, commander, reference_source=planner,
                        allocator=AllocatorStage(vehicle, thrust_margin=planner.settings.model.thrust_margin))
    plant = Plant(vehicle, PlantState(np.zeros(3), np.zeros(3), np.eye(3), np.zeros(3), np.zeros(n)), ground=True)
    references = {}
    sources = {}
    target = (np.array([0.6, -0.4, 2.2]), so3_exp(np.array([0.0, 0.0, 0.6])))
    try:
        for k in range((window + 1) * hc + h):
            if k == 5:
                assert commander.arm().accepted and commander.takeoff(2.0).accepted
            t = k * vehicle.dt
            if t >= 11.0 and k % 10 == 0:         # 50 Hz offboard stream
                commander.offboard_setpoint(*target if t >= 12.0 else (np.array([0.0, 0.0, 2.0]), np.eye(3)))
                if commander.mode != NavMode.OFFBOARD and t >= 11.5:
                    assert commander.set_mode(NavMode.OFFBOARD).accepted
            out = stack.tick(plant.sensors(k))
            plant.step(out.command.thrust)
            r = out.reference
            sources[k] = (out.command.source, out.command.thrust.copy())
            references[k] = np.concatenate([r.position, r.velocity, r.acceleration, r.attitude.ravel(),
                                            r.angular_velocity, r.angular_acceleration])
    finally:
        planner.close()
    assert commander.mode == NavMode.OFFBOARD
    request = planner.snapshots[window]
    tracked = np.array([references[k] for k in range(request.start_tick, request.start_tick + h)])
    assert np.abs(request.stage - tracked).max() < 1e-12
    assert np.linalg.norm(tracked[:, 3:6], axis=1).max() > 0.05    # the window saw shaped motion
    # Plans solved before the setpoint step were applied as usual: no fallback from the step on
    # (the plan-tracking QP holds the bounds on every tick whatever the reference does).
    after_step = [k for k in sources if k * vehicle.dt >= 12.0]
    assert all(sources[k][0] == AllocationSource.PLAN for k in after_step)
    thrust = np.array([sources[k][1] for k in after_step])
    assert thrust.min() >= vehicle.thrust_min[0] + planner.settings.model.thrust_margin - 1e-9
    assert thrust.max() <= vehicle.thrust_max[0] + 1e-9
