"""The feasible-attitude recovery in flight: hover with each motor failing (the issue's position bound,
no ground contact), flying the stored recovery maneuver where level hover is lost and the shaped
turn with FD_REC_MAN 0, and the touchdown speed against the plant's own contact event."""

import numpy as np
import pytest

from flightstack.health.recovery import RecoveryAttitudes, RecoverySettings
from flightstack.messages import AllocationSource
from flightstack.model.equations import attitude_torque
from flightstack.vehicle.params import load_vehicle
from sitl.failures import FailureEvent
from sitl.runner import run_scenario
from repo import TOOLS


def test_touchdown_speed_is_the_plants_contact_event():
    """Motors 2 and 3 off in hover: no attitude hovers, so the vehicle descends with the most lift and
    touches down. The metric is the plant's contact event, and the log agrees: airborne at the
    contact tick, on the ground at the next, with the logged vertical speed within one step of
    the most acceleration of the contact speed."""
    v = load_vehicle()
    result = run_scenario("hover", "mbno", duration=6.0, fail_motor=[FailureEvent(1, 0.5), FailureEvent(2, 0.5)])
    contacts = result.plant.contacts
    m = result.metrics
    assert contacts, "the vehicle never touched down"
    first = contacts[0]
    assert m["touchdown_speed_mps"] == pytest.approx(first.vertical_speed)
    assert m["touchdown_t_s"] == pytest.approx((first.step + 1) * v.dt)
    z = result.log["position"][:, 2]
    vz = result.log["velocity"][:, 2]
    k = first.step
    assert z[k] > 0.0 and z[k + 1] == 0.0 and np.all(z[:k + 1] > 0.0)
    a_max = v.gravity + np.sum(v.thrust_max) / v.mass
    assert abs(-vz[k] - first.vertical_speed) <= a_max * v.dt
    assert m["min_altitude_after_failure_m"] == 0.0
    assert any("no attitude hovers" in text for text in result.flight_stack.setpoint_source.reports)


# On the shaped turn (FD_REC_MAN 0): the torque asked is then what is flown. A maneuver sends its own
# command; the gains are switched for the hold after it all the same (``failure_mode``).
@pytest.mark.parametrize("failed, recovery, flies", [
    ((6,), RecoverySettings(failure_gains=True, maneuvers=False), True),   # motor 7: hover at (0, 50) deg
    ((6,), RecoverySettings(failure_gains=True), True),                    # the maneuver first
    ((6,), RecoverySettings(maneuvers=False), False),                      # FD_REC_GAINS 0, the default
    ((6,), RecoverySettings(enabled=False, failure_gains=True), False),    # FD_REC_EN 0: no recovery, no failure gains
    ((1, 2), RecoverySettings(failure_gains=True), False),  # 2 + 3: no attitude hovers, the descent keeps its gains
])
def test_the_failure_gains_follow_the_recovery(failed, recovery, flies):
    """The attitude torque the controller asks after the failure is the law's with the failure gains
    exactly when the recovery flies them, and with the vehicle's otherwise (recomputed from the
    logged state and reference, the reference's angular acceleration from its logged rates)."""
    v = load_vehicle()
    result = run_scenario("hover", "mbno", duration=0.6, fail_motor=[FailureEvent(m, 0.2) for m in failed],
                          recovery=recovery)
    log = result.log
    assert result.flight_stack.controller.failure_mode is flies
    gains = v.failure_gains if flies else v.gains
    if recovery.maneuvers and result.flight_stack.setpoint_source.maneuver is not None:
        return                                  # still flying its maneuver: the torque asked is not sent
    k = int(0.5 / v.dt)
    dw_ref = (log["ref_angular_vel"][k + 1] - log["ref_angular_vel"][k - 1]) / (2 * v.dt)
    torque = attitude_torque(log["attitude"][k], log["angular_velocity"][k], log["ref_attitude"][k],
                             log["ref_angular_vel"][k], dw_ref, v.inertia, gains.attitude_p, gains.attitude_d)
    assert np.allclose(log["wrench_request"][k][3:], torque, atol=0.05 + 0.01 * np.abs(torque).max())


