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
2. **attitude**, then 3. **the rest** (the horizontal force: its part along d is fixed by 1), each
   along its requested direction where that is possible, else closest:

   * along (direct allocation, Durham's direction-preserving idea): with tau_req the requested
     torque and f_h the requested force's part across d, the largest s_tau, then s_f, in [0, 1]
     with A u = [l* d + s_f f_h; s_tau tau_req] in bounds (an LP: maximize s_tau + 1e-3 s_f).
     Possible whenever the lift alone, with no torque and no horizontal force, is (hover is
     attainable at this attitude with this lift). The position and attitude loops then get a
     scaled-down version of what they asked, never a force in another direction: the closest
     point of a small attainable set to a far request can lie well off the request's direction,
     and a position loop fed that diverges (measured: 8 m after motor 2 at its recovery attitude,
     3.7 N of force margin);
   * closest, where not even that exists (the turn to a feasible attitude): the torque error
     weighted 10x the force error (``TORQUE_WEIGHT``, the bounded wrench fit's "attitude first"):

         u* = argmin |W (A u - w)|^2 + eps |u|^2   s.t.  c^T u = l*,  lo <= u <= hi

Both are solved with piqp (the LP with a 1e-7 regularization: at 1e-9 piqp was measured to stall on
requests attainable in full). When l* is an extreme (l_req beyond what the motors
make), the equality leaves only the face of the box where every motor with c_i != 0 sits at the
bound that maximizes (minimizes) its lift: those motors are fixed there and the QP runs over the
others (an interior-point solver on a face with no interior would stall). If the solver fails, the
point on the segment between the two extreme-lift vertices with lift l* is used: in bounds, with
exactly the lift, and finite whatever happens.
"""

from __future__ import annotations

import numpy as np
import piqp

#: W's torque/force ratio (the bounded wrench fit's): attitude before the horizontal force.
TORQUE_WEIGHT = 10.0
#: eps of the regularization (N^-2 in the W norm): picks one u among equally good ones.
REGULARIZATION = 1e-6
#: |c_i| below this [1] counts as a motor that makes no lift (it stays free at an extreme lift).
LIFT_COLUMN_TOLERANCE = 1e-9
#: lift within this [N] of an extreme counts as the extreme.
EXTREME_TOLERANCE = 1e-9
#: weight of the horizontal force's share against the torque's in the LP (torque first)
SHARE_PRIORITY = 1e-3
#: piqp iteration limit of the LP
LP_MAX_ITERATIONS = 400
#: regularization of the LP (piqp solves it as a QP)
LP_REGULARIZATION = 1e-7
#: an LP answer off its equalities by more than this [N, N m] is not used
ALONG_TOLERANCE = 1e-6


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
        self._lp = piqp.DenseSolver()
        for solver in (self._solver, self._lp):
            solver.settings.verbose = False
        self._solver.settings.max_iter = 100
        # the LP's degenerate cases (the whole request attainable: both shares at 1) were measured
        # to need up to ~150 iterations
        self._lp.settings.max_iter = LP_MAX_ITERATIONS
        self._lp_hessian = LP_REGULARIZATION * np.eye(n + 2)
        #: (s_tau, s_f) of the last solve along the request, None if it was the closest fit
        self.shares: tuple[float, float] | None = None

    def lift(self, thrust: np.ndarray, up_body: np.ndarray) -> float:
        """The lift d^T A_f u [N] of thrusts u (n,)."""
        return float(up_body @ (self.A[:3] @ thrust))

    def target_lift(self, wrench_body: np.ndarray, up_body: np.ndarray) -> float:
        """l* [N]: the requested lift, within what the motors make at this attitude."""
        l_min, l_max, _ = lift_range(self.A, self.lo, self.hi, up_body)
        return min(max(float(up_body @ wrench_body[:3]), l_min), l_max)

    def along_request(self, wrench_body: np.ndarray, up_body: np.ndarray, target: float) -> np.ndarray | None:
        """Thrusts (n,) with lift ``target`` making the largest share s_tau of the requested torque,
        then s_f of the requested horizontal force, both along their direction (module docstring);
        None if not even the lift alone is attainable."""
        n = self.A.shape[1]
        d = np.asarray(up_body, float)
        f = np.asarray(wrench_body[:3], float)
        across = f - (d @ f) * d
        Aeq = np.zeros((6, n + 2))
        Aeq[:, :n] = self.A
        Aeq[:3, n] = -across
        Aeq[3:, n + 1] = -np.asarray(wrench_body[3:], float)
        beq = np.concatenate([target * d, np.zeros(3)])
        cost = np.zeros(n + 2)
        cost[n], cost[n + 1] = -SHARE_PRIORITY, -1.0
        solver = self._lp
        solver.setup(np.asfortranarray(self._lp_hessian), cost, np.asfortranarray(Aeq), beq, None, None, None,
                     np.concatenate([self.lo, [0.0, 0.0]]), np.concatenate([self.hi, [1.0, 1.0]]))
        # A request attainable in full puts both shares at their bound 1 (a degenerate optimum):
        # piqp was measured to reach it and then run out of iterations, so an iterate that meets the
        # equalities is taken as it is (the shares are then within its tolerance of 1).
        if solver.solve() not in (piqp.PIQP_SOLVED, piqp.PIQP_MAX_ITER_REACHED):
            return None
        x = np.clip(np.array(solver.result.x), np.concatenate([self.lo, [0.0, 0.0]]),
                    np.concatenate([self.hi, [1.0, 1.0]]))
        if not np.all(np.isfinite(x)) or np.max(np.abs(Aeq @ x - beq)) > ALONG_TOLERANCE:
            return None
        self.shares = (float(x[n + 1]), float(x[n]))
        return x[:n]

    def solve(self, wrench_body: np.ndarray, up_body: np.ndarray) -> np.ndarray:
        """Thrusts (n,) [N] in bounds with lift l*, then the torque and the horizontal force along
        their requested directions, else closest to wrench_body (6,) in the W norm (module
        docstring). up_body (3,): the world's up direction in the body frame (unit)."""
        l_min, l_max, c = lift_range(self.A, self.lo, self.hi, up_body)
        target = min(max(float(up_body @ wrench_body[:3]), l_min), l_max)
        self.shares = None
        if l_min + EXTREME_TOLERANCE < target < l_max - EXTREME_TOLERANCE:
            u = self.along_request(wrench_body, up_body, target)
            if u is not None:
                return np.clip(u, self.lo, self.hi)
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
        # Set up afresh each time: an 8-variable dense setup costs microseconds, and piqp's update
        # path (a changed equality row) was measured to stall at its iteration limit where a fresh
        # setup converges in ~30 iterations.
        Ceq, beq = (None, None) if equality is None else equality
        self._solver.setup(np.asfortranarray(self._hessian), -(self._AtW @ wrench_body), Ceq, beq, None, None, None,
                           lo, hi)
        if self._solver.solve() != piqp.PIQP_SOLVED:
            return None
        u = np.array(self._solver.result.x)
        return u if np.all(np.isfinite(u)) else None
