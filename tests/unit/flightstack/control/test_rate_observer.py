"""The rate observer (IMU_GYRO_OBS, flightstack/control/gyro_filter.py; docs/rate_filter.md): the rigid
body under the motors' torque, corrected towards the gyro. Against independent answers: the motion
of a rigid body integrated by scipy (no lag for the torque it models, where the low-pass lags), a
torque the model misses learned with no steady error, the gyro's path a second-order low-pass with
both poles where the cutoff puts them (scipy.signal's response of the observer's state space), a
bad sample predicted through, and in the closed loop the gyro noise out of the torque command with
the vehicle's own gains."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal
from scipy.integrate import solve_ivp

from flightstack.control.gyro_filter import GyroFilter, GyroFilterSettings, observer_gains
from flightstack.vehicle.params import load_vehicle

VEHICLE = load_vehicle()
FS = 1.0 / VEHICLE.dt
B_TAU = VEHICLE.allocation_matrix[3:]
J = VEHICLE.inertia


def _rigid_body(thrusts: np.ndarray, extra_torque: np.ndarray, w0: np.ndarray) -> np.ndarray:
    """The body rate at each tick (ticks + 1, 3) under thrust ``thrusts[k]`` held over step k and a
    constant ``extra_torque``: Euler's equations J dw/dt = tau - w x J w, integrated by scipy."""
    rates = [np.array(w0, float)]
    J_inv = np.linalg.inv(J)
    for f in thrusts:
        tau = B_TAU @ f + extra_torque
        sol = solve_ivp(lambda t, w: J_inv @ (tau - np.cross(w, J @ w)), (0.0, VEHICLE.dt), rates[-1],
                        rtol=1e-11, atol=1e-13)
        rates.append(sol.y[:, -1])
    return np.array(rates)


def _thrust_profile(ticks: int) -> np.ndarray:
    """Motor thrusts (ticks, 8) [N] around hover with sines of 1-12 Hz: a torque of up to ~1 N m."""
    t = np.arange(ticks) * VEHICLE.dt
    hover = VEHICLE.mass * VEHICLE.gravity / 8 * 1.6
    phases = np.linspace(0.0, np.pi, 8)
    frequencies = np.linspace(1.0, 12.0, 8)
    return hover + 2.0 * np.sin(2 * np.pi * frequencies[None, :] * t[:, None] + phases[None, :])


