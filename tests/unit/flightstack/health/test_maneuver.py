"""Recovery maneuvers (flightstack/health/maneuver.py, maneuver_design.py) against independent answers:
which failures need one (a scipy LP at level), the stored turn as a solution of the rigid body
(scipy's adaptive integrator, not the optimizer's RK4 or the loop's step) within the motors' rate
bounds, the time-varying LQR flying it on a continuous plant from a perturbed start, and the
optimizer finding the stored turn again."""

import importlib.util

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import linprog
from scipy.spatial.transform import Rotation

from flightstack.allocation.stage import AllocatorStage
from flightstack.health.maneuver_design import END_THRUST_MARGIN_N, END_UP_TOLERANCE_DEG
from flightstack.health.maneuver import (MANEUVER_START_RATE_RADPS, VARIANTS, ManeuverLibrary, ManeuverTracker,
                                         level_hover_thrust, sample)
from flightstack.health.recovery import HELD_ATTITUDE_RAD, RecoveryAttitudes, failure_sets
from flightstack.messages import AllocationSource, AllocationStatus, StateEstimate, WrenchRequest
from flightstack.vehicle.params import load_vehicle, parse_vehicle

V = load_vehicle()
LIBRARY, NOTE = ManeuverLibrary.for_vehicle(V)
E3 = np.array([0.0, 0.0, 1.0])


def _level_hover_attainable(failed) -> bool:
    lo, hi = np.array(V.thrust_min, float), np.array(V.thrust_max, float)
    lo[list(failed)] = hi[list(failed)] = 0.0
    res = linprog(np.zeros(V.rotor_count), A_eq=V.allocation_matrix, b_eq=V.hover_wrench_body(),
                  bounds=list(zip(lo, hi)), method="highs")
    return res.status == 0


def test_the_library_covers_every_failure_that_must_turn():
    """A maneuver is stored for exactly the single failures and pairs whose level hover is lost
    and some attitude hovers, and it starts from a level hover of this vehicle."""
    assert LIBRARY is not None, NOTE
    attitudes = RecoveryAttitudes(V)
    must_turn = {s for s in failure_sets(V.rotor_count) if not _level_hover_attainable(s)
                 and attitudes.survey(s).feasible.any()}
    assert {(1,), (2,), (4,), (5,), (6,)} <= must_turn       # motors 2, 3, 5, 6, 7
    assert set(LIBRARY.failure_sets()) == must_turn
    assert set(LIBRARY.failure_sets("detected")) == {s for s in must_turn if len(s) == 1}
    assert np.allclose(V.allocation_matrix @ LIBRARY.hover_thrust, V.hover_wrench_body(), atol=1e-6)


def _rigid_body(t, x, thrust_at):
    """Continuous rigid body (world ENU, body rates), quaternion (x, y, z, w) for scipy."""
    v, q, w = x[3:6], x[6:10], x[10:13]
    wrench = V.allocation_matrix @ thrust_at(t)
    R = Rotation.from_quat(q / np.linalg.norm(q)).as_matrix()
    J = np.asarray(V.inertia)
    w_dot = np.linalg.solve(J, wrench[3:] - np.cross(w, J @ w))
    qx, qy, qz, qw = q
    q_dot = 0.5 * np.array([qw * w[0] + qy * w[2] - qz * w[1], qw * w[1] + qz * w[0] - qx * w[2],
                            qw * w[2] + qx * w[1] - qy * w[0], -qx * w[0] - qy * w[1] - qz * w[2]])
    return np.concatenate([v, R @ wrench[:3] / V.mass - V.gravity * E3, q_dot, w_dot])


