"""The general AL-iLQR solver on problems with independent solutions.

1. Linear-quadratic: one iteration equals the finite-horizon discrete Riccati solution.
2. Constrained double integrator (bounded control, bounded velocity): the optimum of scipy's SLSQP.
"""

import numpy as np
import sys

import scipy.optimize
from numba import njit

from flightstack import cilqr

# Params layout of both test problems: [nx, nu, A (nx*nx), B (nx*nu), Q diag (nx), R diag (nu),
# Qf diag (nx), u_max, v_max].


@njit(cache=True)
def _unpack(P):
    nx, nu = int(P[0]), int(P[1])
    i = 2
    A = np.ascontiguousarray(P[i:i + nx * nx]).reshape(nx, nx); i += nx * nx
    B = np.ascontiguousarray(P[i:i + nx * nu]).reshape(nx, nu); i += nx * nu
    Q = P[i:i + nx]; i += nx
    R = P[i:i + nu]; i += nu
    Qf = P[i:i + nx]; i += nx
    return A, B, Q, R, Qf, P[i], P[i + 1]


def _stage_box(x, u, k, s, P, c):
    A, B, Q, R, Qf, umax, vmax = _unpack(P)
    dx = x - s
    c[0] = u[0] - umax
    c[1] = -u[0] - umax
    c[2] = x[1] - vmax
    c[3] = -x[1] - vmax
    return A @ x + B @ u, 0.5 * (dx @ (Q * dx) + u @ (R * u))


def _deriv(x, u, k, s, P, fx, fu, lx, lu, lxx, luu, lux, cx, cu):
    A, B, Q, R, Qf, umax, vmax = _unpack(P)
    fx[:] = A
    fu[:] = B
    lx[:] = Q * (x - s)
    lu[:] = R * u
    lxx[:] = np.diag(Q)
    luu[:] = np.diag(R)
    lux[:] = 0.0
    cx[:] = 0.0
    cu[:] = 0.0
    cu[0, 0] = 1.0
    cu[1, 0] = -1.0
    cx[2, 1] = 1.0
    cx[3, 1] = -1.0


def _term(x, P, lx, lxx):
    A, B, Q, R, Qf, umax, vmax = _unpack(P)
    lx[:] = Qf * x
    lxx[:] = np.diag(Qf)
    return 0.5 * x @ (Qf * x)


def _diff(a, b):
    return a - b


_c = cilqr.compile_problem_function
STAGE = _c(_stage_box, cilqr.STAGE_SIG)
DERIV = _c(_deriv, cilqr.DERIVATIVES_SIG)
TERM = _c(_term, cilqr.TERMINAL_SIG)
DIFF = _c(_diff, cilqr.DIFFERENCE_SIG)


def _problem(nx, nu):
    return cilqr.make_problem("test_box_lq", STAGE, DERIV, TERM, DIFF, nx=nx, ndx=nx, nu=nu, nc=4,
                              version=cilqr.source_version(sys.modules[__name__]))


DT = 0.1
A_DI = np.array([[1.0, DT], [0.0, 1.0]])
B_DI = np.array([[0.5 * DT * DT], [DT]])


def _params(A, B, Q, R, Qf, umax=1e9, vmax=1e9):
    return np.concatenate([[A.shape[0], B.shape[1]], A.ravel(), B.ravel(), Q, R, Qf, [umax, vmax]])


def riccati(A, B, Q, R, Qf, x0, T):
    """Independent finite-horizon LQR: controls and cost from x0."""
    P = np.diag(Qf)
    gains = []
    for _ in range(T):
        Rm, Qm = np.diag(R), np.diag(Q)
        K = -np.linalg.solve(Rm + B.T @ P @ B, B.T @ P @ A)
        P = Qm + A.T @ P @ (A + B @ K)
        gains.append(K)
    gains.reverse()
    x, U = x0.copy(), []
    for K in gains:
        u = K @ x
        U.append(u)
        x = A @ x + B @ u
    return np.array(U)