# --- closed loop: hover at 3 m, the failure at 1 s, told at once ----------------------------------
RECOVERY_FAIL_T = 1.0


RECOVERY_DURATION = 8.0


def _quasi_static_excursion(v, failed):
    """tools/recovery_excursion.py's estimate for a turn on the shaped profile with zero torque."""
    import sys
    sys.path.insert(0, str(TOOLS))
    import recovery_excursion
    return recovery_excursion.excursion(v, failed, RecoveryAttitudes(v))["zero_torque"]["excursion_m"]


NOT_YET = {
    # the shaped turn (FD_REC_MAN 0) is what a failure away from level hover gets
    ((2,), False): "motor 3: the shaped 90 deg turn to a 76 deg tilt costs metres and the vehicle comes down "
                   "(docs/failures.md); the maneuver holds it",
}
#: the issue's bound on a single failure's position error after it [m]: 1.5 m where the capability
#: analysis needs more than 45 deg of tilt (motors 3 and 6), 0.5 m for the others (the issue asks a
#: pair only to fly on: the quasi-static turn's excursion bounds it)
ISSUE_BOUND_M = {(2,): 1.5, (5,): 1.5}


def _issue_bound(failed: tuple[int, ...]) -> float:
    return ISSUE_BOUND_M.get(failed, 0.5) if len(failed) == 1 else np.inf


CASES = [((m,), True) for m in range(8)] + [((0, 4), True), ((2,), False), ((6,), False)]


@pytest.mark.parametrize("failed, maneuvers", [
    pytest.param(f, on, marks=pytest.mark.xfail(strict=True, reason=NOT_YET[(f, on)])) if (f, on) in NOT_YET
    else (f, on) for f, on in CASES])
def test_hover_recovers_at_a_feasible_attitude(failed, maneuvers):
    """Every single failure and the pair 1 + 5, with the stored maneuvers, and motors 3 and 7 with the
    shaped turn (FD_REC_MAN 0, with FD_REC_GAINS 1): no ground contact, at most 0.5 m of height lost (lift first), the
    vehicle ends at the recovery attitude (up direction within 15 deg), and the largest position
    error within the issue's bound for a single failure (0.5 m; 1.5 m for motors 3 and 6) and within
    the excursion of the quasi-static turn (the ideal turn on the shaped profile with zero torque;
    tools/recovery_excursion.py) where level hover is lost; where it is not, the wrench made on
    the last 0.5 s and 0.15 m (test_motor_failure's bound). Where level hover is lost and a
    maneuver is stored, the maneuver's command is what was sent, from the failure for its length."""
    v = load_vehicle()
    # the shaped turn with the failure gains (FD_REC_GAINS 1), which it needs in hover (docs/failures.md)
    result = run_scenario("hover", "mbno", duration=RECOVERY_DURATION,
                          fail_motor=[FailureEvent(m, RECOVERY_FAIL_T) for m in failed],
                          recovery=RecoverySettings(maneuvers=maneuvers, failure_gains=not maneuvers))
    m, log = result.metrics, result.log
    recovery = result.flight_stack.setpoint_source
    assert m["touchdown_speed_mps"] is None and not result.plant.contacts
    assert m["min_altitude_after_failure_m"] > 3.0 - 0.5
    u = log["u_cmd"]
    assert np.all(np.isfinite(u)) and np.all(u >= 0.0) and np.all(u <= v.thrust_max)
    k = int(RECOVERY_FAIL_T / v.dt)
    assert np.all(u[k:, list(failed)] == 0.0)
    if recovery.target is None:                  # level hover still flies: the setpoint's attitude
        end = log["t"] >= RECOVERY_DURATION - 0.5
        assert np.all(log["alloc_status"][end] == 0), "the wrench is not made at the end"
        assert m["pos_err_after_failure_max_m"] < 0.15
        return
    up_end = log["attitude"][-1][2]
    assert np.degrees(np.arccos(np.clip(up_end @ recovery.target.up_body, -1, 1))) < 15.0
    maneuver = recovery.maneuvers.get(failed) if maneuvers else None
    flown = log["alloc_source"][k:] == AllocationSource.MANEUVER
    if maneuver is None:
        assert not flown.any()
    else:
        assert flown[:maneuver.ticks].all() and not flown[maneuver.ticks:].any()
    assert m["pos_err_after_failure_max_m"] <= min(_issue_bound(failed), _quasi_static_excursion(v, failed))


