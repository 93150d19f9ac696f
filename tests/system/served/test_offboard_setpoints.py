"""Every offboard setpoint type, flown over real UDP with pymavlink against the in-process SITL and
checked in the telemetry against independent answers (scipy rotations, the allocation matrix,
kinematics); unsupported combinations refused by name. docs/offboard.md describes the types.

One SITL (speed 4) serves the module; each test starts from a hover it flies to itself.
"""

import math
import struct
import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mavlink_helpers import command, start_sitl, wait  # sets MAVLINK20 first
from pymavlink.dialects.v20 import common as ML

from flightstack.navigation import Commander, NavMode
from flightstack.messages import AllocationStatus
from flightstack.navigation.offboard import AngularSetpoint, AxisMode, LinearSetpoint, OffboardSetpoint
from mavlink_bridge.offboard import WRENCH_GROUP

MASK = {name: getattr(ML, f"POSITION_TARGET_TYPEMASK_{name}_IGNORE")
        for name in ("X", "Y", "Z", "VX", "VY", "VZ", "AX", "AY", "AZ", "YAW", "YAW_RATE")}
ALL_IGNORED = sum(MASK.values())


def keep(*names):
    """A type_mask using only the named fields."""
    return ALL_IGNORED & ~sum(MASK[n] for n in names)


POSITION = keep("X", "Y", "Z", "YAW")
POS_VEL_ACC = keep("X", "Y", "Z", "VX", "VY", "VZ", "AX", "AY", "AZ", "YAW")
VELOCITY = keep("VX", "VY", "VZ")
HOVER = (0.0, 0.0, -2.5)                 # NED
SEND_PERIOD = 0.01                       # s of wall time between setpoints (25 Hz simulated at speed 4)
THRUST_BODY_SET = 32                     # ATTITUDE_TARGET_TYPEMASK_THRUST_BODY_SET (MAVLink common.xml)


@pytest.fixture(scope="module")
def sitl(tmp_path_factory):
    server, gcs = start_sitl(tmp_path_factory.mktemp("offboard"))
    wait(gcs, "HEARTBEAT")
    gcs.target_system, gcs.target_component = 1, 1
    for name in ("LOCAL_POSITION_NED", "ATTITUDE", "ATTITUDE_QUATERNION", "ACTUATOR_OUTPUT_STATUS"):
        command(gcs, ML.MAV_CMD_SET_MESSAGE_INTERVAL, getattr(ML, f"MAVLINK_MSG_ID_{name}"), 10000)   # 100 Hz
    yield server, gcs
    server.stop()
    gcs.close()


def sim_time(server):
    return server.tick * server.vehicle.dt


def position_target(gcs, mask, p=(0, 0, 0), v=(0, 0, 0), a=(0, 0, 0), yaw=0.0, yaw_rate=0.0,
                    frame=ML.MAV_FRAME_LOCAL_NED):
    gcs.mav.set_position_target_local_ned_send(0, 1, 1, frame, mask, *p, *v, *a, yaw, yaw_rate)


def fly(server, gcs, seconds, send):
    """Call send(sim_time) every SEND_PERIOD for ``seconds`` simulated; returns the telemetry
    received meanwhile: {type: [messages]}."""
    got = {}
    end = sim_time(server) + seconds
    deadline = time.monotonic() + 10 * seconds + 10
    while sim_time(server) < end:
        assert time.monotonic() < deadline, "simulation stalled"
        send(sim_time(server))
        while (msg := gcs.recv_match(blocking=False)) is not None:
            got.setdefault(msg.get_type(), []).append(msg)
        time.sleep(SEND_PERIOD)
    return got


