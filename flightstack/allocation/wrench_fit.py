"""Bounded wrench fit for requests no thrusts in bounds can make.

    u* = argmin_u |W (A u - w)|^2 + eps |u|^2   s.t.  u_min <= u <= u_max,

with W weighting torque above force ("attitude first": a vehicle that keeps its attitude can still
recover its position, the reverse rarely holds). A box-constrained QP in n variables, solved with
piqp; the result is clipped, so it is finite and in bounds whatever the solver reports.
"""

from __future__ import annotations

import numpy as np
import piqp


class BoundedWrenchFit:
    """Args: allocation_matrix A (6, n); thrust bounds (n,) [N]; torque_weight: W's torque/force ratio."""

    def __init__(self, allocation_matrix: np.ndarray, thrust_min: np.ndarray, thrust_max: np.ndarray,
                 torque_weight: float = 10.0, regularization: float = 1e-6) -> None:
        self.A = np.asarray(allocation_matrix, float)
        self.thrust_min = np.asarray(thrust_min, float)
        self.thrust_max = np.asarray(thrust_max, float)
        n = self.A.shape[1]
        self._weights = np.array([1.0, 1.0, 1.0, torque_weight, torque_weight, torque_weight]) ** 2
        self._AtW = self.A.T * self._weights
        hessian = self._AtW @ self.A + regularization * np.eye(n)
        self._solver = piqp.DenseSolver()
        self._solver.settings.verbose = False
        self._solver.settings.max_iter = 100
        self._solver.setup(np.asfortranarray(hessian), np.zeros(n), None, None, None, None, None,
                           self.thrust_min.copy(), self.thrust_max.copy())

    def solve(self, wrench_body: np.ndarray) -> np.ndarray:
        """Thrusts (n,) [N] in bounds whose wrench is closest to wrench_body (6,) in the W norm."""
        self._solver.update(c=-(self._AtW @ wrench_body))
        status = self._solver.solve()
        if status == piqp.PIQP_SOLVED:
            u = np.array(self._solver.result.x)
        else:
            u = np.clip(np.linalg.lstsq(self.A, wrench_body, rcond=None)[0], self.thrust_min, self.thrust_max)
        return np.clip(u, self.thrust_min, self.thrust_max)
