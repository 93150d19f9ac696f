"""MBNO: Motor Bounds Nullspace Optimization (paper eq. 14), with plan tracking as its generalization.

wrench (6,) -> u0 = A^+ wrench -> nullspace QP around X_ref -> u_cmd (n,), always finite and in
bounds. X_ref = 0 is the paper's single-step baseline; the CiLQR planner supplies X_ref = X_plan.
When no thrusts in bounds make the wrench, the bounded wrench fit answers instead, and the status
says so.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..equations import nominal_allocation
from ..messages import AllocationStatus
from ..vehicle import VehicleParams
from .nullspace_qp import NullspaceQP
from .wrench_fit import BoundedWrenchFit


class NonFiniteInputError(ValueError):
    """A wrench request or nullspace reference holds NaN or infinity."""


@dataclass(slots=True)
class Allocation:
    thrust: np.ndarray                 # (n,) N, u_cmd
    nullspace_coordinates: np.ndarray  # (k,) X with u_cmd = u0 + N X (exact only when status is OK)
    nominal: np.ndarray                # (n,) N, u0
    status: AllocationStatus
    qp_iterations: int


class MBNOAllocator:
    """Nullspace allocation for a vehicle: u_cmd = u0 + N X*, X* the QP's optimum around X_ref.

    thrust_margin m [N]: an idle band; the QP keeps u_cmd >= u_min + m (a motor that never rests on
    zero does not have to rise again with the slow time constant). When no allocation outside the
    band makes the wrench, the band is given up before the wrench is (status MARGIN_RELAXED).
    """

    def __init__(self, vehicle: VehicleParams, thrust_margin: float = 0.0) -> None:
        if not (np.isfinite(thrust_margin) and 0.0 <= thrust_margin < float(np.min(vehicle.thrust_max - vehicle.thrust_min))):
            raise ValueError(f"thrust margin must be >= 0 N and below the thrust range, got {thrust_margin!r}")
        self.vehicle = vehicle
        self.thrust_margin = float(thrust_margin)
        self.qp = NullspaceQP(vehicle.nullspace, vehicle.thrust_min + self.thrust_margin, vehicle.thrust_max)
        self.qp_without_margin = (NullspaceQP(vehicle.nullspace, vehicle.thrust_min, vehicle.thrust_max)
                                  if self.thrust_margin > 0.0 else None)
        self.fit = BoundedWrenchFit(vehicle.allocation_matrix, vehicle.thrust_min, vehicle.thrust_max)
        self._zero = np.zeros(vehicle.nullspace.shape[1])

    def allocate(self, wrench_body: np.ndarray, nullspace_reference: np.ndarray | None = None) -> Allocation:
        """Allocate a body wrench (6,) [N, N m]; nullspace_reference X_ref (k,) or None for MBNO.

        Raises NonFiniteInputError for a non-finite wrench or reference (nothing is computed).
        """
        wrench_body = np.asarray(wrench_body, dtype=float)
        if wrench_body.shape != (6,) or not np.all(np.isfinite(wrench_body)):
            raise NonFiniteInputError(f"wrench request must be 6 finite numbers, got {wrench_body!r}")
        if nullspace_reference is None:
            nullspace_reference = self._zero
        elif not np.all(np.isfinite(nullspace_reference)):
            raise NonFiniteInputError(f"nullspace reference must be finite, got {nullspace_reference!r}")
        u0 = nominal_allocation(wrench_body, self.vehicle.allocation_pinv)
        result = self.qp.solve(u0, nullspace_reference)
        if result.feasible:
            return Allocation(result.thrust, result.coordinates, u0, AllocationStatus.OK, result.iterations)
        if self.qp_without_margin is not None:
            result = self.qp_without_margin.solve(u0, nullspace_reference)
            if result.feasible:
                return Allocation(result.thrust, result.coordinates, u0, AllocationStatus.MARGIN_RELAXED,
                                  result.iterations)
        thrust = self.fit.solve(wrench_body)
        status = AllocationStatus.WRENCH_INFEASIBLE if result.solved else AllocationStatus.SOLVER_FAILED
        return Allocation(thrust, self.vehicle.nullspace.T @ (thrust - u0), u0, status, result.iterations)
