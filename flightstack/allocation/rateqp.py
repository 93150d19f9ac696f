"""``rateqp``: dynamic control allocation with a rate penalty (Harkegard, "Dynamic control allocation
using constrained quadratic programming", 2004), one step:

    u_k = argmin |u - u_{k-1}|^2_W1 + gamma |u - u_s|^2_W2   s.t.  A u = w,  u_min <= u <= u_max

with u_s the static allocation (MBNO) and u_{k-1} this allocator's previous command. On u = u0 + N X
the equality holds for every X, so it is the nullspace QP with
    H = N^T (W1 + gamma W2) N,   g = N^T (W1 (u0 - u_{k-1}) + gamma W2 (u0 - u_s)),
solved exactly (k <= 2). Unconstrained it is a first-order filter from u_{k-1} towards u_s inside
the exact allocations: with W1 = W2 = I, u_k - u_s = (u_{k-1} - u_s)/(1 + gamma) projected, a time
constant of dt / ln(1 + gamma) (gamma = 0.1 at 500 Hz: 21 ms, the falling motor's).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from flightstack.messages import AllocationStatus
from flightstack.allocation.mbno import MBNOAllocator

if TYPE_CHECKING:
    from flightstack.vehicle.params import VehicleParams


class RateQPAllocator(MBNOAllocator):
    """Args: gamma > 0 (weight of the static allocation); rate_weights W1 and static_weights W2
    (n,) > 0, the diagonals (default ones); thrust_margin as MBNO's."""

    name = "rateqp"

    def __init__(self, vehicle: VehicleParams, gamma: float = 0.1, rate_weights: np.ndarray | None = None,
                 static_weights: np.ndarray | None = None, thrust_margin: float = 0.0) -> None:
        n = vehicle.rotor_count
        self.gamma = float(gamma)
        self.rate_weights = np.ones(n) if rate_weights is None else np.array(rate_weights, float)
        self.static_weights = np.ones(n) if static_weights is None else np.array(static_weights, float)
        if not (np.isfinite(self.gamma) and self.gamma > 0.0):
            raise ValueError(f"rateqp gamma must be > 0, got {gamma!r}")
        for what, w in (("rate_weights", self.rate_weights), ("static_weights", self.static_weights)):
            if w.shape != (n,) or not np.all(np.isfinite(w)) or np.any(w <= 0.0):
                raise ValueError(f"rateqp {what} must be {n} numbers > 0, got {w!r}")
        self.previous: np.ndarray | None = None
        super().__init__(vehicle, thrust_margin)

    def _configure(self) -> None:
        super()._configure()
        N = self.nullspace
        self._hessian = N.T @ ((self.rate_weights + self.gamma * self.static_weights)[:, None] * N)

    def _allocate(self, wrench, nominal, nullspace_reference, motor_thrust):
        static, status, iterations = self.solve_static(wrench, nominal, self._identity, self._zero)
        if status in (AllocationStatus.OK, AllocationStatus.MARGIN_RELAXED):
            previous = static if self.previous is None else self.previous
            linear = self.nullspace.T @ (self.rate_weights * (nominal - previous)
                                         + self.gamma * self.static_weights * (nominal - static))
            solver = self.solver if status == AllocationStatus.OK else self.solver_without_margin
            feasible, _, x, more = solver.solve(nominal, self._hessian, linear)
            if feasible:       # u_s is feasible for the same bounds, so this holds but for rounding
                static, iterations = nominal + self.nullspace @ x, iterations + more
        self.previous = np.clip(static, self.u_min, self.u_max)
        return static, status, iterations