@pytest.mark.parametrize("failed", [(1,), (2,), (4,), (5,), (6,), (0, 4)])
def test_each_stored_maneuver_is_a_turn_the_motors_make(failed):
    """Commands and thrusts in bounds, the failed motors at zero, the thrust's rate within what the
    asymmetric motor allows; the stored pose is what the rigid body does under the stored thrust
    (integrated independently); it ends at rest, hovering, near the recovery attitude's up direction,
    every working motor with room both ways."""
    m = LIBRARY.get(failed)
    lo, hi = V.thrust_min, V.thrust_max
    assert np.all(m.command >= lo - 1e-9) and np.all(m.command <= hi + 1e-9)
    assert np.all(m.thrust >= lo - 1e-6) and np.all(m.thrust <= hi + 1e-6)
    assert np.all(m.command[:, list(failed)] == 0.0) and np.all(m.thrust[:, list(failed)] == 0.0)
    rate = np.diff(m.thrust, axis=0) / m.dt
    u = m.thrust[:-1]
    assert np.all(rate <= (hi - u) / V.tau_rise + 1e-3) and np.all(rate >= (lo - u) / V.tau_fall - 1e-3)

    t = np.arange(m.ticks + 1) * m.dt
    thrust_at = lambda s: np.array([np.interp(s, t, m.thrust[:, i]) for i in range(V.rotor_count)])  # noqa: E731
    x0 = np.concatenate([np.zeros(6), [0, 0, 0, 1.0], np.zeros(3)])
    sol = solve_ivp(_rigid_body, (0, t[-1]), x0, args=(thrust_at,), t_eval=t, rtol=1e-9, atol=1e-10,
                    max_step=m.dt)
    assert np.abs(sol.y[0:3].T - m.position).max() < 0.01
    R = Rotation.from_quat(sol.y[6:10].T).as_matrix()
    angle = np.linalg.norm(Rotation.from_matrix(np.einsum("kji,kjl->kil", m.attitude, R)).as_rotvec(), axis=1)
    assert np.degrees(angle.max()) < 1.0

    assert np.linalg.norm(m.velocity[-1]) < 1e-6 and np.linalg.norm(m.angular_velocity[-1]) < 1e-6
    R_end = m.final_attitude
    hover = np.concatenate([R_end.T @ (V.mass * V.gravity * E3), np.zeros(3)])
    # to the optimizer's quaternion, which RK4 keeps unit to ~1e-4 (the sampled attitude is normalized)
    assert np.allclose(V.allocation_matrix @ m.thrust[-1], hover, atol=0.02)
    up = RecoveryAttitudes(V).choose(failed, np.eye(3)).up_body
    assert np.degrees(np.arccos(np.clip(R_end.T @ E3 @ up, -1, 1))) < END_UP_TOLERANCE_DEG + 0.1
    end = m.thrust[-1][m.working]
    assert np.all(end >= V.thrust_min[m.working] + END_THRUST_MARGIN_N - 1e-3)
    assert np.all(end <= V.thrust_max[m.working] - END_THRUST_MARGIN_N + 1e-3)


def _motor_rate(u, c):
    return np.where(c >= u, (c - u) / V.tau_rise, (c - u) / V.tau_fall)


#: the issue's bound on a single failure's position error in hover [m] (1.5 m where it needs more than
#: 45 deg of tilt: motors 3 and 6)
ISSUE_BOUND_M = {(2,): 1.5, (5,): 1.5}


@pytest.mark.parametrize("rate_off", [0.0, 0.9 * MANEUVER_START_RATE_RADPS])
@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("failed", [(1,), (2,), (4,), (5,), (6,)])
def test_the_lqr_flies_each_maneuver_from_a_perturbed_start(failed, variant, rate_off):
    """On a continuous plant (scipy's integrator, the continuous asymmetric motor), the command held
    over each tick, starting from the maneuver's start 1 N off on every working motor and 3 deg off in
    attitude: the vehicle stays within the maneuver's excursion + 5 cm and ends at its attitude, at
    rest. With the body rates also 0.9 MANEUVER_START_RATE_RADPS off (the most a maneuver is started
    with, as an EKF's detection one tick late gives), it ends within the recovery hold's band (15 deg) with half the rate error or less, within the issue's bound."""
    m = LIBRARY.get(failed, variant)
    assert m is not None
    rng = np.random.default_rng(1)
    u = m.thrust[0].copy()
    u[m.working] = np.clip(u[m.working] + rng.choice([-1.0, 1.0], len(m.working)), 0, V.thrust_max[m.working])
    tilt = Rotation.from_rotvec(np.radians(3.0) * np.array([0.6, 0.8, 0.0]))
    rate = m.angular_velocity[0] + rate_off * np.array([0.0, 0.6, -0.8])
    R0 = Rotation.from_matrix(m.attitude[0]) * tilt
    x = np.concatenate([m.position[0], m.velocity[0], R0.as_quat(), rate, u])
    start = StateEstimate(0, m.position[0], m.velocity[0], m.attitude[0], m.angular_velocity[0], m.thrust[0])
    tracker = ManeuverTracker(m, 0, start)
    worst = 0.0
    for j in range(m.ticks):
        R = Rotation.from_quat(x[6:10] / np.linalg.norm(x[6:10])).as_matrix()
        state = StateEstimate(j, x[0:3], x[3:6], R, x[10:13], x[13:])
        command = np.clip(tracker.command(j, state), V.thrust_min, V.thrust_max)
        command[list(failed)] = 0.0

        def plant(t, y):
            return np.concatenate([_rigid_body(t, y[:13], lambda s: y[13:]), _motor_rate(y[13:], command)])
        x = solve_ivp(plant, (0, m.dt), x, rtol=1e-8, atol=1e-9).y[:, -1]
        worst = max(worst, np.linalg.norm(x[0:3]))
    R = Rotation.from_quat(x[6:10] / np.linalg.norm(x[6:10])).as_matrix()
    assert worst < (m.excursion + 0.05 if rate_off == 0.0 else ISSUE_BOUND_M.get(failed, 0.5))
    # at its end: tight from a near start; from the far one within the recovery hold's band, with
    # less body-rate error left than it started with (the hold takes it from there)
    angle, rate, speed = (3.0, 0.3, 0.1) if rate_off == 0.0 else (np.degrees(HELD_ATTITUDE_RAD), 0.5 * rate_off, 0.3)
    assert np.degrees(np.arccos(np.clip((R.T @ E3) @ (m.final_attitude.T @ E3), -1, 1))) < angle
    assert np.linalg.norm(x[10:13]) < rate and np.linalg.norm(x[3:6]) < speed


