"""Motor and rigid-body physics: time constants, invariants, SO(3)."""

import math

import numpy as np
import pytest

from flightstack.model.equations import hat, motor_step, rigid_body_step, so3_exp, so3_log, vee

DT = 0.002


def _time_to_fraction(u, target, start, fraction):
    crossed = np.nonzero(np.abs(u - start) >= fraction * abs(target - start))[0]
    return crossed[0] * DT


@pytest.mark.parametrize("discretization", ["euler", "exact"])
def test_motor_step_responses_show_rise_and_fall_time_constants(vehicle, discretization):
    tau_r, tau_f = vehicle.tau_rise, vehicle.tau_fall
    if discretization == "exact":
        a_r, a_f = 1 - math.exp(-DT / tau_r), 1 - math.exp(-DT / tau_f)
    else:
        a_r, a_f = DT / tau_r, DT / tau_f
    u = np.zeros(1)
    rise = []
    for _ in range(1000):
        u = motor_step(u, np.array([40.0]), a_r, a_f)
        rise.append(u[0])
    fall = []
    for _ in range(1000):
        u = motor_step(u, np.array([0.0]), a_r, a_f)
        fall.append(u[0])
    # The sample at k is after k+1 steps; 63.2 % is reached at tau within a tick (and 1 % for Euler).
    t_rise = _time_to_fraction(np.array(rise), 40.0, 0.0, 1 - math.exp(-1)) + DT
    t_fall = _time_to_fraction(np.array(fall), 0.0, rise[-1], 1 - math.exp(-1)) + DT
    assert abs(t_rise - tau_r) <= DT + 0.01 * tau_r
    assert abs(t_fall - tau_f) <= DT + 0.01 * tau_f
    assert t_rise / t_fall > 5          # asymmetric: rise much slower than fall


def test_motor_model_is_continuous_at_the_kink(vehicle):
    a_r, a_f = vehicle.motor_alphas()
    u = np.array([10.0])
    above = motor_step(u, u + 1e-9, a_r, a_f)
    below = motor_step(u, u - 1e-9, a_r, a_f)
    assert abs(above[0] - below[0]) < 1e-9


def test_so3_exp_log_round_trip(rng):
    for _ in range(200):
        phi = rng.standard_normal(3)
        phi *= rng.uniform(0, math.pi - 1e-3) / np.linalg.norm(phi)
        R = so3_exp(phi)
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-14)
        assert np.allclose(so3_log(R), phi, atol=1e-9)
    assert np.allclose(vee(hat(np.array([1.0, 2.0, 3.0]))), [1, 2, 3])
    # Near pi the log still finds the axis.
    phi = np.array([0.0, math.pi - 1e-7, 0.0])
    assert np.allclose(so3_log(so3_exp(phi)), phi, atol=1e-6)


def _spin(inertia, w0, seconds, substeps, wrench=None):
    J = np.asarray(inertia, float)
    Jinv = np.linalg.inv(J)
    p, v, R, w = np.zeros(3), np.zeros(3), np.eye(3), np.asarray(w0, float)
    wrench = np.zeros(6) if wrench is None else wrench
    for _ in range(int(round(seconds / DT))):
        p, v, R, w = rigid_body_step(p, v, R, w, wrench, 1.0, J, Jinv, 0.0, DT, substeps)
    return p, v, R, w


def test_torque_free_rotation_conserves_energy_and_momentum():
    J = np.diag([0.02, 0.03, 0.05])
    w0 = np.array([1.0, 0.3, 2.0])           # near the stable major axis, but tumbling
    E0, L0 = 0.5 * w0 @ J @ w0, J @ w0
    errors = {}
    for substeps in (2, 8):
        _, _, R, w = _spin(J, w0, 5.0, substeps)
        E = 0.5 * w @ J @ w
        L = R @ J @ w                        # world-frame angular momentum
        errors[substeps] = (abs(E - E0) / E0, np.linalg.norm(L - L0) / np.linalg.norm(L0))
        assert errors[substeps][0] < 1e-7 and errors[substeps][1] < 1e-5
    # Second order: four times the sub-steps cut the momentum error by about 16.
    assert errors[8][1] < errors[2][1] / 8


def test_free_fall_is_exact():
    J = np.eye(3) * 0.03
    p, v, R, w = np.array([0.0, 0.0, 100.0]), np.array([1.0, -2.0, 3.0]), np.eye(3), np.zeros(3)
    for _ in range(1000):
        p, v, R, w = rigid_body_step(p, v, R, w, np.zeros(6), 3.2, J, np.linalg.inv(J), 9.81, DT, 1)
    t = 1000 * DT
    assert np.allclose(p, [t, -2 * t, 100 + 3 * t - 0.5 * 9.81 * t * t], atol=1e-9)
    assert np.allclose(v, [1.0, -2.0, 3.0 - 9.81 * t], atol=1e-12)


def test_constant_body_force_accelerates_along_its_world_direction():
    J = np.eye(3) * 0.03
    R0 = so3_exp(np.array([0.3, -0.2, 0.5]))
    p, v, R, w = np.zeros(3), np.zeros(3), R0, np.zeros(3)
    f_b = np.array([1.0, 2.0, 3.0])
    for _ in range(100):
        p, v, R, w = rigid_body_step(p, v, R, w, np.concatenate([f_b, np.zeros(3)]), 2.0, J,
                                     np.linalg.inv(J), 0.0, DT, 1)
    assert np.allclose(v, R0 @ f_b / 2.0 * 100 * DT, atol=1e-12)


def test_attitude_stays_orthonormal_over_a_long_run(rng):
    J = np.diag([0.02, 0.03, 0.05])
    Jinv = np.linalg.inv(J)
    p, v, R, w = np.zeros(3), np.zeros(3), np.eye(3), np.array([3.0, -2.0, 5.0])
    for i in range(100_000):
        wrench = np.zeros(6)
        wrench[3:] = 0.05 * np.sin(0.001 * i + np.array([0.0, 1.0, 2.0]))
        p, v, R, w = rigid_body_step(p, v, R, w, wrench, 1.0, J, Jinv, 0.0, DT, 1)
    assert np.max(np.abs(R.T @ R - np.eye(3))) < 1e-12
    assert abs(np.linalg.det(R) - 1.0) < 1e-12
