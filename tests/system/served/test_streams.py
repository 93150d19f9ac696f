"""The streams QGroundControl and mavros expect, checked against the truth state by computations of
their own (not the encoders'), the connect sequence of QGroundControl replayed, and GCS link loss
over UDP."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from mavlink_bridge.client import command, wait
from mavlink_helpers import latest, sim_wait
from pymavlink import mavutil

ML = mavutil.mavlink
NAN = float("nan")
HOME_ALT_M = 488.0                 # PX4 SITL's home altitude (AMSL), as the served vehicle reports it
#: Message ids QGroundControl requests on connect that this pymavlink's common dialect lacks
#: (MAVLink's development.xml / newer common.xml): PROTOCOL_VERSION, COMPONENT_INFORMATION,
#: COMPONENT_METADATA, AVAILABLE_MODES.
PROTOCOL_VERSION_ID, COMPONENT_INFORMATION_ID, COMPONENT_METADATA_ID, AVAILABLE_MODES_ID = 300, 395, 397, 435


def _gcs_heartbeat(gcs):
    gcs.mav.heartbeat_send(ML.MAV_TYPE_GCS, ML.MAV_AUTOPILOT_INVALID, 0, 0, ML.MAV_STATE_ACTIVE)


def _take_off(server, gcs, height=2.5):
    assert command(gcs, ML.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == ML.MAV_RESULT_ACCEPTED
    assert command(gcs, ML.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN, HOME_ALT_M + height).result == ML.MAV_RESULT_ACCEPTED
    deadline = time.monotonic() + 30
    while server.commander.mode.value != "AUTO.LOITER":
        _gcs_heartbeat(gcs)
        assert time.monotonic() < deadline, "takeoff did not finish"
        time.sleep(0.2)
    sim_wait(server, 2.0)                # settle into the hover


def test_qgroundcontrol_connect_sequence_is_answered(sitl):
    """What QGC's InitialConnectStateMachine and Vehicle send on connect (QGC 4.x source): heartbeat,
    REQUEST_MESSAGE AUTOPILOT_VERSION / PROTOCOL_VERSION / COMPONENT_METADATA / COMPONENT_INFORMATION /
    AVAILABLE_MODES, PARAM_REQUEST_LIST, MISSION_REQUEST_LIST for mission, fence and rally,
    REQUEST_MESSAGE HOME_POSITION. Each gets an ACK, and the accepted ones their message."""
    server, gcs = sitl
    _gcs_heartbeat(gcs)
    gcs.mav.command_long_send(1, ML.MAV_COMP_ID_AUTOPILOT1, ML.MAV_CMD_REQUEST_MESSAGE, 0,
                              ML.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
    ack = wait(gcs, "COMMAND_ACK", lambda m: m.command == ML.MAV_CMD_REQUEST_MESSAGE)
    assert ack.result == ML.MAV_RESULT_ACCEPTED and ack.target_system == 255
    version = wait(gcs, "AUTOPILOT_VERSION")
    assert version.capabilities & ML.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert not version.capabilities & ML.MAV_PROTOCOL_CAPABILITY_FTP        # so QGC does not try FTP
    # Requests of messages we do not have: answered at once (QGC falls back instead of retrying).
    for msg_id in (PROTOCOL_VERSION_ID, COMPONENT_METADATA_ID, COMPONENT_INFORMATION_ID, AVAILABLE_MODES_ID):
        ack = command(gcs, ML.MAV_CMD_REQUEST_MESSAGE, msg_id)
        assert ack.result == ML.MAV_RESULT_UNSUPPORTED, msg_id
    gcs.mav.param_request_list_send(1, 1)
    values = {}
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        m = gcs.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
        if m is not None:
            values[m.param_index] = m
            if len(values) == m.param_count:
                break
    assert len(values) == len(server.params) and set(values) == set(range(len(server.params)))
    for mission_type in (ML.MAV_MISSION_TYPE_MISSION, ML.MAV_MISSION_TYPE_FENCE, ML.MAV_MISSION_TYPE_RALLY):
        gcs.mav.mission_request_list_send(1, 1, mission_type)
        count = wait(gcs, "MISSION_COUNT", lambda m, t=mission_type: m.mission_type == t)
        assert count.count == 0 and count.target_system == 255
    ack = command(gcs, ML.MAV_CMD_REQUEST_MESSAGE, ML.MAVLINK_MSG_ID_HOME_POSITION)
    assert ack.result == ML.MAV_RESULT_ACCEPTED
    home = wait(gcs, "HOME_POSITION")
    assert home.altitude == pytest.approx(HOME_ALT_M * 1000, abs=1)
    # MAVLink FTP, which MAVProxy tries first: a NAK naming the error, addressed to us.
    request = bytes([0, 0, 0, ML.MAV_FTP_OPCODE_OPENFILERO, 5, 0, 0, 0, 0, 0, 0, 0]) + b"@PARAM"
    gcs.mav.file_transfer_protocol_send(0, 1, 1, list(request.ljust(251, b"\0")))
    reply = wait(gcs, "FILE_TRANSFER_PROTOCOL")
    payload = bytes(reply.payload)
    assert reply.target_system == 255
    assert payload[0] | payload[1] << 8 == 1                             # seq + 1
    assert payload[3] == ML.MAV_FTP_OPCODE_NAK and payload[5] == ML.MAV_FTP_OPCODE_OPENFILERO
    assert payload[4] == 1 and payload[12] == ML.MAV_FTP_ERR_FILENOTFOUND


def _heading_deg(R_enu_flu):
    """Compass heading of the body's forward axis: atan2(east, north) of R's first column."""
    forward = R_enu_flu[:, 0]
    return math.degrees(math.atan2(forward[0], forward[1])) % 360.0


def _specific_force_frd(server, snap):
    """The accelerometer's reading from the forces: (A u_act) / m in body FLU, to FRD."""
    v = server.vehicle
    f_flu = (v.allocation_matrix @ snap.motor_thrust)[:3] / v.mass
    return np.array([f_flu[0], -f_flu[1], -f_flu[2]])


