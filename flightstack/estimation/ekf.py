"""Error-state EKF built as PX4's EKF2: IMU-driven prediction every tick, gated fusion of position,
velocity, attitude and magnetometer aids, delayed measurements fused at their own time.

Delay handling: a ring buffer over the fusion horizon holds the nominal state and covariance
(before and after fusion), the IMU sample and the accepted aids of every tick. A sample measured
at tick k_m (delivered later) is fused into the state of tick k_m, and the buffer is then
re-propagated to the current tick with the stored IMU samples, fusing the aids of those ticks
again (a magnetometer read in the meantime is not lost). Unlike EKF2's delayed horizon plus output predictor, the current estimate is then exactly
what an undelayed fusion at k_m would have given (no complementary-filter lag), at the cost of one
prediction (and re-fusion) per tick of delay when a delayed sample arrives (GNSS 100 ms: 50
predictions every 100 ms; measured by tools/bench_estimator.py).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np

from flightstack.messages import AidKind, AidSample, EstimatorReport, ImuSample
from flightstack.estimation import kernels as kn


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


@dataclass
class Fusion:
    """The last fusion attempt of an aid (for tests and telemetry)."""

    tick: int
    innovation: np.ndarray
    innovation_covariance: np.ndarray
    test_ratios: np.ndarray
    accepted: bool


class ErrorStateEKF:
    """step(tick, imu, aids) once per tick; the current estimate is ``state`` / ``covariance``.

    Buffers over the horizon (slot = tick mod horizon): the prior (after the IMU prediction) and
    the posterior (after that tick's fusions) of every tick, its IMU sample, and the aids accepted
    at it. A delayed sample is gated and fused at its tick, and the ticks after it are replayed:
    predicted again and their accepted aids fused again (ungated: they passed their gate once).
    """

    max_aids_per_tick = 8

    def __init__(self, params: EkfParams, dt: float, gravity: float, position: np.ndarray, velocity: np.ndarray,
                 attitude: np.ndarray, gyro_bias: np.ndarray | None = None, accel_bias: np.ndarray | None = None,
                 start_tick: int = 0) -> None:
        self.params = params
        self.dt, self.gravity = float(dt), float(gravity)
        self.imu_variance = np.concatenate([np.full(3, params.gyro_noise ** 2 / dt),
                                            np.full(3, params.accel_noise ** 2 / dt)])
        self.bias_variance = np.concatenate([np.full(3, params.gyro_bias_walk ** 2 * dt),
                                             np.full(3, params.accel_bias_walk ** 2 * dt)])
        self.aid_variance = np.ones((len(AidKind), 3))
        for kind, std in params.aid_std.items():
            self.aid_variance[int(kind)] = np.asarray(std, float) ** 2
        self.lever_arm = np.ascontiguousarray(params.lever_arm, dtype=float)
        self.field_world = np.ascontiguousarray(params.mag_field_world, dtype=float)
        H = params.horizon_ticks
        self.x_prior = np.zeros((H, kn.STATE_SIZE))
        self.P_prior = np.zeros((H, kn.ERROR_SIZE, kn.ERROR_SIZE))
        self.x_post = np.zeros((H, kn.STATE_SIZE))
        self.P_post = np.zeros((H, kn.ERROR_SIZE, kn.ERROR_SIZE))
        self.imu_hist = np.zeros((H, 6))
        self.aid_kind = np.full((H, self.max_aids_per_tick), -1, dtype=np.int64)
        self.aid_value = np.zeros((H, self.max_aids_per_tick, kn.AID_VALUE_SIZE))
        x0 = np.zeros(kn.STATE_SIZE)
        x0[kn.P_], x0[kn.V_], x0[kn.Q_] = position, velocity, kn.rotation_to_quat(np.asarray(attitude, float))
        if gyro_bias is not None:
            x0[kn.BG_] = gyro_bias
        if accel_bias is not None:
            x0[kn.BA_] = accel_bias
        self.tick = start_tick
        self.first_tick = start_tick
        slot = start_tick % H
        self.x_prior[slot] = self.x_post[slot] = x0
        self.P_prior[slot] = self.P_post[slot] = np.diag(np.asarray(params.initial_std, float) ** 2)
        self.last_imu = np.concatenate([np.zeros(3), np.array([0.0, 0.0, gravity])])
        self.rejected = {r: 0 for r in RejectReason}
        self.fused = {k: 0 for k in AidKind}
        self.last_fusion: dict[AidKind, Fusion] = {}
        self.last_accepted_position_tick = start_tick

    # -- the estimate ---------------------------------------------------------------------------
    @property
    def state(self) -> np.ndarray:
        return self.x_post[self.tick % self.params.horizon_ticks]

    @property
    def covariance(self) -> np.ndarray:
        return self.P_post[self.tick % self.params.horizon_ticks]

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
                self.aid_kind[k % H] = -1                          # a new tick in a reused slot
            self._replay(self.tick, tick)
            self.tick = tick
        if aids:
            self._fuse_delayed(aids)

    def _replay(self, first: int, last: int) -> None:
        kn.replay(self.x_prior, self.P_prior, self.x_post, self.P_post, self.imu_hist, self.aid_kind,
                  self.aid_value, first, last, self.dt, self.gravity, self.imu_variance, self.bias_variance,
                  self.aid_variance, self.lever_arm, self.field_world)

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
                self._replay(k, aid.measured_tick)
                k = aid.measured_tick
            self._fuse_at(aid)
        if k < self.tick:
            self._replay(k, self.tick)

    def _fuse_at(self, aid: AidSample) -> None:
        slot = aid.measured_tick % self.params.horizon_ticks
        x, P = self.x_post[slot], self.P_post[slot]
        value = np.zeros(kn.AID_VALUE_SIZE)
        flat = np.ravel(aid.value)
        value[:flat.size] = flat
        innovation, H = kn.observe(int(aid.kind), x, value, self.lever_arm, self.field_world)
        gate = self.params.gate.get(aid.kind, self.params.default_gate)
        x_new, P_new, ratios, S, accepted = kn.fuse(x, P, innovation, H, self.aid_variance[int(aid.kind)], gate)
        self.last_fusion[aid.kind] = Fusion(aid.measured_tick, innovation, S, ratios, accepted)
        free = np.flatnonzero(self.aid_kind[slot] < 0)
        if not accepted or free.size == 0:
            self.rejected[RejectReason.GATE] += 1
            return
        self.x_post[slot], self.P_post[slot] = x_new, P_new
        self.aid_kind[slot, free[0]] = int(aid.kind)
        self.aid_value[slot, free[0]] = value
        self.fused[aid.kind] += 1
        if aid.kind == AidKind.POSITION:
            self.last_accepted_position_tick = max(self.last_accepted_position_tick, aid.measured_tick)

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
