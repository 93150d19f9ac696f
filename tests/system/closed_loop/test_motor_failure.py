"""Motor failures (issue 14): the plant's motor stops, the flight stack learns of it (told or from the
observer residual), every allocator pins the motor at 0, and a failure the vehicle cannot fly with
ends in an emergency landing. Checked against independent answers: the rigid-body equations by
hand, scipy's LP and linear-system responses, pymavlink over real UDP."""

from __future__ import annotations

import struct
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as ML
from scipy import optimize, signal

from flightstack.allocation import MBNOAllocator
from flightstack.health.failures import DetectionMode, FailureSettings, FailureSource
from flightstack.messages import AllocationSource, AllocationStatus, WrenchRequest
from sitl import cli
from sitl.failures import FailureEvent
from sitl.plant import Plant, PlantState
from sitl.runner import run_scenario

DT = 0.002
FAIL_MOTOR = 0          # 0-based: motor 1, 8.5 N in the level hover, survivable (two neighbours are not)
FAIL_T = 1.0            # s


# --- plant ----------------------------------------------------------------------------------------
def test_the_plants_failed_motor_makes_no_thrust(vehicle):
    """Flight-stack independent: one step of the plant with motor 3 failed moves the body as the
    other seven's thrust does, by the rigid-body equations written out here."""
    u = np.full(vehicle.rotor_count, 20.0)
    plant = Plant(vehicle, PlantState(np.zeros(3), np.zeros(3), np.eye(3), np.zeros(3), u.copy()))
    plant.fail_motor(2)
    plant.step(np.full(vehicle.rotor_count, vehicle.thrust_max[0]))        # commanded full thrust
    assert plant.state.motor_thrust[2] == 0.0
    expected_act = u + DT / vehicle.tau_rise * (vehicle.thrust_max[0] - u)    # Euler motor rise
    expected_act[2] = 0.0
    np.testing.assert_allclose(plant.state.motor_thrust, expected_act, rtol=1e-12)
    force = vehicle.allocation_matrix[:3] @ expected_act
    dv = DT * (force / vehicle.mass - np.array([0.0, 0.0, vehicle.gravity]))   # R = I at the start
    np.testing.assert_allclose(plant.state.velocity, dv, rtol=1e-12, atol=1e-15)
    for _ in range(100):                                       # stays off, whatever it is commanded
        plant.step(np.full(vehicle.rotor_count, vehicle.thrust_max[0]))
        assert plant.state.motor_thrust[2] == 0.0
    plant.restore_motor(2)
    plant.step(np.full(vehicle.rotor_count, vehicle.thrust_max[0]))
    assert plant.state.motor_thrust[2] == pytest.approx(DT / vehicle.tau_rise * vehicle.thrust_max[0])


# --- hover with one motor off ---------------------------------------------------------------------
def hover_deviation_bound(vehicle) -> float:
    """Upper bound on the position error of the hover after motor 1 stops.

    The force the motors owe is at most the lost motor's force |a_f,1| u_1 plus the force of the
    redistribution the rising motors still owe, |A_f,rising du_rising| (falling motors follow in
    tau_fall = 21 ms, the rising ones in tau_rise = 150 ms; du is the least-change redistribution, an
    LP solved by scipy). Held in full for 3 tau_rise (95 % of the rise) and then gone, it drives the
    position PID as the linear system m s^3 + K_d s^2 + K_p s + K_i (the force is commanded in the
    world frame from the measured attitude, so the attitude transient does not misdirect it; the
    OmniOcta makes force and torque independently). The bound is that system's peak response."""
    A, n, m = vehicle.allocation_matrix, vehicle.rotor_count, vehicle.mass
    w = vehicle.hover_wrench_body()
    u_old = MBNOAllocator(vehicle).allocate(w).thrust
    # min sum |du| s.t. A (u_old + du) = w, u_old + du in bounds, motor 1 at 0: du = p - q, p, q >= 0.
    bounds = [(0.0, None)] * (2 * n)
    A_eq = np.hstack([A, -A])
    lo, hi = vehicle.thrust_min - u_old, vehicle.thrust_max - u_old
    lo[FAIL_MOTOR] = hi[FAIL_MOTOR] = -u_old[FAIL_MOTOR]
    A_ub = np.vstack([np.hstack([np.eye(n), -np.eye(n)]), np.hstack([-np.eye(n), np.eye(n)])])
    lp = optimize.linprog(np.ones(2 * n), A_ub=A_ub, b_ub=np.concatenate([hi, -lo]), A_eq=A_eq,
                          b_eq=w - A @ u_old, bounds=bounds)
    assert lp.status == 0, "motor 1 off must be feasible in the level hover"
    du = lp.x[:n] - lp.x[n:]
    rising = du > 1e-9
    rising[FAIL_MOTOR] = False
    deficit = (np.linalg.norm(A[:3, FAIL_MOTOR]) * u_old[FAIL_MOTOR]
               + np.linalg.norm(A[:3, rising] @ du[rising]))
    g = vehicle.gains
    t = np.linspace(0.0, 4.0, 4001)
    pid = signal.lti([1.0, 0.0], [m, g.position_d[0], g.position_p[0], g.position_i[0]])
    _, x, _ = signal.lsim(pid, deficit * (t < 3.0 * vehicle.tau_rise), t)
    return float(np.max(np.abs(x)))


