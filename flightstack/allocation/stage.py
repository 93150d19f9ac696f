"""Allocator stage: the glue between the controller's wrench and the motors (PX4's control_allocator
module). It picks the nullspace reference (zero for MBNO, or the planner's X_plan for the tick),
runs the allocation algorithm (any ``ControlAllocation``), publishes the unallocated wrench (PX4's
control_allocator_status) and guarantees a finite, in-bounds command on every tick: a rejected input
holds the previous command and is counted and reported. When the request cannot be made, whatever
the algorithm, the command keeps the vehicle in the air first (``best_effort``: lift against
gravity, then attitude, then the rest).

With estimated motor gains (``set_thrust_gain``, docs/thrust_estimation.md) every algorithm works in
effective thrust v = D_hat u: it allocates v for A within the scaled bounds, and the stage divides
by D_hat. The command's nullspace coordinates X and unallocated wrench are then in effective thrust
(u_cmd = D_hat^-1 (u0 + N X)), and its ``nominal`` is D_hat^-1 u0.
"""

from __future__ import annotations

from collections import Counter
from typing import TYPE_CHECKING, Callable

import numpy as np

from flightstack.messages import ActuatorCommand, AllocationSource, AllocationStatus, WrenchRequest
from flightstack.allocation.base import Allocation, ControlAllocation, NonFiniteInputError, all_finite, finish_allocation
from flightstack.allocation.best_effort import LiftFirstAllocation
from flightstack.allocation.mbno import MBNOAllocator

if TYPE_CHECKING:
    from flightstack.vehicle.params import VehicleParams


#: statuses whose command is the best-effort one whatever its lift (the algorithm found no exact allocation)
UNMADE = (AllocationStatus.WRENCH_INFEASIBLE, AllocationStatus.SOLVER_FAILED)
#: a clipped or desaturated command (SATURATED) whose lift falls short of the achievable by more
#: than this [N] is replaced by the best-effort one
LIFT_SHORTFALL_TOLERANCE = 1e-6