def hover(server, gcs, ned=HOVER, yaw=0.0):
    """In OFFBOARD, armed, at rest at a pose (position setpoints)."""
    def send(_):
        position_target(gcs, POSITION, ned, yaw=yaw)

    fly(server, gcs, 0.3, send)
    if server.commander.mode != NavMode.OFFBOARD:
        assert command(gcs, ML.MAV_CMD_DO_SET_MODE, 1, 6, 0).result == ML.MAV_RESULT_ACCEPTED
    if not server.commander.armed:
        assert command(gcs, ML.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == ML.MAV_RESULT_ACCEPTED
    for _ in range(30):
        got = fly(server, gcs, 0.5, send)
        pos = got["LOCAL_POSITION_NED"][-1]
        att = got["ATTITUDE"][-1]
        if (math.dist((pos.x, pos.y, pos.z), ned) < 0.03 and math.hypot(pos.vx, pos.vy, pos.vz) < 0.03
                and abs(math.remainder(att.yaw - yaw, math.tau)) < 0.01):
            return
    raise AssertionError(f"no hover: at {pos}, {att}, mode {server.commander.mode}")


def in_window(msgs, start_s):
    return [m for m in msgs if m.time_boot_ms / 1000.0 >= start_s]


def test_velocity_only_setpoint_flies_at_the_commanded_speed(sitl):
    server, gcs = sitl
    hover(server, gcs)
    t0 = sim_time(server)
    got = fly(server, gcs, 4.0, lambda t: position_target(gcs, VELOCITY, v=(1.0, 0.0, 0.0)))
    window = in_window(got["LOCAL_POSITION_NED"], t0 + 2.0)      # past the jerk-limited speed-up
    first, last = window[0], window[-1]
    elapsed = (last.time_boot_ms - first.time_boot_ms) / 1000.0
    # Speed from the distance flown (not from the velocity field alone), and the velocity field.
    assert (last.x - first.x) / elapsed == pytest.approx(1.0, abs=0.02)
    assert abs(last.y - first.y) < 0.02 and abs(last.z - first.z) < 0.02
    assert np.mean([m.vx for m in window]) == pytest.approx(1.0, abs=0.02)
    assert last.z == pytest.approx(HOVER[2], abs=0.05)             # vz = 0 holds the altitude


def test_acceleration_only_setpoint_accelerates_at_the_commanded_rate(sitl):
    server, gcs = sitl
    hover(server, gcs)
    t0 = sim_time(server)
    got = fly(server, gcs, 2.0, lambda t: position_target(gcs, keep("AX", "AY", "AZ"), a=(0.0, 0.4, 0.0)))
    window = in_window(got["LOCAL_POSITION_NED"], t0 + 0.8)       # past the jerk-limited ramp
    t = np.array([m.time_boot_ms / 1000.0 for m in window])
    slope_east = np.polyfit(t, [m.vy for m in window], 1)[0]       # least-squares dv/dt
    assert slope_east == pytest.approx(0.4, abs=0.03)
    assert abs(np.polyfit(t, [m.vx for m in window], 1)[0]) < 0.03
    assert window[-1].z == pytest.approx(HOVER[2], abs=0.05)        # az = 0: the climb rate stays 0


def test_yaw_rate_setpoint_turns_while_the_position_holds(sitl):
    server, gcs = sitl
    hover(server, gcs)
    t0 = sim_time(server)
    got = fly(server, gcs, 3.0, lambda t: position_target(gcs, keep("X", "Y", "Z", "YAW_RATE"), HOVER, yaw_rate=0.4))
    att = in_window(got["ATTITUDE"], t0 + 1.5)
    assert np.mean([m.yawspeed for m in att]) == pytest.approx(0.4, abs=0.01)
    yaw = np.unwrap([m.yaw for m in att])
    slope = np.polyfit([m.time_boot_ms / 1000.0 for m in att], yaw, 1)[0]
    assert slope == pytest.approx(0.4, abs=0.01)                   # NED yaw grows: clockwise from above
    assert max(abs(m.roll) + abs(m.pitch) for m in att) < 0.01      # level
    pos = got["LOCAL_POSITION_NED"][-1]
    assert math.dist((pos.x, pos.y, pos.z), HOVER) < 0.03


def _lat_lon(north, east):
    """Flat earth around PX4 SITL's home (47.397742, 8.545594), WGS-84 equatorial radius."""
    lat0, lon0, radius = 47.397742, 8.545594, 6378137.0
    return (int(round((lat0 + math.degrees(north / radius)) * 1e7)),
            int(round((lon0 + math.degrees(east / (radius * math.cos(math.radians(lat0))))) * 1e7)))


def test_global_position_setpoints_in_both_altitude_frames(sitl):
    server, gcs = sitl
    hover(server, gcs)
    for frame, (north, east, up), alt in ((ML.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, (1.0, 1.0, 2.0), 2.0),
                                          (ML.MAV_FRAME_GLOBAL_INT, (-1.0, 0.5, 3.0), 488.0 + 3.0)):
        lat, lon = _lat_lon(north, east)
        got = fly(server, gcs, 6.0, lambda t: gcs.mav.set_position_target_global_int_send(
            0, 1, 1, frame, POSITION, lat, lon, alt, 0, 0, 0, 0, 0, 0, 0.0, 0.0))
        pos = got["LOCAL_POSITION_NED"][-1]
        assert math.dist((pos.x, pos.y, pos.z), (north, east, -up)) < 0.03, frame


def _rms_lag(server, gcs, mask, amplitude=0.5, omega=1.5, seconds=7.0, settle=2.5):
    """Fly north along x = A sin(w t) with a setpoint type; RMS of the telemetry's x against the
    target at the telemetry's own timestamps, after ``settle`` s."""
    t0 = sim_time(server) + 0.1

    def target(t):
        s = max(0.0, t - t0)
        return (amplitude * math.sin(omega * s), amplitude * omega * math.cos(omega * s),
                -amplitude * omega ** 2 * math.sin(omega * s))

    def send(t):
        x, v, a = target(t)
        position_target(gcs, mask, (x, 0.0, HOVER[2]), (v, 0.0, 0.0), (a, 0.0, 0.0))

    got = fly(server, gcs, seconds, send)
    window = in_window(got["LOCAL_POSITION_NED"], t0 + settle)
    errors = [m.x - target(m.time_boot_ms / 1000.0)[0] for m in window]
    return float(np.sqrt(np.mean(np.square(errors))))


def test_position_velocity_acceleration_feed_forward_reduces_lag(sitl):
    server, gcs = sitl
    hover(server, gcs)
    lag_position = _rms_lag(server, gcs, POSITION)
    hover(server, gcs)
    lag_feed_forward = _rms_lag(server, gcs, POS_VEL_ACC)
    print(f"RMS lag: position only {lag_position:.4f} m, position + velocity + acceleration {lag_feed_forward:.4f} m")
    assert lag_position > 0.1                                      # a real lag to remove
    # At least half the lag. Measured 0.14-0.24 on the loaded 2-core machine: what remains is mostly
    # the setpoints' UDP latency (each sets the target of its send time; 10 ms of wall is 40 ms
    # simulated at speed 4, 3 cm at 0.75 m/s) and the motors' 0.15 s rise time.
    assert lag_feed_forward / lag_position < 0.5


def _body_rates_from_quaternions(msgs):
    """Mean body rate (FRD) between successive ATTITUDE_QUATERNIONs: R(t2) = R(t1) Exp(w dt)."""
    rates = []
    for m1, m2 in zip(msgs, msgs[1:]):
        dt = (m2.time_boot_ms - m1.time_boot_ms) / 1000.0
        if dt <= 0:
            continue
        r1 = Rotation.from_quat([m1.q2, m1.q3, m1.q4, m1.q1])
        r2 = Rotation.from_quat([m2.q2, m2.q3, m2.q4, m2.q1])
        rates.append((r1.inv() * r2).as_rotvec() / dt)
    return np.mean(rates, axis=0)


def test_body_rates_are_held_while_the_position_holds(sitl):
    server, gcs = sitl
    hover(server, gcs)
    rates = np.array([0.3, -0.2, 0.5])                             # FRD, rad/s: a tumbling omni vehicle
    t0 = sim_time(server)
    mask = ML.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE | ML.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
    got = fly(server, gcs, 4.0, lambda t: gcs.mav.set_attitude_target_send(0, 1, 1, mask, [1, 0, 0, 0], *rates, 0.0))
    att = in_window(got["ATTITUDE"], t0 + 1.5)
    measured = np.mean([[m.rollspeed, m.pitchspeed, m.yawspeed] for m in att], axis=0)
    assert np.allclose(measured, rates, atol=0.02)
    assert np.allclose(_body_rates_from_quaternions(in_window(got["ATTITUDE_QUATERNION"], t0 + 1.5)), rates, atol=0.02)
    pos = got["LOCAL_POSITION_NED"][-1]
    assert math.dist((pos.x, pos.y, pos.z), HOVER) < 0.05         # throttle ignored: the position loop holds


def test_body_ned_velocity_rotates_with_the_vehicle_yaw(sitl):
    server, gcs = sitl
    yaw = math.radians(60.0)
    hover(server, gcs, yaw=yaw)
    body_velocity = np.array([0.6, 0.3, 0.0])                      # FRD: forward and right
    t0 = sim_time(server)
    got = fly(server, gcs, 4.0, lambda t: position_target(gcs, VELOCITY, v=body_velocity, frame=ML.MAV_FRAME_BODY_NED))
    window = in_window(got["LOCAL_POSITION_NED"], t0 + 2.0)
    elapsed = (window[-1].time_boot_ms - window[0].time_boot_ms) / 1000.0
    flown = np.array([window[-1].x - window[0].x, window[-1].y - window[0].y, window[-1].z - window[0].z]) / elapsed
    expected = Rotation.from_euler("z", yaw).apply(body_velocity)  # NED <- FRD of a level vehicle at that yaw
    assert np.allclose(flown, expected, atol=0.02)
    assert abs(math.remainder(got["ATTITUDE"][-1].yaw - yaw, math.tau)) < 0.01   # no yaw given: held


def _allocated_wrench(server, msg):
    """Body wrench (FLU) of the motor thrusts the telemetry reports, through the allocation matrix."""
    veh = server.vehicle
    thrust = np.array(msg.actuator[:veh.rotor_count]) * veh.thrust_max
    return veh.allocation_matrix @ thrust, thrust


FRD_TO_FLU = np.diag([1.0, -1.0, -1.0])


def _px4_force_scale(A, thrust_max):
    """N per unit normalized thrust per body axis, written out from PX4's
    ControlAllocationPseudoInverse::updateControlAllocationMatrixScale: mean |mix| of the acting
    actuators, mix = pinv(effectiveness) with actuators normalized to 0..1."""
    mix = np.linalg.pinv(A * thrust_max[None, :])
    return np.array([1.0 / np.mean(np.abs(c[np.abs(c) > 1.2e-7])) for c in mix[:, :3].T])


def _thrust_body_packet(gcs, mask, q, thrust_body):
    """SET_ATTITUDE_TARGET with the thrust_body extension (the pinned pymavlink does not know it),
    framed by hand as MAVLink 2 with pymavlink's CRC."""
    base = ML.MAVLink_set_attitude_target_message
    payload = base.unpacker.pack(0, *q, 0.0, 0.0, 0.0, 0.0, 1, 1, mask) + struct.pack("<3f", *thrust_body)
    msgid = ML.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET
    header = struct.pack("<BBBBBBBHB", ML.PROTOCOL_MARKER_V2, len(payload), 0, 0, 0, 255, 0,
                         msgid & 0xFFFF, msgid >> 16)
    crc = ML.x25crc(header[1:] + payload)
    crc.accumulate(struct.pack("B", base.crc_extra))
    return header + payload + struct.pack("<H", crc.crc)


def test_thrust_body_is_the_body_force_normalized_as_px4(sitl):
    server, gcs = sitl
    hover(server, gcs)
    veh = server.vehicle
    scale = _px4_force_scale(veh.allocation_matrix, veh.thrust_max)
    force_flu = np.array([0.8, 0.0, veh.mass * veh.gravity])        # hover plus 0.8 N forward
    normalized_frd = FRD_TO_FLU @ force_flu / scale
    mask = ML.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE | ML.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE \
        | ML.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE | THRUST_BODY_SET
    packet = _thrust_body_packet(gcs, mask, [1.0, 0.0, 0.0, 0.0], normalized_frd)
    got = fly(server, gcs, 1.5, lambda t: gcs.write(packet))
    wrench, _ = _allocated_wrench(server, got["ACTUATOR_OUTPUT_STATUS"][-1])
    assert np.allclose(wrench[:3], force_flu, atol=5e-3)
    assert np.abs(wrench[3:]).max() < 0.05                           # the attitude law keeps it level
    pos = got["LOCAL_POSITION_NED"]
    assert pos[-1].vx - pos[0].vx > 0.1                              # and the vehicle accelerates north


def test_wrench_setpoint_is_allocated_exactly_when_feasible(sitl):
    server, gcs = sitl
    hover(server, gcs)
    veh = server.vehicle
    wrench_flu = np.array([0.5, -0.3, veh.mass * veh.gravity, 0.0, 0.0, 0.02])
    force_frd, torque_frd = FRD_TO_FLU @ wrench_flu[:3], FRD_TO_FLU @ wrench_flu[3:]
    controls = [*torque_frd, *force_frd, 0.0, 0.0]
    got = fly(server, gcs, 1.5, lambda t: gcs.mav.set_actuator_control_target_send(0, WRENCH_GROUP, 1, 1, controls))
    made, thrust = _allocated_wrench(server, got["ACTUATOR_OUTPUT_STATUS"][-1])
    assert np.allclose(made, wrench_flu, atol=5e-3)
    assert np.all(thrust >= veh.thrust_min - 1e-6) and np.all(thrust <= veh.thrust_max + 1e-6)
    # An infeasible wrench (400 N up; the rotors pointing up make ~120 N), sent once and replaced
    # as soon as the allocator met it: bounds hold, the bounded fit is reported.
    counts = server.stack.allocator.status_counts
    infeasible_before = counts[AllocationStatus.WRENCH_INFEASIBLE]
    gcs.mav.set_actuator_control_target_send(0, WRENCH_GROUP, 1, 1, [0.0, 0.0, 0.0, 0.0, 0.0, -400.0, 0.0, 0.0])
    deadline = time.monotonic() + 2.0
    while counts[AllocationStatus.WRENCH_INFEASIBLE] == infeasible_before and time.monotonic() < deadline:
        time.sleep(0.001)
    assert counts[AllocationStatus.WRENCH_INFEASIBLE] > infeasible_before
    got = fly(server, gcs, 0.5, lambda t: gcs.mav.set_actuator_control_target_send(0, WRENCH_GROUP, 1, 1, controls))
    for msg in got["ACTUATOR_OUTPUT_STATUS"]:
        _, thrust = _allocated_wrench(server, msg)
        assert np.all(thrust >= veh.thrust_min - 1e-6) and np.all(thrust <= veh.thrust_max + 1e-6)
    hover(server, gcs)                                               # and position setpoints take over again


UNSUPPORTED = [
    ("LOCAL_OFFSET_NED", lambda g: position_target(g, POSITION, HOVER, frame=ML.MAV_FRAME_LOCAL_OFFSET_NED),
     "frame LOCAL_OFFSET_NED unsupported"),
    ("BODY_OFFSET_NED", lambda g: position_target(g, VELOCITY, frame=ML.MAV_FRAME_BODY_OFFSET_NED),
     "frame BODY_OFFSET_NED unsupported"),
    ("terrain altitude", lambda g: g.mav.set_position_target_global_int_send(
        0, 1, 1, ML.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT, POSITION, *_lat_lon(0, 0), 2.0, 0, 0, 0, 0, 0, 0, 0, 0),
     "frame GLOBAL_TERRAIN_ALT_INT unsupported"),
    ("force", lambda g: position_target(g, keep("AX", "AY", "AZ") | ML.POSITION_TARGET_TYPEMASK_FORCE_SET),
     "FORCE_SET"),
    ("body position", lambda g: position_target(g, POSITION, HOVER, frame=ML.MAV_FRAME_BODY_NED),
     "position in BODY_NED"),
    ("partial body velocity", lambda g: position_target(g, keep("VX", "VY"), frame=ML.MAV_FRAME_BODY_NED),
     "partial velocity in BODY_NED"),
    ("nothing", lambda g: position_target(g, keep("YAW")), "no position, velocity or acceleration"),
    ("axis without setpoint", lambda g: position_target(g, keep("X", "Y")), "axis z has no setpoint"),
    ("NaN", lambda g: position_target(g, VELOCITY, v=(math.nan, 0, 0)), "velocity x not finite"),
    ("inf yaw", lambda g: position_target(g, POSITION, HOVER, yaw=math.inf), "yaw not finite"),
    ("attitude nothing", lambda g: g.mav.set_attitude_target_send(0, 1, 1, 0xFF & ~THRUST_BODY_SET, [1, 0, 0, 0], 0, 0, 0, 0),
     "no attitude nor roll+pitch rates"),
    ("zero quaternion", lambda g: g.mav.set_attitude_target_send(0, 1, 1, 0b1000111, [0, 0, 0, 0], 0, 0, 0, 0),
     "quaternion is not a rotation"),
    ("thrust range", lambda g: g.mav.set_attitude_target_send(0, 1, 1, 0b0000111, [1, 0, 0, 0], 0, 0, 0, 2.0),
     "thrust outside -1..1"),
    ("actuator group", lambda g: g.mav.set_actuator_control_target_send(0, 0, 1, 1, [0.0] * 8),
     "actuator group 0 unsupported"),
]


def test_unsupported_combinations_are_refused_by_name_and_the_reference_kept(sitl):
    server, gcs = sitl
    hover(server, gcs)
    counters = server.bridge.counters
    navigator = server.commander.navigator
    time.sleep(ATTITUDE_HOLD_WALL)           # no position setpoint owns the thrust any more
    for label, send, text in UNSUPPORTED:
        before_count, before_setpoint = counters["setpoints_rejected"], navigator._offboard
        while gcs.recv_match(type="STATUSTEXT", blocking=False) is not None:
            pass
        send(gcs)
        msg = wait(gcs, "STATUSTEXT", lambda m: "rejected" in m.text, timeout=3.0)
        assert text in msg.text, (label, msg.text)
        assert msg.severity == ML.MAV_SEVERITY_WARNING
        assert counters["setpoints_rejected"] == before_count + 1, label
        assert navigator._offboard is before_setpoint, label        # the reference is unchanged


#: Wall time after which the bridge's 1 s full-pose rule (monotonic, wall clock) has passed.
ATTITUDE_HOLD_WALL = 1.1


# -- the planner's preview predicts what the loop tracks, for every mode (no UDP) --------------
DT = 0.002


@pytest.mark.parametrize("setpoint", [
    OffboardSetpoint(LinearSetpoint((AxisMode.VELOCITY,) * 3, np.zeros(3), np.array([1.0, -0.5, 0.3]), np.zeros(3)),
                     AngularSetpoint(None, np.array([0.4, -0.3, 1.0]))),          # re-anchors on the way
    OffboardSetpoint(LinearSetpoint((AxisMode.POSITION, AxisMode.VELOCITY, AxisMode.ACCELERATION),
                                    np.array([1.0, 0.0, 0.0]), np.array([0.4, 0.2, 0.0]), np.array([0.1, 0.2, 0.3])),
                     AngularSetpoint(np.eye(3), np.array([0.0, 0.0, 0.5]))),      # yaw with yaw-rate feed-forward
], ids=["velocity+rates", "mixed"])
def test_preview_predicts_the_moving_references_the_loop_tracks(setpoint):
    c = Commander(DT)
    c.params.offboard_loss_timeout = 5.0            # one setpoint, previewed and flown for 2.4 s
    c._tick = 1000
    c.offboard_setpoint(np.array([0.0, 0.0, 2.0]), np.eye(3))
    c._tick = 1100
    c.offboard_setpoint(np.array([0.0, 0.0, 2.0]), np.eye(3))
    assert c.set_mode(NavMode.OFFBOARD).accepted
    c.armed, c.landed = True, False
    assert c.offboard_target(setpoint).accepted
    tick = 1100
    c.update(tick)
    count = 1200                                                   # 2.4 s: |phi| passes 1 rad at 1.1 rad/s
    rows = c.preview_source(tick).rows(tick, count)
    refs = [c._current_reference()] + [c.update(k) for k in range(tick + 1, tick + count)]
    actual = np.array([np.concatenate([r.position, r.velocity, r.acceleration, r.attitude.ravel(),
                                       r.angular_velocity, r.angular_acceleration]) for r in refs])
    assert np.abs(rows - actual).max() < 1e-12
    # ... and the references do move: each velocity axis at its target (which moves along its
    # acceleration feed-forward), body rates held.
    lin, elapsed = setpoint.linear, (count - 1) * DT
    for axis, mode in enumerate(lin.modes):
        if mode == AxisMode.VELOCITY:
            expected = lin.velocity[axis] + lin.acceleration[axis] * elapsed
            assert actual[-1, 3 + axis] == pytest.approx(expected, abs=1e-3)
    if setpoint.angular.attitude is None:
        # Within 0.5 %: the shaper tracks the rates in the rotation-vector chart, where
        # w = J_r(phi) phi_dot is the body rate exactly only while phi stays parallel to it.
        assert np.allclose(actual[-1, 18:21], setpoint.angular.rate, atol=5e-3)
