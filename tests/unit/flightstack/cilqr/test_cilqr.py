"""The general AL-iLQR solver on problems with independent solutions.

1. Linear-quadratic: one iteration equals the finite-horizon discrete Riccati solution.
2. Constrained double integrator (bounded control, bounded velocity): the optimum of scipy's SLSQP.
"""

import sys
import threading
import time

import numpy as np

import scipy.optimize
from numba import njit

from flightstack import cilqr
from repo import DATA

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


def _stage_box(x, u, k, s, P, c, aux, x_next, work):
    A, B, Q, R, Qf, umax, vmax = _unpack(P)
    dx = x - s
    c[0] = u[0] - umax
    c[1] = -u[0] - umax
    c[2] = x[1] - vmax
    c[3] = -x[1] - vmax
    x_next[:] = A @ x + B @ u
    return 0.5 * (dx @ (Q * dx) + u @ (R * u))


def _deriv(x, u, k, s, P, aux, fx, fu, lx, lu, lxx, luu, lux, cx, cu, work):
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
    assert result.status == cilqr.Status.CONVERGED, result.status_name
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
    assert result.status == cilqr.Status.NON_FINITE and not result.ok


# ----------------------------------------------------------------------------------------------
# The compiled solve against its reference path, its budget, its callback and the GIL
# ----------------------------------------------------------------------------------------------
def _constrained_case():
    T, umax, vmax = 40, 1.0, 0.6
    x0 = np.array([-2.0, 0.0])
    P = _params(A_DI, B_DI, np.array([1.0, 0.1]), np.array([0.01]), np.array([50.0, 50.0]), umax, vmax)
    return T, x0, P


def test_compiled_solve_equals_python_driven_steps():
    """One compiled call and the same named steps driven from Python (with a callback) give the
    same iterates bit for bit: the compiled loop is the reference loop, not an approximation."""
    T, x0, P = _constrained_case()
    settings = cilqr.Settings(max_iterations=60, max_outer=10, constraint_tolerance=1e-6, cost_tolerance=1e-10)
    problem = _problem(2, 1)
    compiled = cilqr.Solver(problem, T, settings).solve(x0, np.zeros((T, 1)), np.zeros((T, 2)), P)
    seen = []
    stepwise = cilqr.Solver(problem, T, settings).solve(x0, np.zeros((T, 1)), np.zeros((T, 2)), P,
                                                        callback=seen.append)
    assert compiled.outer_iterations >= 1              # the multiplier updates were exercised
    assert np.array_equal(compiled.controls, stepwise.controls)
    assert np.array_equal(compiled.multipliers, stepwise.multipliers)
    assert (compiled.cost, compiled.iterations, compiled.status) == \
        (stepwise.cost, stepwise.iterations, stepwise.status)
    # The callback saw every inner iteration, in order, ending at the returned iterate.
    assert [info.iteration for info in seen] == list(range(1, compiled.iterations + 1))
    assert seen[-1].cost == compiled.cost
    assert all(0.0 <= info.step <= 1.0 for info in seen)


def test_deadline_in_the_past_stops_before_the_first_iteration():
    """The compiled solve reads the same clock as time.perf_counter (deadlines set in Python hold)."""
    T, x0, P = _constrained_case()
    solver = cilqr.Solver(_problem(2, 1), T, cilqr.Settings(max_iterations=50))
    result = solver.solve(x0, np.zeros((T, 1)), np.zeros((T, 2)), P, deadline=time.perf_counter() - 1.0)
    assert result.status == cilqr.Status.TIME_BUDGET and result.iterations == 0
    assert abs(cilqr.clock() - time.perf_counter()) < 0.01
    # A deadline far ahead does not bind.
    result = solver.solve(x0, np.zeros((T, 1)), np.zeros((T, 2)), P, deadline=time.perf_counter() + 60.0)
    assert result.status != cilqr.Status.TIME_BUDGET and result.iterations > 0


def test_a_solve_does_not_hold_the_gil(vehicle):
    """While a planner-sized solve runs in a thread, the main thread keeps running Python (a
    GIL-holding solve would freeze it: its CPU time would stop)."""
    from flightstack.planning import rhno

    data = np.load(DATA / "rhno_ocp_paper_t34s.npz")
    P = rhno.pack_params(vehicle, rhno.ModelOptions(thrust_margin=0.0))      # as stored (data/README.md)
    solver = cilqr.Solver(rhno.problem(vehicle), data["stage"].shape[0],
                          cilqr.Settings(max_iterations=40, max_outer=10, cost_tolerance=1e-12,
                                         constraint_tolerance=1e-9))
    solver.solve(data["x_start"], data["controls_init"], data["stage"], P)      # load the kernels
    done = threading.Event()
    result = {}

    def work():
        result["r"] = solver.solve(data["x_start"], data["controls_init"], data["stage"], P)
        done.set()

    worker = threading.Thread(target=work)
    cpu0, wall0 = time.thread_time(), time.perf_counter()
    worker.start()
    spins = 0
    while not done.is_set():
        spins += 1                     # pure Python: it needs the GIL to make any progress
    cpu, wall = time.thread_time() - cpu0, time.perf_counter() - wall0
    worker.join()
    solve_time = result["r"].solve_time
    assert solve_time > 0.02, "the solve must be long enough for the check to mean something"
    # A GIL-holding solve would leave this thread ~no CPU time while it runs; a GIL-free one leaves
    # it running (on the other core, or sharing one) for a large part of the solve.
    assert cpu > 0.3 * wall, (cpu, wall, spins)


def test_planner_ocp_reaches_the_ipopt_optimum(vehicle):
    """The planner's problem, stored from a paper flight (tests/data/README.md): CiLQR run to
    convergence reaches the cost IPOPT found on the same problem, to 1e-6 relative."""
    from flightstack.planning import rhno

    data = np.load(DATA / "rhno_ocp_paper_t34s.npz")
    P = rhno.pack_params(vehicle, rhno.ModelOptions(thrust_margin=0.0))      # as stored (data/README.md)
    settings = cilqr.Settings(max_iterations=300, max_outer=20, cost_tolerance=1e-10, constraint_tolerance=1e-6)
    result = cilqr.Solver(rhno.problem(vehicle), 300, settings).solve(
        data["x_start"], data["controls_init"], data["stage"], P)
    assert result.status == cilqr.Status.CONVERGED
    assert result.max_violation <= 1e-6
    ipopt = float(data["ipopt_cost"])
    assert abs(result.cost - ipopt) <= 1e-6 * ipopt, (result.cost, ipopt)


def test_parallel_linearization_changes_nothing_but_time(vehicle):
    """threads = 2 shares the linearization over numba's thread pool inside the compiled solve; the
    steps are independent, so the iterates are bit for bit those of one thread."""
    from flightstack.planning import rhno

    data = np.load(DATA / "rhno_ocp_paper_t34s.npz")
    P = rhno.pack_params(vehicle, rhno.ModelOptions(thrust_margin=0.0))
    results = []
    for threads in (1, 2):
        solver = cilqr.Solver(rhno.problem(vehicle), 300, cilqr.Settings(max_iterations=6, max_outer=4, threads=threads))
        results.append(solver.solve(data["x_start"], data["controls_init"], data["stage"], P))
    assert np.array_equal(results[0].controls, results[1].controls)
    assert results[0].cost == results[1].cost and results[0].iterations == results[1].iterations