def _electrical_power(battery, thrust):
    """Momentum theory: P = sum T^1.5 / sqrt(2 rho pi d^2 / 4), over the propulsion efficiency."""
    area = math.pi * battery.rotor_diameter ** 2 / 4
    return sum(max(t, 0.0) ** 1.5 for t in thrust) / math.sqrt(2 * battery.air_density * area) / battery.propulsion_efficiency


def _check_sys_status(gcs, armed):
    st = latest(gcs, "SYS_STATUS")
    assert not st.onboard_control_sensors_present & ML.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE   # no baro here
    # The truth estimator stands for a perfect GNSS fix and compass (MAVSDK's health reads these bits).
    imu = (ML.MAV_SYS_STATUS_SENSOR_3D_GYRO | ML.MAV_SYS_STATUS_SENSOR_3D_ACCEL | ML.MAV_SYS_STATUS_SENSOR_GPS
           | ML.MAV_SYS_STATUS_SENSOR_3D_MAG)
    for bits in (st.onboard_control_sensors_present, st.onboard_control_sensors_enabled,
                 st.onboard_control_sensors_health):
        assert bits & imu == imu and bits & ML.MAV_SYS_STATUS_GEOFENCE   # MAVProxy: no "fence breach"
        assert bits & ML.MAV_SYS_STATUS_SENSOR_BATTERY
    motors = bool(st.onboard_control_sensors_enabled & ML.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)
    assert motors == armed
    assert 0 < st.load < 1000
    return st


