"""What the commander, navigator and land detector share: PX4's vehicle_status, as one object.

The commander owns arming and decides modes; the navigator reads them, and requests the mode
changes that end a maneuver (takeoff done -> LOITER) through :meth:`VehicleStatus.set_mode`, as
PX4's navigator does with a vehicle command. Events and messages are the outbox the bridge drains.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np


class MissionState(enum.IntEnum):
    """Where the mission stands (MAVLink's MISSION_STATE, the values MISSION_CURRENT carries)."""

    UNKNOWN = 0
    NO_MISSION = 1
    NOT_STARTED = 2      # uploaded, never started (or restarted by an upload)
    ACTIVE = 3           # being flown (AUTO.MISSION)
    PAUSED = 4           # started, then left for another mode before its end
    COMPLETE = 5         # every item done


class NavMode(enum.Enum):
    MANUAL = "MANUAL"
    POSCTL = "POSCTL"          # hold the current pose (no sticks in SITL)
    OFFBOARD = "OFFBOARD"
    TAKEOFF = "AUTO.TAKEOFF"
    LOITER = "AUTO.LOITER"
    MISSION = "AUTO.MISSION"
    RTL = "AUTO.RTL"
    LAND = "AUTO.LAND"


class DataLinkLossAction(enum.IntEnum):
    """NAV_DLL_ACT: what the commander does when the GCS link is lost (PX4's values; 4 is unused)."""

    DISABLED = 0        # warn only
    HOLD = 1            # AUTO.LOITER where the vehicle is
    RTL = 2             # return to launch
    LAND = 3            # land where the vehicle is
    DISARM = 5          # motors off at once
    TERMINATE = 6       # flight termination: motors off at once (no parachute here), as DISARM


@dataclass(frozen=True)
class CommandResult:
    """accepted; reason: why (a refusal) or what changed (an acceptance); warning: the reason is a
    warning although the command was accepted (PX4's "Using minimum takeoff altitude")."""

    accepted: bool
    reason: str = ""
    warning: bool = False


@dataclass
class VehicleStatus:
    """The shared state of one vehicle's navigation.

    dt: s per tick; home: ENU [m] of the arming point's ground; tick: the loop's current tick.
    events: ("reached", seq), ("mode", 0), drained by the bridge; messages: STATUSTEXT-worthy news.
    """

    dt: float
    home: np.ndarray
    tick: int = 0
    mode: NavMode = NavMode.POSCTL
    armed: bool = False
    events: list[tuple[str, int]] = field(default_factory=list)
    messages: list[str] = field(default_factory=list)
    #: Why the vehicle cannot arm yet while it boots (its kernels load), None once it can: PX4's
    #: MAV_STATE_BOOT, before its modules run.
    booting: str | None = None

    @property
    def now(self) -> float:
        """Time of the current tick [s]."""
        return self.tick * self.dt

    def set_mode(self, mode: NavMode) -> None:
        """Switch to ``mode``, with a "mode" event only when it changes (the bridge sends a heartbeat)."""
        if mode != self.mode:
            self.mode = mode
            self.events.append(("mode", 0))


__all__ = ["MissionState", "NavMode", "DataLinkLossAction", "CommandResult", "VehicleStatus"]
