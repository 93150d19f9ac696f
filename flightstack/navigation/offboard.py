"""Offboard setpoints as the navigator takes them: world ENU / body FLU, SI units, checked finite.

One setpoint has up to four parts (PX4's trajectory_setpoint, vehicle_attitude_setpoint /
vehicle_rates_setpoint, and thrust and torque setpoints, as one message): a part left None keeps
what the previous setpoints said, except the force and torque, which each setpoint states anew (a
position setpoint ends a wrench setpoint). docs/offboard.md maps the MAVLink messages onto them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flightstack.setpoint.shaper import AxisMode


@dataclass(frozen=True)
class LinearSetpoint:
    """Per world axis: its mode and target. In POSITION mode velocity and acceleration are the
    target's feed-forward (it moves along them); in VELOCITY mode acceleration is; position is
    unused outside POSITION mode."""

    modes: tuple[AxisMode, AxisMode, AxisMode]
    position: np.ndarray        # (3,) m, ENU
    velocity: np.ndarray        # (3,) m/s
    acceleration: np.ndarray    # (3,) m/s^2

    @staticmethod
    def hold(position: np.ndarray) -> "LinearSetpoint":
        z = np.zeros(3)
        return LinearSetpoint((AxisMode.POSITION,) * 3, np.array(position, float), z, z.copy())


@dataclass(frozen=True)
class AngularSetpoint:
    """An attitude (body FLU -> world ENU) with ``rate`` its body-rate feed-forward, or, with no
    attitude, the body rates [rad/s] to hold."""

    attitude: np.ndarray | None     # (3, 3)
    rate: np.ndarray                # (3,) rad/s, body FLU


@dataclass(frozen=True)
class OffboardSetpoint:
    linear: LinearSetpoint | None = None
    angular: AngularSetpoint | None = None
    force_body: np.ndarray | None = None     # (3,) N, body FLU: replaces the position loop's force
    torque_body: np.ndarray | None = None    # (3,) N m: replaces the attitude law's torque

    def arrays(self) -> list[np.ndarray]:
        """Every number of the setpoint (for the finiteness check)."""
        out = [a for a in (self.force_body, self.torque_body) if a is not None]
        if self.linear is not None:
            out += [self.linear.position, self.linear.velocity, self.linear.acceleration]
        if self.angular is not None:
            out += [self.angular.rate] + ([] if self.angular.attitude is None else [self.angular.attitude])
        return out


__all__ = ["AxisMode", "LinearSetpoint", "AngularSetpoint", "OffboardSetpoint"]
