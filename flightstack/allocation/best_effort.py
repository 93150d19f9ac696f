"""Best-effort allocation of a request no thrusts in bounds can make: lift first.

A motor failure can leave the controller's wrench out of reach. The answer the motors give then
decides whether the vehicle stays in the air, so the priority is fixed (docs/failures.md):

1. **lift** against gravity: the body force along the world's up direction d = R^T e3,
   l(u) = c^T u with c = A_f^T d. It is held at

       l* = clip(l_req, l_min, l_max),   l_req = d^T f_req (the world z force asked for),

   where l_max = sum_i max(c_i lo_i, c_i hi_i) and l_min = sum_i min(c_i lo_i, c_i hi_i) are the most
   and least lift any thrusts in bounds make at this attitude (a box: the extremes are per motor).
   A hard equality: the vehicle never gets less lift than it could have at its attitude, so it is
   never all-zero while the request asks for lift and some is possible;
2. **attitude**: among the thrusts with that lift, the torque error, weighted 2x the force error
   (``TORQUE_WEIGHT``; docs/failures.md says how it was chosen);
3. **the rest**: the force error. Its part along d is fixed by 1, so what is traded is the
   horizontal force.

    u* = argmin |W (A u - w)|^2 + eps |u|^2   s.t.  c^T u = l*,  lo <= u <= hi

A box-and-one-equality QP, solved with piqp. When l* is an extreme (l_req beyond what the motors
make), the equality leaves only the face of the box where every motor with c_i != 0 sits at the
bound that maximizes (minimizes) its lift: those motors are fixed there and the QP runs over the
others (an interior-point solver on a face with no interior would stall). If the solver fails, the
point on the segment between the two extreme-lift vertices with lift l* is used: in bounds, with
exactly the lift, and finite whatever happens.
"""

from __future__ import annotations

import numpy as np
import piqp

#: W's torque/force ratio [N per N m]: attitude before the horizontal force. Chosen by a sweep of
#: {1, 2, 3, 10, 30} over the eight single failures in hover (docs/failures.md): 10 (the bounded
#: wrench fit's) lets the turn to a feasible attitude cost metres of horizontal force, 1 loses the
#: attitude and the vehicle falls.
TORQUE_WEIGHT = 2.0
#: eps of the regularization (N^-2 in the W norm): picks one u among equally good ones.
REGULARIZATION = 1e-6
#: |c_i| below this [1] counts as a motor that makes no lift (it stays free at an extreme lift).
LIFT_COLUMN_TOLERANCE = 1e-9
#: lift within this [N] of an extreme counts as the extreme.
EXTREME_TOLERANCE = 1e-9


def lift_range(A: np.ndarray, lo: np.ndarray, hi: np.ndarray, up_body: np.ndarray) -> tuple[float, float, np.ndarray]:
    """(l_min, l_max, c): the least and most lift d^T A_f u [N] over lo <= u <= hi, and c = A_f^T d."""
    c = A[:3].T @ up_body
    return float(np.sum(np.minimum(c * lo, c * hi))), float(np.sum(np.maximum(c * lo, c * hi))), c


class LiftFirstAllocation:
    """Args: allocation matrix A (6, n); per-motor bounds lo, hi (n,) [N] (a failed motor [0, 0])."""

    def __init__(self, allocation_matrix: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                 torque_weight: float = TORQUE_WEIGHT, regularization: float = REGULARIZATION) -> None:
        self.A = np.ascontiguousarray(allocation_matrix, dtype=float)
        self.lo = np.array(lo, dtype=float)
        self.hi = np.array(hi, dtype=float)
        n = self.A.shape[1]
        weights = np.array([1.0, 1.0, 1.0, torque_weight, torque_weight, torque_weight]) ** 2
        self._AtW = self.A.T * weights
        self._hessian = self._AtW @ self.A + regularization * np.eye(n)
        self._solver = piqp.DenseSolver()
        s = self._solver.settings
        s.verbose = False
        s.max_iter = 100

    def lift(self, thrust: np.ndarray, up_body: np.ndarray) -> float:
        """The lift d^T A_f u [N] of thrusts u (n,)."""
        return float(up_body @ (self.A[:3] @ thrust))

    def target_lift(self, wrench_body: np.ndarray, up_body: np.ndarray) -> float:
        """l* [N]: the requested lift, within what the motors make at this attitude."""
        l_min, l_max, _ = lift_range(self.A, self.lo, self.hi, up_body)
        return min(max(float(up_body @ wrench_body[:3]), l_min), l_max)

    def solve(self, wrench_body: np.ndarray, up_body: np.ndarray) -> np.ndarray:
        """Thrusts (n,) [N] in bounds with lift l* whose wrench is closest to wrench_body (6,) in the
        W norm. up_body (3,): the world's up direction in the body frame (unit)."""
        l_min, l_max, c = lift_range(self.A, self.lo, self.hi, up_body)
        target = min(max(float(up_body @ wrench_body[:3]), l_min), l_max)
        at_max = c >= 0.0
        vertex_max = np.where(at_max, self.hi, self.lo)        # the most lift
        vertex_min = np.where(at_max, self.lo, self.hi)        # the least
        lo, hi = self.lo.copy(), self.hi.copy()
        lifting = np.abs(c) > LIFT_COLUMN_TOLERANCE
        extreme = None
        if target >= l_max - EXTREME_TOLERANCE:
            extreme = vertex_max
        elif target <= l_min + EXTREME_TOLERANCE:
            extreme = vertex_min
        if extreme is not None:
            lo = np.where(lifting, extreme, lo)
            hi = np.where(lifting, extreme, hi)
            equality = None
        else:
            equality = (np.asfortranarray(c.reshape(1, -1)), np.array([target]))
        u = self._qp(wrench_body, lo, hi, equality)
        if u is None:
            span = l_max - l_min
            share = 0.0 if span <= 0.0 else (target - l_min) / span
            u = vertex_min + share * (vertex_max - vertex_min)
        return np.clip(u, self.lo, self.hi)

    def _qp(self, wrench_body, lo, hi, equality) -> np.ndarray | None:
        # Motors pinned to one thrust (a failed motor, a lifting motor at an extreme lift) are not
        # variables: piqp was measured to call a feasible problem with a [0, 0] motor primal
        # infeasible. Set up afresh each time: a dense setup of 8 variables costs microseconds, and
        # piqp's update path (a changed equality row) was measured to stall at its iteration limit
        # where a fresh setup converges in ~30 iterations.
        free = hi > lo
        u = lo.copy()
        if not free.any():
            return u
        H = self._hessian
        g = -(self._AtW @ wrench_body) + H[:, ~free] @ lo[~free]
        Ceq, beq = None, None
        if equality is not None:
            row, target = equality
            Ceq = np.asfortranarray(row[:, free])
            beq = target - row[:, ~free] @ lo[~free]
        self._solver.setup(np.asfortranarray(H[np.ix_(free, free)]), g[free], Ceq, beq, None, None, None,
                           lo[free], hi[free])
        if self._solver.solve() != piqp.PIQP_SOLVED:
            return None
        u[free] = np.array(self._solver.result.x)
        return u if np.all(np.isfinite(u)) else None
