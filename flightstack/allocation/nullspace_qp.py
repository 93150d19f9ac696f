"""The nullspace QP behind MBNO and plan tracking (docs/design.md, sections 2.3 and 3.7).

    X* = argmin_X 1/2 |X - X_ref|^2   s.t.  u_min <= u0 + N X <= u_max,   u_cmd = u0 + N X*.

With N orthonormal and u0 = A^+ w in the row space of A (so N^T u0 = 0), X_ref = 0 is the paper's
MBNO (eq. 14); X_ref = X_plan makes the planner's output reach the motors with the bounds enforced.
Every u0 + N X makes the same wrench, so the QP only picks among exact allocations.
Solved with piqp's dense interior-point solver, set up once and updated per tick, then polished:
an interior-point iterate sits ~1e-9 off its active bounds, so the active set it identifies is
solved exactly (as OSQP's polish does), which makes the wrench exact to rounding and the bounds hold
without clipping away wrench accuracy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import piqp
from numba import njit

from flightstack.jit import KERNEL


@dataclass(slots=True)
class QPResult:
    feasible: bool            # False: no X puts every thrust in bounds (the wrench is infeasible)
    solved: bool              # the solver converged (to the optimum or to an infeasibility proof)
    coordinates: np.ndarray   # (k,) X*, meaningful when feasible
    thrust: np.ndarray        # (n,) u0 + N X*, clipped to the bounds against solver tolerance
    iterations: int


class NullspaceQP:
    """Least-distance QP over the k-dimensional nullspace, k = n - 6 (2 for the OmniOcta).

    Args:
        nullspace: N (n, k), orthonormal basis of ker A.
        thrust_min, thrust_max: (n,) bounds [N].
        tolerance: piqp's absolute and relative tolerance.
    """

    def __init__(self, nullspace: np.ndarray, thrust_min: np.ndarray, thrust_max: np.ndarray,
                 tolerance: float = 1e-10) -> None:
        self.nullspace = np.ascontiguousarray(nullspace, dtype=float)
        self.thrust_min = np.asarray(thrust_min, float)
        self.thrust_max = np.asarray(thrust_max, float)
        n, k = self.nullspace.shape
        self._solver = piqp.DenseSolver()
        s = self._solver.settings
        s.verbose = False
        s.eps_abs = tolerance
        s.eps_rel = tolerance
        s.max_iter = 60
        s.compute_timings = False
        u0 = np.zeros(n)
        self._solver.setup(np.asfortranarray(np.eye(k)), np.zeros(k), None, None,
                           np.asfortranarray(self.nullspace),
                           self.thrust_min - u0, self.thrust_max - u0)

    def solve(self, nominal: np.ndarray, reference: np.ndarray) -> QPResult:
        """Solve for nominal u0 (n,) [N] and nullspace reference X_ref (k,). Inputs must be finite."""
        self._solver.update(c=-reference, h_l=self.thrust_min - nominal, h_u=self.thrust_max - nominal)
        status = self._solver.solve()
        result = self._solver.result
        iterations = int(result.info.iter)
        if status == piqp.PIQP_SOLVED:
            x = polish_active_set(result.x, nominal, reference, result.z_l, result.z_u,
                                  self.nullspace, self.thrust_min, self.thrust_max)
            thrust = np.clip(nominal + self.nullspace @ x, self.thrust_min, self.thrust_max)
            return QPResult(True, True, x, thrust, iterations)
        infeasible = status == piqp.PIQP_PRIMAL_INFEASIBLE
        return QPResult(False, infeasible, np.zeros(self.nullspace.shape[1]),
                        np.clip(nominal, self.thrust_min, self.thrust_max), iterations)


@njit(**KERNEL)
def polish_active_set(x, nominal, reference, dual_lower, dual_upper, nullspace, thrust_min, thrust_max):
    """Re-solve the QP exactly on the active set read off an interior-point solution x (k,).

    A bound is active when it is tight (slack < 1e-4 N) and its multiplier is not negligible, so a
    bound that merely passes near the optimum is not forced to equality. On active rows E X = d:
    X = X_ref - E^T (E E^T)^-1 (E X_ref - d). Returns the polished point if it is feasible to 1e-12,
    else x unchanged (also when more bounds are active than there are dimensions).
    """
    n, k = nullspace.shape
    u = nominal + nullspace @ x
    gap = 0.0
    for j in range(k):
        gap = max(gap, abs(reference[j] - x[j]))
    dual_tol = 1e-7 * max(1.0, gap)
    E = np.zeros((k, k))
    d = np.zeros(k)
    m = 0
    for i in range(n):
        is_lower = u[i] - thrust_min[i] < 1e-4 and dual_lower[i] > dual_tol
        is_upper = thrust_max[i] - u[i] < 1e-4 and dual_upper[i] > dual_tol
        if not (is_lower or is_upper):
            continue
        if m == k:
            return x
        E[m] = nullspace[i]
        d[m] = (thrust_min[i] if is_lower else thrust_max[i]) - nominal[i]
        m += 1
    if m == 0:
        return x
    Em = E[:m]
    gram = Em @ Em.T
    if np.linalg.cond(gram) > 1e10:
        return x
    polished = reference - Em.T @ np.linalg.solve(gram, Em @ reference - d[:m])
    u_pol = nominal + nullspace @ polished
    for i in range(n):
        if u_pol[i] < thrust_min[i] - 1e-12 or u_pol[i] > thrust_max[i] + 1e-12:
            return x
    return polished
