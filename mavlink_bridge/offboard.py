"""Offboard setpoints: SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT, SET_ATTITUDE_TARGET and this
project's wrench setpoint (SET_ACTUATOR_CONTROL_TARGET, group ``WRENCH_GROUP``), checked, converted to the
commander's ENU/FLU frames and SI units, and handed over as one
:class:`~flightstack.navigation.offboard.OffboardSetpoint`.

What each type_mask combination and frame does is in docs/offboard.md. The rules follow PX4's
mavlink_receiver.cpp (handle_message_set_position_target_local_ned / _set_attitude_target): a
field is used when its ignore bit is clear; per axis, position wins, velocity and acceleration
are its feed-forward. Where PX4 drops a setpoint silently (or only logs), we refuse it with a
STATUSTEXT naming what is not supported, counted in ``setpoints_rejected`` and per kind
(``setpoints_rejected_<kind>``): setpoints have no ACK. The reference is then unchanged.

Two rules make a stream of both SET_POSITION_TARGET_LOCAL_NED and SET_ATTITUDE_TARGET mean the full
pose (an omnidirectional vehicle's natural setpoint): for ``ATTITUDE_SETPOINT_HOLD_S`` after an
attitude setpoint the position setpoints' yaw is not used, and for as long after a position
setpoint the attitude setpoints' scalar thrust is not used (the position loop makes the force).
"""

from __future__ import annotations

import enum
import math
import struct
import time
from typing import TYPE_CHECKING, Callable

import numpy as np
from pymavlink.dialects.v20 import common as ML

from flightstack.navigation.offboard import AngularSetpoint, AxisMode, LinearSetpoint, OffboardSetpoint

from flightstack.model import frames

if TYPE_CHECKING:
    from mavlink_bridge.link import BridgeServices
    from mavlink_bridge.receiver import MessageHandler

#: How long an attitude setpoint overrides the yaw of position setpoints, and a position setpoint
#: the scalar thrust of attitude setpoints [s].
ATTITUDE_SETPOINT_HOLD_S = 1.0
POSITION_SETPOINT_HOLD_S = 1.0

# SET_POSITION_TARGET_LOCAL_NED ignore bits per NED axis (north, east, down).
POSITION_BITS = (ML.POSITION_TARGET_TYPEMASK_X_IGNORE, ML.POSITION_TARGET_TYPEMASK_Y_IGNORE,
                 ML.POSITION_TARGET_TYPEMASK_Z_IGNORE)
VELOCITY_BITS = (ML.POSITION_TARGET_TYPEMASK_VX_IGNORE, ML.POSITION_TARGET_TYPEMASK_VY_IGNORE,
                 ML.POSITION_TARGET_TYPEMASK_VZ_IGNORE)
ACCELERATION_BITS = (ML.POSITION_TARGET_TYPEMASK_AX_IGNORE, ML.POSITION_TARGET_TYPEMASK_AY_IGNORE,
                     ML.POSITION_TARGET_TYPEMASK_AZ_IGNORE)
NED_AXIS_NAMES = ("x", "y", "z")
#: NED axis i is ENU axis ENU_OF_NED[i] (north -> y, east -> x, down -> -z).
ENU_OF_NED = (1, 0, 2)

# SET_ATTITUDE_TARGET. Bit 5 and the thrust_body extension field (float[3] after the 39-byte base
# payload) are in MAVLink's common.xml but not in the pymavlink build this project pins, so both
# are read here by their documented layout.
ATTITUDE_TARGET_TYPEMASK_THRUST_BODY_SET = getattr(ML, "ATTITUDE_TARGET_TYPEMASK_THRUST_BODY_SET", 32)
ATTITUDE_TARGET_BASE_LEN = ML.MAVLink_set_attitude_target_message.unpacker.size
THRUST_BODY = struct.Struct("<3f")
MAVLINK2_HEADER_LEN = 10
RATE_BITS = (ML.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE, ML.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE,
             ML.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE)
#: Normalized thrust range (MAVLink: -1 .. 1 for vehicles that can reverse, as these axes can).
THRUST_LIMIT = 1.0

#: SET_ACTUATOR_CONTROL_TARGET group_mlx of this project's body-wrench setpoint: controls[0:3]
#: torque [N m] and controls[3:6] force [N], body FRD; controls[6:8] must be 0. PX4 uses groups 0-3
#: (normalized mixer inputs, gimbal, passthrough), so a PX4 client never sends this one by accident.
WRENCH_GROUP = 87
WRENCH_UNUSED = slice(6, 8)


