"""Telemetry streams: a table of encoders (message name -> function(snapshot) -> message), their rates,
and the requests that change them (SET_MESSAGE_INTERVAL, REQUEST_DATA_STREAM) or ask for one message
now (REQUEST_MESSAGE, REQUEST_AUTOPILOT_CAPABILITIES), as PX4's mavlink streams do.

What the snapshot does not hold is derived here, once per new snapshot, in the bridge's thread (never
in the 500 Hz loop): the specific force (HIGHRES_IMU) from the change of the velocity between two
snapshots, and the battery (BATTERY_STATUS, SYS_STATUS) from the motors' thrust (flightstack.vehicle.battery).

Streams are broadcast to every link outside the answer budget: they are the vehicle's news, and a
ground station without heartbeats declares the link lost.
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING, Callable

import numpy as np
from pymavlink.dialects.v20 import common as ML

from flightstack.vehicle.battery import MAH_PER_AMPERE_SECOND, BatteryModel, BatteryParams, BatteryState
from flightstack.navigation import MissionState, NavMode
from flightstack.messages import EstimatorReport, TelemetrySnapshot

from flightstack.model import frames
from mavlink_bridge.commands import Ack, CommandHandler
from mavlink_bridge.modes import NAV_TO_FLIGHT, FlightMode

if TYPE_CHECKING:
    from mavlink_bridge.link import BridgeServices
    from mavlink_bridge.receiver import MessageHandler

#: Default telemetry rates [Hz] per message (SET_MESSAGE_INTERVAL and REQUEST_DATA_STREAM change them).
DEFAULT_RATES = {
    "HEARTBEAT": 1.0, "SYS_STATUS": 1.0, "EXTENDED_SYS_STATE": 1.0, "ATTITUDE": 20.0,
    "ATTITUDE_QUATERNION": 20.0, "LOCAL_POSITION_NED": 20.0, "GLOBAL_POSITION_INT": 10.0,
    "HOME_POSITION": 0.5, "ACTUATOR_OUTPUT_STATUS": 10.0, "MISSION_CURRENT": 1.0,
    "VFR_HUD": 4.0, "ALTITUDE": 10.0, "BATTERY_STATUS": 1.0, "HIGHRES_IMU": 10.0, "ODOMETRY": 10.0,
    "ESTIMATOR_STATUS": 1.0,
}
MESSAGE_IDS = {name: getattr(ML, f"MAVLINK_MSG_ID_{name}") for name in DEFAULT_RATES}
MESSAGE_NAMES = {msg_id: name for name, msg_id in MESSAGE_IDS.items()}
#: Stream rates a client may ask for [Hz]: REQUEST_DATA_STREAM's rate is a uint16 and must not make
#: the telemetry a flood of its own; without heartbeats ground stations declare the link lost.
MAX_STREAM_RATE = 250.0
MIN_STREAM_RATES = {"HEARTBEAT": DEFAULT_RATES["HEARTBEAT"]}
#: REQUEST_DATA_STREAM groups -> messages (PX4 has no raw sensors nor RC: the nearest streams).
DATA_STREAMS = {
    ML.MAV_DATA_STREAM_RAW_SENSORS: ["SYS_STATUS", "EXTENDED_SYS_STATE", "HIGHRES_IMU"],
    ML.MAV_DATA_STREAM_EXTENDED_STATUS: ["SYS_STATUS", "EXTENDED_SYS_STATE", "MISSION_CURRENT", "BATTERY_STATUS",
                                         "ESTIMATOR_STATUS"],
    ML.MAV_DATA_STREAM_RC_CHANNELS: ["ACTUATOR_OUTPUT_STATUS"],
    ML.MAV_DATA_STREAM_POSITION: ["LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "ODOMETRY"],
    ML.MAV_DATA_STREAM_EXTRA1: ["ATTITUDE", "ATTITUDE_QUATERNION"],
    ML.MAV_DATA_STREAM_EXTRA2: ["HOME_POSITION", "VFR_HUD"],
    ML.MAV_DATA_STREAM_EXTRA3: ["ALTITUDE"],
}
#: SYS_STATUS bits, what is really there. The truth "estimator" reads the plant (external ground truth)
#: through simulated IMU rates, and stands for a perfect GNSS fix and compass, as PX4 SITL's simulated
#: GPS and magnetometer do: the vehicle streams a valid global position (GLOBAL_POSITION_INT from
#: home) and heading, and MAVSDK's health (global and local position, magnetometer) reads exactly
#: these bits. There is no barometer. The flight envelope
#: (GF_MAX_HOR_DIST, GF_MAX_VER_DIST) is a geofence: reported, and healthy while inside it (MAVProxy
#: says "fence breach" when the bit is present-but-unhealthy or, from its start state, absent from health).
SENSORS_ALWAYS = (ML.MAV_SYS_STATUS_SENSOR_3D_GYRO | ML.MAV_SYS_STATUS_SENSOR_3D_ACCEL | ML.MAV_SYS_STATUS_AHRS
                  | ML.MAV_SYS_STATUS_GEOFENCE | ML.MAV_SYS_STATUS_PREARM_CHECK)
#: What the truth estimator stands for (above): a perfect GNSS fix and compass.
SENSORS_TRUTH = ML.MAV_SYS_STATUS_SENSOR_GPS | ML.MAV_SYS_STATUS_SENSOR_3D_MAG
#: Present always, enabled while armed: the controllers and the motors.
SENSORS_ARMED = (ML.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | ML.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
                 | ML.MAV_SYS_STATUS_SENSOR_YAW_POSITION | ML.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
                 | ML.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | ML.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)
#: Flags of ESTIMATOR_STATUS for a good solution: attitude, velocity, position (relative and absolute).
ESTIMATOR_GOOD = (ML.ESTIMATOR_ATTITUDE | ML.ESTIMATOR_VELOCITY_HORIZ | ML.ESTIMATOR_VELOCITY_VERT
                  | ML.ESTIMATOR_POS_HORIZ_REL | ML.ESTIMATOR_POS_HORIZ_ABS | ML.ESTIMATOR_POS_VERT_ABS
                  | ML.ESTIMATOR_PRED_POS_HORIZ_REL | ML.ESTIMATOR_PRED_POS_HORIZ_ABS)
#: HIGHRES_IMU.fields_updated: accelerometer and gyroscope only (no magnetometer, no pressure).
IMU_FIELDS = (ML.HIGHRES_IMU_UPDATED_XACC | ML.HIGHRES_IMU_UPDATED_YACC | ML.HIGHRES_IMU_UPDATED_ZACC
              | ML.HIGHRES_IMU_UPDATED_XGYRO | ML.HIGHRES_IMU_UPDATED_YGYRO | ML.HIGHRES_IMU_UPDATED_ZGYRO)
#: SYS_STATUS / BATTERY_STATUS "unknown" values (MAVLink's).
BATTERY_UNKNOWN_VOLTAGE_MV = 0xFFFF
BATTERY_UNKNOWN_CURRENT_CA = -1
BATTERY_UNKNOWN_REMAINING = -1
CELL_VOLTAGE_UNUSED = 0xFFFF      # BATTERY_STATUS.voltages beyond the cells
TEMPERATURE_UNKNOWN = 0x7FFF      # BATTERY_STATUS.temperature (INT16_MAX)
BATTERY_CELLS_FIELD = 10          # BATTERY_STATUS.voltages has 10 cells (voltages_ext the next 4)
#: Charge left below which BATTERY_STATUS says LOW / CRITICAL (PX4's BAT_LOW_THR, BAT_CRIT_THR defaults).
BATTERY_LOW = 0.15
BATTERY_CRITICAL = 0.07
#: Gravity [m/s^2] for the specific force when the vehicle data is not given (ISO 80000-3).
STANDARD_GRAVITY = 9.80665
MAVLINK_VERSION = 3          # HEARTBEAT.mavlink_version, as every MAVLink 1/2 sender puts it
PERMILLE = 1000              # SYS_STATUS.load's unit is 0.1 %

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


#: Messages sent only when asked for (REQUEST_MESSAGE), not streamed.
ON_REQUEST = {ML.MAVLINK_MSG_ID_AUTOPILOT_VERSION: autopilot_version}


def heartbeat(snap: TelemetrySnapshot | None):
    armed = bool(snap and snap.armed)
    mode = NAV_TO_FLIGHT[NavMode(snap.mode)] if snap else FlightMode.POSCTL
    base = ML.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | ML.MAV_MODE_FLAG_STABILIZE_ENABLED
    if armed:
        base |= ML.MAV_MODE_FLAG_SAFETY_ARMED
    # Before the loop's first tick, and while the kernels load, the vehicle boots (PX4's MAV_STATE_BOOT).
    if snap is None or snap.booting:
        state = ML.MAV_STATE_BOOT
    else:
        state = ML.MAV_STATE_ACTIVE if armed else ML.MAV_STATE_STANDBY
    return ML.MAVLink_heartbeat_message(ML.MAV_TYPE_OCTOROTOR, ML.MAV_AUTOPILOT_PX4, base, mode.custom_mode, state,
                                        MAVLINK_VERSION)


def _time_ms(snap: TelemetrySnapshot) -> int:
    return int(snap.time_s * 1000) & 0xFFFFFFFF          # time_boot_ms is a uint32: it wraps


#: The landed state of a flying vehicle per mode (others: in the air).
LANDED_STATE_OF_MODE = {NavMode.TAKEOFF.value: ML.MAV_LANDED_STATE_TAKEOFF, NavMode.LAND.value: ML.MAV_LANDED_STATE_LANDING}


def extended_sys_state(snap: TelemetrySnapshot):
    landed = (ML.MAV_LANDED_STATE_ON_GROUND if snap.landed
              else LANDED_STATE_OF_MODE.get(snap.mode, ML.MAV_LANDED_STATE_IN_AIR))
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


def _yaw_deg(snap: TelemetrySnapshot) -> float:
    """Heading [deg] in 0..360 (north 0, east 90)."""
    return math.degrees(frames.euler_zyx(frames.attitude_to_ned(snap.attitude))[2]) % 360.0


def vfr_hud(snap: TelemetrySnapshot, thrust_max: float):
    """VFR_HUD: no wind, so airspeed is the ground speed; throttle is the mean motor command [%]."""
    ground_speed = float(np.hypot(snap.velocity[0], snap.velocity[1]))
    throttle = int(round(100.0 * float(np.mean(snap.thrust_command)) / thrust_max))
    alt_amsl = frames.local_to_global(snap.position)[2]
    return ML.MAVLink_vfr_hud_message(ground_speed, ground_speed, int(round(_yaw_deg(snap))) % 360,
                                      min(100, max(0, throttle)), alt_amsl, float(snap.velocity[2]))


def altitude(snap: TelemetrySnapshot, home: np.ndarray):
    """ALTITUDE: the ground is the plane z = 0, so the terrain height and bottom clearance are known."""
    z = float(snap.position[2])
    amsl = frames.local_to_global(snap.position)[2]
    return ML.MAVLink_altitude_message(int(snap.time_s * 1e6), amsl, amsl, z, z - float(home[2]), z, z)


def odometry(snap: TelemetrySnapshot):
    """ODOMETRY: pose in LOCAL_NED, velocity and rates in BODY_FRD (the child frame, as PX4 sends);
    the covariances from the estimator's report, or unknown (first element NaN) for the truth."""
    R = frames.attitude_to_ned(snap.attitude)                  # body FRD -> NED
    q = frames.rotation_to_quaternion(R)
    v_body = R.T @ frames.enu_to_ned(snap.velocity)
    report = snap.estimator
    pose_cov = [math.nan] + [0.0] * 20
    vel_cov = [math.nan] + [0.0] * 20
    if report is not None:
        pose_cov = _upper_triangle(np.diag(np.concatenate([_enu_variance_to_ned(report.position_variance),
                                                           report.attitude_variance])))
        vel_world = np.diag(_enu_variance_to_ned(report.velocity_variance))
        cov = np.zeros((6, 6))
        cov[:3, :3] = R.T @ vel_world @ R
        vel_cov = _upper_triangle(cov)
    quality = 100 if report is None or report.solution_ok else 0
    estimator_type = ML.MAV_ESTIMATOR_TYPE_UNKNOWN if report is None else ML.MAV_ESTIMATOR_TYPE_AUTOPILOT
    return ML.MAVLink_odometry_message(int(snap.time_s * 1e6), ML.MAV_FRAME_LOCAL_NED, ML.MAV_FRAME_BODY_FRD,
                                       *frames.enu_to_ned(snap.position), q, *v_body,
                                       *frames.flu_to_frd(snap.angular_velocity), pose_cov, vel_cov, 0,
                                       estimator_type, quality)


