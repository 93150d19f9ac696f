"""Telemetry streams: a table of encoders (message name -> function(snapshot) -> message), their rates,
and the requests that change them (SET_MESSAGE_INTERVAL, REQUEST_DATA_STREAM) or ask for one message
now (REQUEST_MESSAGE, REQUEST_AUTOPILOT_CAPABILITIES), as PX4's mavlink streams do.

Streams are broadcast to every link outside the answer budget: they are the vehicle's news, and a
ground station without heartbeats declares the link lost.
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING, Callable

from pymavlink.dialects.v20 import common as ML

from flightstack.commander import MissionState, NavMode
from flightstack.messages import TelemetrySnapshot

from . import frames
from .commands import Ack, CommandHandler
from .modes import NAV_TO_FLIGHT, FlightMode

if TYPE_CHECKING:
    from .bridge import MavlinkBridge
    from .receiver import MessageHandler

#: Default telemetry rates [Hz] per message (SET_MESSAGE_INTERVAL and REQUEST_DATA_STREAM change them).
DEFAULT_RATES = {
    "HEARTBEAT": 1.0, "SYS_STATUS": 1.0, "EXTENDED_SYS_STATE": 1.0, "ATTITUDE": 20.0,
    "ATTITUDE_QUATERNION": 20.0, "LOCAL_POSITION_NED": 20.0, "GLOBAL_POSITION_INT": 10.0,
    "HOME_POSITION": 0.5, "ACTUATOR_OUTPUT_STATUS": 10.0, "MISSION_CURRENT": 1.0,
}
MESSAGE_IDS = {name: getattr(ML, f"MAVLINK_MSG_ID_{name}") for name in DEFAULT_RATES}
MESSAGE_NAMES = {msg_id: name for name, msg_id in MESSAGE_IDS.items()}
#: Stream rates a client may ask for [Hz]: REQUEST_DATA_STREAM's rate is a uint16 and must not make
#: the telemetry a flood of its own; without heartbeats ground stations declare the link lost.
MAX_STREAM_RATE = 250.0
MIN_STREAM_RATES = {"HEARTBEAT": DEFAULT_RATES["HEARTBEAT"]}
#: REQUEST_DATA_STREAM groups -> messages (PX4 has no raw sensors nor RC: the nearest streams).
DATA_STREAMS = {
    ML.MAV_DATA_STREAM_RAW_SENSORS: ["SYS_STATUS", "EXTENDED_SYS_STATE"],
    ML.MAV_DATA_STREAM_EXTENDED_STATUS: ["SYS_STATUS", "EXTENDED_SYS_STATE", "MISSION_CURRENT"],
    ML.MAV_DATA_STREAM_RC_CHANNELS: ["ACTUATOR_OUTPUT_STATUS"],
    ML.MAV_DATA_STREAM_POSITION: ["LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"],
    ML.MAV_DATA_STREAM_EXTRA1: ["ATTITUDE", "ATTITUDE_QUATERNION"],
    ML.MAV_DATA_STREAM_EXTRA2: ["HOME_POSITION"],
}
#: What SYS_STATUS reports present, enabled and healthy: the sensors the simulated estimate fuses.
SENSORS = (ML.MAV_SYS_STATUS_SENSOR_3D_GYRO | ML.MAV_SYS_STATUS_SENSOR_3D_ACCEL | ML.MAV_SYS_STATUS_SENSOR_3D_MAG
           | ML.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | ML.MAV_SYS_STATUS_SENSOR_GPS)
#: The loop's tick period [s]: SYS_STATUS's load is the tick's compute time over it.
TICK_PERIOD_S = 0.002
MAVLINK_VERSION = 3          # HEARTBEAT.mavlink_version, as every MAVLink 1/2 sender puts it

Encoder = Callable[[TelemetrySnapshot | None], object]


#: MISSION_CURRENT.mission_mode (MAVLink has no enum for it): in a mission mode, or suspended.
MISSION_MODE_ACTIVE, MISSION_MODE_SUSPENDED = 1, 2
#: The navigator's mission states -> MAVLink's MISSION_STATE.
MISSION_STATES = {
    MissionState.UNKNOWN: ML.MISSION_STATE_UNKNOWN, MissionState.NO_MISSION: ML.MISSION_STATE_NO_MISSION,
    MissionState.NOT_STARTED: ML.MISSION_STATE_NOT_STARTED, MissionState.ACTIVE: ML.MISSION_STATE_ACTIVE,
    MissionState.PAUSED: ML.MISSION_STATE_PAUSED, MissionState.COMPLETE: ML.MISSION_STATE_COMPLETE,
}


def mission_current(snap: TelemetrySnapshot | None):
    """MISSION_CURRENT: a stream, an answer to MISSION_SET_CURRENT and news when the item or the
    mission state changes. MAVSDK's is_mission_finished turns true on MISSION_STATE_COMPLETE."""
    seq = snap.mission_current if snap else 0
    total = snap.mission_count if snap else 0
    state = MISSION_STATES[MissionState(snap.mission_state)] if snap else ML.MISSION_STATE_NO_MISSION
    # mission_mode: 1 in a mission mode, 2 suspended (outside one), as the MAVLink field says.
    mode = (MISSION_MODE_ACTIVE if snap.mode == NavMode.MISSION.value else MISSION_MODE_SUSPENDED) if snap else 0
    return ML.MAVLink_mission_current_message(seq, total, state, mode)