@pytest.fixture(scope="module")
def bound(vehicle):
    b = hover_deviation_bound(vehicle)
    assert 0.05 < b < 0.3          # ~0.15 m for the OmniOcta; not knowing the failure costs 0.59 m
    return b


def _hover_with_failure(allocator: str, **failure_settings):
    return run_scenario("hover", allocator, duration=4.0, fail_motor=[FailureEvent(FAIL_MOTOR, FAIL_T)],
                        failure=FailureSettings(**failure_settings))


def _check_hover(result, vehicle, bound, known_tick: int) -> None:
    log = result.log
    u = log["u_cmd"]
    assert np.all(np.isfinite(u)) and np.all(u >= vehicle.thrust_min) and np.all(u <= vehicle.thrust_max)
    # exactly zero from the tick the failure is known, on every tick after
    assert np.all(u[known_tick:, FAIL_MOTOR] == 0.0)
    assert np.all(log["u_act"][int(FAIL_T / DT) + 1:, FAIL_MOTOR] == 0.0)      # the plant's motor
    after = log["t"] >= FAIL_T
    err = np.linalg.norm(log["ref_position"] - log["position"], axis=1)
    assert err[after].max() < bound
    assert err[-1] < 0.02                                     # and it comes back
    # where the allocator says the wrench is made, the seven healthy motors make the request
    healthy = np.arange(vehicle.rotor_count) != FAIL_MOTOR
    known = np.arange(log["t"].size) >= known_tick
    made = known & np.isin(log["alloc_status"], (AllocationStatus.OK, AllocationStatus.MARGIN_RELAXED))
    assert made.sum() > 0.8 * after.sum()
    produced = u[made][:, healthy] @ vehicle.allocation_matrix[:, healthy].T
    np.testing.assert_allclose(produced, log["wrench_request"][made], atol=1e-6)
    m = result.metrics
    assert m["failure_motor"] == FAIL_MOTOR + 1 and m["failure_t_s"] == pytest.approx(FAIL_T)
    assert m["pos_err_after_failure_max_m"] == pytest.approx(err[after].max())
    assert m["time_to_recover_s"] is not None and m["emergency_t_s"] is None


@pytest.mark.parametrize("allocator", ["mbno", "cilqr"])
def test_hover_with_one_motor_off_holds_position(allocator, vehicle, bound):
    result = _hover_with_failure(allocator)
    _check_hover(result, vehicle, bound, known_tick=int(FAIL_T / DT))
    if allocator == "cilqr":
        # the planner kept planning with the motor pinned (its plans ran most ticks after the failure)
        after = result.log["t"] >= FAIL_T + 0.1
        assert np.mean(result.log["alloc_source"][after] == AllocationSource.PLAN) > 0.5


def test_a_known_failure_after_a_detection_delay(vehicle, bound):
    delay = 25                                                # ticks (FD_KNOWN_DELAY)
    result = _hover_with_failure("mbno", known_delay_ticks=delay)
    k = int(FAIL_T / DT)
    assert result.log["u_cmd"][k + delay - 1, FAIL_MOTOR] > 0.0            # not known yet: still commanded
    _check_hover(result, vehicle, bound, known_tick=k + delay)
    assert result.metrics["failure_detection_delay_s"] == pytest.approx(delay * DT)