class AllocatorStage:
    """period: every tick. update(tick, wrench, nullspace_reference, motor_thrust) -> ActuatorCommand.

    Args:
        vehicle: the vehicle's parameters.
        initial_thrust: (n,) command held if the very first request is rejected [N].
        report: callable(str) told of each rejected input (e.g. a STATUSTEXT sender).
        thrust_margin: idle band above u_min [N] of the default MBNO algorithm, the same as the planner's.
        algorithm: the allocation algorithm (default MBNO); ``algorithm`` may be replaced later, and
            the stage's actuator bounds (``set_actuator_bounds``) are applied to the new one.
    """

    period_ticks = 1

    def __init__(self, vehicle: VehicleParams, initial_thrust: np.ndarray | None = None,
                 report: Callable[[str], None] | None = None, thrust_margin: float = 0.0,
                 algorithm: ControlAllocation | None = None) -> None:
        self.vehicle = vehicle
        self.actuator_min = np.array(vehicle.thrust_min, float)
        self.actuator_max = np.array(vehicle.thrust_max, float)
        # Each motor's thrust per newton commanded, 1 + delta_hat (set_thrust_gain); ones: the nominal motors.
        self.thrust_gain = np.ones(vehicle.rotor_count)
        self._scaled = False
        self._algorithm = algorithm if algorithm is not None else MBNOAllocator(vehicle, thrust_margin)
        self._apply_bounds(self._algorithm)
        self._initial_thrust = None if initial_thrust is None else np.asarray(initial_thrust, float)
        # The hover allocation before the first tick, made when first needed: building a stage
        # compiles nothing (a served vehicle is on the link before its kernels are compiled).
        self._last: ActuatorCommand | None = None
        self.status_counts: Counter[AllocationStatus] = Counter()
        self.report = report or (lambda message: None)
        self._best_effort: LiftFirstAllocation | None = None
        #: ticks whose command came from the best-effort allocation
        self.best_effort_ticks = 0

    @property
    def algorithm(self) -> ControlAllocation:
        return self._algorithm

    @algorithm.setter
    def algorithm(self, algorithm: ControlAllocation) -> None:
        self._apply_bounds(algorithm)
        self._algorithm = algorithm

    def effective_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The bounds in effective thrust, D_hat u_min and D_hat u_max (n,) [N]: what the algorithm
        (and the planner) allocate within."""
        if not self._scaled:
            return self.actuator_min, self.actuator_max
        return self.actuator_min * self.thrust_gain, self.actuator_max * self.thrust_gain

    def _apply_bounds(self, algorithm: ControlAllocation) -> None:
        u_min, u_max = self.effective_bounds()
        if not (np.array_equal(algorithm.u_min, u_min) and np.array_equal(algorithm.u_max, u_max)):
            algorithm.set_effectiveness_and_bounds(algorithm.effectiveness, u_min, u_max)

    @property
    def scaled(self) -> bool:
        """The algorithm allocates for estimated motor gains other than ones."""
        return self._scaled

    def set_thrust_gain(self, gain: np.ndarray) -> None:
        """Allocate for the motors' estimated gains D_hat = diag(gain) (n,), 1 + delta_hat, from the next
        tick on: the algorithm allocates effective thrust v (true wrench A v) within D_hat [u_min, u_max],
        and the command is u = D_hat^-1 v, so the true wrench A D u is the request when D_hat = D.
        Non-finite gains, or gains outside (0.5, 1.5), raise ValueError and change nothing."""
        gain = np.array(gain, dtype=float)
        n = self.vehicle.rotor_count
        if gain.shape != (n,) or not all_finite(gain) or np.any(gain <= 0.5) or np.any(gain >= 1.5):
            raise ValueError(f"thrust gains must be {n} finite numbers in (0.5, 1.5), got {gain!r}")
        self.thrust_gain = gain
        self._scaled = not np.all(gain == 1.0)
        self._apply_bounds(self._algorithm)

    def set_actuator_bounds(self, u_min: np.ndarray, u_max: np.ndarray) -> None:
        """Per-motor thrust bounds (n,) [N] for every later tick, of this and any later algorithm
        (a failed motor: [0, 0]). Bounds outside the vehicle's, non-finite or crossed raise ValueError."""
        n = self.vehicle.rotor_count
        u_min = np.array(u_min, dtype=float)
        u_max = np.array(u_max, dtype=float)
        if u_min.shape != (n,) or u_max.shape != (n,) or not (np.all(np.isfinite(u_min)) and np.all(np.isfinite(u_max))):
            raise ValueError(f"actuator bounds must be {n} finite numbers each")
        if np.any(u_min > u_max) or np.any(u_min < self.vehicle.thrust_min) or np.any(u_max > self.vehicle.thrust_max):
            raise ValueError(f"actuator bounds must satisfy thrust_min <= u_min <= u_max <= thrust_max, got {u_min}, {u_max}")
        self.actuator_min, self.actuator_max = u_min, u_max
        self._apply_bounds(self._algorithm)
        # The command held after a rejected input must obey the new bounds too (a failed motor's
        # command is 0 from the tick its bounds are [0, 0]).
        last = self.last_command
        self._last = ActuatorCommand(last.tick, np.clip(last.thrust, u_min, u_max), last.nullspace_coordinates,
                                     last.nominal, last.status, last.source, last.unallocated_wrench)

    @property
    def last_command(self) -> ActuatorCommand:
        """The command of the latest tick (the hover allocation before the first)."""
        if self._last is None:
            k = self._algorithm.nullspace.shape[1]
            hover = self._algorithm.allocate(self.vehicle.hover_wrench_body())
            thrust = hover.thrust if self._initial_thrust is None else self._initial_thrust
            self._last = ActuatorCommand(-1, thrust, np.zeros(k), hover.nominal, AllocationStatus.OK,
                                         AllocationSource.MBNO, np.zeros(6))
        return self._last

    def _lift_first(self) -> LiftFirstAllocation:
        """The best-effort allocation for the algorithm's effectiveness and bounds (rebuilt when they change)."""
        a, be = self._algorithm, self._best_effort
        if (be is None or not np.array_equal(be.A, a.effectiveness) or not np.array_equal(be.lo, a.u_min)
                or not np.array_equal(be.hi, a.u_max)):
            be = self._best_effort = LiftFirstAllocation(a.effectiveness, a.u_min, a.u_max)
        return be

    def _keep_lift(self, wrench: np.ndarray, result: Allocation, up_body: np.ndarray | None) -> Allocation:
        """The algorithm's result, or the best-effort one when the wrench was not made and the
        result is infeasible or gives less lift than the motors can at this attitude."""
        if up_body is None or result.status not in UNMADE + (AllocationStatus.SATURATED,):
            return result
        best = self._lift_first()
        if result.status not in UNMADE and best.lift(result.thrust, up_body) >= \
                best.target_lift(wrench, up_body) - LIFT_SHORTFALL_TOLERANCE:
            return result
        a = self._algorithm
        u, allocated, unallocated, coordinates = finish_allocation(wrench, best.solve(wrench, up_body), result.nominal,
                                                                   a.effectiveness, a.nullspace, a.u_min, a.u_max)
        self.best_effort_ticks += 1
        return Allocation(u, coordinates, result.nominal, result.status, result.qp_iterations, allocated, unallocated)

    def maneuver_command(self, tick: int, wrench: WrenchRequest, thrust: np.ndarray,
                         allocated: ActuatorCommand) -> ActuatorCommand:
        """A recovery maneuver's thrust (n,) [N] in place of the tick's allocation ``allocated``: clipped to
        the bounds (SATURATED if that changed it), with what it leaves of the controller's wrench as the
        unallocated wrench. A non-finite thrust is rejected, counted and reported: the allocation stands."""
        if not all_finite(thrust):
            self.status_counts[AllocationStatus.INPUT_REJECTED] += 1
            self.report(f"allocator: non-finite maneuver command at tick {tick} rejected, allocation used")
            return allocated
        clipped = np.minimum(np.maximum(thrust, self.actuator_min), self.actuator_max)
        status = AllocationStatus.OK if np.array_equal(clipped, thrust) else AllocationStatus.SATURATED
        self.status_counts[allocated.status] -= 1          # the tick counts once, as what was sent
        self.status_counts[status] += 1
        unallocated = np.asarray(wrench.wrench_body, float) - self.vehicle.allocation_matrix @ clipped
        command = ActuatorCommand(tick, clipped, allocated.nullspace_coordinates, allocated.nominal, status,
                                  AllocationSource.MANEUVER, unallocated)
        self._last = command
        return command

    def update(self, tick: int, wrench: WrenchRequest, nullspace_reference: np.ndarray | None = None,
               motor_thrust: np.ndarray | None = None, up_body: np.ndarray | None = None) -> ActuatorCommand:
        """motor_thrust: the estimator's u_act (n,) [N], for the algorithms that model the motors.
        up_body: the world's up direction in the body frame, R^T e3 (3,) (the estimate's): with it,
        a request that cannot be made gets the lift-first best effort (``best_effort``)."""
        if nullspace_reference is not None and not np.all(np.isfinite(nullspace_reference)):
            self.status_counts[AllocationStatus.INPUT_REJECTED] += 1
            self.report(f"allocator: non-finite plan at tick {tick} rejected, MBNO used")
            nullspace_reference = None
        if not self._algorithm.uses_motor_state or (motor_thrust is not None and not all_finite(motor_thrust)):
            motor_thrust = None      # a bad motor estimate must not cost the tick its allocation
        source = AllocationSource.MBNO if nullspace_reference is None else AllocationSource.PLAN
        if self._scaled and motor_thrust is not None:
            motor_thrust = motor_thrust * self.thrust_gain      # the motors' state in effective thrust
        try:
            result = self._algorithm.allocate(wrench.wrench_body, nullspace_reference, motor_thrust)
        except NonFiniteInputError as exc:
            self.status_counts[AllocationStatus.INPUT_REJECTED] += 1
            self.report(f"allocator: input rejected at tick {tick}, holding previous command: {exc}")
            last = self.last_command
            # The held command makes the wrench it made before; what this tick wanted is unknown, so
            # nothing is reported unallocated (the integrator of a non-finite tick is held anyway).
            command = ActuatorCommand(tick, last.thrust, last.nullspace_coordinates, last.nominal,
                                      AllocationStatus.INPUT_REJECTED, last.source, np.zeros(6))
            self._last = command
            return command
        if up_body is not None and all_finite(up_body):
            result = self._keep_lift(np.asarray(wrench.wrench_body, float), result, up_body)
        self.status_counts[result.status] += 1
        thrust, nominal = result.thrust, result.nominal
        if self._scaled:
            # back from effective thrust to commands; the clip only catches rounding (v is within D_hat bounds)
            thrust = np.minimum(np.maximum(thrust / self.thrust_gain, self.actuator_min), self.actuator_max)
            nominal = nominal / self.thrust_gain
        command = ActuatorCommand(tick, thrust, result.nullspace_coordinates, nominal,
                                  result.status, source, result.unallocated_wrench)
        self._last = command
        return command
