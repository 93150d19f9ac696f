"""Offboard setpoints: SET_POSITION_TARGET_LOCAL_NED and SET_ATTITUDE_TARGET, checked, converted to
the commander's ENU/FLU frames, and refused with a STATUSTEXT (setpoints have no ACK).

An attitude setpoint wins over a position setpoint's yaw for a second: an offboard client that
streams both means the attitude.
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING

import numpy as np
from pymavlink.dialects.v20 import common as ML

from . import frames

if TYPE_CHECKING:
    from .bridge import MavlinkBridge
    from .receiver import MessageHandler

POSITION_IGNORED = (ML.POSITION_TARGET_TYPEMASK_X_IGNORE | ML.POSITION_TARGET_TYPEMASK_Y_IGNORE
                    | ML.POSITION_TARGET_TYPEMASK_Z_IGNORE)
#: How long an attitude setpoint overrides the yaw of position setpoints [s].
ATTITUDE_SETPOINT_HOLD_S = 1.0


class Offboard:
    """The offboard setpoints a bridge receives."""

    def __init__(self, module: MavlinkBridge) -> None:
        self.module = module
        self._last_attitude_setpoint = -math.inf      # monotonic time of the last SET_ATTITUDE_TARGET

    def message_handlers(self) -> dict[int, MessageHandler]:
        return {
            ML.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: self.on_set_position_target_local_ned,
            ML.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET: self.on_set_attitude_target,
        }

    def _reject(self, link, why: str) -> None:
        self.module.counters["setpoints_rejected"] += 1
        self.module.statustext(f"setpoint rejected: {why}", ML.MAV_SEVERITY_WARNING, link)

    def _apply(self, link, position, attitude) -> None:
        outcome = self.module.commander.offboard_setpoint(position, attitude)
        if not outcome.accepted:
            self._reject(link, outcome.reason)

    def on_set_position_target_local_ned(self, link, msg) -> None:
        if msg.coordinate_frame != ML.MAV_FRAME_LOCAL_NED:
            return self._reject(link, f"frame {msg.coordinate_frame} (need LOCAL_NED)")
        mask = msg.type_mask
        position = None
        if not mask & POSITION_IGNORED:
            ned = np.array([msg.x, msg.y, msg.z], float)
            if not np.all(np.isfinite(ned)):
                return self._reject(link, "position not finite")
            position = frames.ned_to_enu(ned) + self.module.commander.home
        attitude = None
        use_yaw = not mask & ML.POSITION_TARGET_TYPEMASK_YAW_IGNORE
        if use_yaw and math.isfinite(msg.yaw) and self._attitude_setpoint_age() > ATTITUDE_SETPOINT_HOLD_S:
            attitude = frames.level_attitude_from_ned_yaw(msg.yaw)
        elif use_yaw and not math.isfinite(msg.yaw):
            return self._reject(link, "yaw not finite")
        self._apply(link, position, attitude)

    def _attitude_setpoint_age(self) -> float:
        return time.monotonic() - self._last_attitude_setpoint

    def on_set_attitude_target(self, link, msg) -> None:
        if msg.type_mask & ML.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE:
            return
        q = list(msg.q)
        if not all(math.isfinite(x) for x in q):
            return self._reject(link, "attitude quaternion not finite")
        try:
            R = frames.attitude_from_ned(frames.quaternion_to_rotation(q))
        except ValueError as exc:
            return self._reject(link, str(exc))
        self._last_attitude_setpoint = time.monotonic()
        self._apply(link, None, R)
