"""PX4's flight modes and their custom_mode encoding (main << 16 | sub << 24)."""

from __future__ import annotations

import enum

from flightstack.commander import NavMode


class FlightMode(enum.Enum):
    """Modes the stack flies, with PX4's (main, sub) mode numbers."""

    MANUAL = (1, 0)
    POSCTL = (3, 0)
    OFFBOARD = (6, 0)
    AUTO_TAKEOFF = (4, 2)
    AUTO_LOITER = (4, 3)
    AUTO_MISSION = (4, 4)
    AUTO_RTL = (4, 5)
    AUTO_LAND = (4, 6)

    @property
    def custom_mode(self) -> int:
        main, sub = self.value
        return (main << 16) | (sub << 24)

    @property
    def px4_name(self) -> str:
        return self.name.replace("AUTO_", "AUTO.")

    @classmethod
    def from_custom_mode(cls, custom_mode: int) -> "FlightMode":
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        for mode in cls:
            if mode.value == (main, sub):
                return mode
            if main == 4 and sub == 0 and mode is cls.AUTO_LOITER:
                continue
        # PX4 maps a bare AUTO (sub 0) and other unknowns to errors; POSCTL's sub-modes to POSCTL.
        if main == 3:
            return cls.POSCTL
        raise ValueError(f"custom_mode {custom_mode} (main {main}, sub {sub}) is not a mode this vehicle flies")


#: The commander's navigation modes <-> PX4's flight modes (NavMode values are PX4's mode names).
NAV_TO_FLIGHT = {nav: next(fm for fm in FlightMode if fm.px4_name == nav.value) for nav in NavMode}
FLIGHT_TO_NAV = {fm: nav for nav, fm in NAV_TO_FLIGHT.items()}
