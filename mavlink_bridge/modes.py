"""PX4's flight modes and their custom_mode encoding (main << 16 | sub << 24)."""

from __future__ import annotations

import enum

from pymavlink import mavutil

from flightstack.navigation import NavMode

#: custom_mode's bytes: PX4 puts the main mode in the third byte and the sub mode in the fourth.
MAIN_MODE_SHIFT, SUB_MODE_SHIFT = 16, 24
BYTE = 0xFF


def encode_custom_mode(main: int, sub: int) -> int:
    """HEARTBEAT.custom_mode / DO_SET_MODE's param2, param3 as one number."""
    return (main << MAIN_MODE_SHIFT) | (sub << SUB_MODE_SHIFT)


class FlightMode(enum.Enum):
    """Modes the stack flies, with PX4's (main, sub) mode numbers."""

    MANUAL = (mavutil.PX4_CUSTOM_MAIN_MODE_MANUAL, 0)
    POSCTL = (mavutil.PX4_CUSTOM_MAIN_MODE_POSCTL, 0)
    OFFBOARD = (mavutil.PX4_CUSTOM_MAIN_MODE_OFFBOARD, 0)
    AUTO_TAKEOFF = (mavutil.PX4_CUSTOM_MAIN_MODE_AUTO, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_TAKEOFF)
    AUTO_LOITER = (mavutil.PX4_CUSTOM_MAIN_MODE_AUTO, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_LOITER)
    AUTO_MISSION = (mavutil.PX4_CUSTOM_MAIN_MODE_AUTO, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_MISSION)
    AUTO_RTL = (mavutil.PX4_CUSTOM_MAIN_MODE_AUTO, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_RTL)
    AUTO_LAND = (mavutil.PX4_CUSTOM_MAIN_MODE_AUTO, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_LAND)

    @property
    def custom_mode(self) -> int:
        return encode_custom_mode(*self.value)

    @property
    def px4_name(self) -> str:
        return self.name.replace("AUTO_", "AUTO.")

    @classmethod
    def from_custom_mode(cls, custom_mode: int) -> "FlightMode":
        main, sub = (custom_mode >> MAIN_MODE_SHIFT) & BYTE, (custom_mode >> SUB_MODE_SHIFT) & BYTE
        for mode in cls:
            if mode.value == (main, sub):
                return mode
        # PX4 maps a bare AUTO (sub 0) and other unknowns to errors; POSCTL's sub-modes to POSCTL.
        if main == mavutil.PX4_CUSTOM_MAIN_MODE_POSCTL:
            return cls.POSCTL
        raise ValueError(f"custom_mode {custom_mode} (main {main}, sub {sub}) is not a mode this vehicle flies")


#: The commander's navigation modes <-> PX4's flight modes (NavMode values are PX4's mode names).
NAV_TO_FLIGHT = {nav: next(fm for fm in FlightMode if fm.px4_name == nav.value) for nav in NavMode}
FLIGHT_TO_NAV = {fm: nav for nav, fm in NAV_TO_FLIGHT.items()}
