"""Analytic derivatives of the prediction model against central finite differences."""

import numpy as np
import pytest

from flightstack.planning import rhno
from flightstack.model.equations import so3_exp
from flightstack.planning.rhno import ModelOptions
from flightstack.setpoint.trajectory import paper_trajectory


def _retract(x, dx, n):
    y = x.copy()
    y[0:6] += dx[0:6]
    y[6:15] = (x[6:15].reshape(3, 3) @ so3_exp(dx[6:9])).ravel()
    y[15:21 + n] += dx[9:15 + n]
    return y


def _eval(x, u, s, P, nc):
    c = np.zeros(nc)
    n = int(P[rhno.ROTORS])
    aux = np.zeros(rhno.aux_size(n))
    x_next = np.empty_like(x)
    cost = rhno.stage(x, u, 0, s, P, c, aux, x_next, np.empty(rhno.work_size(n)))
    return x_next, cost, c


def _state(vehicle, rng):
    n = vehicle.rotor_count
    R = so3_exp(rng.standard_normal(3) * 0.5)
    u_act = rng.uniform(5.0, 25.0, n)
    return rhno.pack_state(rng.standard_normal(3) * 0.05 + [0.3, 0.2, 2.7], rng.standard_normal(3) * 0.1, R,
                           rng.standard_normal(3) * 0.5, rng.standard_normal(3) * 0.01, u_act)


def _stage(t):
    return rhno.pack_stage([paper_trajectory().sample(t)])[0]


@pytest.mark.parametrize("options", [ModelOptions(smoothing=0.5), ModelOptions(smoothing=0.0),
                                     ModelOptions(smoothing=0.5, wrench_weight=0.3,
                                                  increment_weights=tuple(np.linspace(0.5, 2.0, 8)))])
@pytest.mark.parametrize("t", [12.0, 30.0])
def test_model_derivatives_match_finite_differences(vehicle, rng, options, t):
    P = rhno.pack_params(vehicle, options)
    prob = rhno.problem(vehicle)
    n, ndx, nu, nc = vehicle.rotor_count, prob.ndx, prob.nu, prob.nc
    s = _stage(t)
    for trial in range(3):
        x = _state(vehicle, rng)
        u = rng.standard_normal(nu) * 5.0
        fx, fu = np.zeros((ndx, ndx)), np.zeros((ndx, nu))
        lx, lu = np.zeros(ndx), np.zeros(nu)
        lxx, luu, lux = np.zeros((ndx, ndx)), np.zeros((nu, nu)), np.zeros((nu, ndx))
        cx, cu = np.zeros((nc, ndx)), np.zeros((nc, nu))
        aux = np.zeros(rhno.aux_size(n))
        work = np.full(rhno.work_size(n), np.nan)          # scratch: nothing may be read before written
        rhno.stage(x, u, 0, s, P, np.zeros(nc), aux, np.empty_like(x), work)  # derivatives read what it computed
        rhno.derivatives(x, u, 0, s, P, aux, fx, fu, lx, lu, lxx, luu, lux, cx, cu, work)
        eps = 1e-6
        fx_fd, lx_fd, cx_fd = np.zeros_like(fx), np.zeros_like(lx), np.zeros_like(cx)
        for j in range(ndx):
            e = np.zeros(ndx)
            e[j] = eps
            xp, xm = _retract(x, e, n), _retract(x, -e, n)
            (fp, lp, cp), (fm, lm, cm) = _eval(xp, u, s, P, nc), _eval(xm, u, s, P, nc)
            fx_fd[:, j] = rhno.difference(fp, fm) / (2 * eps)
            lx_fd[j] = (lp - lm) / (2 * eps)
            cx_fd[:, j] = (cp - cm) / (2 * eps)
        fu_fd, lu_fd, cu_fd = np.zeros_like(fu), np.zeros_like(lu), np.zeros_like(cu)
        for j in range(nu):
            e = np.zeros(nu)
            e[j] = eps
            (fp, lp, cp), (fm, lm, cm) = _eval(x, u + e, s, P, nc), _eval(x, u - e, s, P, nc)
            fu_fd[:, j] = rhno.difference(fp, fm) / (2 * eps)
            lu_fd[j] = (lp - lm) / (2 * eps)
            cu_fd[:, j] = (cp - cm) / (2 * eps)
        for name, analytic, fd in [("fx", fx, fx_fd), ("fu", fu, fu_fd), ("cx", cx, cx_fd), ("cu", cu, cu_fd),
                                   ("lx", lx, lx_fd), ("lu", lu, lu_fd)]:
            scale = max(1.0, np.max(np.abs(fd)))
            assert np.max(np.abs(analytic - fd)) < 1e-6 * scale, (name, np.max(np.abs(analytic - fd)))
        # Gauss-Newton Hessians are positive semi-definite.
        H = np.block([[lxx, lux.T], [lux, luu]])
        assert np.min(np.linalg.eigvalsh(0.5 * (H + H.T))) > -1e-9


def test_model_reproduces_the_flight_stack_step(vehicle):
    """One prediction step with the exact motor model equals one tick of stage + plant equations."""
    from flightstack.runtime import FlightStack
    from flightstack.setpoint.sources import TrajectorySetpoint
    from sitl.plant import Plant, PlantState

    traj = paper_trajectory()
    stack = FlightStack(vehicle, TrajectorySetpoint(traj, vehicle.dt))
    k = 7000
    ref = traj.sample(k * vehicle.dt)
    R0 = ref.attitude @ so3_exp(np.array([0.02, -0.03, 0.01]))
    u_act0 = np.linspace(3.0, 20.0, 8)
    stack.estimator.motor_thrust = u_act0.copy()
    plant = Plant(vehicle, PlantState(ref.position + 0.01, ref.velocity, R0, np.array([0.1, 0.0, 0.0]),
                                      u_act0.copy()))
    x = rhno.pack_state(plant.state.position, plant.state.velocity, plant.state.attitude,
                        plant.state.angular_velocity, stack.controller.position_integral, u_act0)
    out = stack.tick(plant.sensors(k))
    assert out.command.status == 0
    plant.step(out.command.thrust)
    P = rhno.pack_params(vehicle, ModelOptions(smoothing=0.0))
    x_next, u_cmd, u_act_next, _ = rhno.closed_loop_step(x, out.command.nullspace_coordinates.copy(),
                                                         rhno.pack_stage([traj.sample(k * vehicle.dt)])[0], P)
    assert np.allclose(u_cmd, out.command.thrust, atol=1e-9)
    assert np.allclose(u_act_next, plant.state.motor_thrust, atol=1e-9)
    assert np.allclose(x_next[0:3], plant.state.position, atol=1e-12)
    assert np.allclose(x_next[6:15], plant.state.attitude.ravel(), atol=1e-12)
    assert np.allclose(x_next[18:21], stack.controller.position_integral, atol=1e-15)
