"""Setpoint sources: what the controller should track at a tick.

A source answers ``update(tick) -> Reference`` and, for a planner that predicts ahead,
``preview(tick, count)``. Offboard and mission sources (MAVLink) implement the same interface.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from .messages import Reference, StateEstimate
from .trajectory import PoseTrajectory


class SetpointSource(Protocol):
    def update(self, tick: int, estimate: StateEstimate | None = None) -> Reference: ...

    def preview(self, tick: int, count: int) -> np.ndarray:
        """Stage rows (count, 24) of the references at ticks tick .. tick + count - 1."""
        ...


class TrajectorySetpoint:
    """A time-parameterized pose trajectory sampled at t = tick * dt. period: every tick."""

    period_ticks = 1

    def __init__(self, trajectory: PoseTrajectory, dt: float) -> None:
        self.trajectory = trajectory
        self.dt = dt

    def update(self, tick: int, estimate: StateEstimate | None = None) -> Reference:
        return self.trajectory.sample(tick * self.dt)

    def preview(self, tick: int, count: int) -> np.ndarray:
        return self.trajectory.sample_rows((tick + np.arange(count)) * self.dt)
