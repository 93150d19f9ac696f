"""``mbno``: Motor Bounds Nullspace Optimization (paper eq. 14), with plan tracking (``cilqr``) as its
generalization.

wrench (6,) -> u0 = A^+ wrench -> nullspace QP around X_ref -> u_cmd (n,), always finite and in
bounds. X_ref = 0 is the paper's single-step baseline; the CiLQR planner supplies X_ref = X_plan.
The QP is solved exactly by enumeration for k <= 2 nullspace coordinates (``exact_qp``: a few
microseconds) and with piqp for k > 2 (``nullspace_qp``). When no thrusts in bounds make the
wrench, the bounded wrench fit answers instead, and the status says so.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from flightstack.messages import AllocationStatus
from flightstack.allocation.base import Allocation, ControlAllocation, NonFiniteInputError  # noqa: F401  (re-exported)
from flightstack.allocation.exact_qp import SOLVED, least_distance_allocation, nullspace_allocation
from flightstack.allocation.nullspace_qp import NullspaceQP

if TYPE_CHECKING:
    from flightstack.vehicle.params import VehicleParams


class NullspaceSolver:
    """min 1/2 X^T H X + g^T X  s.t.  lower <= u0 + N X <= upper: exact for k <= 2, piqp beyond.

    For k > 2, H = L L^T is folded into the constraint matrix (Y = L^T X, N L^-T), so the piqp
    least-distance QP with its active-set polish serves any H; it is set up again when H changes.
    """

    def __init__(self, nullspace: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> None:
        self.nullspace = nullspace
        self.lower, self.upper = lower, upper
        self.exact = nullspace.shape[1] <= 2
        self._qp: NullspaceQP | None = None
        self._qp_hessian: np.ndarray | None = None

    def solve(self, nominal: np.ndarray, hessian: np.ndarray, linear: np.ndarray) -> tuple[bool, bool, np.ndarray, int]:
        """(feasible, solved, X, iterations); X is meaningful when feasible."""
        if self.exact:
            status, x, _ = nullspace_allocation(nominal, hessian, linear, self.nullspace, self.lower, self.upper)
            return status == SOLVED, True, x, 0
        L = np.linalg.cholesky(hessian)
        if self._qp is None or not np.array_equal(hessian, self._qp_hessian):
            self._qp = NullspaceQP(np.linalg.solve(L, self.nullspace.T).T, self.lower, self.upper)
            self._qp_hessian = hessian.copy()
        # 1/2 X^T H X + g^T X = 1/2 |Y - Y_ref|^2 + const with Y = L^T X, Y_ref = -L^-1 g
        result = self._qp.solve(nominal, -np.linalg.solve(L, linear))
        x = np.linalg.solve(L.T, result.coordinates)
        return result.feasible, result.solved, x, result.iterations


class MBNOAllocator(ControlAllocation):
    """Nullspace allocation for a vehicle: u_cmd = u0 + N X*, X* the QP's optimum around X_ref.

    thrust_margin m [N]: an idle band; the QP keeps u_cmd >= u_min + m (a motor that never rests on
    zero does not have to rise again with the slow time constant). When no allocation outside the
    band makes the wrench, the band is given up before the wrench is (status MARGIN_RELAXED).
    A pinned motor (u_min == u_max) keeps its bound: the band never lifts it.
    """

    name = "mbno"

    def __init__(self, vehicle: VehicleParams, thrust_margin: float = 0.0) -> None:
        if not (np.isfinite(thrust_margin) and 0.0 <= thrust_margin < float(np.min(vehicle.thrust_max - vehicle.thrust_min))):
            raise ValueError(f"thrust margin must be >= 0 N and below the thrust range, got {thrust_margin!r}")
        self.thrust_margin = float(thrust_margin)
        super().__init__(vehicle)

    def _configure(self) -> None:
        k = self.nullspace.shape[1]
        lower = np.minimum(self.u_min + self.thrust_margin, self.u_max)
        self.solver = NullspaceSolver(self.nullspace, lower, self.u_max)
        self.solver_without_margin = (NullspaceSolver(self.nullspace, self.u_min, self.u_max)
                                      if self.thrust_margin > 0.0 else None)
        self._identity = np.eye(k)
        self._zero = np.zeros(k)

    def solve_static(self, wrench: np.ndarray, nominal: np.ndarray, hessian: np.ndarray, linear: np.ndarray
                     ) -> tuple[np.ndarray, AllocationStatus, int]:
        """The nullspace QP with the margin, then without it, then the bounded wrench fit."""
        feasible, solved, x, iterations = self.solver.solve(nominal, hessian, linear)
        if feasible:
            return nominal + self.nullspace @ x, AllocationStatus.OK, iterations
        if self.solver_without_margin is not None:
            feasible, solved, x, iterations = self.solver_without_margin.solve(nominal, hessian, linear)
            if feasible:
                return nominal + self.nullspace @ x, AllocationStatus.MARGIN_RELAXED, iterations
        status = AllocationStatus.WRENCH_INFEASIBLE if solved else AllocationStatus.SOLVER_FAILED
        return self.fit.solve(wrench), status, iterations

    def _allocate(self, wrench, nominal, nullspace_reference, motor_thrust):
        reference = self._zero if nullspace_reference is None else nullspace_reference
        return self.solve_static(wrench, nominal, self._identity, -reference)

    def allocate(self, wrench_body: np.ndarray, nullspace_reference: np.ndarray | None = None,
                 motor_thrust: np.ndarray | None = None) -> Allocation:
        """As ``ControlAllocation.allocate``; the common tick (k <= 2, the QP with the margin
        feasible) is one compiled call, the rest takes the general path."""
        w, reference, motor_thrust = self._checked_inputs(wrench_body, nullspace_reference, motor_thrust)
        if self.solver.exact and type(self)._allocate is MBNOAllocator._allocate:
            status, u, x, u0, allocated, unallocated = least_distance_allocation(
                w, self._zero if reference is None else reference, self.pinv, self.nullspace, self.effectiveness,
                self.solver.lower, self.solver.upper)
            if status == SOLVED:
                return Allocation(u, x, u0, AllocationStatus.OK, 0, allocated, unallocated)
        return self._allocate_checked(w, reference, motor_thrust)