# --- detection from the residual ------------------------------------------------------------------
def test_the_residual_detector_isolates_the_failed_motor(vehicle, bound):
    """Detected within FD_MOT_TTRI + 2 filter time constants + 2 ticks: the residual shows one tick
    after the failure (the estimate after the first step without the motor); the low-passed residual
    (tau 10 ms) passes the 2 N threshold of an 8.5 N loss after 0.27 tau and is 86 % of it after
    2 tau, well inside the fit tolerance; then it must persist FD_MOT_TTRI."""
    settings = FailureSettings(mode=DetectionMode.RESIDUAL)
    result = _hover_with_failure("mbno", mode=DetectionMode.RESIDUAL)
    failures = result.flight_stack.health.failures
    assert [f.motor for f in failures] == [FAIL_MOTOR] and failures[0].source == FailureSource.DETECTED
    delay = failures[0].tick * DT - FAIL_T
    assert 0.0 < delay <= settings.residual_persistence + 2 * settings.residual_filter_tau + 2 * DT
    assert result.metrics["failure_detection_delay_s"] == pytest.approx(delay)
    _check_hover(result, vehicle, bound + 0.05, known_tick=failures[0].tick)   # + the detection time's drift


def test_no_false_detection_in_the_fault_free_paper_maneuver():
    """The paper's maneuver (turn about y, the motors through zero) for 30 s without a failure."""
    result = run_scenario("paper", "mbno", duration=30.0, failure=FailureSettings(mode=DetectionMode.RESIDUAL))
    assert result.flight_stack.health.failures == []
    assert "failure_t_s" not in result.metrics


# --- the unsurvivable failure ---------------------------------------------------------------------
def test_two_adjacent_motors_off_end_in_an_emergency_landing(vehicle):
    """Motors 2 and 3 off in the level hover: no thrusts of the other six make the hover wrench at
    any attitude, so the recovery descends at once and, after FD_UNALLOC_T, the monitor reports the
    emergency."""
    settings = FailureSettings()
    events = [FailureEvent(1, FAIL_T), FailureEvent(2, FAIL_T)]
    result = run_scenario("hover", "mbno", duration=4.0, fail_motor=events, failure=settings)
    health = result.flight_stack.health
    log = result.log
    u = log["u_cmd"]
    assert np.all(np.isfinite(u)) and np.all(u >= 0.0) and np.all(u <= vehicle.thrust_max)
    for name in ("position", "velocity", "attitude", "angular_velocity", "wrench_request"):
        assert np.all(np.isfinite(log[name])), name
    k = int(FAIL_T / DT)
    assert np.all(u[k:, 1:3] == 0.0)
    assert health.emergency_tick is not None
    assert health.emergency_tick * DT - FAIL_T == pytest.approx(settings.unallocated_time, abs=2 * DT)
    assert health.emergency_reason == "Motor 2,3 failed: wrench not achievable, landing"
    # no attitude hovers with 2 and 3 off (docs/capability.md), so the recovery descends at once
    # with the most lift: the reference leaves 3 m from the failure on, and keeps going down
    ref_z = log["ref_position"][:, 2]
    e = health.emergency_tick
    assert ref_z[k - 1] == pytest.approx(3.0) and ref_z[k + 50] < 3.0 and ref_z[-1] < ref_z[e] - 0.1
    assert result.flight_stack.setpoint_source.descending
    assert result.metrics["emergency_t_s"] == pytest.approx(e * DT)


def test_a_held_command_obeys_the_failed_motors_bounds(vehicle):
    """A rejected (non-finite) request holds the previous command: never the failed motor's old value."""
    from flightstack.allocation.stage import AllocatorStage
    stage = AllocatorStage(vehicle)
    assert stage.last_command.thrust[FAIL_MOTOR] > 0.0
    u_min, u_max = vehicle.thrust_min.copy(), vehicle.thrust_max.copy()
    u_min[FAIL_MOTOR] = u_max[FAIL_MOTOR] = 0.0
    stage.set_actuator_bounds(u_min, u_max)
    bad = WrenchRequest(np.zeros(3), np.zeros(3), np.full(6, np.nan), np.zeros(3))
    command = stage.update(0, bad)
    assert command.status == AllocationStatus.INPUT_REJECTED and command.thrust[FAIL_MOTOR] == 0.0


