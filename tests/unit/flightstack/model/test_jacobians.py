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


#: Motor-gain variances for the leakage term's cases: a spread wider than the prior's (0.09^2), one motor known.
LEAK_VARIANCE = tuple(np.r_[np.linspace(0.002, 0.02, 7), 0.0])


@pytest.mark.parametrize("options", [ModelOptions(smoothing=0.5), ModelOptions(smoothing=0.0),
                                     ModelOptions(smoothing=0.5, wrench_weight=0.3,
                                                  increment_weights=tuple(np.linspace(0.5, 2.0, 8))),
                                     ModelOptions(smoothing=0.5, leak_weight=3.0),
                                     ModelOptions(smoothing=0.0, wrench_weight=0.3, leak_weight=0.7,
                                                  leak_torque_arm=0.3)])
@pytest.mark.parametrize("t", [12.0, 30.0])
def test_model_derivatives_match_finite_differences(vehicle, rng, options, t):
    P = rhno.pack_params(vehicle, options, gain_variance=np.array(LEAK_VARIANCE))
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


def _derivatives(x, u, s, P, prob):
    n, ndx, nu, nc = int(P[rhno.ROTORS]), prob.ndx, prob.nu, prob.nc
    out = dict(fx=np.zeros((ndx, ndx)), fu=np.zeros((ndx, nu)), lx=np.zeros(ndx), lu=np.zeros(nu),
               lxx=np.zeros((ndx, ndx)), luu=np.zeros((nu, nu)), lux=np.zeros((nu, ndx)),
               cx=np.zeros((nc, ndx)), cu=np.zeros((nc, nu)))
    aux, work = np.zeros(rhno.aux_size(n)), np.full(rhno.work_size(n), np.nan)
    cost = rhno.stage(x, u, 0, s, P, np.zeros(nc), aux, np.empty_like(x), work)
    rhno.derivatives(x, u, 0, s, P, aux, *out.values(), work)
    return cost, out


@pytest.mark.parametrize("arm", [None, 0.25])
def test_leakage_term_is_its_formula_with_exact_gradient_and_hessian(vehicle, rng, arm):
    """The leakage term alone (the same point with the term on less off): its cost is
    rho_L sum_i sigma_i^2 (N X)_i^2 a_i^T W_L a_i (numpy), its gradient and Hessian in X match central
    finite differences of the cost and of the gradient (it is quadratic in X: the Hessian is exact, not
    Gauss-Newton), and it has no derivative in x."""
    prob = rhno.problem(vehicle)
    variance = np.array(LEAK_VARIANCE)
    rho_leak = 2.5
    on = rhno.pack_params(vehicle, ModelOptions(leak_weight=rho_leak, leak_torque_arm=arm), gain_variance=variance)
    off = rhno.pack_params(vehicle, ModelOptions(leak_weight=0.0, leak_torque_arm=arm), gain_variance=variance)
    A, N = vehicle.allocation_matrix, vehicle.nullspace
    L = rhno.rotor_torque_arm(vehicle) if arm is None else arm
    W_L = np.diag([1.0, 1.0, 1.0, L ** -2, L ** -2, L ** -2])
    s = _stage(30.0)

    def leak(x, u):
        (c_on, d_on), (c_off, d_off) = _derivatives(x, u, s, on, prob), _derivatives(x, u, s, off, prob)
        return c_on - c_off, {name: d_on[name] - d_off[name] for name in d_on}

    for trial in range(3):
        x = _state(vehicle, rng)
        u = rng.standard_normal(prob.nu) * 5.0
        cost, d = leak(x, u)
        along = N @ u
        expected = rho_leak * sum(variance[i] * along[i] ** 2 * A[:, i] @ W_L @ A[:, i] for i in range(len(along)))
        assert cost == pytest.approx(expected, rel=1e-12)
        eps = 1e-5
        lu_fd, luu_fd = np.zeros(prob.nu), np.zeros((prob.nu, prob.nu))
        for j in range(prob.nu):
            e = np.zeros(prob.nu)
            e[j] = eps
            (cp, dp), (cm, dm) = leak(x, u + e), leak(x, u - e)
            lu_fd[j] = (cp - cm) / (2 * eps)
            luu_fd[:, j] = (dp["lu"] - dm["lu"]) / (2 * eps)
        scale = max(1.0, np.max(np.abs(lu_fd)))
        assert np.max(np.abs(d["lu"] - lu_fd)) < 1e-7 * scale
        assert np.max(np.abs(d["luu"] - luu_fd)) < 1e-7 * max(1.0, np.max(np.abs(luu_fd)))
        assert np.allclose(d["luu"], d["luu"].T) and np.min(np.linalg.eigvalsh(d["luu"])) >= 0.0
        for name in ("fx", "fu", "lx", "lxx", "lux", "cx", "cu"):
            assert not np.any(d[name]), name


def test_leakage_term_off_is_the_paper_cost_bit_for_bit(vehicle, rng):
    """RHNO_LEAK_W 0 with variances, or variances 0 with a weight: cost and derivatives are those of
    the cost without the term, bit for bit."""
    prob = rhno.problem(vehicle)
    variance = np.array(LEAK_VARIANCE)
    paper = rhno.pack_params(vehicle, ModelOptions(leak_weight=0.0))
    weight_off = rhno.pack_params(vehicle, ModelOptions(leak_weight=0.0), gain_variance=variance)
    known = rhno.pack_params(vehicle, ModelOptions(leak_weight=5.0))
    s = _stage(12.0)
    x, u = _state(vehicle, rng), rng.standard_normal(prob.nu) * 5.0
    cost, d = _derivatives(x, u, s, paper, prob)
    for P in (weight_off, known):
        cost_P, d_P = _derivatives(x, u, s, P, prob)
        assert cost_P == cost
        assert all(np.array_equal(d_P[name], d[name]) for name in d)


def test_packed_gain_variance_is_replaced_and_a_pinned_motor_leaks_nothing(vehicle):
    n = vehicle.rotor_count
    options = ModelOptions(leak_weight=1.0)
    u_max = vehicle.thrust_max.copy()
    u_max[3] = 0.0                                           # motor 4 failed: pinned at [0, 0]
    P = rhno.pack_params(vehicle, options, np.zeros(n), u_max, gain_variance=np.full(n, 0.01))
    assert np.array_equal(rhno.gain_variance_of(P), np.where(np.arange(n) == 3, 0.0, 0.01))
    Q = rhno.with_gain_variance(P, np.linspace(0.0, 0.07, n))
    assert np.array_equal(rhno.gain_variance_of(P), np.where(np.arange(n) == 3, 0.0, 0.01))    # P untouched
    expected = np.linspace(0.0, 0.07, n)
    expected[3] = 0.0
    assert np.array_equal(rhno.gain_variance_of(Q), expected)
    assert np.count_nonzero(Q != P) <= n                      # nothing else moved
    with pytest.raises(ValueError):
        rhno.with_gain_variance(P, np.full(n, -1.0))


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
