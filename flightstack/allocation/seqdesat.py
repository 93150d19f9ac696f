"""``seqdesat``: PX4's ControlAllocationSequentialDesaturation (MC_AIRMODE 0, PX4's default).

Mix roll, pitch and thrust; desaturate along thrust z (reducing thrust only), then roll, then
pitch; add yaw and desaturate along yaw against an upper bound raised by 15 % of the range (some
yaw authority at full thrust); reduce thrust z once more; clip. A desaturation step moves u along
one column of the mix, which changes that axis of the wrench only; motors whose entry in the
column is below 0.2 are not used to desaturate. Thrust x and y are never traded (PX4's multirotor
assumption), so a lateral request beyond the bounds is clipped.
"""

from __future__ import annotations

import numpy as np

from .base import ControlAllocation
from .px4_mix import PITCH, ROLL, THRUST_X, THRUST_Y, THRUST_Z, YAW, PX4Mix

#: PX4: "Do not use try to desaturate using an actuator with weak effectiveness"
WEAK_EFFECTIVENESS = 0.2
#: PX4 mixYaw: the upper bound is raised by this fraction of the range while desaturating yaw
YAW_HEADROOM = 0.15


def desaturation_gain(direction: np.ndarray, u: np.ndarray, u_min: np.ndarray, u_max: np.ndarray) -> float:
    """PX4's computeDesaturationGain: k_min + k_max of the steps that bring each saturated motor to its bound."""
    usable = np.abs(direction) >= WEAK_EFFECTIVENESS
    below = usable & (u < u_min)
    above = usable & (u > u_max)
    steps = np.concatenate([(u_min[below] - u[below]) / direction[below], (u_max[above] - u[above]) / direction[above]])
    if steps.size == 0:
        return 0.0
    return min(0.0, steps.min()) + max(0.0, steps.max())


def desaturate(u: np.ndarray, direction: np.ndarray, u_min: np.ndarray, u_max: np.ndarray,
               decrease_only: bool = False) -> np.ndarray:
    """PX4's desaturateActuators: a full step, then half of the remaining one (``increase_only`` in PX4)."""
    gain = desaturation_gain(direction, u, u_min, u_max)
    if decrease_only and gain < 0.0:
        return u
    u = u + gain * direction
    return u + 0.5 * desaturation_gain(direction, u, u_min, u_max) * direction


class SequentialDesaturationAllocator(ControlAllocation):
    name = "seqdesat"

    def _configure(self) -> None:
        self.px4 = PX4Mix(self.effectiveness, self.u_min, self.u_max, self.vehicle.hover_wrench_body())
        self._yaw_max = self.u_max + (self.u_max - self.u_min) * YAW_HEADROOM

    def _allocate(self, wrench, nominal, nullspace_reference, motor_thrust):
        mix, lo, hi = self.px4.mix, self.u_min, self.u_max
        c = self.px4.control_delta(wrench)
        without_yaw = [ROLL, PITCH, THRUST_X, THRUST_Y, THRUST_Z]
        u = self.px4.trim + mix[:, without_yaw] @ c[without_yaw]
        u = desaturate(u, mix[:, THRUST_Z], lo, hi, decrease_only=True)
        u = desaturate(u, mix[:, ROLL], lo, hi)
        u = desaturate(u, mix[:, PITCH], lo, hi)
        u = u + mix[:, YAW] * c[YAW]
        u = desaturate(u, mix[:, YAW], lo, self._yaw_max)
        u = desaturate(u, mix[:, THRUST_Z], lo, hi, decrease_only=True)
        return u, None, 0