def test_the_tracker_places_the_maneuver_at_the_vehicles_position_and_heading():
    """A level hover at any position and heading is the same start: the reference is the maneuver's
    moved there, and on it the command is the maneuver's exactly."""
    m = LIBRARY.get((2,))
    H = Rotation.from_euler("z", 60, degrees=True).as_matrix()
    origin = np.array([1.0, -2.0, 3.0])
    tracker = ManeuverTracker(m, 100, StateEstimate(100, origin, np.zeros(3), H, np.zeros(3), m.thrust[0]))
    j = 200
    ref = tracker.reference(100 + j)
    assert np.allclose(ref.position, origin + H @ m.position[j]) and np.allclose(ref.attitude, H @ m.attitude[j])
    on = StateEstimate(100 + j, ref.position, H @ m.velocity[j], ref.attitude, m.angular_velocity[j], m.thrust[j])
    assert np.allclose(tracker.command(100 + j, on), m.command[j])
    assert tracker.command(100 + m.ticks, on) is None


def test_a_changed_vehicle_does_not_fly_the_stored_maneuvers():
    """The key holds what the maneuvers depend on: another mass finds none, and says how to design them."""
    import tomllib
    from flightstack.vehicle.params import DEFAULT_VEHICLE
    data = tomllib.loads(DEFAULT_VEHICLE.read_text())
    data["rigid_body"]["mass"] = 3.3
    heavier = parse_vehicle(data, source=str(DEFAULT_VEHICLE))
    library, note = ManeuverLibrary.for_vehicle(heavier)
    assert library is None and "python -m sitl maneuvers" in note
    assert ManeuverLibrary.for_vehicle(V)[0] is not None


def test_a_maneuver_command_keeps_the_bounds_and_a_bad_one_is_rejected():
    stage = AllocatorStage(V)
    wrench = WrenchRequest(np.array([0, 0, V.mass * V.gravity]), np.zeros(3), V.hover_wrench_body(), np.zeros(3))
    allocated = stage.update(0, wrench)
    high = np.full(V.rotor_count, 2 * V.thrust_max[0])
    command = stage.maneuver_command(1, wrench, high, allocated)
    assert np.all(command.thrust == V.thrust_max) and command.status == AllocationStatus.SATURATED
    assert command.source == AllocationSource.MANEUVER
    bad = stage.maneuver_command(2, wrench, np.full(V.rotor_count, np.nan), allocated)
    assert bad is allocated and stage.status_counts[AllocationStatus.INPUT_REJECTED] == 1


@pytest.mark.skipif(importlib.util.find_spec("casadi") is None, reason="needs the '.[ocp]' extra (CasADi)")
def test_the_optimizer_finds_the_stored_turn_again():
    """Designing motor 5's maneuver again gives the stored excursion and end attitude."""
    from flightstack.health.maneuver_design import solve_turn
    stored = LIBRARY.get((4,))
    up = RecoveryAttitudes(V).choose((4,), np.eye(3)).up_body
    turn, _ = solve_turn(V, (4,), level_hover_thrust(V), up)
    again = sample(V, turn)
    assert abs(again.excursion - stored.excursion) < 2e-3
    assert np.degrees(np.linalg.norm(Rotation.from_matrix(again.final_attitude.T @ stored.final_attitude).as_rotvec())) < 1.0
