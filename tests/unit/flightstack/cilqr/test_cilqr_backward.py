"""The backward pass the solve runs (``BACKWARD_PASS``, compiled for the problem's sizes) against the
reference dense one (``kernels.backward_pass_dense``) and against an independent NumPy Riccati
recursion (``numpy.linalg.solve`` on the textbook formulas), on random problems and on the planner's
stored problem (tests/data/README.md), and the whole solve with either backward pass.
"""


import numpy as np
import pytest

from flightstack import cilqr
from flightstack.cilqr import kernels

from test_cilqr import _problem      # the box-constrained LQ test problem (sizes 2x1 and 4x2 there)
from repo import DATA

DATA = DATA / "rhno_ocp_paper_t34s.npz"
MIN_PIVOT = 1e-14


def numpy_riccati(fx, fu, lx, lu, lxx, luu, lux, lxT, lxxT, reg):
    """K, d, dV1, dV2 of the regularized Riccati recursion, written from the formulas:
    Q = l'' + [A B]^T Vxx [A B], [K d] = -(Quu + reg I)^-1 [Qux Qu],
    Vx = Qx + K^T Quu d + K^T Qu + Qux^T d, Vxx = Qxx + K^T Quu K + K^T Qux + Qux^T K."""
    T, ndx, nu = fu.shape
    Vx, Vxx = lxT.copy(), lxxT.copy()
    K, d = np.zeros((T, nu, ndx)), np.zeros((T, nu))
    dV1 = dV2 = 0.0
    for k in range(T - 1, -1, -1):
        A, B = fx[k], fu[k]
        Qx, Qu = lx[k] + A.T @ Vx, lu[k] + B.T @ Vx
        Qxx, Quu, Qux = lxx[k] + A.T @ Vxx @ A, luu[k] + B.T @ Vxx @ B, lux[k] + B.T @ Vxx @ A
        H = Quu + reg * np.eye(nu)
        K[k], d[k] = -np.linalg.solve(H, Qux), -np.linalg.solve(H, Qu)
        Vx = Qx + K[k].T @ Quu @ d[k] + K[k].T @ Qu + Qux.T @ d[k]
        Vxx = Qxx + K[k].T @ Quu @ K[k] + K[k].T @ Qux + Qux.T @ K[k]
        Vxx = 0.5 * (Vxx + Vxx.T)
        dV1 += d[k] @ Qu
        dV2 += 0.5 * d[k] @ Quu @ d[k]
    return K, d, dV1, dV2