# --- scenario files and the command line ---------------------------------------------------------
def test_a_scenario_file_sets_the_failure_and_the_command_line_overrides_it(tmp_path, monkeypatch):
    path = tmp_path / "fail.toml"
    path.write_text('[scenario]\nbase = "hover"\nduration = 2.0\nestimator = "truth"\nwind = "none"\n'
                    'fail_motor = ["3@1.5"]\nfailure_detection = "residual"\n')
    seen = {}
    monkeypatch.setattr("sitl.cli.run.run_scenario", lambda scenario, allocator, **kw: seen.update(kw, scenario=scenario)
                        or (_ for _ in ()).throw(SystemExit(0)))
    with pytest.raises(SystemExit):
        cli.main(["run", "--quiet", "--scenario", str(path)])
    assert [(e.motor, e.time) for e in seen["fail_motor"]] == [(2, 1.5)]
    assert seen["failure"].mode == DetectionMode.RESIDUAL and seen["scenario"].duration == 2.0
    with pytest.raises(SystemExit):
        cli.main(["run", "--quiet", "--scenario", str(path), "--fail-motor", "5@0.5", "--failure-detection", "known"])
    assert [(e.motor, e.time) for e in seen["fail_motor"]] == [(4, 0.5)]
    assert seen["failure"].mode == DetectionMode.KNOWN


