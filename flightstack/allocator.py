"""Allocator stage: the glue between the controller's wrench and the motors (PX4's control_allocator
module). It picks the nullspace reference (zero for MBNO, or the planner's X_plan for the tick),
runs the allocation algorithm, and guarantees a finite, in-bounds command on every tick: a rejected
input holds the previous command and is counted and reported.
"""

from __future__ import annotations

from collections import Counter
from typing import Callable

import numpy as np

from .allocation import MBNOAllocator, NonFiniteInputError
from .messages import ActuatorCommand, AllocationSource, AllocationStatus, WrenchRequest
from .vehicle import VehicleParams


class AllocatorStage:
    """period: every tick. update(tick, wrench, nullspace_reference) -> ActuatorCommand.

    Args:
        vehicle: the vehicle's parameters.
        initial_thrust: (n,) command held if the very first request is rejected [N].
        report: callable(str) told of each rejected input (e.g. a STATUSTEXT sender).
        thrust_margin: idle band above u_min [N] (see ``MBNOAllocator``), the same as the planner's.
    """

    period_ticks = 1

    def __init__(self, vehicle: VehicleParams, initial_thrust: np.ndarray | None = None,
                 report: Callable[[str], None] | None = None, thrust_margin: float = 0.0) -> None:
        self.vehicle = vehicle
        self.algorithm = MBNOAllocator(vehicle, thrust_margin)
        k = vehicle.nullspace.shape[1]
        hover = self.algorithm.allocate(vehicle.hover_wrench_body())
        self._last = ActuatorCommand(-1, hover.thrust if initial_thrust is None else np.asarray(initial_thrust, float),
                                     np.zeros(k), hover.nominal, AllocationStatus.OK, AllocationSource.MBNO)
        self.status_counts: Counter[AllocationStatus] = Counter()
        self.report = report or (lambda message: None)

    @property
    def last_command(self) -> ActuatorCommand:
        """The command of the latest tick (the hover allocation before the first)."""
        return self._last

    def update(self, tick: int, wrench: WrenchRequest, nullspace_reference: np.ndarray | None = None) -> ActuatorCommand:
        if nullspace_reference is not None and not np.all(np.isfinite(nullspace_reference)):
            self.status_counts[AllocationStatus.INPUT_REJECTED] += 1
            self.report(f"allocator: non-finite plan at tick {tick} rejected, MBNO used")
            nullspace_reference = None
        source = AllocationSource.MBNO if nullspace_reference is None else AllocationSource.PLAN
        try:
            result = self.algorithm.allocate(wrench.wrench_body, nullspace_reference)
        except NonFiniteInputError as exc:
            self.status_counts[AllocationStatus.INPUT_REJECTED] += 1
            self.report(f"allocator: input rejected at tick {tick}, holding previous command: {exc}")
            last = self._last
            command = ActuatorCommand(tick, last.thrust, last.nullspace_coordinates, last.nominal,
                                      AllocationStatus.INPUT_REJECTED, last.source)
            self._last = command
            return command
        self.status_counts[result.status] += 1
        command = ActuatorCommand(tick, result.thrust, result.nullspace_coordinates, result.nominal,
                                  result.status, source)
        self._last = command
        return command
