"""Land detector: is the vehicle on the ground (PX4's land_detector module, without I/O).

Contact needs the vehicle low and nearly still; a touchdown only counts while the vehicle is
meant to come down (a descending leg, AUTO.LAND, or disarmed), so that a leg passing near the
ground does not end the flight. Taking off needs a clear climb above a higher threshold, so that
sensor noise at the contact height does not toggle the state (hysteresis).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Callable

from flightstack.params import default


@dataclass
class LandDetectorParams:
    """Thresholds of the land detector (heights above home)."""

    max_ground_height: float = default("LNDMC_GND_HGT")   # m    at or below this height the vehicle may be on the ground
    max_ground_speed: float = default("LNDMC_GND_SPD")    # m/s  and slower than this (norm of the velocity)
    takeoff_height: float = default("LNDMC_TKO_HGT")      # m    above this (and off the ground) it has taken off


class LandingChange(enum.Enum):
    LANDED = "landed"
    TOOK_OFF = "took off"


class LandDetector:
    """Holds the landed state; ``update`` once per tick with the estimate."""

    def __init__(self, params: LandDetectorParams | None = None, landed: bool = True) -> None:
        self.params = params or LandDetectorParams()
        self.landed = landed            # a vehicle starts on the ground

    def on_ground(self, height: float, speed: float) -> bool:
        """Whether a vehicle at ``height`` above home [m] moving at ``speed`` [m/s] touches the ground."""
        return height <= self.params.max_ground_height and speed < self.params.max_ground_speed

    def update(self, height: float, speed: float,
               may_touch_down: Callable[[], bool] = lambda: True) -> LandingChange | None:
        """Advance one tick; returns the change of the landed state, if any.

        may_touch_down: whether the vehicle is meant to come down now; a callable because the
        answer samples the active leg, which is only worth it when the vehicle is on the ground.
        """
        on_ground = self.on_ground(height, speed)
        if on_ground and not self.landed:
            if may_touch_down():
                self.landed = True
                return LandingChange.LANDED
        elif not on_ground and self.landed and height > self.params.takeoff_height:
            self.landed = False
            return LandingChange.TOOK_OFF
        return None


__all__ = ["LandDetectorParams", "LandingChange", "LandDetector"]
