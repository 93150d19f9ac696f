"""MAVLink frame conversions: ENU/NED, FLU/FRD, quaternions, global positions, PX4 modes."""

import math

import numpy as np
from pymavlink import mavutil

from flightstack.model.equations import so3_exp
from flightstack.model import frames
from mavlink_bridge.modes import FlightMode


def test_quaternion_round_trip(rng):
    for _ in range(200):
        R = so3_exp(rng.standard_normal(3) * 2.0)
        q = frames.rotation_to_quaternion(R)
        assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
        assert np.allclose(frames.quaternion_to_rotation(q), R, atol=1e-12)


def test_frames_map_level_east_facing_vehicle_to_yaw_90():
    # The flight stack's identity attitude: body x points east (ENU). In NED/FRD that is yaw +90 deg.
    roll, pitch, yaw = frames.euler_zyx(frames.attitude_to_ned(np.eye(3)))
    assert abs(roll) < 1e-12 and abs(pitch) < 1e-12 and abs(yaw - math.pi / 2) < 1e-12
    assert np.allclose(frames.enu_to_ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    R = so3_exp(np.array([0.3, -0.2, 1.0]))
    assert np.allclose(frames.attitude_from_ned(frames.attitude_to_ned(R)), R)
    assert np.allclose(frames.level_attitude_from_ned_yaw(math.pi / 2), np.eye(3), atol=1e-12)


def test_global_local_round_trip():
    p = np.array([12.5, -30.0, 4.0])
    lat, lon, alt = frames.local_to_global(p)
    assert abs(alt - frames.HOME_ALT_M - 4.0) < 1e-9
    assert np.allclose(frames.global_to_local(lat, lon, 4.0), p, atol=1e-6)


def test_px4_custom_modes_decode_with_pymavlink():
    names = {"POSCTL": "POSCTL", "OFFBOARD": "OFFBOARD", "AUTO_TAKEOFF": "TAKEOFF", "AUTO_LOITER": "LOITER",
             "AUTO_MISSION": "MISSION", "AUTO_RTL": "RTL", "AUTO_LAND": "LAND", "MANUAL": "MANUAL"}
    for mode in FlightMode:
        assert mavutil.interpret_px4_mode(1, mode.custom_mode) == names[mode.name]
        assert FlightMode.from_custom_mode(mode.custom_mode) is mode
