"""Mission items: MAVLink MISSION_ITEM_INT <-> the commander's local-frame :class:`MissionItem`.

Supported commands (others are rejected at upload with MAV_MISSION_UNSUPPORTED):

* MAV_CMD_NAV_TAKEOFF (22): climb to z (altitude) above home.
* MAV_CMD_NAV_WAYPOINT (16): fly to x, y, z; param1 hold [s]; param4 yaw [deg, NED] (NaN: keep the
  attitude); the vehicle stays level otherwise.
* MAV_CMD_USER_1 (31010), full-pose waypoint of an omnidirectional vehicle: fly to x, y, z while
  turning by the rotation vector (param1, param2, param3) [deg], expressed in the previous
  waypoint's body frame (FRD); param4: leg duration [s] (0: from cruise speed and turn rate).
  A rotation vector, not an end attitude, so that a full turn is expressible: the paper's maneuver
  (one turn about body y, FLU) is param2 = -360 (FRD's y points the other way).
* MAV_CMD_NAV_LAND (21): fly to x, y, then descend and land.
* MAV_CMD_NAV_RETURN_TO_LAUNCH (20).

Frames: MAV_FRAME_GLOBAL (0) and GLOBAL_INT (5) with AMSL altitude, GLOBAL_RELATIVE_ALT (3) and
GLOBAL_RELATIVE_ALT_INT (6) with altitude above home, LOCAL_NED (1) in metres from home.
"""

from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import common as ML

from flightstack.commander import MissionItem
from flightstack.equations import so3_exp, so3_log

from . import frames

CMD_WAYPOINT, CMD_TAKEOFF, CMD_LAND, CMD_RTL, CMD_FULL_POSE = (
    ML.MAV_CMD_NAV_WAYPOINT, ML.MAV_CMD_NAV_TAKEOFF, ML.MAV_CMD_NAV_LAND, ML.MAV_CMD_NAV_RETURN_TO_LAUNCH,
    ML.MAV_CMD_USER_1)
SUPPORTED_COMMANDS = (CMD_WAYPOINT, CMD_TAKEOFF, CMD_LAND, CMD_RTL, CMD_FULL_POSE)
GLOBAL_FRAMES = (ML.MAV_FRAME_GLOBAL, ML.MAV_FRAME_GLOBAL_RELATIVE_ALT, ML.MAV_FRAME_GLOBAL_INT,
                 ML.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
LOCAL_NED = ML.MAV_FRAME_LOCAL_NED
AMSL_FRAMES = (ML.MAV_FRAME_GLOBAL, ML.MAV_FRAME_GLOBAL_INT)          # altitude above mean sea level


class MissionError(ValueError):
    pass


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
    if item.frame == LOCAL_NED:
        return frames.ned_to_enu(np.array([x, y, z]))
    raise MissionError(f"item {item.seq}: frame {item.frame} not supported")


def to_mission(items: list) -> list[MissionItem]:
    """Convert received items (in order) to the commander's mission; raises MissionError."""
    out: list[MissionItem] = []
    attitude = np.eye(3)
    for item in items:
        cmd = item.command
        if cmd not in SUPPORTED_COMMANDS:
            raise MissionError(f"item {item.seq}: command {cmd} not supported")
        if cmd == CMD_RTL:
            out.append(MissionItem("rtl", np.zeros(3)))
            continue
        position = item_position(item)
        if cmd == CMD_TAKEOFF:
            out.append(MissionItem("takeoff", position))
        elif cmd == CMD_LAND:
            out.append(MissionItem("land", position))
        elif cmd == CMD_WAYPOINT:
            rotation = np.zeros(3)
            if math.isfinite(item.param4):
                yaw_enu = math.pi / 2 - math.radians(item.param4)
                target = so3_exp(np.array([0.0, 0.0, yaw_enu]))
                rotation = so3_log(attitude.T @ target)
                attitude = target
            hold = item.param1 if math.isfinite(item.param1) and item.param1 > 0 else 0.0
            out.append(MissionItem("waypoint", position, rotation, hold=hold))
        elif cmd == CMD_FULL_POSE:
            rot_frd = np.radians([item.param1, item.param2, item.param3])
            if not np.all(np.isfinite(rot_frd)):
                raise MissionError(f"item {item.seq}: rotation (param1..3) must be finite")
            rotation = frames.frd_to_flu(rot_frd)
            attitude = attitude @ so3_exp(rotation)
            duration = item.param4 if math.isfinite(item.param4) and item.param4 > 0 else 0.0
            out.append(MissionItem("waypoint", position, rotation, duration=duration))
    return out
