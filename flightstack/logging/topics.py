"""What a flight log holds: PX4's topics, their fields and rates, built from the loop's rows.

The loop records one ring row per due tick (:class:`RowLayout` says which columns hold what); the
writer thread (``flightstack.logging.logger``) hands the rows to :func:`topics_for`'s builders,
which convert them to PX4's frames (world NED, body FRD: ``flightstack.model.frames``) and PX4's
messages (vehicle_local_position, vehicle_attitude, actuator_motors, control_allocator_status,
...), at PX4's default intervals (``src/modules/logger/logged_topics.cpp``) or every tick in the
high-rate profile. The CiLQR planner's status is this project's own topic (``rhno_planner_status``).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np

from flightstack.model.frames import (HOME_ALT_M, HOME_LAT_DEG, HOME_LON_DEG, attitude_to_ned, enu_to_ned, euler_zyx,
                                      flu_to_frd, rotation_to_quaternion)
from flightstack.navigation.status import NavMode
from flightstack.vehicle.params import VehicleParams

#: Wrench error below which control_allocator_status says a setpoint was achieved [N, N m].
ACHIEVED_TOLERANCE = 1e-3
#: actuator_motors.control has PX4's 12 entries (unused ones NaN); saturation flags 16.
PX4_MAX_MOTORS = 12
PX4_MAX_ACTUATORS = 16
#: estimator_states.states has PX4 EKF2's 24 entries; we fill quaternion, velocity, position.
PX4_ESTIMATOR_STATES = 24


class LogProfile(enum.IntEnum):
    """Which topics at which rates (PX4's SDLOG_PROFILE sets)."""

    DEFAULT = 0      # PX4's default set, at its default intervals
    HIGH_RATE = 1    # + PX4's high-rate set at full rate, and the allocator's command/status every tick


PROFILE_NAMES = {"default": LogProfile.DEFAULT, "high-rate": LogProfile.HIGH_RATE}

#: SDLOG_PROFILE bits, as PX4's (bit 0: default set, bit 4: high rate); other bits are ignored.
SDLOG_PROFILE_DEFAULT = 1 << 0
SDLOG_PROFILE_HIGH_RATE = 1 << 4


def profile_from_sdlog(value: int) -> LogProfile:
    return LogProfile.HIGH_RATE if int(value) & SDLOG_PROFILE_HIGH_RATE else LogProfile.DEFAULT


def sdlog_from_profile(profile: LogProfile) -> int:
    return SDLOG_PROFILE_DEFAULT | (SDLOG_PROFILE_HIGH_RATE if profile == LogProfile.HIGH_RATE else 0)


# PX4 vehicle_status constants (msg/VehicleStatus.msg).
ARMING_STATE_DISARMED = 1
ARMING_STATE_ARMED = 2
VEHICLE_TYPE_ROTARY_WING = 1
MAV_TYPE_OCTOROTOR = 14                 # MAVLink MAV_TYPE_OCTOROTOR (the vehicle_status topic carries it)
#: NavMode -> PX4 vehicle_status.nav_state (NAVIGATION_STATE_*).
NAV_STATE = {NavMode.MANUAL: 0, NavMode.POSCTL: 2, NavMode.MISSION: 3, NavMode.LOITER: 4, NavMode.RTL: 5,
             NavMode.OFFBOARD: 14, NavMode.TAKEOFF: 17, NavMode.LAND: 18}
#: ``sitl run`` has no commander: its trajectory comes from outside the navigator, as OFFBOARD's.
SCENARIO_MODE = NavMode.OFFBOARD
# PX4 control_allocator_status.actuator_saturation values.
SATURATION_UPPER = 2
SATURATION_LOWER = -2


# -- what a ring row holds ------------------------------------------------------------------------

@dataclass(frozen=True)
class RowLayout:
    """Column slices of a ring row, in the order :meth:`FlightLogger.record` concatenates."""

    rotors: int
    nullspace: int
    slices: dict[str, slice] = field(default_factory=dict)

    SCALARS = ("tick", "armed", "nav_state", "landed", "compute_s", "alloc_status", "alloc_source", "plan_window")

    @classmethod
    def build(cls, rotors: int, nullspace: int) -> RowLayout:
        sizes = [(name, 1) for name in cls.SCALARS] + [
            ("position", 3), ("velocity", 3), ("attitude", 9), ("angular_velocity", 3), ("motor_thrust", rotors),
            ("ref_position", 3), ("ref_velocity", 3), ("ref_acceleration", 3), ("ref_attitude", 9),
            ("ref_angular_velocity", 3), ("wrench_request", 6), ("u_cmd", rotors), ("nullspace_x", nullspace),
            ("thrust_gain", rotors), ("thrust_gain_std", rotors), ("thrust_gain_alloc", rotors)]
        slices, start = {}, 0
        for name, size in sizes:
            slices[name] = slice(start, start + size)
            start += size
        return cls(rotors, nullspace, slices)

    @property
    def width(self) -> int:
        return max(s.stop for s in self.slices.values())


class Rows:
    """A block of ring rows with named, reshaped columns (what the topic builders read)."""

    def __init__(self, block: np.ndarray, layout: RowLayout, dt_us: int) -> None:
        self.block, self.layout = block, layout
        self.tick = block[:, 0].astype(np.int64)
        self.timestamp = (self.tick * dt_us).astype(np.uint64)

    def __getitem__(self, name: str) -> np.ndarray:
        col = self.block[:, self.layout.slices[name]]
        if name in ("attitude", "ref_attitude"):
            return col.reshape(-1, 3, 3)
        return col[:, 0] if col.shape[1] == 1 and name in RowLayout.SCALARS else col

    def select(self, mask: np.ndarray) -> Rows:
        out = object.__new__(Rows)
        out.block, out.layout = self.block[mask], self.layout
        out.tick, out.timestamp = self.tick[mask], self.timestamp[mask]
        return out

    def __len__(self) -> int:
        return len(self.tick)


def _ned(v: np.ndarray) -> np.ndarray:
    """(m, 3) world ENU -> NED."""
    return enu_to_ned(v.T).T


def _frd(v: np.ndarray) -> np.ndarray:
    """(m, 3) body FLU -> FRD."""
    return flu_to_frd(v.T).T


def _quaternions(R_enu_flu: np.ndarray) -> np.ndarray:
    return np.array([rotation_to_quaternion(R) for R in attitude_to_ned(R_enu_flu)]).reshape(-1, 4)


def _yaw(R_enu_flu: np.ndarray) -> np.ndarray:
    return np.array([euler_zyx(R)[2] for R in attitude_to_ned(R_enu_flu)])


# -- topics: PX4's names and fields; each builder maps rows to field arrays -------------------------

Builder = Callable[[Rows, "TopicContext"], dict[str, np.ndarray]]


@dataclass(frozen=True)
class TopicContext:
    """What builders need besides the rows: the vehicle's constants."""

    vehicle: VehicleParams
    sysid: int
    compid: int


@dataclass(frozen=True)
class Topic:
    """A logged topic: PX4 name, ULog fields (timestamp implied), build function, and its interval
    per profile [ms] (0: every row, i.e. every tick in the high-rate profile). ``on_change``: row
    columns whose change also makes a sample due (vehicle_status is published on change)."""

    name: str
    fields: tuple[tuple[str, str], ...]
    build: Builder
    interval_ms: dict[LogProfile, int]
    on_change: tuple[str, ...] = ()


def _rates(default: int, high_rate: int | None = None) -> dict[LogProfile, int]:
    return {LogProfile.DEFAULT: default, LogProfile.HIGH_RATE: default if high_rate is None else high_rate}


def _local_position(r: Rows, c: TopicContext) -> dict:
    p, v = _ned(r["position"]), _ned(r["velocity"])
    ones = np.ones(len(r), bool)
    return {"timestamp_sample": r.timestamp, "xy_valid": ones, "z_valid": ones, "v_xy_valid": ones,
            "v_z_valid": ones, "x": p[:, 0], "y": p[:, 1], "z": p[:, 2], "vx": v[:, 0], "vy": v[:, 1],
            "vz": v[:, 2], "heading": _yaw(r["attitude"]), "xy_global": ones, "z_global": ones,
            "ref_lat": np.full(len(r), HOME_LAT_DEG), "ref_lon": np.full(len(r), HOME_LON_DEG),
            "ref_alt": np.full(len(r), HOME_ALT_M)}


def _local_position_setpoint(r: Rows, c: TopicContext) -> dict:
    p, v, a = _ned(r["ref_position"]), _ned(r["ref_velocity"]), _ned(r["ref_acceleration"])
    return {"x": p[:, 0], "y": p[:, 1], "z": p[:, 2], "yaw": _yaw(r["ref_attitude"]),
            "vx": v[:, 0], "vy": v[:, 1], "vz": v[:, 2], "acceleration": a}


def _attitude(r: Rows, c: TopicContext) -> dict:
    return {"timestamp_sample": r.timestamp, "q": _quaternions(r["attitude"])}


def _attitude_setpoint(r: Rows, c: TopicContext) -> dict:
    return {"q_d": _quaternions(r["ref_attitude"]), "thrust_body": _frd(r["wrench_request"][:, :3])}


def _angular_velocity(r: Rows, c: TopicContext) -> dict:
    return {"timestamp_sample": r.timestamp, "xyz": _frd(r["angular_velocity"])}


def _rates_setpoint(r: Rows, c: TopicContext) -> dict:
    w = _frd(r["ref_angular_velocity"])
    return {"roll": w[:, 0], "pitch": w[:, 1], "yaw": w[:, 2], "thrust_body": _frd(r["wrench_request"][:, :3])}


def _thrust_setpoint(r: Rows, c: TopicContext) -> dict:
    return {"timestamp_sample": r.timestamp, "xyz": _frd(r["wrench_request"][:, :3])}


def _torque_setpoint(r: Rows, c: TopicContext) -> dict:
    return {"timestamp_sample": r.timestamp, "xyz": _frd(r["wrench_request"][:, 3:])}


def _actuator_motors(r: Rows, c: TopicContext) -> dict:
    control = np.full((len(r), PX4_MAX_MOTORS), np.nan)
    control[:, :c.vehicle.rotor_count] = r["u_cmd"] / c.vehicle.thrust_max
    return {"timestamp_sample": r.timestamp, "reversible_flags": np.zeros(len(r), np.uint16), "control": control}


def _allocator_status(r: Rows, c: TopicContext) -> dict:
    u = r["u_cmd"]
    allocated = u @ c.vehicle.allocation_matrix.T                # (m, 6) body FLU [force; torque]
    unallocated = r["wrench_request"] - allocated
    saturation = np.zeros((len(r), PX4_MAX_ACTUATORS), np.int8)
    n = c.vehicle.rotor_count
    saturation[:, :n][u >= c.vehicle.thrust_max - ACHIEVED_TOLERANCE] = SATURATION_UPPER
    saturation[:, :n][u <= c.vehicle.thrust_min + ACHIEVED_TOLERANCE] = SATURATION_LOWER
    return {"torque_setpoint_achieved": np.linalg.norm(unallocated[:, 3:], axis=1) < ACHIEVED_TOLERANCE,
            "unallocated_torque": _frd(unallocated[:, 3:]),
            "thrust_setpoint_achieved": np.linalg.norm(unallocated[:, :3], axis=1) < ACHIEVED_TOLERANCE,
            "unallocated_thrust": _frd(unallocated[:, :3]),
            "actuator_saturation": saturation, "handled_motor_failure_mask": np.zeros(len(r), np.uint16),
            "allocated_torque": _frd(allocated[:, 3:]), "allocated_thrust": _frd(allocated[:, :3]),
            "allocation_status": r["alloc_status"], "allocation_source": r["alloc_source"],
            "nullspace_x": r["nullspace_x"]}


def _vehicle_status(r: Rows, c: TopicContext) -> dict:
    m = len(r)
    return {"arming_state": np.where(r["armed"] > 0, ARMING_STATE_ARMED, ARMING_STATE_DISARMED),
            "nav_state": r["nav_state"], "vehicle_type": np.full(m, VEHICLE_TYPE_ROTARY_WING),
            "system_type": np.full(m, MAV_TYPE_OCTOROTOR), "system_id": np.full(m, c.sysid),
            "component_id": np.full(m, c.compid), "failsafe": np.zeros(m, bool)}


def _land_detected(r: Rows, c: TopicContext) -> dict:
    return {"landed": r["landed"] > 0, "maybe_landed": r["landed"] > 0, "ground_contact": r["landed"] > 0}


def _estimator_states(r: Rows, c: TopicContext) -> dict:
    # EKF2's state order: quaternion (0-3), velocity NED (4-6), position NED (7-9), then biases
    # this estimator does not have (NaN).
    states = np.full((len(r), PX4_ESTIMATOR_STATES), np.nan)
    states[:, 0:4] = _quaternions(r["attitude"])
    states[:, 4:7] = _ned(r["velocity"])
    states[:, 7:10] = _ned(r["position"])
    return {"states": states, "n_states": np.full(len(r), 10)}


def _motor_observer(r: Rows, c: TopicContext) -> dict:
    return {"thrust": r["motor_thrust"]}


def _thrust_gain(r: Rows, c: TopicContext) -> dict:
    return {"delta": r["thrust_gain"], "delta_std": r["thrust_gain_std"], "allocated_gain": r["thrust_gain_alloc"]}


def _fields(*pairs: str) -> tuple[tuple[str, str], ...]:
    """'type name' strings -> (type, name) pairs."""
    return tuple(tuple(p.split()) for p in pairs)  # type: ignore[misc]


def topics_for(vehicle: VehicleParams) -> tuple[Topic, ...]:
    """The logged topics, with PX4's default intervals (src/modules/logger/logged_topics.cpp,
    add_default_topics) and its high-rate set (add_high_rate_topics) at 0."""
    n, k = vehicle.rotor_count, vehicle.nullspace.shape[1]
    return (
        Topic("vehicle_local_position", _fields(
            "uint64_t timestamp_sample", "bool xy_valid", "bool z_valid", "bool v_xy_valid", "bool v_z_valid",
            "float x", "float y", "float z", "float vx", "float vy", "float vz", "float heading", "bool xy_global",
            "bool z_global", "double ref_lat", "double ref_lon", "float ref_alt"), _local_position, _rates(100)),
        Topic("vehicle_local_position_setpoint", _fields(
            "float x", "float y", "float z", "float yaw", "float vx", "float vy", "float vz", "float[3] acceleration"),
            _local_position_setpoint, _rates(100)),
        Topic("vehicle_attitude", _fields("uint64_t timestamp_sample", "float[4] q"), _attitude, _rates(50, 0)),
        Topic("vehicle_attitude_setpoint", _fields("float[4] q_d", "float[3] thrust_body"), _attitude_setpoint,
              _rates(50, 0)),
        Topic("vehicle_angular_velocity", _fields("uint64_t timestamp_sample", "float[3] xyz"), _angular_velocity,
              _rates(20, 0)),
        Topic("vehicle_rates_setpoint", _fields("float roll", "float pitch", "float yaw", "float[3] thrust_body"),
              _rates_setpoint, _rates(20, 0)),
        Topic("vehicle_thrust_setpoint", _fields("uint64_t timestamp_sample", "float[3] xyz"), _thrust_setpoint,
              _rates(20, 0)),
        Topic("vehicle_torque_setpoint", _fields("uint64_t timestamp_sample", "float[3] xyz"), _torque_setpoint,
              _rates(20, 0)),
        Topic("actuator_motors", _fields("uint64_t timestamp_sample", "uint16_t reversible_flags",
                                         f"float[{PX4_MAX_MOTORS}] control"), _actuator_motors, _rates(100, 0)),
        Topic("control_allocator_status", _fields(
            "bool torque_setpoint_achieved", "float[3] unallocated_torque", "bool thrust_setpoint_achieved",
            "float[3] unallocated_thrust", f"int8_t[{PX4_MAX_ACTUATORS}] actuator_saturation",
            "uint16_t handled_motor_failure_mask", "float[3] allocated_torque", "float[3] allocated_thrust",
            "uint8_t allocation_status", "uint8_t allocation_source", f"float[{k}] nullspace_x"),
            _allocator_status, _rates(200, 0)),
        Topic("vehicle_status", _fields("uint8_t arming_state", "uint8_t nav_state", "uint8_t vehicle_type",
                                        "uint8_t system_type", "uint8_t system_id", "uint8_t component_id",
                                        "bool failsafe"),
              _vehicle_status, _rates(1000), on_change=("armed", "nav_state")),
        Topic("vehicle_land_detected", _fields("bool landed", "bool maybe_landed", "bool ground_contact"),
              _land_detected, _rates(1000), on_change=("landed",)),
        Topic("estimator_states", _fields(f"float[{PX4_ESTIMATOR_STATES}] states", "uint8_t n_states"),
              _estimator_states, _rates(500)),
        Topic("estimator_motor_thrust", _fields(f"float[{n}] thrust"), _motor_observer, _rates(500)),
        Topic("estimator_thrust_gain", _fields(f"float[{n}] delta", f"float[{n}] delta_std", f"float[{n}] allocated_gain"),
              _thrust_gain, _rates(100)),
    )


#: The planner's counters at each handoff (``CiLQRPlanner.status``), this project's own topic: taken on
#: the loop thread, so a lockstep run logs the same records every time.
PLANNER_TOPIC = "rhno_planner_status"
PLANNER_FIELDS = _fields(
    "uint32_t windows", "uint32_t plan_windows", "uint32_t fallback_windows", "uint32_t unplanned_windows",
    "uint32_t solves", "uint32_t late_plans", "uint32_t skipped_solves", "uint32_t failed_plans",
    "float last_solve_ms", "uint16_t last_iterations", "float last_slack_ms", "int32_t plan_window")
PLANNER_FIELD_NAMES = tuple(name for _, name in PLANNER_FIELDS)


def interval_ticks(interval_ms: int, dt: float) -> int:
    return max(1, int(round(interval_ms * 1e-3 / dt))) if interval_ms else 1


def row_period(topics: Iterable[Topic], profile: LogProfile, dt: float) -> int:
    """Ticks between ring rows: the gcd of the topics' intervals (every due sample has a row)."""
    return math.gcd(*(interval_ticks(t.interval_ms[profile], dt) for t in topics))
