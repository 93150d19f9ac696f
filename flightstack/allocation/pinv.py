"""``pinv``: PX4's ControlAllocationPseudoInverse.

    u = u_trim + mix_n (c - c_trim),   then clip to [u_min, u_max]

with mix_n PX4's normalized pseudo-inverse (``px4_mix``). Exact inside the bounds; a clipped motor
leaves part of the wrench unallocated (status SATURATED), with no attempt to redistribute it.
"""

from __future__ import annotations

from flightstack.allocation.base import ControlAllocation
from flightstack.allocation.px4_mix import PX4Mix


class PseudoInverseAllocator(ControlAllocation):
    name = "pinv"

    def _configure(self) -> None:
        self.px4 = PX4Mix(self.effectiveness, self.u_min, self.u_max, self.vehicle.hover_wrench_body())

    def _allocate(self, wrench, nominal, nullspace_reference, motor_thrust):
        return self.px4.trim + self.px4.mix @ self.px4.control_delta(wrench), None, 0