def random_lq(rng, T, ndx, nu, definite=True):
    """A random linear-quadratic approximation: stable-ish dynamics, PSD state and PD control costs
    (or negative-definite control costs when not ``definite``), coupled by lux."""
    fx = np.eye(ndx) + 0.1 * rng.standard_normal((T, ndx, ndx))
    fx[:, ndx // 2, :] = 0.0                 # a zero row and identity blocks, as in the planner's Jacobians
    fx[:, ndx // 2, ndx // 2] = 1.0
    fu = rng.standard_normal((T, ndx, nu))
    G = rng.standard_normal((T, ndx, ndx))
    lxx = np.einsum("kij,kil->kjl", G, G) / ndx
    Hu = rng.standard_normal((T, nu, nu))
    luu = np.einsum("kij,kil->kjl", Hu, Hu) + np.eye(nu)
    if not definite:
        luu = -luu
    lux = 0.1 * rng.standard_normal((T, nu, ndx))
    G = rng.standard_normal((ndx, ndx))
    return (fx, fu, rng.standard_normal((T, ndx)), rng.standard_normal((T, nu)), lxx, luu, lux,
            rng.standard_normal(ndx), G.T @ G / ndx)


def both_passes(problem, lq, reg):
    """(ok, K, d, dV1, dV2) of the bound and of the dense backward pass on the same arrays."""
    T, ndx, nu = lq[1].shape
    out = []
    for kernel in (problem.kernels["BACKWARD_PASS"], kernels.backward_pass_dense):
        K, d = np.zeros((T, nu, ndx)), np.zeros((T, nu))
        ok, dV1, dV2 = kernel(*(np.ascontiguousarray(a) for a in lq), reg, MIN_PIVOT, K, d)
        out.append((ok, K, d, dV1, dV2))
    return out


def assert_close(a, b, tol):
    scale = max(1.0, float(np.max(np.abs(b))))
    assert float(np.max(np.abs(np.asarray(a) - np.asarray(b)))) <= tol * scale


def assert_bound_equals_dense_and_numpy(problem, lq, reg, numpy_tol):
    """K, d, dV1, dV2: bound == dense to 1e-10, and both == the NumPy recursion to numpy_tol."""
    (ok_b, *bound), (ok_d, *dense) = both_passes(problem, lq, reg)
    assert ok_b and ok_d
    for b, r in zip(bound, dense):
        assert_close(b, r, 1e-10)
    for b, r in zip(bound, numpy_riccati(*lq, reg)):
        assert_close(b, r, numpy_tol)


@pytest.mark.parametrize("ndx, nu", [(2, 1), (4, 2)])
@pytest.mark.parametrize("reg", [0.0, 1e-6, 1.0])
def test_bound_backward_pass_equals_dense_and_numpy_on_random_problems(ndx, nu, reg):
    rng = np.random.default_rng(100 * ndx + nu)
    problem = _problem(ndx, nu)
    for _ in range(5):
        assert_bound_equals_dense_and_numpy(problem, random_lq(rng, 40, ndx, nu), reg, 1e-9)


def test_bound_backward_pass_rejects_an_indefinite_control_hessian_as_the_dense_one_does():
    rng = np.random.default_rng(7)
    lq = random_lq(rng, 40, 4, 2, definite=False)
    (ok_b, *_), (ok_d, *_) = both_passes(_problem(4, 2), lq, 1e-6)
    assert not ok_b and not ok_d
    # Enough regularization makes Quu + reg I definite again for both.
    (ok_b, K_b, *_), (ok_d, K_d, *_) = both_passes(_problem(4, 2), lq, 1e6)
    assert ok_b and ok_d
    assert_close(K_b, K_d, 1e-10)


@pytest.fixture(scope="module")
def planner_lq(vehicle):
    """The planner's stored problem, linearized (with multipliers) at its initial guess: fx, fu, ...,
    lxT, lxxT, as the solve hands them to the backward pass."""
    from flightstack.planning import rhno

    data = np.load(DATA)
    P = rhno.pack_params(vehicle, rhno.ModelOptions(thrust_margin=0.0))      # as stored (data/README.md)
    problem = rhno.problem(vehicle)
    T = data["stage"].shape[0]
    solver = cilqr.Solver(problem, T, cilqr.Settings(max_iterations=1))
    solver.solve(data["x_start"], data["controls_init"], data["stage"], P)
    U, X, C, AUX = solver.traj
    solver.lam[:] = np.where(C > -1.0, 0.05, 0.0)        # some constraints active, as in later outer loops
    problem.kernels["LINEARIZE"](X, U, data["stage"], P, solver.lam, solver.mu, C, AUX, *solver.lq,
                                 solver.lxT, solver.lxxT, 0, T)
    assert np.count_nonzero(solver.lam) > 0
    return problem, tuple(a.copy() for a in (*solver.lq[:7], solver.lxT, solver.lxxT))


@pytest.mark.parametrize("reg", [1e-6, 1e-2])
def test_bound_backward_pass_equals_dense_and_numpy_on_the_planner_problem(planner_lq, reg):
    problem, lq = planner_lq
    assert_bound_equals_dense_and_numpy(problem, lq, reg, 1e-8)


def test_solve_with_either_backward_pass_reaches_the_same_optimum(vehicle):
    """The stored problem solved to convergence with the bound and with the dense backward pass:
    the same converged cost to 1e-10 relative, and the IPOPT optimum (tests/data/README.md) to 1e-6."""
    from flightstack.planning import rhno

    data = np.load(DATA)
    P = rhno.pack_params(vehicle, rhno.ModelOptions(thrust_margin=0.0))
    costs = []
    for dense in (False, True):
        settings = cilqr.Settings(max_iterations=300, max_outer=20, cost_tolerance=1e-10, constraint_tolerance=1e-6,
                                  dense_backward_pass=dense)
        result = cilqr.Solver(rhno.problem(vehicle), 300, settings).solve(
            data["x_start"], data["controls_init"], data["stage"], P)
        assert result.status == cilqr.Status.CONVERGED
        costs.append(result.cost)
    ipopt = float(data["ipopt_cost"])
    assert abs(costs[0] - costs[1]) <= 1e-10 * costs[1], costs
    assert abs(costs[0] - ipopt) <= 1e-6 * ipopt, (costs[0], ipopt)


@pytest.mark.parametrize("horizon", [300, 37, 10])
def test_overlapped_linearization_and_backward_pass_change_nothing_but_time(vehicle, horizon):
    """threads = 2 overlaps linearization and backward pass in chunks of the horizon (the last one
    partial for 37, a single one for 10); every iterate is bit for bit that of one thread."""
    from flightstack.planning import rhno

    data = np.load(DATA)
    P = rhno.pack_params(vehicle, rhno.ModelOptions(thrust_margin=0.0))
    results = []
    for threads in (1, 2):
        solver = cilqr.Solver(rhno.problem(vehicle), horizon, cilqr.Settings(max_iterations=8, max_outer=4, threads=threads))
        results.append(solver.solve(data["x_start"], data["controls_init"][:horizon], data["stage"][:horizon], P))
        solver.close()
    assert results[0].iterations >= 2
    assert np.array_equal(results[0].controls, results[1].controls)
    assert results[0].cost == results[1].cost and results[0].iterations == results[1].iterations


def test_overlapped_direction_raises_the_regularization_as_the_serial_one():
    """A control cost that is negative (Quu indefinite until reg outweighs it): the overlapped
    pass fails, and the regularization goes up exactly as in the serial compute_direction."""
    from test_cilqr import A_DI, B_DI, _params

    T = 40
    P = _params(A_DI, B_DI, np.array([1.0, 0.1]), np.array([-0.02]), np.array([50.0, 50.0]))
    results, regularization = [], []
    for threads in (1, 2):
        settings = cilqr.Settings(max_iterations=5, threads=threads)
        solver = cilqr.Solver(_problem(2, 1), T, settings)
        results.append(solver.solve(np.array([-2.0, 0.0]), np.zeros((T, 1)), np.zeros((T, 2)), P))
        regularization.append(float(solver.out[kernels.Out.REGULARIZATION]))
        solver.close()
    serial, overlapped = results
    assert serial.iterations >= 1 and np.all(np.isfinite(serial.controls))
    # The first backward pass (reg 1e-6) failed: reg ended orders of magnitude above its start.
    assert regularization[0] > 1e3 * settings.regularization_initial
    assert regularization[0] == regularization[1]
    assert np.array_equal(serial.controls, overlapped.controls)
    assert (serial.cost, serial.iterations, serial.status) == (overlapped.cost, overlapped.iterations, overlapped.status)


@pytest.mark.parametrize("serial", [False, True])
def test_linearize_and_direction_equals_linearize_then_backward_pass(vehicle, serial):
    """The overlapped kernel called directly, on two threads and in its serial fallback (what a
    stalled phase switches to): the same derivatives, gains and expected decrease as LINEARIZE
    followed by BACKWARD_PASS, bit for bit."""
    import numba

    from flightstack.planning import rhno

    data = np.load(DATA)
    P = rhno.pack_params(vehicle, rhno.ModelOptions(thrust_margin=0.0))
    problem = rhno.problem(vehicle)
    T = 300
    solver = cilqr.Solver(problem, T, cilqr.Settings(max_iterations=1))
    solver.solve(data["x_start"], data["controls_init"], data["stage"], P)
    U, X, C, AUX = solver.traj
    lam = np.where(C > -1.0, 0.05, 0.0)
    args = (X, U, data["stage"], P, lam, solver.mu, C, AUX)
    outputs = []
    for overlapped in (False, True):
        lq = [np.full_like(a, np.nan) for a in (*solver.lq, solver.lxT, solver.lxxT)]
        K, d = np.zeros_like(solver.K), np.zeros_like(solver.d)
        if overlapped:
            numba.set_num_threads(min(2, numba.config.NUMBA_NUM_THREADS))
            busy = np.array([0.0, 1.0 if serial else 0.0])
            ok, dV1, dV2 = problem.kernels["LINEARIZE_AND_DIRECTION"](*args, *lq, 1e-6, MIN_PIVOT, K, d, busy)
            assert busy[0] > 0.0
        else:
            problem.kernels["LINEARIZE"](*args, *lq, 0, T)
            ok, dV1, dV2 = problem.kernels["BACKWARD_PASS"](*lq[:7], lq[9], lq[10], 1e-6, MIN_PIVOT, K, d)
        outputs.append((ok, dV1, dV2, K, d, lq))
    (ok_s, dV1_s, dV2_s, K_s, d_s, lq_s), (ok_o, dV1_o, dV2_o, K_o, d_o, lq_o) = outputs
    assert ok_s and ok_o and (dV1_s, dV2_s) == (dV1_o, dV2_o)
    assert np.array_equal(K_s, K_o) and np.array_equal(d_s, d_o)
    assert all(np.array_equal(a, b) for a, b in zip(lq_s, lq_o))      # every derivative written (no NaN left)