def _enu_variance_to_ned(variance: np.ndarray) -> np.ndarray:
    """A diagonal variance (3,) from ENU axes to NED axes (north is ENU y, down is -up)."""
    return np.array([variance[1], variance[0], variance[2]], float)


def _upper_triangle(cov: np.ndarray) -> list[float]:
    """MAVLink's 21-element row-major upper triangle of a 6x6 covariance."""
    return [float(cov[i, j]) for i in range(6) for j in range(i, 6)]


def estimator_status(snap: TelemetrySnapshot):
    """ESTIMATOR_STATUS from the estimator's report; the truth: zero variances, a good solution.
    MAVLink has no attitude test ratio: it rides in mag_ratio (the heading's, in PX4's EKF)."""
    report = snap.estimator or TRUTH_REPORT
    flags = ESTIMATOR_GOOD if report.solution_ok else 0
    pv = report.position_variance
    return ML.MAVLink_estimator_status_message(
        int(snap.time_s * 1e6), flags, report.test_ratio_velocity, report.test_ratio_position_horizontal,
        report.test_ratio_position_vertical, report.test_ratio_attitude, 0.0, 0.0,
        math.sqrt(max(pv[0], pv[1])), math.sqrt(pv[2]))


#: What the truth estimator reports: exact, fused nothing, never rejects.
TRUTH_REPORT = EstimatorReport(np.zeros(3), np.zeros(3), np.zeros(3), 0.0, 0.0, 0.0, 0.0, True, 0)


