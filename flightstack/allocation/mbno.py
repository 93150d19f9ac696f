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
    """Nullspace allocation for a vehicle: u_cmd = u0 + N X*, X* the QP's optimum around X_ref."""

    def __init__(self, vehicle: VehicleParams) -> None:
        self.vehicle = vehicle
        self.qp = NullspaceQP(vehicle.nullspace, vehicle.thrust_min, vehicle.thrust_max)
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
        thrust = self.fit.solve(wrench_body)
        status = AllocationStatus.WRENCH_INFEASIBLE if result.solved else AllocationStatus.SOLVER_FAILED
        return Allocation(thrust, self.vehicle.nullspace.T @ (thrust - u0), u0, status, result.iterations)
