"""The rate loop after a motor failure: the vehicle file's [failure_rate_loop] gains have the phase
margin their design states (an independent discrete-time loop built from scipy's filter design and
polynomial products), and the controller flies them in failure mode only."""

import numpy as np
import pytest
from scipy import signal

from flightstack.control.controller import Controller
from flightstack.messages import Reference, StateEstimate
from flightstack.model.equations import attitude_torque, so3_exp

#: the design's phase margin [deg] (tools/tune_rate_loop.py, FAILURE_PHASE_MARGIN_DEG)
DESIGN_PM_DEG = 30.0


def _phase_margin(J: float, dt: float, tau_rise: float, tau_fall: float, k_R: float, k_w: float,
                  cutoff_hz: float) -> float:
    """PM [deg] of one axis's loop with the half-rising, half-falling motor, polynomials in z:
    motor a z / (z - 1 + a) (a = dt / tau), rate (dt / J) / (z - 1), angle by the trapezoid,
    the gyro low-pass scipy's 2nd-order Butterworth (none at cutoff 0)."""
    P = np.polynomial.polynomial          # ascending powers of z
    rate_num, rate_den = np.array([dt / J]), np.array([-1.0, 1.0])
    angle_num, angle_den = P.polymul(rate_num, [dt / 2, dt / 2]), P.polymul(rate_den, [-1.0, 1.0])
    if cutoff_hz > 0.0:
        b, a = signal.butter(2, cutoff_hz, fs=1.0 / dt)
        f_num, f_den = b[::-1], a[::-1]
    else:
        f_num, f_den = np.array([1.0]), np.array([1.0])
    w = np.logspace(-1.0, np.log10(0.999 * np.pi / dt), 200000)
    z = np.exp(1j * w * dt)
    ev = lambda num, den: P.polyval(z, num) / P.polyval(z, den)  # noqa: E731
    motor = sum(0.5 * ev([0.0, dt / tau], [dt / tau - 1.0, 1.0]) for tau in (tau_rise, tau_fall))
    L = (k_R * ev(angle_num, angle_den) + k_w * ev(P.polymul(f_num, rate_num), P.polymul(f_den, rate_den))) * motor
    i = np.nonzero(np.abs(L) >= 1.0)[0][-1]            # the highest crossover
    return float((np.degrees(np.angle(L[i])) + 360.0) % 360.0 - 180.0)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_failure_gains_have_the_design_phase_margin(vehicle, axis):
    """Each loop's failure gains: a phase margin of at least 30 deg (within the gains' rounding), and
    where the loop's own gains have less, scaled to just that (not further: the loop stays as stiff
    as the margin allows). The paper's x, y loop has about 18 deg, so its gains are scaled."""
    J = vehicle.inertia[axis, axis]
    for gains, failure, cutoff in ((vehicle.gains, vehicle.failure_gains, 0.0),
                                   (vehicle.filtered_gains, vehicle.filtered_failure_gains,
                                    vehicle.filtered_gyro_cutoff_hz)):
        args = (J, vehicle.dt, vehicle.tau_rise, vehicle.tau_fall)
        own = _phase_margin(*args, gains.attitude_p[axis], gains.attitude_d[axis], cutoff)
        pm = _phase_margin(*args, failure.attitude_p[axis], failure.attitude_d[axis], cutoff)
        assert failure.attitude_d[axis] == pytest.approx(0.5 * failure.attitude_p[axis], abs=0.01)
        if own >= DESIGN_PM_DEG:
            assert failure.attitude_p[axis] == gains.attitude_p[axis] and failure.attitude_d[axis] == gains.attitude_d[axis]
        else:
            assert DESIGN_PM_DEG - 0.3 <= pm <= DESIGN_PM_DEG + 0.3
    if axis < 2:
        assert _phase_margin(J, vehicle.dt, vehicle.tau_rise, vehicle.tau_fall, vehicle.gains.attitude_p[axis],
                             vehicle.gains.attitude_d[axis], 0.0) < 20.0


def test_controller_flies_the_failure_gains_in_failure_mode_only(vehicle):
    """The torque for an attitude and rate error is the attitude law's with the failure gains in
    failure mode, with the vehicle's gains before and after; the position force is the same in both."""
    controller = Controller(vehicle)
    R = so3_exp(np.array([0.2, -0.1, 0.05]))
    w = np.array([0.3, -0.2, 0.1])
    estimate = StateEstimate(0, np.array([0.1, 0.0, 2.9]), np.zeros(3), R, w, np.zeros(vehicle.rotor_count))
    reference = Reference(np.array([0.0, 0.0, 3.0]), np.zeros(3), np.zeros(3), np.eye(3), np.zeros(3), np.zeros(3))

    def expected(gains):
        return attitude_torque(R, w, np.eye(3), np.zeros(3), np.zeros(3), vehicle.inertia, gains.attitude_p,
                               gains.attitude_d)

    def update(failure_mode: bool):
        controller.reset()                   # the same integrator each time
        controller.set_failure_mode(failure_mode)
        return controller.update(estimate, reference)

    before, failed, after = update(False), update(True), update(False)
    assert np.allclose(before.torque_body, expected(vehicle.gains), atol=1e-12)
    assert np.allclose(failed.torque_body, expected(vehicle.failure_gains), atol=1e-12)
    assert np.allclose(after.torque_body, before.torque_body, atol=1e-12)
    assert not np.allclose(failed.torque_body, before.torque_body, atol=1e-3)
    assert np.array_equal(failed.force_world, before.force_world)
