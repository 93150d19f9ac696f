"""``asym1``: a one-step actuation-aware allocator (the paper's idea at horizon one, no thread).

Of the exact allocations u_cmd = u0 + N X in bounds, choose the one whose predicted next motor
state changes least under the asymmetric motor model (``equations.motor_step``):

    u_act,k+1 = u_act,k + alpha(e) e,   e = u_cmd - u_act,k,   alpha = alpha_rise if e >= 0 else alpha_fall
    X* = argmin_X sum_i (alpha(e_i) e_i)^2

The cost is convex and continuously differentiable (two parabolas meeting at e_i = 0 with zero
slope), a weighted least-distance QP once the sign pattern of e is fixed. We iterate: fix the
pattern, solve the QP exactly, read the pattern of the solution. A solution whose pattern is the
one it was solved with satisfies the KKT conditions of the true cost (same gradient), so it is
the optimum; after ``max_patterns`` without that, the best iterate is used (counted in
``uncertified``). u_act,k is the estimator's motor state (the previous command when none is given).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numba import njit

from flightstack.jit import KERNEL
from flightstack.messages import AllocationStatus
from flightstack.allocation.exact_qp import SOLVED, nullspace_allocation
from flightstack.allocation.mbno import MBNOAllocator

if TYPE_CHECKING:
    from flightstack.vehicle.params import VehicleParams


def predicted_change_cost(u_cmd: np.ndarray, u_act: np.ndarray, alpha_rise: float, alpha_fall: float) -> float:
    """sum_i (u_act,k+1 - u_act,k)_i^2 [N^2] under the motor model."""
    e = u_cmd - u_act
    return float(np.sum((np.where(e >= 0.0, alpha_rise, alpha_fall) * e) ** 2))


@njit(**KERNEL)
def _change_cost(u, u_act, alpha_rise, alpha_fall):
    cost = 0.0
    for i in range(u.shape[0]):
        e = u[i] - u_act[i]
        step = (alpha_rise if e >= 0.0 else alpha_fall) * e
        cost += step * step
    return cost


@njit(**KERNEL)
def pattern_iteration(nominal, u_act, start, N, lower, upper, alpha_rise, alpha_fall, max_patterns):
    """The sign-pattern iteration with the exact solver (k <= 2). Returns (u, patterns used, certified)."""
    n, k = N.shape
    best = start.copy()
    best_cost = _change_cost(start, u_act, alpha_rise, alpha_fall)
    rising = start - u_act >= 0.0
    offset = nominal - u_act
    weights = np.empty(n)
    for count in range(1, max_patterns + 1):
        for i in range(n):
            a = alpha_rise if rising[i] else alpha_fall
            weights[i] = a * a
        WN = N * weights.reshape(n, 1)
        status, x, u = nullspace_allocation(nominal, N.T @ WN, WN.T @ offset, N, lower, upper)
        if status != SOLVED:
            break
        cost = _change_cost(u, u_act, alpha_rise, alpha_fall)
        if cost < best_cost:
            best[:] = u
            best_cost = cost
        consistent = True
        for i in range(n):
            e = u[i] - u_act[i]
            # e_i == 0 (to rounding) contributes nothing whatever its weight: either side is consistent
            if (e >= 0.0) != rising[i] and abs(e) >= 1e-12:
                consistent = False
            rising[i] = e >= 0.0
        if consistent:
            return u, count, True
    return best, max_patterns, False


class OneStepActuationAllocator(MBNOAllocator):
    name = "asym1"
    uses_motor_state = True

    def __init__(self, vehicle: VehicleParams, thrust_margin: float = 0.0, max_patterns: int = 8) -> None:
        self.alpha_rise, self.alpha_fall = vehicle.motor_alphas()
        self.max_patterns = int(max_patterns)
        self.previous: np.ndarray | None = None
        self.uncertified = 0
        super().__init__(vehicle, thrust_margin)

    def _allocate(self, wrench, nominal, nullspace_reference, motor_thrust):
        static, status, iterations = self.solve_static(wrench, nominal, self._identity, self._zero)
        if status in (AllocationStatus.OK, AllocationStatus.MARGIN_RELAXED):
            u_act = motor_thrust if motor_thrust is not None else (static if self.previous is None else self.previous)
            solver = self.solver if status == AllocationStatus.OK else self.solver_without_margin
            static, more = self._minimize(nominal, u_act, static, solver)
            iterations += more
        self.previous = np.clip(static, self.u_min, self.u_max)
        return static, status, iterations

    def _minimize(self, nominal, u_act, start, solver):
        if solver.exact:
            u, count, certified = pattern_iteration(nominal, u_act, start, self.nullspace, solver.lower, solver.upper,
                                                    self.alpha_rise, self.alpha_fall, self.max_patterns)
            self.uncertified += not certified
            return u, count
        N, a_r, a_f = self.nullspace, self.alpha_rise, self.alpha_fall
        best, best_cost = start, predicted_change_cost(start, u_act, a_r, a_f)
        rising = start - u_act >= 0.0
        offset = nominal - u_act
        for count in range(1, self.max_patterns + 1):
            weights = np.where(rising, a_r * a_r, a_f * a_f)
            feasible, _, x, _ = solver.solve(nominal, N.T @ (weights[:, None] * N), N.T @ (weights * offset))
            if not feasible:
                break
            u = nominal + N @ x
            cost = predicted_change_cost(u, u_act, a_r, a_f)
            if cost < best_cost:
                best, best_cost = u, cost
            pattern = u - u_act >= 0.0
            # e_i == 0 (to rounding) contributes nothing whatever its weight: either side is consistent
            consistent = (pattern == rising) | (np.abs(u - u_act) < 1e-12)
            if np.all(consistent):
                return u, count
            rising = pattern
        self.uncertified += 1
        return best, self.max_patterns