def test_one_iteration_equals_riccati():
    rng = np.random.default_rng(3)
    nx, nu, T = 4, 2, 40
    A = np.eye(nx) + 0.1 * rng.standard_normal((nx, nx))
    B = rng.standard_normal((nx, nu))
    Q, R, Qf = rng.uniform(0.5, 2, nx), rng.uniform(0.1, 1, nu), rng.uniform(1, 5, nx)
    x0 = rng.standard_normal(nx)
    problem = _problem(nx, nu)          # bounds at 1e9: inactive, so the problem is LQ
    settings = cilqr.Settings(max_iterations=1, regularization_initial=0.0, regularization_min=0.0)
    solver = cilqr.Solver(problem, T, settings)
    result = solver.solve(x0, np.zeros((T, nu)), np.zeros((T, nx)), _params(A, B, Q, R, Qf))
    assert result.iterations == 1
    U_ref = riccati(A, B, Q, R, Qf, x0, T)
    assert np.max(np.abs(result.controls - U_ref)) < 1e-10


def _slsqp_reference(x0, T, P, umax, vmax):
    A, B, Q, R, Qf = A_DI, B_DI, *(_unpack(P)[2:5])

    def states(U):
        xs = [x0]
        for u in U:
            xs.append(A @ xs[-1] + B[:, 0] * u)
        return np.array(xs)

    def objective(U):
        xs = states(U)
        return 0.5 * (np.sum(xs[:-1] ** 2 * Q) + np.sum(U ** 2 * R[0]) + xs[-1] @ (Qf * xs[-1]))

    cons = [{"type": "ineq", "fun": lambda U: vmax - states(U)[:-1, 1]},
            {"type": "ineq", "fun": lambda U: vmax + states(U)[:-1, 1]}]
    res = scipy.optimize.minimize(objective, np.zeros(T), method="SLSQP", bounds=[(-umax, umax)] * T,
                                  constraints=cons, options={"ftol": 1e-12, "maxiter": 1000})
    assert res.success
    return res.x, res.fun


def test_constrained_problem_reaches_slsqp_optimum():
    T, umax, vmax = 40, 1.0, 0.6
    x0 = np.array([-2.0, 0.0])        # must travel 2 m: both the control and the velocity bound bite
    P = _params(A_DI, B_DI, np.array([1.0, 0.1]), np.array([0.01]), np.array([50.0, 50.0]), umax, vmax)
    problem = _problem(2, 1)
    settings = cilqr.Settings(max_iterations=200, max_outer=20, constraint_tolerance=1e-6,
                              cost_tolerance=1e-10)
    result = cilqr.Solver(problem, T, settings).solve(x0, np.zeros((T, 1)), np.zeros((T, 2)), P)
    U_ref, J_ref = _slsqp_reference(x0, T, P, umax, vmax)
    assert result.status == cilqr.STATUS_CONVERGED, result.status_name
    assert result.max_violation <= 1e-6
    # Both constraints are active somewhere (the test really is constrained).
    assert np.max(np.abs(result.controls)) > umax - 1e-3
    assert np.max(np.abs(result.states[:, 1])) > vmax - 1e-3
    assert abs(result.cost - J_ref) <= 1e-4 * abs(J_ref)
    assert np.max(np.abs(result.controls[:, 0] - U_ref)) < 2e-2


def test_non_finite_rollout_is_reported():
    T = 10
    P = _params(A_DI, B_DI, np.ones(2), np.ones(1), np.ones(2))
    problem = _problem(2, 1)
    U0 = np.zeros((T, 1))
    U0[3, 0] = np.nan
    result = cilqr.Solver(problem, T).solve(np.array([1.0, 0.0]), U0, np.zeros((T, 2)), P)
    assert result.status == cilqr.STATUS_NON_FINITE and not result.ok