def test_streams_match_the_truth_on_the_ground_and_in_hover(sitl):
    server, gcs = sitl
    battery = server.vehicle.battery
    # On the ground, level and at rest: the accelerometer reads -g on z (FRD), nothing on x, y.
    imu = latest(gcs, "HIGHRES_IMU")
    assert imu.zacc == pytest.approx(-server.vehicle.gravity, abs=1e-6) and abs(imu.xacc) < 1e-6
    assert imu.fields_updated & ML.HIGHRES_IMU_UPDATED_XMAG == 0
    st = _check_sys_status(gcs, armed=False)
    assert st.voltage_battery == pytest.approx(battery.cells * battery.cell_voltage_full * 1000, rel=0.01)
    _take_off(server, gcs)
    _check_sys_status(gcs, armed=True)

    snap = server.telemetry()
    hud = latest(gcs, "VFR_HUD")
    assert hud.alt == pytest.approx(HOME_ALT_M + snap.position[2], abs=0.05)
    assert hud.heading == pytest.approx(_heading_deg(snap.attitude), abs=1.0)
    assert abs(hud.climb) < 0.1 and hud.groundspeed < 0.1
    assert hud.throttle == pytest.approx(100 * np.mean(snap.thrust_command) / server.vehicle.thrust_max[0], abs=2)

    alt = latest(gcs, "ALTITUDE")
    snap = server.telemetry()
    assert alt.altitude_relative == pytest.approx(snap.position[2] - server.commander.home[2], abs=0.05)
    assert alt.altitude_amsl == pytest.approx(HOME_ALT_M + snap.position[2], abs=0.05)
    assert alt.altitude_relative == pytest.approx(2.5, abs=0.15)

    imu = latest(gcs, "HIGHRES_IMU")
    expected = _specific_force_frd(server, server.telemetry())
    assert np.allclose([imu.xacc, imu.yacc, imu.zacc], expected, atol=0.3), ([imu.xacc, imu.yacc, imu.zacc], expected)

    odo = latest(gcs, "ODOMETRY")
    snap = server.telemetry()
    assert (odo.frame_id, odo.child_frame_id) == (ML.MAV_FRAME_LOCAL_NED, ML.MAV_FRAME_BODY_FRD)
    assert np.allclose([odo.x, odo.y, odo.z], [snap.position[1], snap.position[0], -snap.position[2]], atol=0.05)
    assert math.isnan(odo.pose_covariance[0]) and math.isnan(odo.velocity_covariance[0])    # truth: unknown
    # The quaternion's yaw is the heading (NED yaw from north): independent of the encoder's rotation code.
    w, x, y, z = odo.q
    yaw = math.degrees(math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))) % 360
    assert yaw == pytest.approx(_heading_deg(snap.attitude), abs=1.0)

    est = latest(gcs, "ESTIMATOR_STATUS")
    assert est.flags & ML.ESTIMATOR_ATTITUDE and est.flags & ML.ESTIMATOR_POS_HORIZ_ABS
    assert est.pos_horiz_accuracy == 0.0 and est.vel_ratio == 0.0

    # Battery: the terminal voltage is the open-circuit voltage of the charge left less I R, and the
    # motors' current delivers the momentum-theory power of the thrusts at that voltage.
    bat = latest(gcs, "BATTERY_STATUS")
    snap = server.telemetry()
    current = bat.current_battery / 100.0
    volts = sum(v for v in bat.voltages if v != 0xFFFF) / 1000.0
    remaining = 1 - bat.current_consumed / battery.capacity_mah
    ocv = battery.cells * (battery.cell_voltage_empty + (battery.cell_voltage_full - battery.cell_voltage_empty) * remaining)
    assert volts == pytest.approx(ocv - current * battery.internal_resistance, abs=0.01 + 0.001 * battery.cells)
    assert volts < ocv - 0.1                                                  # a visible I R drop in hover
    power = _electrical_power(battery, snap.motor_thrust)
    assert (current - battery.avionics_current) * volts == pytest.approx(power, rel=0.05)
    assert bat.current_consumed > 0 and 0 < bat.battery_remaining <= 100


def test_gcs_link_loss_lands_after_com_dl_loss_t_over_udp(sitl):
    server, gcs = sitl
    gcs.mav.param_set_send(1, 1, b"NAV_DLL_ACT", struct_int(3), ML.MAV_PARAM_TYPE_INT32)
    wait(gcs, "PARAM_VALUE", lambda m: m.param_id == "NAV_DLL_ACT")
    gcs.mav.param_set_send(1, 1, b"COM_DL_LOSS_T", 5.0, ML.MAV_PARAM_TYPE_REAL32)
    wait(gcs, "PARAM_VALUE", lambda m: m.param_id == "COM_DL_LOSS_T")
    _take_off(server, gcs)
    last_heartbeat = server.tick * server.vehicle.dt
    _gcs_heartbeat(gcs)                                                    # then silence
    text = wait(gcs, "STATUSTEXT", lambda m: "data link lost" in m.text, timeout=30)
    lost_at = server.tick * server.vehicle.dt
    assert server.commander.mode.value == "AUTO.LAND", text.text
    assert 5.0 <= lost_at - last_heartbeat < 5.0 + 0.5                     # simulated seconds


def struct_int(value: int) -> float:
    """An INT32 parameter value as PARAM_SET carries it (bytewise in the float)."""
    import struct
    return struct.unpack("<f", struct.pack("<i", value))[0]
