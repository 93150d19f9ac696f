"""The lift-first best-effort allocation (flightstack/allocation/best_effort.py) against independent
answers: the most lift at an attitude from scipy's LP (HiGHS), the attitude-then-force optimum
among the thrusts with that lift from BVLS, and through the stage for every allocator."""

import itertools

import numpy as np
import pytest
from scipy.optimize import linprog, lsq_linear
from scipy.spatial.transform import Rotation

from flightstack.allocation import ALLOCATORS
from flightstack.allocation.best_effort import REGULARIZATION, TORQUE_WEIGHT, LiftFirstAllocation
from flightstack.allocation.stage import AllocatorStage
from flightstack.messages import AllocationStatus, WrenchRequest
from flightstack.vehicle.params import load_vehicle

FAILURES = [(m,) for m in range(8)] + [(1, 2), (0, 6), (2, 5)]


def bounds(v, failed):
    lo = np.array(v.thrust_min, float)
    hi = np.array(v.thrust_max, float)
    lo[list(failed)] = hi[list(failed)] = 0.0
    return lo, hi


def lp_max_lift(A, lo, hi, up):
    """max d^T A_f u over the box, by HiGHS (not the closed form the module uses)."""
    res = linprog(-(A[:3].T @ up), bounds=list(zip(lo, hi)), method="highs")
    assert res.status == 0
    return -res.fun


def hover_request(v, R, extra=np.zeros(6)):
    return np.concatenate([R.T @ np.array([0.0, 0.0, v.mass * v.gravity]), np.zeros(3)]) + extra


@pytest.mark.parametrize("failed", FAILURES)
def test_lift_is_the_most_the_lp_finds_when_the_request_asks_more(failed):
    v = load_vehicle()
    A = v.allocation_matrix
    lo, hi = bounds(v, failed)
    best = LiftFirstAllocation(A, lo, hi)
    for k, R in enumerate(Rotation.random(12, random_state=7).as_matrix()):
        up = R[2]
        l_max = lp_max_lift(A, lo, hi, up)
        assert l_max > 0.0                       # some lift is possible at every one of these
        # ask far more lift than any motors make (a falling vehicle's position loop does)
        w = hover_request(v, R) * 20.0 + np.r_[0, 0, 0, 3.0, -2.0, 1.0]
        u = best.solve(w, up)
        assert np.all(u >= lo - 1e-12) and np.all(u <= hi + 1e-12)
        assert best.lift(u, up) == pytest.approx(l_max, abs=1e-6)
        assert np.any(u > 0.0)


@pytest.mark.parametrize("failed", FAILURES)
def test_lift_is_the_requested_one_when_it_is_possible_and_attitude_comes_next(failed):
    """Inside the lift range the lift is exactly the requested one, and the thrusts are the optimum
    of the weighted wrench error among all thrusts with that lift (BVLS, independently)."""
    v = load_vehicle()
    A = v.allocation_matrix
    lo, hi = bounds(v, failed)
    best = LiftFirstAllocation(A, lo, hi)
    sqrt_w = np.array([1, 1, 1, TORQUE_WEIGHT, TORQUE_WEIGHT, TORQUE_WEIGHT], float)
    rng = np.random.default_rng(len(failed) * 10 + failed[0])
    checked = 0
    for R in Rotation.random(8, random_state=11).as_matrix():
        up = R[2]
        w = hover_request(v, R, np.r_[rng.normal(0, 5, 3), rng.normal(0, 3, 3)])
        l_req = float(up @ w[:3])
        if l_req >= lp_max_lift(A, lo, hi, up) - 1e-3:
            continue
        u = best.solve(w, up)
        assert best.lift(u, up) == pytest.approx(l_req, abs=1e-6)
        c = A[:3].T @ up

        def cost(x):
            r = sqrt_w * (A @ x - w)
            return float(r @ r + REGULARIZATION * x @ x)

        # the same problem as one bounded least squares (BVLS), the lift equality a row of weight 1e5
        # (over the working motors: BVLS wants lo < hi, and a failed motor is 0 anyway)
        on = hi > lo
        k = int(on.sum())
        rows = np.vstack([sqrt_w[:, None] * A[:, on], np.sqrt(REGULARIZATION) * np.eye(k), 1e5 * c[None, on]])
        rhs = np.concatenate([sqrt_w * w, np.zeros(k), [1e5 * l_req]])
        ref_on = lsq_linear(rows, rhs, bounds=(lo[on], hi[on]), method="bvls", tol=1e-14).x
        ref = np.zeros_like(u)
        ref[on] = ref_on
        assert abs(c @ ref - l_req) < 1e-6
        assert cost(u) <= cost(ref) + 1e-4 + 1e-6 * cost(ref)
        checked += 1
    assert checked >= 3


def test_level_hover_with_motor_3_off_is_not_all_zero_through_the_stage():
    """The case of issue 24: the torque-first fit's closest wrench at level with motor 3 off was
    no thrust at all. Through the stage, MBNO's infeasible tick now keeps the weight's lift."""
    v = load_vehicle()
    lo, hi = bounds(v, (2,))
    stage = AllocatorStage(v)
    stage.set_actuator_bounds(lo, hi)
    w = v.hover_wrench_body()
    request = WrenchRequest(np.array([0, 0, v.mass * v.gravity]), np.zeros(3), w, np.zeros(3))
    old = stage.algorithm.allocate(w)
    assert old.status == AllocationStatus.WRENCH_INFEASIBLE
    g = v.mass * v.gravity
    assert (v.allocation_matrix @ old.thrust)[2] < 0.5 * g      # the torque-first fit lets it fall
    cmd = stage.update(0, request, up_body=np.array([0.0, 0.0, 1.0]))
    lift = float((v.allocation_matrix @ cmd.thrust)[2])
    assert lift == pytest.approx(min(v.mass * v.gravity, lp_max_lift(v.allocation_matrix, lo, hi, np.r_[0, 0, 1.0])),
                                 abs=1e-6)
    assert cmd.thrust[2] == 0.0 and np.all(cmd.thrust >= lo) and np.all(cmd.thrust <= hi)
    assert stage.best_effort_ticks == 1


@pytest.mark.parametrize("name", list(ALLOCATORS))
@pytest.mark.parametrize("failed", [(1,), (5,), (1, 2)])
def test_every_allocator_keeps_the_achievable_lift(name, failed):
    v = load_vehicle()
    A = v.allocation_matrix
    lo, hi = bounds(v, failed)
    stage = AllocatorStage(v, algorithm=ALLOCATORS[name].build(v, 0.0))
    stage.set_actuator_bounds(lo, hi)
    for R in itertools.islice(Rotation.random(6, random_state=5).as_matrix(), 6):
        up = R[2]
        w = hover_request(v, R, np.r_[0, 0, 0, 2.0, -1.0, 0.5])
        request = WrenchRequest(R @ w[:3], w[3:], w, np.zeros(3))
        cmd = stage.update(0, request, motor_thrust=stage.last_command.thrust, up_body=up)
        made = np.max(np.abs(cmd.unallocated_wrench)) <= 1e-6
        lift = float(up @ (A[:3] @ cmd.thrust))
        achievable = min(float(up @ w[:3]), lp_max_lift(A, lo, hi, up))
        assert made or lift >= achievable - 1e-5, (name, failed, lift, achievable)
        assert np.all(cmd.thrust >= lo - 1e-12) and np.all(cmd.thrust <= hi + 1e-12)