@pytest.mark.parametrize("body, words", [
    ('[scenario]\nbase = "hover"\nmotor = 3\n', "unknown key 'motor'"),
    ('[scenario]\nbase = "nowhere"\n', "base 'nowhere'"),
    ('[scenario]\nfail_motor = ["0@1"]\n', "--fail-motor"),
    ('[scenario]\nfail_motor = ["3@-1"]\n', "--fail-motor"),
    ('[scenario]\nduration = -1\n', "duration"),
    ('[scenario]\nfailure_detection = "maybe"\n', "failure_detection"),
    ('not toml [', "not TOML"),
])
def test_a_bad_scenario_file_is_one_line_exit_2(tmp_path, capsys, body, words, monkeypatch):
    monkeypatch.setattr("sitl.cli.run.run_scenario", lambda *a, **k: pytest.fail("must not run"))
    path = tmp_path / "bad.toml"
    path.write_text(body)
    assert cli.main(["run", "--quiet", "--scenario", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert words in err and "\n" not in err


# --- over MAVLink ---------------------------------------------------------------------------------
def _set_int_param(gcs, name: bytes, value: int):
    wire = struct.unpack("<f", struct.pack("<i", value))[0]
    gcs.mav.param_set_send(1, 1, name, wire, ML.MAV_PARAM_TYPE_INT32)


@pytest.mark.parametrize("bridge", ["thread", "process"])
def test_inject_failure_over_mavlink(tmp_path, bridge):
    """pymavlink over real UDP: DENIED with a STATUSTEXT while SYS_FAILURE_EN is 0; after PARAM_SET 1,
    motor 1 off is ACCEPTED, ACTUATOR_OUTPUT_STATUS shows it at 0, SYS_STATUS clears the motor
    outputs' health and the vehicle keeps its altitude; then motors 2 and 3 off: the emergency's
    STATUSTEXT, the land mode, and every output finite and in bounds."""
    from mavlink_helpers import latest, sim_wait, start_sitl, wait
    from mavlink_bridge.client import command

    server, gcs = start_sitl(tmp_path, speed=2.0, bridge=bridge)
    try:
        wait(gcs, "HEARTBEAT")
        inject = ML.MAV_CMD_INJECT_FAILURE
        motor = ML.FAILURE_UNIT_SYSTEM_MOTOR
        ack = command(gcs, inject, motor, ML.FAILURE_TYPE_OFF, 1)
        assert ack.result == ML.MAV_RESULT_DENIED
        wait(gcs, "STATUSTEXT", lambda m: "Failure injection disabled" in m.text)
        _set_int_param(gcs, b"SYS_FAILURE_EN", 1)
        wait(gcs, "PARAM_VALUE", lambda m: m.param_id == "SYS_FAILURE_EN")
        assert server.commander.failure_injection_enabled
        assert command(gcs, inject, ML.FAILURE_UNIT_SENSOR_GPS, ML.FAILURE_TYPE_OFF, 1).result == ML.MAV_RESULT_UNSUPPORTED
        assert command(gcs, inject, motor, ML.FAILURE_TYPE_OFF, 9).result == ML.MAV_RESULT_DENIED

        assert command(gcs, ML.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == ML.MAV_RESULT_ACCEPTED
        assert command(gcs, ML.MAV_CMD_NAV_TAKEOFF, *[float("nan")] * 7).result == ML.MAV_RESULT_ACCEPTED
        sim_wait(server, 6.0)
        z_before = latest(gcs, "LOCAL_POSITION_NED").z
        assert z_before < -2.0
        sys_status = latest(gcs, "SYS_STATUS")
        assert sys_status.onboard_control_sensors_health & ML.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS

        assert command(gcs, inject, motor, ML.FAILURE_TYPE_OFF, 1).result == ML.MAV_RESULT_ACCEPTED
        sim_wait(server, 0.2)
        outputs = latest(gcs, "ACTUATOR_OUTPUT_STATUS")
        assert outputs.actuator[0] == 0.0 and max(outputs.actuator[1:8]) > 0.0
        health = latest(gcs, "SYS_STATUS", timeout=3.0).onboard_control_sensors_health
        assert not health & ML.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
        sim_wait(server, 3.0)
        assert abs(latest(gcs, "LOCAL_POSITION_NED").z - z_before) < 0.2      # still flying, same height
        assert server.stack.health.emergency_tick is None

        assert command(gcs, inject, motor, ML.FAILURE_TYPE_OFF, 2).result == ML.MAV_RESULT_ACCEPTED
        assert command(gcs, inject, motor, ML.FAILURE_TYPE_OFF, 3).result == ML.MAV_RESULT_ACCEPTED
        text = wait(gcs, "STATUSTEXT", lambda m: "not achievable" in m.text, timeout=10.0).text
        assert text == "Motor 1,2,3 failed: wrench not achievable, landing"
        deadline = time.monotonic() + 5.0
        while server.commander.mode.value != "AUTO.LAND" and time.monotonic() < deadline:
            time.sleep(0.05)
        assert server.commander.mode.value == "AUTO.LAND"
        for _ in range(10):
            u = server.telemetry().thrust_command
            assert np.all(np.isfinite(u)) and np.all(u >= 0.0) and np.all(u <= server.vehicle.thrust_max)
            assert u[0] == u[1] == u[2] == 0.0
            time.sleep(0.02)
    finally:
        server.stop()
        gcs.close()


def test_the_monitor_knows_after_its_delay_and_restores(vehicle):
    """Known mode: bounds [0, 0] exactly at tick + FD_KNOWN_DELAY, back to the vehicle's after a
    restore; residual mode ignores the injection's word (the detector has to find it)."""
    from flightstack.health.failures import MotorFailureMonitor
    from flightstack.messages import StateEstimate
    est = [StateEstimate(k, np.zeros(3), np.zeros(3), np.eye(3), np.zeros(3), np.zeros(vehicle.rotor_count))
           for k in range(12)]
    messages = []
    monitor = MotorFailureMonitor(vehicle, FailureSettings(known_delay_ticks=3), report=messages.append)
    monitor.notify_failure(4, 2)
    assert [monitor.before_allocation(k, est[k]) for k in range(5)] == [None] * 5
    change = monitor.before_allocation(5, est[5])
    assert change.u_max[4] == change.u_min[4] == 0.0 and np.all(change.u_max[np.arange(8) != 4] == vehicle.thrust_max[0])
    assert monitor.failed_mask == 1 << 4 and messages == ["Motor 5 failure reported: motor off, allocating with the others"]
    monitor.notify_restored(4)
    change = monitor.before_allocation(6, est[6])
    np.testing.assert_array_equal(change.u_max, vehicle.thrust_max)
    assert monitor.failed_mask == 0
    with pytest.raises(ValueError):
        monitor.notify_failure(8, 7)
    residual = MotorFailureMonitor(vehicle, FailureSettings(mode=DetectionMode.RESIDUAL))
    residual.notify_failure(4, 0)
    assert all(residual.before_allocation(k, est[k]) is None for k in range(12))
