"""ODOMETRY, ESTIMATOR_STATUS and SYS_STATUS from an estimator's EstimatorReport (the EKF fills it in
another module; the truth estimator gives None): encoded, packed and decoded by pymavlink, and
checked against covariances rotated here by hand."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as ML

from flightstack.messages import EstimatorReport, TelemetrySnapshot
from mavlink_bridge.streams import Streams, estimator_status, odometry


def _snapshot(report, yaw=0.0, position=(1.0, 2.0, 3.0)):
    c, s = math.cos(yaw), math.sin(yaw)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])          # body FLU -> world ENU, yaw about up
    return TelemetrySnapshot(10, 0.02, np.array(position, float), np.array([0.5, 0.0, 0.0]), R, np.zeros(3),
                             np.zeros(8), np.zeros(8), True, "AUTO.LOITER", False, 0, 0, "mbno", 0.0, estimator=report)


def _report(ok=True):
    return EstimatorReport(np.array([0.04, 0.01, 0.09]), np.array([0.25, 0.0, 0.16]), np.array([1e-4, 2e-4, 3e-4]),
                           0.3, 0.4, 0.5, 0.6, ok, 2)


def _roundtrip(msg):
    mav = ML.MAVLink(None, srcSystem=1, srcComponent=1)
    return mav.decode(bytearray(msg.pack(mav)))


def test_odometry_carries_the_report_covariances_in_ned_and_body_frd():
    yaw = math.radians(90)                       # body forward = world north (ENU y)
    odo = _roundtrip(odometry(_snapshot(_report(), yaw)))
    # Pose covariance, row-major upper triangle of 6x6: diagonal at 0, 6, 11, 15, 18, 20.
    diag = [odo.pose_covariance[i] for i in (0, 6, 11, 15, 18, 20)]
    assert diag == pytest.approx([0.01, 0.04, 0.09, 1e-4, 2e-4, 3e-4])    # NED: north = ENU y's variance
    # Velocity variance in body FRD: world east (0.25) is the body's right (FRD y) when facing north;
    # north (0.0) is forward (x); up (0.16) is down (z).
    vel = [odo.velocity_covariance[i] for i in (0, 6, 11)]
    assert vel == pytest.approx([0.0, 0.25, 0.16], abs=1e-7)
    # Velocity in the child frame: moving east at 0.5 m/s while facing north is moving right.
    assert (odo.vx, odo.vy, odo.vz) == pytest.approx((0.0, 0.5, 0.0), abs=1e-7)
    assert odo.estimator_type == ML.MAV_ESTIMATOR_TYPE_AUTOPILOT and odo.quality == 100


def test_odometry_of_the_truth_says_its_covariance_is_unknown():
    odo = _roundtrip(odometry(_snapshot(None)))
    assert math.isnan(odo.pose_covariance[0]) and math.isnan(odo.velocity_covariance[0])


def test_estimator_status_from_a_report_and_from_the_truth():
    est = _roundtrip(estimator_status(_snapshot(_report())))
    assert (est.vel_ratio, est.pos_horiz_ratio, est.pos_vert_ratio, est.mag_ratio) == pytest.approx((0.3, 0.4, 0.5, 0.6))
    assert est.pos_horiz_accuracy == pytest.approx(0.2) and est.pos_vert_accuracy == pytest.approx(0.3)
    assert est.flags & ML.ESTIMATOR_ATTITUDE and est.flags & ML.ESTIMATOR_POS_HORIZ_ABS
    bad = _roundtrip(estimator_status(_snapshot(_report(ok=False))))
    assert bad.flags == 0
    truth = _roundtrip(estimator_status(_snapshot(None)))
    assert truth.pos_horiz_accuracy == 0.0 and truth.flags & ML.ESTIMATOR_VELOCITY_VERT


def _streams(inside=True):
    commander = SimpleNamespace(dt=0.002, within_envelope=lambda p: inside)
    return Streams(SimpleNamespace(commander=commander, counters={"rx_malformed": 0}), 1.0)


def test_sys_status_bits_follow_the_estimator_and_the_envelope():
    present, enabled, health = _streams().sensor_bits(_snapshot(_report(ok=False)))
    assert not present & ML.MAV_SYS_STATUS_SENSOR_EXTERNAL_GROUND_TRUTH      # an estimator, not the truth
    assert not health & ML.MAV_SYS_STATUS_AHRS and not health & ML.MAV_SYS_STATUS_PREARM_CHECK
    present, enabled, health = _streams().sensor_bits(_snapshot(None))
    assert present & ML.MAV_SYS_STATUS_SENSOR_EXTERNAL_GROUND_TRUTH and health & ML.MAV_SYS_STATUS_AHRS
    assert not present & ML.MAV_SYS_STATUS_SENSOR_BATTERY                   # no battery data given
    _, _, health = _streams(inside=False).sensor_bits(_snapshot(None))
    assert not health & ML.MAV_SYS_STATUS_GEOFENCE                           # outside GF_MAX_*: a breach