def _fly(settings: GyroFilterSettings, thrusts: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """The rate the stage hands on at each tick, the gyro the true rate, the thrust the one over the
    step that led to the sample."""
    f = GyroFilter(VEHICLE, settings)
    out = [f.filter(truth[0], np.zeros(8))]
    for k in range(1, len(truth)):
        out.append(f.filter(truth[k], thrusts[k - 1]))
    return np.array(out), f


def test_the_modelled_torque_reaches_the_rate_without_lag():
    """Noise-free gyro, the model's torque: the observer's rate is the rigid body's within the
    one-step Euler error; PX4's 40 Hz low-pass lags the same motion by more than 20 times that."""
    ticks = 1000
    thrusts = _thrust_profile(ticks)
    truth = _rigid_body(thrusts, np.zeros(3), np.array([0.2, -0.1, 0.05]))
    observed, f = _fly(GyroFilterSettings(observer_hz=5.0), thrusts, truth)
    low_passed, _ = _fly(GyroFilterSettings(cutoff_hz=40.0), thrusts, truth)
    observer_error = np.abs(observed - truth)[100:].max()
    lowpass_error = np.abs(low_passed - truth)[100:].max()
    swing = np.abs(truth).max()
    assert swing > 1.0                                  # the profile moves the body
    assert observer_error < 2e-3 * swing
    assert lowpass_error > 20 * observer_error
    assert np.abs(f._disturbance).max() < 0.01          # nothing is missing from the model


def test_a_torque_the_model_misses_is_learned_without_a_steady_error():
    """The plant has 0.3 N m on x and -0.2 on z that the model does not know (a thrust spread's
    torque): after 1 s (5 time constants of 5 Hz) the disturbance is that torque and the rate error
    is gone; a new cutoff (a PARAM_SET) goes on from there, with what was learned."""
    ticks = 1000
    thrusts = _thrust_profile(ticks)
    extra = np.array([0.3, 0.0, -0.2])
    truth = _rigid_body(thrusts, extra, np.zeros(3))
    observed, f = _fly(GyroFilterSettings(observer_hz=5.0), thrusts, truth[:-1])
    assert np.allclose(f._disturbance, extra, atol=0.01)
    assert np.abs(observed - truth[:-1])[-100:].max() < 2e-3
    f.settings.observer_hz = 10.0
    after = f.filter(truth[-1], thrusts[len(truth) - 2])
    assert f.observer_in_use == 10.0 and np.allclose(f._disturbance, extra, atol=0.01)
    assert np.abs(after - truth[-1]).max() < 2e-3


@pytest.mark.parametrize("observer_hz", [VEHICLE.filtered_observer_hz, 20.0])
def test_the_gyro_reaches_the_rate_through_the_observers_error_dynamics(observer_hz):
    """With no torque the stage is a linear filter of the gyro: its measured response is scipy's of
    the observer's state space x+ = (I - K H) F x + K y (F = [[1, 1], [0, 1]] in rate units,
    H = [1, 0], K = [k_w, k_d]), whose poles are both exp(-2 pi f_obs / fs)."""
    k_w, k_d = observer_gains(FS, observer_hz)
    F, H, K = np.array([[1.0, 1.0], [0.0, 1.0]]), np.array([[1.0, 0.0]]), np.array([[k_w], [k_d]])
    A = (np.eye(2) - K @ H) @ F
    assert np.allclose(np.linalg.eigvals(A), np.exp(-2 * np.pi * observer_hz / FS), atol=1e-6)
    system = signal.dlti(A, K, H @ A, H @ K, dt=1.0 / FS)
    for frequency in (0.5, observer_hz, 4 * observer_hz, 60.0):
        _, expected = signal.dfreqresp(system, w=[2 * np.pi * frequency / FS])
        measured = _sine_response(observer_hz, frequency)
        assert abs(measured - expected[0]) < 2e-3 * max(1.0, abs(expected[0])), (frequency, measured, expected[0])


def _sine_response(observer_hz: float, frequency_hz: float) -> complex:
    """The stage's gain at ``frequency_hz`` for a gyro sine (amplitude 1e-3 rad/s: the gyroscopic term
    of the model is zero for a spherical inertia anyway), zero thrust, measured over whole periods."""
    f = GyroFilter(VEHICLE, GyroFilterSettings(observer_hz=observer_hz))
    settle = int(5 * FS / observer_hz)
    n = settle + int(round(20 * FS / frequency_hz))
    t = np.arange(n) / FS
    x = 1e-3 * np.sin(2 * np.pi * frequency_hz * t)
    no_thrust = np.zeros(8)                  # no torque: the stage is the observer's error dynamics
    y = np.array([f.filter(np.array([x[k], 0.0, 0.0]), no_thrust)[0] for k in range(n)]) / 1e-3
    t, y = t[settle:], y[settle:]
    basis = np.column_stack([np.sin(2 * np.pi * frequency_hz * t), np.cos(2 * np.pi * frequency_hz * t)])
    (a, b), *_ = np.linalg.lstsq(basis, y, rcond=None)
    return complex(a, b)


def test_a_non_finite_sample_is_predicted_through_and_counted():
    """A NaN gyro sample: the rate is the model's prediction (the motion goes on), counted; a NaN
    thrust: the last rate is kept. Nothing non-finite comes out."""
    ticks = 200
    thrusts = _thrust_profile(ticks)
    truth = _rigid_body(thrusts, np.zeros(3), np.zeros(3))
    f = GyroFilter(VEHICLE, GyroFilterSettings(observer_hz=5.0))
    f.filter(truth[0], np.zeros(8))
    for k in range(1, ticks):
        gyro = truth[k] if k % 10 else np.full(3, np.nan)
        out = f.filter(gyro, thrusts[k - 1])
        assert np.all(np.isfinite(out))
        assert np.abs(out - truth[k]).max() < 0.01
    assert f.rejected == (ticks - 1) // 10
    last = f.filter(truth[ticks - 1], np.full(8, np.nan))
    assert np.all(np.isfinite(last))


def test_a_bad_observer_cutoff_is_refused():
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="rate observer"):
            GyroFilterSettings(observer_hz=bad)


def test_a_failure_made_known_is_not_counted_twice():
    """Motor 3 stops at 0.2 s; until the failure is known (0.5 s) the model still has its thrust and
    the disturbance learns the torque it lost. When the motor observer's thrust is set to 0, the
    flight stack tells the observer (``motors_changed``, at the bounds change): the disturbance
    starts again, the model has the torque now, and the rate error left from the unknown failure
    only decays. Kept, the learned torque counts twice and the error doubles first."""
    ticks = 1000
    commanded = _thrust_profile(ticks)
    actual = commanded.copy()
    actual[100:, 2] = 0.0                                   # motor 3 stops at tick 100
    truth = _rigid_body(actual, np.zeros(3), np.zeros(3))
    known = 250                                             # the failure becomes known at tick 250

    def fly(move: bool) -> np.ndarray:
        f = GyroFilter(VEHICLE, GyroFilterSettings(observer_hz=5.0))
        out = [f.filter(truth[0], np.zeros(8))]
        for k in range(1, len(truth)):
            model = commanded[k - 1].copy()
            if k >= known:
                model[2] = 0.0
            if k == known and move:
                f.motors_changed()
            out.append(f.filter(truth[k], model))
        return np.array(out)

    moved = np.abs(fly(True) - truth).max(axis=1)
    not_moved = np.abs(fly(False) - truth).max(axis=1)
    before = moved[known - 1]                 # the lag on the torque lost while the failure was unknown
    assert before > 0.1
    after = slice(known, known + 100)
    assert moved[after].max() <= 1.05 * before             # from there it only decays
    assert not_moved[after].max() > 1.8 * before           # counted twice: it doubles first
    assert moved[known + 100] < 0.01 and moved[known + 100] < 0.25 * not_moved[known + 100]