def _needs_snapshot(encode: Callable[[TelemetrySnapshot], object]) -> Encoder:
    """Before the loop's first tick there is no state to report: such a stream sends nothing."""
    return lambda snap: None if snap is None else encode(snap)


class Streams:
    """The telemetry streams of a bridge, and the requests about them."""

    def __init__(self, module: BridgeServices, thrust_max: float, battery: BatteryParams | None = None,
                 gravity: float = STANDARD_GRAVITY) -> None:
        self.module = module
        self.thrust_max = thrust_max              # N, to normalize ACTUATOR_OUTPUT_STATUS to [0, 1]
        self.gravity = gravity                    # m/s^2, for the specific force
        self.battery = BatteryModel(battery) if battery is not None else None
        self.rates = dict(DEFAULT_RATES)
        self._next_due = {name: 0.0 for name in self.rates}
        # Derived per new snapshot (see observe): the last snapshot seen and the specific force.
        self._last: TelemetrySnapshot | None = None
        self.specific_force_frd = np.array([0.0, 0.0, -gravity])      # at rest, level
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
            "VFR_HUD": _needs_snapshot(lambda snap: vfr_hud(snap, self.thrust_max)),
            "ALTITUDE": _needs_snapshot(lambda snap: altitude(snap, self.module.commander.home)),
            "HIGHRES_IMU": _needs_snapshot(self._highres_imu),
            "ODOMETRY": _needs_snapshot(odometry),
            "ESTIMATOR_STATUS": _needs_snapshot(estimator_status),
        }
        if self.battery is not None:
            self.encoders["BATTERY_STATUS"] = _needs_snapshot(self._battery_status)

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

    def observe(self, snap: TelemetrySnapshot | None) -> None:
        """Derive, once per new snapshot, what it does not hold: the specific force from the change of
        velocity since the last snapshot (world ENU: a - g), and the battery drained by the motors."""
        last = self._last
        if snap is None or (last is not None and snap.tick == last.tick):
            return
        self._last = snap
        if last is None:
            return
        dt = snap.time_s - last.time_s
        if dt <= 0:
            return
        accel = (snap.velocity - last.velocity) / dt
        accel[2] += self.gravity
        self.specific_force_frd = frames.flu_to_frd(snap.attitude.T @ accel)
        if self.battery is not None:
            self.battery.update(snap.motor_thrust, dt)

    def send_due(self, now: float) -> None:
        snap = self.module.telemetry()
        self.observe(snap)
        for name, rate in self.rates.items():
            if rate <= 0 or now < self._next_due[name]:
                continue
            # Due times advance by the period from the last due time, not from now: an iteration a
            # few ms late (the bridge wakes every 5 ms, later under load) must not lower the rate.
            # One more than a period behind restarts from now, so that a stall sends no burst.
            period, due = 1.0 / rate, self._next_due[name]
            self._next_due[name] = due + period if now - due < period else now + period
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

    def sensor_bits(self, snap: TelemetrySnapshot) -> tuple[int, int, int]:
        """SYS_STATUS's (present, enabled, health) bits: what is really there and working."""
        present = SENSORS_ALWAYS | SENSORS_ARMED
        if snap.estimator is None:
            present |= ML.MAV_SYS_STATUS_SENSOR_EXTERNAL_GROUND_TRUTH | SENSORS_TRUTH
        if self.battery is not None:
            present |= ML.MAV_SYS_STATUS_SENSOR_BATTERY
        enabled = present if snap.armed else present & ~SENSORS_ARMED
        health = present
        estimate_ok = bool(np.all(np.isfinite(snap.position))) and (snap.estimator is None
                                                                    or snap.estimator.solution_ok)
        if not estimate_ok:
            health &= ~(ML.MAV_SYS_STATUS_AHRS | ML.MAV_SYS_STATUS_PREARM_CHECK | SENSORS_TRUTH)
        if not self.module.commander.within_envelope(snap.position):
            health &= ~ML.MAV_SYS_STATUS_GEOFENCE
        if self.battery is not None and self.battery.state.remaining <= 0.0:
            health &= ~ML.MAV_SYS_STATUS_SENSOR_BATTERY
        if snap.failed_motors:
            health &= ~ML.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS        # a motor failed (flightstack.health.failures)
        return present, enabled, health

    def _sys_status(self, snap: TelemetrySnapshot):
        # The load: the tick's compute time over the vehicle's own period (the commander's dt).
        load = int(min(PERMILLE, snap.tick_compute_s / self.module.commander.dt * PERMILLE))
        voltage, current, remaining = BATTERY_UNKNOWN_VOLTAGE_MV, BATTERY_UNKNOWN_CURRENT_CA, BATTERY_UNKNOWN_REMAINING
        if self.battery is not None:
            b = self.battery.state
            voltage, current, remaining = int(b.voltage * 1000), int(b.current * 100), int(b.remaining * 100)
        return ML.MAVLink_sys_status_message(*self.sensor_bits(snap), load, voltage, current, remaining, 0,
                                             self.module.counters["rx_malformed"] & 0xFFFF, 0, 0, 0, 0)

    def _battery_status(self, snap: TelemetrySnapshot):
        b: BatteryState = self.battery.state
        cells = self.battery.params.cells
        cell_mv = int(b.voltage / cells * 1000)
        voltages = [cell_mv if i < cells else CELL_VOLTAGE_UNUSED for i in range(BATTERY_CELLS_FIELD)]
        voltages_ext = [cell_mv if BATTERY_CELLS_FIELD + i < cells else 0 for i in range(4)]
        if b.remaining <= BATTERY_CRITICAL:
            charge = ML.MAV_BATTERY_CHARGE_STATE_CRITICAL
        elif b.remaining <= BATTERY_LOW:
            charge = ML.MAV_BATTERY_CHARGE_STATE_LOW
        else:
            charge = ML.MAV_BATTERY_CHARGE_STATE_OK
        left_mah = b.remaining * self.battery.params.capacity_mah
        left_s = left_mah / (b.current * MAH_PER_AMPERE_SECOND) if b.current > 0 else 0.0
        return ML.MAVLink_battery_status_message(
            0, ML.MAV_BATTERY_FUNCTION_ALL, ML.MAV_BATTERY_TYPE_LIPO, TEMPERATURE_UNKNOWN, voltages,
            int(b.current * 100), int(b.consumed_mah), int(b.consumed_energy_j / 100), int(b.remaining * 100),
            int(left_s), charge, voltages_ext)

    def _highres_imu(self, snap: TelemetrySnapshot):
        """HIGHRES_IMU from the truth: specific force and rates in body FRD (no mag, no pressure)."""
        f = self.specific_force_frd
        gyro = frames.flu_to_frd(snap.angular_velocity)
        return ML.MAVLink_highres_imu_message(int(snap.time_s * 1e6), *f, *gyro, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                                              0.0, IMU_FIELDS)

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
        if msg_id in ON_REQUEST:
            msg = ON_REQUEST[msg_id]()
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