class Rejection(enum.IntEnum):
    """Why an offboard setpoint was refused (the counter's suffix)."""

    FRAME = 1               # coordinate frame not supported
    FORCE = 2               # POSITION_TARGET_TYPEMASK_FORCE_SET
    EMPTY = 3               # no position, velocity or acceleration at all
    AXIS = 4                # an axis with no setpoint while others have one
    BODY_FRAME = 5          # BODY_NED with a position, or a partial vector
    NOT_FINITE = 6          # NaN or inf in a used field
    NO_ATTITUDE = 7         # SET_ATTITUDE_TARGET with neither attitude nor roll+pitch rates
    QUATERNION = 8          # not a rotation
    THRUST = 9              # outside -1 .. 1, or no force scale known
    NO_ESTIMATE = 10        # a body-frame setpoint before the first attitude estimate
    GROUP = 11              # SET_ACTUATOR_CONTROL_TARGET group other than WRENCH_GROUP, or bad controls
    COMMANDER = 12          # refused by the navigator (outside the flight envelope, ...)


class SetpointError(Exception):
    def __init__(self, kind: Rejection, why: str) -> None:
        super().__init__(why)
        self.kind = kind


def _enum_name(enum_name: str, value: int, prefix: str) -> str:
    entry = ML.enums[enum_name].get(value)
    return entry.name.removeprefix(prefix) if entry is not None else str(value)


def _finite(values, field: str) -> np.ndarray:
    array = np.array(values, dtype=float)
    if not np.all(np.isfinite(array)):
        raise SetpointError(Rejection.NOT_FINITE, f"{field} not finite")
    return array


def thrust_body_of(msg) -> tuple[float, float, float]:
    """The thrust_body extension of a SET_ATTITUDE_TARGET (zeros when the sender left it out, as
    MAVLink 2 truncates trailing zero bytes)."""
    buf = bytes(msg.get_msgbuf())
    if not buf or buf[0] != ML.PROTOCOL_MARKER_V2:
        return (0.0, 0.0, 0.0)
    payload = buf[MAVLINK2_HEADER_LEN:MAVLINK2_HEADER_LEN + buf[1]]
    extension = payload[ATTITUDE_TARGET_BASE_LEN:ATTITUDE_TARGET_BASE_LEN + THRUST_BODY.size]
    return THRUST_BODY.unpack(extension.ljust(THRUST_BODY.size, b"\0"))


