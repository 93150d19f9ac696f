"""MBNO and the nullspace QP against independent solutions; bounds and bad input."""

import itertools

import numpy as np
import pytest
import scipy.optimize

from flightstack.allocation import MBNOAllocator, NonFiniteInputError
from flightstack.allocation.stage import AllocatorStage
from flightstack.messages import AllocationSource, AllocationStatus, WrenchRequest


def least_distance_2d(N, u0, lb, ub, ref):
    """Exact solution of min 1/2|X - ref|^2 s.t. lb <= u0 + N X <= ub by enumeration.

    A convex QP in 2-D attains its optimum at the unconstrained point, on one constraint line
    (the projection of ref onto it) or at a vertex (two lines). Enumerate all feasible candidates.
    Returns X or None when the polygon is empty.
    """
    G = np.vstack([N, -N])
    h = np.concatenate([ub - u0, u0 - lb])
    tol = 1e-9

    def feasible(x):
        return np.all(G @ x <= h + tol)

    candidates = [ref]
    for i in range(len(h)):
        g = G[i]
        candidates.append(ref - (g @ ref - h[i]) / (g @ g) * g)
    for i, j in itertools.combinations(range(len(h)), 2):
        M = np.vstack([G[i], G[j]])
        if abs(np.linalg.det(M)) > 1e-12:
            candidates.append(np.linalg.solve(M, [h[i], h[j]]))
    best = None
    for x in candidates:
        if feasible(x) and (best is None or np.sum((x - ref) ** 2) < np.sum((best - ref) ** 2)):
            best = x
    return best


def random_feasible_wrenches(vehicle, rng, count):
    u = rng.uniform(vehicle.thrust_min, vehicle.thrust_max, size=(count, vehicle.rotor_count))
    return u @ vehicle.allocation_matrix.T


def test_nominal_allocation_reproduces_random_wrenches(vehicle, rng):
    alloc = MBNOAllocator(vehicle)
    for w in rng.standard_normal((500, 6)) * 30.0:
        result = alloc.allocate(w)
        assert np.max(np.abs(vehicle.allocation_matrix @ result.nominal - w)) < 1e-9


def test_mbno_reproduces_feasible_wrenches_exactly(vehicle, rng):
    alloc = MBNOAllocator(vehicle)
    for w in random_feasible_wrenches(vehicle, rng, 2000):
        result = alloc.allocate(w)
        assert result.status == AllocationStatus.OK
        assert np.max(np.abs(vehicle.allocation_matrix @ result.thrust - w)) < 1e-9


def test_mbno_equals_exact_enumeration(vehicle, rng):
    alloc = MBNOAllocator(vehicle)
    N, lb, ub = vehicle.nullspace, vehicle.thrust_min, vehicle.thrust_max
    worst = 0.0
    for w in random_feasible_wrenches(vehicle, rng, 3000):
        result = alloc.allocate(w)
        x_exact = least_distance_2d(N, result.nominal, lb, ub, np.zeros(2))
        assert x_exact is not None
        worst = max(worst, np.linalg.norm(result.nullspace_coordinates - x_exact))
    assert worst < 1e-6


def test_plan_tracking_qp_equals_exact_enumeration(vehicle, rng):
    alloc = MBNOAllocator(vehicle)
    N, lb, ub = vehicle.nullspace, vehicle.thrust_min, vehicle.thrust_max
    for w in random_feasible_wrenches(vehicle, rng, 1000):
        ref = rng.standard_normal(2) * 20.0
        result = alloc.allocate(w, ref)
        x_exact = least_distance_2d(N, result.nominal, lb, ub, ref)
        assert np.linalg.norm(result.nullspace_coordinates - x_exact) < 1e-6


def test_mbno_matches_scipy_slsqp(vehicle, rng):
    alloc = MBNOAllocator(vehicle)
    N, lb, ub = vehicle.nullspace, vehicle.thrust_min, vehicle.thrust_max
    for w in random_feasible_wrenches(vehicle, rng, 200):
        result = alloc.allocate(w)
        u0 = result.nominal
        cons = [{"type": "ineq", "fun": lambda x: u0 + N @ x - lb, "jac": lambda x: N},
                {"type": "ineq", "fun": lambda x: ub - u0 - N @ x, "jac": lambda x: -N}]
        start = N.T @ (np.clip(u0, lb + 1, ub - 1) - u0)
        ref = scipy.optimize.minimize(lambda x: 0.5 * x @ x, start, jac=lambda x: x, constraints=cons,
                                      method="SLSQP", options={"ftol": 1e-14, "maxiter": 500})
        assert 0.5 * result.nullspace_coordinates @ result.nullspace_coordinates <= ref.fun + 1e-6


def test_bounds_hold_for_infeasible_requests(vehicle, rng):
    alloc = MBNOAllocator(vehicle)
    infeasible = 0
    for w in rng.standard_normal((1000, 6)) * 400.0:
        result = alloc.allocate(w)
        assert np.all(np.isfinite(result.thrust))
        assert np.all(result.thrust >= vehicle.thrust_min) and np.all(result.thrust <= vehicle.thrust_max)
        if result.status == AllocationStatus.WRENCH_INFEASIBLE:
            infeasible += 1
    assert infeasible > 500          # the test does exercise the infeasible path


def test_infeasible_fit_prefers_torque(vehicle):
    alloc = MBNOAllocator(vehicle)
    # Far more force than the rotors make, and a modest torque: the fit keeps the torque closer.
    w = np.array([0.0, 0.0, 2000.0, 2.0, -1.0, 0.5])
    result = alloc.allocate(w)
    assert result.status == AllocationStatus.WRENCH_INFEASIBLE
    made = vehicle.allocation_matrix @ result.thrust
    assert np.linalg.norm(made[3:] - w[3:]) < 0.05 * np.linalg.norm(made[:3] - w[:3])


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_wrench_rejected_with_message(vehicle, bad):
    alloc = MBNOAllocator(vehicle)
    w = np.array([0.0, 0.0, 31.0, 0.0, bad, 0.0])
    with pytest.raises(NonFiniteInputError, match="finite"):
        alloc.allocate(w)


def _request(wrench):
    return WrenchRequest(np.zeros(3), np.zeros(3), np.asarray(wrench, float), np.zeros(3))


def test_stage_holds_previous_command_on_nan_and_reports(vehicle):
    messages = []
    stage = AllocatorStage(vehicle, report=messages.append)
    good = stage.update(0, _request(vehicle.hover_wrench_body()))
    bad = stage.update(1, _request([np.nan, 0, 0, 0, 0, 0]))
    assert bad.status == AllocationStatus.INPUT_REJECTED
    assert np.array_equal(bad.thrust, good.thrust)
    assert messages and "rejected" in messages[0]
    after = stage.update(2, _request(vehicle.hover_wrench_body()))
    assert after.status == AllocationStatus.OK


def test_stage_ignores_non_finite_plan_and_uses_mbno(vehicle):
    stage = AllocatorStage(vehicle)
    mbno = stage.update(0, _request(vehicle.hover_wrench_body()))
    cmd = stage.update(1, _request(vehicle.hover_wrench_body()), np.array([np.nan, 1.0]))
    assert cmd.source == AllocationSource.MBNO
    assert np.allclose(cmd.thrust, mbno.thrust)
    assert stage.status_counts[AllocationStatus.INPUT_REJECTED] == 1