def autopilot_version():
    """AUTOPILOT_VERSION: what a ground station asks for at connect to learn which protocols we speak."""
    caps = (ML.MAV_PROTOCOL_CAPABILITY_MISSION_INT | ML.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | ML.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE | ML.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
            | ML.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED | ML.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
    version = (1 << 24) | (15 << 16) | (0 << 8) | 255          # 1.15.0 release, as PX4 encodes it
    return ML.MAVLink_autopilot_version_message(caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 1)


def heartbeat(snap: TelemetrySnapshot | None):
    armed = bool(snap and snap.armed)
    mode = NAV_TO_FLIGHT[NavMode(snap.mode)] if snap else FlightMode.POSCTL
    base = ML.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | ML.MAV_MODE_FLAG_STABILIZE_ENABLED
    if armed:
        base |= ML.MAV_MODE_FLAG_SAFETY_ARMED
    state = ML.MAV_STATE_ACTIVE if armed else ML.MAV_STATE_STANDBY
    return ML.MAVLink_heartbeat_message(ML.MAV_TYPE_OCTOROTOR, ML.MAV_AUTOPILOT_PX4, base, mode.custom_mode, state,
                                        MAVLINK_VERSION)


def _time_ms(snap: TelemetrySnapshot) -> int:
    return int(snap.time_s * 1000) & 0xFFFFFFFF          # time_boot_ms is a uint32: it wraps


def extended_sys_state(snap: TelemetrySnapshot):
    if snap.landed:
        landed = ML.MAV_LANDED_STATE_ON_GROUND
    elif snap.mode == NavMode.TAKEOFF.value:
        landed = ML.MAV_LANDED_STATE_TAKEOFF
    elif snap.mode == NavMode.LAND.value:
        landed = ML.MAV_LANDED_STATE_LANDING
    else:
        landed = ML.MAV_LANDED_STATE_IN_AIR
    return ML.MAVLink_extended_sys_state_message(ML.MAV_VTOL_STATE_UNDEFINED, landed)


def attitude(snap: TelemetrySnapshot):
    roll, pitch, yaw = frames.euler_zyx(frames.attitude_to_ned(snap.attitude))
    return ML.MAVLink_attitude_message(_time_ms(snap), roll, pitch, yaw, *frames.flu_to_frd(snap.angular_velocity))


def attitude_quaternion(snap: TelemetrySnapshot):
    q = frames.rotation_to_quaternion(frames.attitude_to_ned(snap.attitude))
    return ML.MAVLink_attitude_quaternion_message(_time_ms(snap), *q, *frames.flu_to_frd(snap.angular_velocity),
                                                  [1.0, 0.0, 0.0, 0.0])


def local_position_ned(snap: TelemetrySnapshot):
    return ML.MAVLink_local_position_ned_message(_time_ms(snap), *frames.enu_to_ned(snap.position),
                                                 *frames.enu_to_ned(snap.velocity))


def _needs_snapshot(encode: Callable[[TelemetrySnapshot], object]) -> Encoder:
    """Before the loop's first tick there is no state to report: such a stream sends nothing."""
    return lambda snap: None if snap is None else encode(snap)


class Streams:
    """The telemetry streams of a bridge, and the requests about them."""

    def __init__(self, module: MavlinkBridge, thrust_max: float) -> None:
        self.module = module
        self.thrust_max = thrust_max              # N, to normalize ACTUATOR_OUTPUT_STATUS to [0, 1]
        self.rates = dict(DEFAULT_RATES)
        self._next_due = {name: 0.0 for name in self.rates}
        # HEARTBEAT and HOME_POSITION are sent before the first tick too; the others need its state.
        self.encoders: dict[str, Encoder] = {
            "HEARTBEAT": heartbeat,
            "HOME_POSITION": self._home_position,
            "MISSION_CURRENT": _needs_snapshot(mission_current),
            "SYS_STATUS": _needs_snapshot(self._sys_status),
            "EXTENDED_SYS_STATE": _needs_snapshot(extended_sys_state),
            "ATTITUDE": _needs_snapshot(attitude),
            "ATTITUDE_QUATERNION": _needs_snapshot(attitude_quaternion),
            "LOCAL_POSITION_NED": _needs_snapshot(local_position_ned),
            "GLOBAL_POSITION_INT": _needs_snapshot(self._global_position_int),
            "ACTUATOR_OUTPUT_STATUS": _needs_snapshot(self._actuator_output_status),
        }

    def message_handlers(self) -> dict[int, MessageHandler]:
        return {ML.MAVLINK_MSG_ID_REQUEST_DATA_STREAM: self.on_request_data_stream}

    def command_handlers(self) -> dict[int, CommandHandler]:
        return {
            ML.MAV_CMD_SET_MESSAGE_INTERVAL: lambda link, p, is_int: self.set_interval(p[0], p[1]),
            ML.MAV_CMD_REQUEST_MESSAGE: lambda link, p, is_int: self.request_message(p[0]),
            ML.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
                lambda link, p, is_int: Ack(ML.MAV_RESULT_ACCEPTED, reply=autopilot_version()),
        }

    # -- sending -------------------------------------------------------------------------------
    def encode(self, name: str, snap: TelemetrySnapshot | None):
        """The message ``name`` now (None: not a stream, or no state to report yet)."""
        encoder = self.encoders.get(name)
        return None if encoder is None else encoder(snap)

    def send_due(self, now: float) -> None:
        snap = self.module.telemetry()
        for name, rate in self.rates.items():
            if rate <= 0 or now < self._next_due[name]:
                continue
            self._next_due[name] = now + 1.0 / rate
            msg = self.encode(name, snap)
            if msg is not None:
                self.module.broadcast(msg)

    # -- encoders that need more than the snapshot ----------------------------------------------
    def _home_position(self, snap: TelemetrySnapshot | None):
        home = self.module.commander.home
        lat, lon, alt = frames.local_to_global(home)
        return ML.MAVLink_home_position_message(int(lat * 1e7), int(lon * 1e7), int(alt * 1000),
                                                *frames.enu_to_ned(home), [1, 0, 0, 0],
                                                0, 0, 0, int(time.time() * 1e6))

    def _sys_status(self, snap: TelemetrySnapshot):
        load = int(min(1000, snap.tick_compute_s / TICK_PERIOD_S * 1000))
        return ML.MAVLink_sys_status_message(SENSORS, SENSORS, SENSORS, load, 16000, -1, 100, 0,
                                             self.module.counters["rx_malformed"] & 0xFFFF, 0, 0, 0, 0)

    def _global_position_int(self, snap: TelemetrySnapshot):
        lat, lon, alt = frames.local_to_global(snap.position)
        v = frames.enu_to_ned(snap.velocity)
        yaw = frames.euler_zyx(frames.attitude_to_ned(snap.attitude))[2]
        relative_alt = snap.position[2] - self.module.commander.home[2]
        return ML.MAVLink_global_position_int_message(
            _time_ms(snap), int(lat * 1e7), int(lon * 1e7), int(alt * 1000), int(relative_alt * 1000),
            int(v[0] * 100), int(v[1] * 100), int(v[2] * 100), int(math.degrees(yaw) % 360 * 100))

    def _actuator_output_status(self, snap: TelemetrySnapshot):
        outputs = [0.0] * 32
        for i, u in enumerate(snap.motor_thrust[:32]):
            outputs[i] = float(u) / self.thrust_max
        return ML.MAVLink_actuator_output_status_message(int(snap.time_s * 1e6), (1 << len(snap.motor_thrust)) - 1,
                                                         outputs)

    # -- requests ------------------------------------------------------------------------------
    def set_rate(self, name: str, hz: float) -> None:
        self.rates[name] = min(MAX_STREAM_RATE, max(MIN_STREAM_RATES.get(name, 0.0), hz))
        self._next_due[name] = 0.0

    def set_interval(self, msg_id: float, interval_us: float) -> Ack:
        """MAV_CMD_SET_MESSAGE_INTERVAL: interval < 0 stops the stream, 0 restores its default rate."""
        if not math.isfinite(msg_id) or int(msg_id) not in MESSAGE_NAMES or not math.isfinite(interval_us):
            return Ack(ML.MAV_RESULT_DENIED, f"interval: message {msg_id:g} not streamed")
        name = MESSAGE_NAMES[int(msg_id)]
        if interval_us < 0:
            self.set_rate(name, 0.0)
        elif interval_us == 0:
            self.set_rate(name, DEFAULT_RATES[name])
        else:
            self.set_rate(name, 1e6 / interval_us)
        return Ack(ML.MAV_RESULT_ACCEPTED)

    def request_message(self, msg_id: float) -> Ack:
        """MAV_CMD_REQUEST_MESSAGE: a stream's message or AUTOPILOT_VERSION, sent after the ACK."""
        if not math.isfinite(msg_id):
            return Ack(ML.MAV_RESULT_DENIED, "request: message id not finite")
        msg_id = int(msg_id)
        if msg_id == ML.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            msg = autopilot_version()
        else:
            msg = self.encode(MESSAGE_NAMES[msg_id], self.module.telemetry()) if msg_id in MESSAGE_NAMES else None
        if msg is None:
            return Ack(ML.MAV_RESULT_UNSUPPORTED)
        return Ack(ML.MAV_RESULT_ACCEPTED, reply=msg)

    def on_request_data_stream(self, link, msg) -> None:
        rate = float(msg.req_message_rate) if msg.start_stop else 0.0
        groups = list(DATA_STREAMS) if msg.req_stream_id == ML.MAV_DATA_STREAM_ALL else [msg.req_stream_id]
        for group in groups:
            for name in DATA_STREAMS.get(group, []):
                self.set_rate(name, rate)