class Offboard:
    """The offboard setpoints a bridge receives."""

    def __init__(self, module: BridgeServices) -> None:
        self.module = module
        self._last_attitude_setpoint = -math.inf      # monotonic time of the last SET_ATTITUDE_TARGET
        self._last_position_setpoint = -math.inf      # ... and SET_POSITION_TARGET_LOCAL_NED
        #: coordinate_frame -> handler(message, type_mask) -> LinearSetpoint, one table per message
        self.frames: dict[int, Callable] = {
            ML.MAV_FRAME_LOCAL_NED: self._local_ned,
            ML.MAV_FRAME_BODY_NED: self._body_ned,
        }
        self.global_frames: dict[int, Callable] = {
            ML.MAV_FRAME_GLOBAL_INT: lambda msg, mask: self._global(msg, mask, frames.HOME_ALT_M),
            ML.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: lambda msg, mask: self._global(msg, mask, 0.0),
        }

    def message_handlers(self) -> dict[int, MessageHandler]:
        return {
            ML.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: self._guarded(lambda m: self._position_target(m, self.frames)),
            ML.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT: self._guarded(lambda m: self._position_target(m, self.global_frames)),
            ML.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET: self._guarded(self._attitude_target),
            ML.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET: self._guarded(self._wrench_target),
        }

    # -- the outcome of one setpoint -------------------------------------------------------------
    def _guarded(self, parse: Callable[[object], OffboardSetpoint]) -> MessageHandler:
        def handle(link, msg) -> None:
            try:
                setpoint = parse(msg)
            except SetpointError as exc:
                return self._reject(link, exc.kind, str(exc))
            outcome = self.module.commander.offboard_target(setpoint)
            if not outcome.accepted:
                return self._reject(link, Rejection.COMMANDER, outcome.reason.removeprefix("Offboard setpoint rejected: "))
            self.module.counters["setpoints_accepted"] += 1
        return handle

    def _reject(self, link, kind: Rejection, why: str) -> None:
        counters = self.module.counters
        counters["setpoints_rejected"] += 1
        counters[f"setpoints_rejected_{kind.name.lower()}"] += 1
        self.module.statustext(f"rejected: {why}", ML.MAV_SEVERITY_WARNING, link)

    def _attitude_estimate(self) -> np.ndarray:
        snap = self.module.telemetry()
        if snap is None:
            raise SetpointError(Rejection.NO_ESTIMATE, "body frame before an attitude estimate")
        return snap.attitude

    # -- SET_POSITION_TARGET_LOCAL_NED and _GLOBAL_INT --------------------------------------------
    def _position_target(self, msg, frame_table: dict[int, Callable]) -> OffboardSetpoint:
        frame = frame_table.get(msg.coordinate_frame)
        if frame is None:
            raise SetpointError(Rejection.FRAME, f"frame {_enum_name('MAV_FRAME', msg.coordinate_frame, 'MAV_FRAME_')}"
                                                 " unsupported")
        mask = msg.type_mask
        uses_acceleration = not all(mask & bit for bit in ACCELERATION_BITS)
        if uses_acceleration and mask & ML.POSITION_TARGET_TYPEMASK_FORCE_SET:
            raise SetpointError(Rejection.FORCE, "FORCE_SET (force setpoint) unsupported")
        linear = frame(msg, mask)
        angular = self._yaw_setpoint(msg, mask)
        self._last_position_setpoint = time.monotonic()
        return OffboardSetpoint(linear, angular)

    def _local_ned(self, msg, mask: int) -> LinearSetpoint:
        return self._per_axis(mask, (msg.x, msg.y, msg.z), msg)

    def _global(self, msg, mask: int, altitude_of_home: float) -> LinearSetpoint:
        """Latitude, longitude and altitude (AMSL, or above home) as north, east, down from home
        (each from its own field, so a per-axis mask means the same as in LOCAL_NED)."""
        east, north, up = frames.global_to_local(msg.lat_int * 1e-7, msg.lon_int * 1e-7, msg.alt - altitude_of_home)
        return self._per_axis(mask, (north, east, -up), msg)

    def _per_axis(self, mask: int, position_ned, msg) -> LinearSetpoint:
        """Per NED axis: position (relative to home) wins, velocity and acceleration are its
        feed-forward; then velocity; then acceleration."""
        fields = {"position": position_ned, "velocity": (msg.vx, msg.vy, msg.vz),
                  "acceleration": (msg.afx, msg.afy, msg.afz)}
        bits = {"position": POSITION_BITS, "velocity": VELOCITY_BITS, "acceleration": ACCELERATION_BITS}
        used = {name: [not mask & bit for bit in bits[name]] for name in fields}
        if not any(any(axes) for axes in used.values()):
            raise SetpointError(Rejection.EMPTY, "no position, velocity or acceleration")
        ned = {}
        for name, values in fields.items():
            ned[name] = np.zeros(3)
            for i, on in enumerate(used[name]):
                if on:
                    ned[name][i] = _finite(values[i], f"{name} {NED_AXIS_NAMES[i]}")
        modes = [AxisMode.POSITION] * 3
        for i in range(3):
            if used["position"][i]:
                mode = AxisMode.POSITION
            elif used["velocity"][i]:
                mode = AxisMode.VELOCITY
            elif used["acceleration"][i]:
                mode = AxisMode.ACCELERATION
            else:
                raise SetpointError(Rejection.AXIS, f"axis {NED_AXIS_NAMES[i]} has no setpoint")
            modes[ENU_OF_NED[i]] = mode
        position = frames.ned_to_enu(ned["position"]) + self.module.commander.home
        for axis, mode in enumerate(modes):
            if mode != AxisMode.POSITION:
                position[axis] = 0.0
        return LinearSetpoint(tuple(modes), position, frames.ned_to_enu(ned["velocity"]),
                              frames.ned_to_enu(ned["acceleration"]))

    def _body_ned(self, msg, mask: int) -> LinearSetpoint:
        """PX4: velocity and acceleration in the vehicle's body frame (FRD, the current attitude),
        rotated into the world once, at receipt; no position."""
        if not all(mask & bit for bit in POSITION_BITS):
            raise SetpointError(Rejection.BODY_FRAME, "position in BODY_NED unsupported")
        vectors = {}
        for name, bits, values in (("velocity", VELOCITY_BITS, (msg.vx, msg.vy, msg.vz)),
                                   ("acceleration", ACCELERATION_BITS, (msg.afx, msg.afy, msg.afz))):
            used = [not mask & bit for bit in bits]
            if any(used) and not all(used):
                raise SetpointError(Rejection.BODY_FRAME, f"partial {name} in BODY_NED")
            vectors[name] = _finite(values, name) if all(used) else None
        velocity, acceleration = vectors["velocity"], vectors["acceleration"]
        if velocity is None and acceleration is None:
            raise SetpointError(Rejection.EMPTY, "no velocity or acceleration")
        R = self._attitude_estimate()

        def to_world(v):
            return np.zeros(3) if v is None else R @ frames.frd_to_flu(v)

        mode = AxisMode.VELOCITY if velocity is not None else AxisMode.ACCELERATION
        return LinearSetpoint((mode,) * 3, np.zeros(3), to_world(velocity), to_world(acceleration))

    def _yaw_setpoint(self, msg, mask: int) -> AngularSetpoint | None:
        """Level attitude at the yaw, with the yaw rate as its feed-forward; a yaw rate alone is
        held as a body rate (about the vertical for a level vehicle). None: keep the attitude."""
        use_yaw = not mask & ML.POSITION_TARGET_TYPEMASK_YAW_IGNORE
        use_rate = not mask & ML.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
        yaw = _finite(msg.yaw, "yaw") if use_yaw else None
        rate = np.array([0.0, 0.0, -float(_finite(msg.yaw_rate, "yaw rate"))]) if use_rate else np.zeros(3)
        if time.monotonic() - self._last_attitude_setpoint <= ATTITUDE_SETPOINT_HOLD_S:
            return None          # the attitude setpoints own the attitude
        if yaw is not None:
            return AngularSetpoint(frames.level_attitude_from_ned_yaw(float(yaw)), rate)
        return AngularSetpoint(None, rate) if use_rate else None

    # -- SET_ATTITUDE_TARGET ---------------------------------------------------------------------
    def _attitude_target(self, msg) -> OffboardSetpoint:
        mask = msg.type_mask
        rates_used = [not mask & bit for bit in RATE_BITS]
        rates_frd = np.zeros(3)
        for i, (on, value) in enumerate(zip(rates_used, (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate))):
            if on:
                rates_frd[i] = _finite(value, ("roll", "pitch", "yaw")[i] + " rate")
        rate = frames.frd_to_flu(rates_frd)
        if not mask & ML.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE:
            q = _finite(msg.q, "attitude quaternion")
            try:
                attitude = frames.attitude_from_ned(frames.quaternion_to_rotation(q))
            except ValueError as exc:
                raise SetpointError(Rejection.QUATERNION, "quaternion is not a rotation") from exc
            angular = AngularSetpoint(attitude, rate)
        elif rates_used[0] and rates_used[1]:
            angular = AngularSetpoint(None, rate)        # PX4: body rates need roll and pitch
        else:
            raise SetpointError(Rejection.NO_ATTITUDE, "no attitude nor roll+pitch rates")
        force = self._thrust(msg, mask)
        self._last_attitude_setpoint = time.monotonic()
        return OffboardSetpoint(None, angular, force_body=force)

    def _thrust(self, msg, mask: int) -> np.ndarray | None:
        """The body force [N, FLU] of the thrust fields, normalized as PX4 normalizes them, or None
        (the position loop makes the force)."""
        three_d = bool(mask & ATTITUDE_TARGET_TYPEMASK_THRUST_BODY_SET)
        if three_d:
            normalized = frames.frd_to_flu(_finite(thrust_body_of(msg), "thrust_body"))
        elif not mask & ML.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE:
            normalized = np.array([0.0, 0.0, float(_finite(msg.thrust, "thrust"))])   # PX4 fill_thrust: -z FRD
        else:
            return None
        if np.any(np.abs(normalized) > THRUST_LIMIT):
            raise SetpointError(Rejection.THRUST, f"thrust outside -{THRUST_LIMIT:g}..{THRUST_LIMIT:g}")
        if not three_d and time.monotonic() - self._last_position_setpoint <= POSITION_SETPOINT_HOLD_S:
            return None          # full pose: the position setpoints own the force
        scale = self.module.force_scale
        if scale is None:
            raise SetpointError(Rejection.THRUST, "thrust: no force scale configured")
        return normalized * scale

    # -- this project's body-wrench setpoint ------------------------------------------------------
    def _wrench_target(self, msg) -> OffboardSetpoint:
        if msg.group_mlx != WRENCH_GROUP:
            raise SetpointError(Rejection.GROUP, f"actuator group {msg.group_mlx} unsupported")
        controls = _finite(msg.controls, "controls")
        if np.any(controls[WRENCH_UNUSED] != 0.0):
            raise SetpointError(Rejection.GROUP, "wrench controls 6, 7 must be 0")
        torque = frames.frd_to_flu(controls[0:3])
        force = frames.frd_to_flu(controls[3:6])
        return OffboardSetpoint(None, None, force_body=force, torque_body=torque)
