"""Error-state EKF built as PX4's EKF2: IMU-driven prediction every tick, gated fusion of position,
velocity, attitude and magnetometer aids, delayed measurements fused at their own time.

Delay handling: a ring buffer over the fusion horizon holds the nominal state, the covariance and
the IMU sample of every tick. A sample measured at tick k_m (delivered later) is fused into the
state of tick k_m, and the buffer is then re-propagated to the current tick with the stored IMU
samples. Unlike EKF2's delayed horizon plus output predictor, the current estimate is then exactly
what an undelayed fusion at k_m would have given (no complementary-filter lag), at the cost of one
prediction per tick of delay when a delayed sample arrives (GNSS 100 ms: 50 predictions every
100 ms; measured by tools/bench_estimator.py).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np

from ..messages import AidKind, AidSample, EstimatorReport, ImuSample
from . import kernels as kn
from .generated.attitude_observation import attitude_observation
from .generated.magnetometer_observation import magnetometer_observation
from .generated.position_observation import position_observation


class RejectReason(enum.IntEnum):
    """Why a sensor sample was not fused."""

    NON_FINITE = 0          # NaN or inf in the sample
    GATE = 1                # innovation test ratio above 1 (EKF2's *_innov_gate)
    OUTSIDE_HORIZON = 2     # measured before the buffer's oldest tick, or in the future


@dataclass
class EkfParams:
    """Process and measurement noise, gates and initial uncertainty (EKF2's EKF2_* in spirit)."""

    gyro_noise: float = 4.9e-5           # rad/s/sqrt(Hz), white gyro noise density
    accel_noise: float = 6.9e-4          # m/s^2/sqrt(Hz), white accelerometer noise density
    gyro_bias_walk: float = 1e-5         # rad/s/sqrt(s), gyro bias random walk
    accel_bias_walk: float = 1e-4        # m/s^2/sqrt(s), accelerometer bias random walk
    aid_std: dict[AidKind, np.ndarray] = field(default_factory=dict)   # (3,) per aid, in its unit
    gate: dict[AidKind, float] = field(default_factory=dict)           # sigmas, default 5 (EKF2)
    lever_arm: np.ndarray = field(default_factory=lambda: np.zeros(3))  # m, body: position sensor
    mag_field_world: np.ndarray = field(default_factory=lambda: np.array([0.0, 21.0, -43.0]))  # uT, ENU
    initial_std: np.ndarray = field(default_factory=lambda: np.array(
        [0.01] * 3 + [0.05] * 3 + [0.02] * 3 + [0.005] * 3 + [0.2] * 3))  # error-state sigmas
    horizon_ticks: int = 64              # fusion horizon (must exceed the longest sensor delay)
    aid_timeout_s: float = 1.0           # no accepted position aid for this long: solution not ok

    default_gate: float = 5.0


#: Which test ratio of the report an aid feeds: (name, axes) pairs.
_REPORT_RATIOS = {
    AidKind.POSITION: (("position_horizontal", (0, 1)), ("position_vertical", (2,))),
    AidKind.VELOCITY: (("velocity", (0, 1, 2)),),
    AidKind.ATTITUDE: (("attitude", (0, 1, 2)),),
    AidKind.MAGNETOMETER: (("attitude", (0, 1, 2)),),
}

_VELOCITY_H = np.zeros((3, 15))
_VELOCITY_H[:, 3:6] = np.eye(3)


@dataclass
class Fusion:
    """The last fusion attempt of an aid (for tests and telemetry)."""

    tick: int
    innovation: np.ndarray
    innovation_covariance: np.ndarray
    test_ratios: np.ndarray
    accepted: bool


class ErrorStateEKF:
    """step(tick, imu, aids) once per tick; the current estimate is ``state`` / ``covariance``."""

    def __init__(self, params: EkfParams, dt: float, gravity: float, position: np.ndarray, velocity: np.ndarray,
                 attitude: np.ndarray, gyro_bias: np.ndarray | None = None, accel_bias: np.ndarray | None = None,
                 start_tick: int = 0) -> None:
        self.params = params
        self.dt, self.gravity = float(dt), float(gravity)
        self.imu_variance = np.concatenate([np.full(3, params.gyro_noise ** 2 / dt),
                                            np.full(3, params.accel_noise ** 2 / dt)])
        self.bias_variance = np.concatenate([np.full(3, params.gyro_bias_walk ** 2 * dt),
                                             np.full(3, params.accel_bias_walk ** 2 * dt)])
        H = params.horizon_ticks
        self.x_hist = np.zeros((H, kn.STATE_SIZE))
        self.P_hist = np.zeros((H, kn.ERROR_SIZE, kn.ERROR_SIZE))
        self.imu_hist = np.zeros((H, 6))
        x0 = np.zeros(kn.STATE_SIZE)
        x0[kn.P_], x0[kn.V_], x0[kn.Q_] = position, velocity, kn.rotation_to_quat(np.asarray(attitude, float))
        if gyro_bias is not None:
            x0[kn.BG_] = gyro_bias
        if accel_bias is not None:
            x0[kn.BA_] = accel_bias
        self.tick = start_tick
        self.first_tick = start_tick
        slot = start_tick % H
        self.x_hist[slot] = x0
        self.P_hist[slot] = np.diag(np.asarray(params.initial_std, float) ** 2)
        self.last_imu = np.concatenate([np.zeros(3), np.array([0.0, 0.0, gravity])])
        self.rejected = {r: 0 for r in RejectReason}
        self.fused = {k: 0 for k in AidKind}
        self.last_fusion: dict[AidKind, Fusion] = {}
        self.last_accepted_position_tick = start_tick
        self._observe = {
            AidKind.POSITION: self._observe_position, AidKind.VELOCITY: self._observe_velocity,
            AidKind.ATTITUDE: self._observe_attitude, AidKind.MAGNETOMETER: self._observe_magnetometer,
        }

    # -- the estimate ---------------------------------------------------------------------------
    @property
    def state(self) -> np.ndarray:
        return self.x_hist[self.tick % self.params.horizon_ticks]

    @property
    def covariance(self) -> np.ndarray:
        return self.P_hist[self.tick % self.params.horizon_ticks]

    @property
    def rejected_samples(self) -> int:
        return sum(self.rejected.values())

    # -- one tick -------------------------------------------------------------------------------
    def step(self, tick: int, imu: ImuSample | None, aids: tuple[AidSample, ...] = ()) -> None:
        """Predict to ``tick`` with the IMU sample that ended there, then fuse the aids delivered now."""
        H = self.params.horizon_ticks
        if tick > self.tick:
            if imu is not None:
                sample = np.concatenate([imu.gyro, imu.accel])
                if np.all(np.isfinite(sample)):
                    self.last_imu = sample
                else:
                    self.rejected[RejectReason.NON_FINITE] += 1   # hold the last good sample
            for k in range(self.tick + 1, tick + 1):
                self.imu_hist[k % H] = self.last_imu
            kn.replay(self.x_hist, self.P_hist, self.imu_hist, self.tick, tick, self.dt, self.gravity,
                      self.imu_variance, self.bias_variance)
            self.tick = tick
        if aids:
            self._fuse_delayed(aids)

    def _fuse_delayed(self, aids: tuple[AidSample, ...]) -> None:
        H = self.params.horizon_ticks
        oldest = max(self.first_tick, self.tick - H + 1)
        usable = []
        for aid in aids:
            if not np.all(np.isfinite(aid.value)):
                self.rejected[RejectReason.NON_FINITE] += 1
            elif not oldest <= aid.measured_tick <= self.tick:
                self.rejected[RejectReason.OUTSIDE_HORIZON] += 1
            else:
                usable.append(aid)
        if not usable:
            return
        usable.sort(key=lambda a: a.measured_tick)
        k = usable[0].measured_tick
        for aid in usable:
            if aid.measured_tick > k:        # advance the buffer to this sample's time
                kn.replay(self.x_hist, self.P_hist, self.imu_hist, k, aid.measured_tick, self.dt, self.gravity,
                          self.imu_variance, self.bias_variance)
                k = aid.measured_tick
            self._fuse_at(aid)
        if k < self.tick:
            kn.replay(self.x_hist, self.P_hist, self.imu_hist, k, self.tick, self.dt, self.gravity,
                      self.imu_variance, self.bias_variance)

    def _fuse_at(self, aid: AidSample) -> None:
        slot = aid.measured_tick % self.params.horizon_ticks
        x, P = self.x_hist[slot], self.P_hist[slot]
        innovation, H = self._observe[aid.kind](x, aid.value)
        variance = np.asarray(self.params.aid_std[aid.kind], float) ** 2
        gate = self.params.gate.get(aid.kind, self.params.default_gate)
        x_new, P_new, ratios, S, accepted = kn.fuse(x, P, innovation, H, variance, gate)
        self.last_fusion[aid.kind] = Fusion(aid.measured_tick, innovation, S, ratios, accepted)
        if not accepted:
            self.rejected[RejectReason.GATE] += 1
            return
        self.x_hist[slot], self.P_hist[slot] = x_new, P_new
        self.fused[aid.kind] += 1
        if aid.kind == AidKind.POSITION:
            self.last_accepted_position_tick = max(self.last_accepted_position_tick, aid.measured_tick)

    # -- observation models (table: AidKind -> innovation and H) -----------------------------------
    def _observe_position(self, x, z):
        h, H = position_observation(x[kn.P_].copy(), x[kn.Q_].copy(), self.params.lever_arm, kn.EPSILON)
        return z - h, H

    def _observe_velocity(self, x, z):
        return z - x[kn.V_], _VELOCITY_H

    def _observe_attitude(self, x, R_meas):
        return attitude_observation(x[kn.Q_].copy(), kn.rotation_to_quat(np.ascontiguousarray(R_meas)), kn.EPSILON)

    def _observe_magnetometer(self, x, z):
        h, H = magnetometer_observation(x[kn.Q_].copy(), self.params.mag_field_world, kn.EPSILON)
        return z - h, H

    # -- health ---------------------------------------------------------------------------------
    def report(self) -> EstimatorReport:
        P = self.covariance
        d = np.diag(P)
        ratios = {"velocity": 0.0, "position_horizontal": 0.0, "position_vertical": 0.0, "attitude": 0.0}
        for kind, fusion in self.last_fusion.items():
            for name, axes in _REPORT_RATIOS[kind]:
                ratios[name] = max(ratios[name], float(np.max(fusion.test_ratios[list(axes)])))
        timeout = (self.tick - self.last_accepted_position_tick) * self.dt > self.params.aid_timeout_s
        ok = bool(np.all(np.isfinite(self.state)) and np.all(np.isfinite(P)) and not timeout)
        return EstimatorReport(d[0:3].copy(), d[3:6].copy(), d[6:9].copy(), ratios["velocity"],
                               ratios["position_horizontal"], ratios["position_vertical"], ratios["attitude"],
                               ok, self.rejected_samples)
