"""Controller stage: position PID and geometric attitude law -> desired wrench (paper Sec. III-B).

A reference may carry a body force and/or torque of its own (offboard thrust and wrench setpoints):
they replace the laws' outputs, and the wrench goes on to the allocator as any other.

The equations are in ``equations.py``; this stage holds the integrator and the gains.
"""

from __future__ import annotations

import numpy as np

from .equations import attitude_torque, body_wrench_request, position_force
from .messages import Reference, StateEstimate, WrenchRequest
from .vehicle import ControllerGains, VehicleParams


class Controller:
    """period: every tick. update(estimate, reference) -> WrenchRequest."""

    period_ticks = 1

    def __init__(self, vehicle: VehicleParams, gains: ControllerGains | None = None) -> None:
        self.vehicle = vehicle
        self.gains = vehicle.gains if gains is None else gains
        self.dt = vehicle.dt
        self.position_integral = np.zeros(3)

    def reset(self) -> None:
        self.position_integral = np.zeros(3)

    def update(self, estimate: StateEstimate, reference: Reference) -> WrenchRequest:
        g, veh = self.gains, self.vehicle
        force, integral = position_force(
            estimate.position, estimate.velocity, self.position_integral,
            reference.position, reference.velocity, reference.acceleration,
            veh.mass, veh.gravity, g.position_p, g.position_d, g.position_i,
            g.position_error_max, g.velocity_error_max, self.dt)
        torque = attitude_torque(estimate.attitude, estimate.angular_velocity, reference.attitude,
                                 reference.angular_velocity, reference.angular_acceleration,
                                 veh.inertia, g.attitude_p, g.attitude_d)
        if reference.force_body is not None:
            # The position loop is open: its integrator holds (it must not wind up meanwhile).
            integral = self.position_integral
            force = estimate.attitude @ reference.force_body
        if reference.torque_body is not None:
            torque = np.array(reference.torque_body, dtype=float)
        wrench = body_wrench_request(estimate.attitude, force, torque)
        if np.all(np.isfinite(wrench)):
            # A non-finite estimate must not poison the integrator for the rest of the flight.
            self.position_integral = integral
        return WrenchRequest(force, torque, wrench, self.position_integral)