def test_motor_3_found_by_the_detector_flies_the_detected_maneuver():
    """Motor 3 off in hover, found by the residual detector 30 ms later with the vehicle already
    turning at 6 rad/s: the detected variant's maneuver is flown from there (its start matches), and
    the issue's bound for a detected failure holds (1.5 + 0.3 m), with no ground contact. With the
    maneuvers off (the shaped turn) the same failure misses it by metres: the check can fail."""
    from flightstack.health.failures import DetectionMode, FailureSettings
    errors = {}
    for maneuvers in (True, False):
        result = run_scenario("hover", "mbno", duration=RECOVERY_DURATION, fail_motor=[FailureEvent(2, RECOVERY_FAIL_T)],
                              failure=FailureSettings(mode=DetectionMode.RESIDUAL),
                              recovery=RecoverySettings(maneuvers=maneuvers))
        m = result.metrics
        assert m["failure_detection_delay_s"] > 0.0
        errors[maneuvers] = m["pos_err_after_failure_max_m"]
        flown = result.log["alloc_source"] == AllocationSource.MANEUVER
        assert bool(flown.any()) is maneuvers
        if maneuvers:
            assert m["touchdown_speed_mps"] is None and not result.plant.contacts
    assert errors[True] <= 1.5 + 0.3 < errors[False]


def test_a_mid_turn_failure_lands_where_the_vehicle_is_with_its_attitude_held():
    """Motor 4 off at 20 s in the paper's turn (MBNO): the recovery attitude hovers but the position
    loop asks more than it makes, so the emergency lands. The landing's force is limited to the
    attitude's margin: from half a second after the emergency (23 deg off then) the vehicle stays
    within 15 deg of the recovery attitude's up direction all the way down, and touches down (the
    plant's contact) at the landing speed. Before the
    limit the best-effort allocation gave the torque up for the force: it tumbled and was still
    coming down at 45 s, 155 m away."""
    from flightstack.health.recovery import HELD_ATTITUDE_RAD
    from flightstack.params import default
    v = load_vehicle()
    result = run_scenario("paper", "mbno", duration=31.0, fail_motor=[FailureEvent(3, 20.0)])
    m, log = result.metrics, result.log
    recovery = result.flight_stack.setpoint_source
    assert m["emergency_t_s"] is not None and recovery.descending and recovery.target.hovers
    contacts = result.plant.contacts
    assert contacts, "the vehicle did not touch down"
    assert m["touchdown_speed_mps"] == pytest.approx(contacts[0].vertical_speed)
    assert m["touchdown_speed_mps"] <= 1.0
    assert m["touchdown_speed_mps"] == pytest.approx(default("MPC_LAND_SPEED"), abs=0.1)
    landing = slice(int((m["emergency_t_s"] + 0.5) / v.dt), contacts[0].step)
    up = log["attitude"][landing][:, 2, :]                     # R^T e3 per tick
    tilt = np.arccos(np.clip(up @ recovery.target.up_body, -1.0, 1.0))
    assert tilt.max() < HELD_ATTITUDE_RAD
    # what the CiLQR planner is shown is the landing flown: from the vehicle, down at the landing speed
    last = len(log["position"]) - 1
    rows = recovery.preview_source(last).rows(last, 20)
    np.testing.assert_allclose(rows[:, 3:6], np.tile([0.0, 0.0, -default("MPC_LAND_SPEED")], (20, 1)))
    np.testing.assert_allclose(np.diff(rows[:, 2]), -default("MPC_LAND_SPEED") * v.dt)
    np.testing.assert_allclose(rows[0, :2], log["position"][last, :2], atol=0.01)
