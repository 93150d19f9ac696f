"""Mission items: MAVLink MISSION_ITEM_INT <-> the navigator's local-frame :class:`MissionItem`.

A table maps each supported MAV_CMD to its converter; any other command is rejected at upload
with MAV_MISSION_UNSUPPORTED, naming the item and the command. docs/missions.md has the table of
supported items and what each parameter does. This project's own item:

* MAV_CMD_USER_1 (31010), full-pose waypoint of an omnidirectional vehicle: fly to x, y, z while
  turning by the rotation vector (param1, param2, param3) [deg], expressed in the previous
  waypoint's body frame (FRD); param4: leg duration [s] (0: from cruise speed and turn rate).
  A rotation vector, not an end attitude, so that a full turn is expressible: the paper's maneuver
  (one turn about body y, FLU) is param2 = -360 (FRD's y points the other way).

Frames of positions: MAV_FRAME_GLOBAL (0) and GLOBAL_INT (5) with AMSL altitude,
GLOBAL_RELATIVE_ALT (3) and GLOBAL_RELATIVE_ALT_INT (6) with altitude above home, LOCAL_NED (1) in
metres from home. Items without a position (DO_*, NAV_DELAY) ignore x, y, z and the frame.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from pymavlink.dialects.v20 import common as ML

from flightstack.navigation import MissionItem, MissionKind

from flightstack.model import frames

CMD_FULL_POSE = ML.MAV_CMD_USER_1
GLOBAL_FRAMES = (ML.MAV_FRAME_GLOBAL, ML.MAV_FRAME_GLOBAL_RELATIVE_ALT, ML.MAV_FRAME_GLOBAL_INT,
                 ML.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
AMSL_FRAMES = (ML.MAV_FRAME_GLOBAL, ML.MAV_FRAME_GLOBAL_INT)
#: DO_CHANGE_SPEED's param2 meaning "no change" (MAVLink).
SPEED_NO_CHANGE = -1.0


class MissionError(ValueError):
    pass


def command_name(cmd: int) -> str:
    """MAV_CMD_DO_SET_SERVO -> "DO_SET_SERVO" (the number if pymavlink does not know it)."""
    entry = ML.enums["MAV_CMD"].get(cmd)
    return entry.name.removeprefix("MAV_CMD_") if entry is not None else str(cmd)


def item_position(item) -> np.ndarray:
    """ENU position [m] relative to home of a MISSION_ITEM_INT (x, y int 1e7) or MISSION_ITEM."""
    x, y, z = float(item.x), float(item.y), float(item.z)
    for value, name in ((x, "x"), (y, "y"), (z, "z")):
        if not math.isfinite(value):
            raise MissionError(f"item {item.seq}: {name} is not finite")
    if item.frame in GLOBAL_FRAMES:
        is_int = item.get_type() == "MISSION_ITEM_INT"
        lat, lon = (x * 1e-7, y * 1e-7) if is_int else (x, y)
        alt_rel = z - frames.HOME_ALT_M if item.frame in AMSL_FRAMES else z
        return frames.global_to_local(lat, lon, alt_rel)
    if item.frame == ML.MAV_FRAME_LOCAL_NED:
        return frames.ned_to_enu(np.array([x, y, z]))
    raise MissionError(f"item {item.seq}: frame {item.frame} not supported")


def _yaw_enu(yaw_ned_deg: float) -> float:
    """A MAVLink yaw [deg, NED, from north towards east] as an ENU heading [rad]; NaN stays NaN."""
    return math.pi / 2 - math.radians(yaw_ned_deg) if math.isfinite(yaw_ned_deg) else math.nan


def _seconds(item, value: float, what: str) -> float:
    if not math.isfinite(value) or value < 0:
        raise MissionError(f"item {item.seq}: {what} {value} s")
    return float(value)


def _waypoint(item) -> MissionItem:
    """NAV_WAYPOINT: param1 hold [s], param2 acceptance radius [m] (0: NAV_ACC_RAD), param4 yaw [deg]."""
    hold = item.param1 if math.isfinite(item.param1) and item.param1 > 0 else 0.0
    radius = item.param2 if math.isfinite(item.param2) and item.param2 > 0 else 0.0
    return MissionItem(MissionKind.WAYPOINT, item_position(item), hold=hold, acceptance_radius=radius,
                       yaw=_yaw_enu(item.param4))


def _full_pose(item) -> MissionItem:
    rot_frd = np.radians([item.param1, item.param2, item.param3])
    if not np.all(np.isfinite(rot_frd)):
        raise MissionError(f"item {item.seq}: rotation (param1..3) must be finite")
    duration = item.param4 if math.isfinite(item.param4) and item.param4 > 0 else 0.0
    return MissionItem(MissionKind.WAYPOINT, item_position(item), frames.frd_to_flu(rot_frd), duration=duration)


def _loiter_time(item) -> MissionItem:
    """NAV_LOITER_TIME: param1 time [s] at x, y, z (a multicopter loiters on the spot: no radius)."""
    return MissionItem(MissionKind.LOITER_TIME, item_position(item), hold=_seconds(item, item.param1, "loiter time"))


def _loiter_unlim(item) -> MissionItem:
    """NAV_LOITER_UNLIM: at x, y, z until the mission is moved on; param4 yaw [deg]."""
    return MissionItem(MissionKind.LOITER_UNLIM, item_position(item), yaw=_yaw_enu(item.param4))


def _delay(item) -> MissionItem:
    """NAV_DELAY: param1 delay [s]; a time of day (param1 -1, param2..4 h:m:s) is not supported."""
    if item.param1 < 0:
        raise MissionError(f"item {item.seq}: NAV_DELAY until a time of day unsupported")
    return MissionItem(MissionKind.DELAY, np.zeros(3), hold=_seconds(item, item.param1, "delay"))


def _change_speed(item) -> MissionItem:
    """DO_CHANGE_SPEED: param2 speed [m/s] (-1 or NaN: no change); param1 (speed type) and param3
    (throttle) are ignored, as PX4 ignores them on a multicopter."""
    speed = item.param2 if math.isfinite(item.param2) else SPEED_NO_CHANGE
    return MissionItem(MissionKind.CHANGE_SPEED, np.zeros(3), speed=speed)


def _jump(item) -> MissionItem:
    """DO_JUMP: param1 the item to jump to, param2 the repeat count."""
    target, repeat = item.param1, item.param2
    if not (math.isfinite(target) and math.isfinite(repeat) and target == int(target) and repeat == int(repeat)
            and repeat >= 0):
        raise MissionError(f"item {item.seq}: DO_JUMP to {target} x{repeat}")
    return MissionItem(MissionKind.JUMP, np.zeros(3), jump_target=int(target), repeat=int(repeat))


#: MAV_CMD -> the item it becomes (a received MISSION_ITEM(_INT) -> MissionItem; raises MissionError).
CONVERTERS: dict[int, Callable[[object], MissionItem]] = {
    ML.MAV_CMD_NAV_WAYPOINT: _waypoint,
    ML.MAV_CMD_NAV_TAKEOFF: lambda item: MissionItem(MissionKind.TAKEOFF, item_position(item)),
    ML.MAV_CMD_NAV_LAND: lambda item: MissionItem(MissionKind.LAND, item_position(item)),
    ML.MAV_CMD_NAV_RETURN_TO_LAUNCH: lambda item: MissionItem(MissionKind.RTL, np.zeros(3)),
    ML.MAV_CMD_NAV_LOITER_TIME: _loiter_time,
    ML.MAV_CMD_NAV_LOITER_UNLIM: _loiter_unlim,
    ML.MAV_CMD_NAV_DELAY: _delay,
    ML.MAV_CMD_DO_CHANGE_SPEED: _change_speed,
    ML.MAV_CMD_DO_JUMP: _jump,
    ML.MAV_CMD_DO_SET_ROI_LOCATION: lambda item: MissionItem(MissionKind.SET_ROI, item_position(item)),
    ML.MAV_CMD_DO_SET_ROI_NONE: lambda item: MissionItem(MissionKind.ROI_NONE, np.zeros(3)),
    CMD_FULL_POSE: _full_pose,
}
SUPPORTED_COMMANDS = tuple(CONVERTERS)


def to_mission(items: list) -> list[MissionItem]:
    """Convert received items (in order) to the navigator's mission; raises MissionError."""
    out: list[MissionItem] = []
    for item in items:
        convert = CONVERTERS.get(item.command)
        if convert is None:
            raise MissionError(f"item {item.seq} {command_name(item.command)} unsupported")
        out.append(convert(item))
    return out
