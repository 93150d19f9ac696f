"""Error-state EKF: generated Jacobians vs finite differences, Monte-Carlo consistency (NEES, NIS
against scipy's chi-square bounds), bias convergence, delayed fusion, bad-sample rejection.

The truth here is kinematic (a smooth pose trajectory, its IMU from sitl.sensors) so the
Monte-Carlo runs are cheap and the filter's model is the only approximation; rotations of the
reference answers are scipy's, not ours.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from flightstack.estimation import ErrorStateEKF, RejectReason
from flightstack.estimation import kernels as kn
from flightstack.estimation.generated.magnetometer_observation import magnetometer_observation
from flightstack.estimation.generated.position_observation import position_observation
from flightstack.messages import AidKind, AidSample, ImuSample
from sitl.sensors import SensorSuite, ekf_params, load_sensor_spec

DT, G = 0.002, 9.81


def _quat(rot: Rotation) -> np.ndarray:
    x, y, z, w = rot.as_quat()
    return np.array([w, x, y, z])


def _rot(q: np.ndarray) -> Rotation:
    return Rotation.from_quat([q[1], q[2], q[3], q[0]])


def _boxminus(x: np.ndarray, x_hat: np.ndarray) -> np.ndarray:
    """Error state x [-] x_hat with scipy's rotations: dtheta = Log(R_hat^T R)."""
    e = np.empty(15)
    e[0:6] = x[0:6] - x_hat[0:6]
    e[6:9] = (_rot(x_hat[6:10]).inv() * _rot(x[6:10])).as_rotvec()
    e[9:15] = x[10:16] - x_hat[10:16]
    return e


def _boxplus(x: np.ndarray, dx: np.ndarray) -> np.ndarray:
    out = x.copy()
    out[0:6] += dx[0:6]
    out[6:10] = _quat(_rot(x[6:10]) * Rotation.from_rotvec(dx[6:9]))
    out[10:16] += dx[9:15]
    return out


def _random_state(rng) -> np.ndarray:
    x = np.zeros(16)
    x[0:6] = rng.normal(size=6)
    x[6:10] = _quat(Rotation.random(random_state=rng.integers(1 << 30)))
    x[10:16] = 0.05 * rng.normal(size=6)
    return x


# -- Jacobians -------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_generated_imu_jacobians_match_finite_differences_of_the_nominal_step(seed):
    rng = np.random.default_rng(seed)
    x = _random_state(rng)
    gyro, accel, dt = rng.normal(size=3), rng.normal(size=3) + [0, 0, G], 0.01
    F, Gn = kn.imu_step_jacobians(x[0:3].copy(), x[3:6].copy(), x[6:10].copy(), x[10:13].copy(),
                                  x[13:16].copy(), gyro, accel, dt, G, kn.EPSILON)
    nominal = kn.predict_nominal(x, gyro, accel, dt, G)
    h = 1e-6
    F_fd = np.empty((15, 15))
    for i in range(15):
        dx = np.zeros(15)
        dx[i] = h
        plus = _boxminus(kn.predict_nominal(_boxplus(x, dx), gyro, accel, dt, G), nominal)
        minus = _boxminus(kn.predict_nominal(_boxplus(x, -dx), gyro, accel, dt, G), nominal)
        F_fd[:, i] = (plus - minus) / (2 * h)
    G_fd = np.empty((15, 6))
    for i in range(6):            # the noise enters as gyro - n_g and accel - n_a
        d = np.zeros(6)
        d[i] = h
        plus = _boxminus(kn.predict_nominal(x, gyro - d[:3], accel - d[3:], dt, G), nominal)
        minus = _boxminus(kn.predict_nominal(x, gyro + d[:3], accel + d[3:], dt, G), nominal)
        G_fd[:, i] = (plus - minus) / (2 * h)
    np.testing.assert_allclose(F, F_fd, atol=1e-7)
    np.testing.assert_allclose(Gn, G_fd, atol=1e-7)
    assert np.abs(F[6:9, 6:9] - np.eye(3)).max() > 1e-3      # the rotation block is not trivial


def test_generated_observation_jacobians_match_finite_differences():
    rng = np.random.default_rng(3)
    x = _random_state(rng)
    lever, field = np.array([0.1, -0.2, 0.3]), np.array([0.8, 21.5, -43.4])

    def pos(xx):
        return xx[0:3] + _rot(xx[6:10]).apply(lever)

    def mag(xx):
        return _rot(xx[6:10]).inv().apply(field)

    for model, generated in ((pos, position_observation(x[0:3].copy(), x[6:10].copy(), lever, kn.EPSILON)),
                             (mag, magnetometer_observation(x[6:10].copy(), field, kn.EPSILON))):
        h_gen, H_gen = generated
        np.testing.assert_allclose(h_gen, model(x), atol=1e-12)
        H_fd = np.empty((3, 15))
        for i in range(15):
            dx = np.zeros(15)
            dx[i] = 1e-6
            H_fd[:, i] = (model(_boxplus(x, dx)) - model(_boxplus(x, -dx))) / 2e-6
        np.testing.assert_allclose(H_gen, H_fd, atol=1e-6)


# -- a kinematic truth and the sensors on it -----------------------------------------------------------
def _truth(k: int, moving: bool):
    t = k * DT
    if not moving:
        return np.array([0.0, 0.0, 3.0]), np.zeros(3), np.eye(3)
    p = np.array([0.5 * np.sin(t), 0.3 * np.sin(0.7 * t), 3.0 + 0.2 * np.sin(1.3 * t)])
    v = np.array([0.5 * np.cos(t), 0.21 * np.cos(0.7 * t), 0.26 * np.cos(1.3 * t)])
    R = Rotation.from_rotvec([0.4 * np.sin(0.9 * t), 0.3 * np.sin(0.6 * t), 0.8 * t]).as_matrix()
    return p, v, R


def _run(preset: str, seed: int, ticks: int, moving: bool, spec=None, initial_error: bool = True,
         record_every: int = 25, biases=None):
    """One seeded run; returns (NEES samples, NIS samples of the position aid, ekf, suite).
    biases: (gyro, accel) turn-on biases to inject instead of the seeded draw."""
    spec = spec or load_sensor_spec(preset)
    suite = SensorSuite(spec, DT, G, seed)
    if biases is not None:
        suite.gyro_bias, suite.accel_bias = (np.array(b, float) for b in biases)
    params = ekf_params(spec, DT)
    rng = np.random.default_rng(10_000 + seed)
    p0, v0, R0 = _truth(0, moving)
    x_true0 = np.concatenate([p0, v0, _quat(Rotation.from_matrix(R0)), suite.gyro_bias, suite.accel_bias])
    err0 = params.initial_std * rng.standard_normal(15) if initial_error else np.zeros(15)
    err0[9:15] = 0.0          # the bias estimates start at zero: their error is the turn-on bias itself
    x0 = _boxplus(x_true0, -err0)
    ekf = ErrorStateEKF(params, DT, G, x0[0:3], x0[3:6], _rot(x0[6:10]).as_matrix())
    nees, nis, last_pos_tick = [], [], -1
    for k in range(ticks):
        p, v, R = _truth(k, moving)
        data = suite.sample(k, p, v, R)
        ekf.step(k, data.imu, data.aids)
        fusion = ekf.last_fusion.get(AidKind.POSITION)
        if fusion is not None and fusion.tick != last_pos_tick:
            last_pos_tick = fusion.tick
            r, S = fusion.innovation, fusion.innovation_covariance
            nis.append(float(r @ np.linalg.solve(S, r)))
        if k % record_every == 0 and k > 0:
            x_true = np.concatenate([p, v, _quat(Rotation.from_matrix(R)), suite.gyro_bias, suite.accel_bias])
            e = _boxminus(x_true, ekf.state)
            nees.append(float(e @ np.linalg.solve(ekf.covariance, e)))
    return np.array(nees), np.array(nis), ekf, suite


@pytest.mark.parametrize("preset,moving", [("mocap", False), ("mocap", True), ("gnss", True)])
def test_ekf_is_consistent_over_seeded_monte_carlo_runs(preset, moving):
    runs, ticks = 20, 1500              # 20 runs of 3 s
    results = [_run(preset, seed, ticks, moving) for seed in range(runs)]
    nees = np.array([r[0] for r in results])              # (runs, times)
    # Average NEES over the runs at each time: runs * mean ~ chi2(15 runs) for a consistent filter.
    lo, hi = chi2.ppf([0.025, 0.975], 15 * runs) / runs
    mean_nees = nees.mean(axis=0)
    inside = np.mean((mean_nees >= lo) & (mean_nees <= hi))
    assert inside >= 0.85, (inside, mean_nees.min(), mean_nees.max(), lo, hi)
    # Innovations of a consistent filter are white with covariance S: the mean NIS of M samples
    # times M is chi2(3 M).
    nis = np.concatenate([r[1] for r in results])
    lo, hi = chi2.ppf([0.025, 0.975], 3 * nis.size) / nis.size
    assert lo <= nis.mean() <= hi, (nis.mean(), lo, hi, nis.size)
    assert all(r[2].rejected_samples == 0 for r in results)


def test_constant_biases_are_estimated():
    spec = load_sensor_spec("mocap")
    imu = dataclasses.replace(spec.imu, gyro_bias_walk=0.0, accel_bias_walk=0.0)
    spec = dataclasses.replace(spec, imu=imu)
    injected = ([4e-3, -3e-3, 2e-3], [0.08, -0.06, 0.05])        # rad/s, m/s^2: ~1 sigma turn-on biases
    _, _, ekf, suite = _run("mocap", 7, 5000, True, spec=spec, initial_error=False, biases=injected)   # 10 s
    suite_bias = np.concatenate(injected)
    np.testing.assert_array_equal(np.concatenate([suite.gyro_bias, suite.accel_bias]), suite_bias)   # constant
    err = ekf.state[10:16] - suite_bias
    sigma = np.sqrt(np.diag(ekf.covariance)[9:15])
    assert np.all(np.abs(err) < 4 * sigma), (err, sigma)
    assert np.abs(err[:3]).max() < 5e-4          # rad/s: an eighth of the injected 4e-3
    assert np.abs(err[3:]).max() < 0.01          # m/s^2: an eighth of the injected 0.08


# -- delayed fusion ----------------------------------------------------------------------------------
def _imu_stream(ticks: int, seed: int = 0):
    spec = load_sensor_spec("gnss")
    suite = SensorSuite(spec, DT, G, seed)
    samples = []
    for k in range(ticks):
        samples.append(suite.sample(k, *_truth(k, True)).imu)
    return spec, samples


def test_a_delayed_sample_gives_the_undelayed_estimate():
    spec, imu = _imu_stream(200)
    params = ekf_params(spec, DT)
    k_m, delay = 100, 50
    sample = AidSample(AidKind.POSITION, k_m, _truth(k_m, True)[0] + np.array([0.03, -0.02, 0.05]))
    p0, v0, R0 = _truth(0, True)

    def ekf():
        return ErrorStateEKF(params, DT, G, p0, v0, R0)

    delayed, undelayed, naive = ekf(), ekf(), ekf()
    rng = np.random.default_rng(4)
    for k in range(k_m + delay + 1):
        # An undelayed magnetometer sample every tick: fused in between, it must survive the replay.
        R = _truth(k, True)[2]
        mag = (AidSample(AidKind.MAGNETOMETER, k, R.T @ spec.mag_field_world + 0.3 * rng.standard_normal(3)),)
        delayed.step(k, imu[k], mag + ((sample,) if k == k_m + delay else ()))
        undelayed.step(k, imu[k], mag + ((sample,) if k == k_m else ()))
        # Fusing the old sample as if measured now (no buffer) is what the horizon avoids:
        naive.step(k, imu[k], mag + ((dataclasses.replace(sample, measured_tick=k),) if k == k_m + delay else ()))
    assert delayed.fused[AidKind.POSITION] == undelayed.fused[AidKind.POSITION] == 1
    assert delayed.fused[AidKind.MAGNETOMETER] == k_m + delay + 1
    np.testing.assert_allclose(delayed.state, undelayed.state, atol=1e-10)
    np.testing.assert_allclose(delayed.covariance, undelayed.covariance, atol=1e-12)
    assert np.abs(naive.state[:6] - undelayed.state[:6]).max() > 1e-3


def test_a_sample_older_than_the_horizon_is_rejected_and_counted():
    spec, imu = _imu_stream(200)
    params = ekf_params(spec, DT)
    ekf = ErrorStateEKF(params, DT, G, *_truth(0, True))
    for k in range(150):
        ekf.step(k, imu[k])
    ekf.step(150, imu[150], (AidSample(AidKind.POSITION, 150 - params.horizon_ticks, np.zeros(3)),))
    assert ekf.rejected[RejectReason.OUTSIDE_HORIZON] == 1 and ekf.fused[AidKind.POSITION] == 0


# -- bad samples -----------------------------------------------------------------------------------
def test_nan_and_jumps_are_rejected_counted_and_never_fused():
    spec = load_sensor_spec("mocap")
    suite = SensorSuite(spec, DT, G, 5)
    ekf = ErrorStateEKF(ekf_params(spec, DT), DT, G, *_truth(0, True))
    bad = {}
    for k in range(1500):
        p, v, R = _truth(k, True)
        data = suite.sample(k, p, v, R)
        imu, aids = data.imu, list(data.aids)
        if k == 300:
            imu = ImuSample(k, np.full(3, np.nan), imu.accel)
            bad[RejectReason.NON_FINITE] = bad.get(RejectReason.NON_FINITE, 0) + 1
        for i, aid in enumerate(aids):
            if aid.kind == AidKind.POSITION and aid.measured_tick in (500, 800):
                jump = np.array([10.0, 0.0, 0.0]) if aid.measured_tick == 500 else np.array([np.nan, 0.0, 0.0])
                aids[i] = dataclasses.replace(aid, value=aid.value + jump)
                reason = RejectReason.GATE if aid.measured_tick == 500 else RejectReason.NON_FINITE
                bad[reason] = bad.get(reason, 0) + 1
        ekf.step(k, imu, tuple(aids))
        assert np.all(np.isfinite(ekf.state))
        e = _boxminus(np.concatenate([p, v, _quat(Rotation.from_matrix(R)), suite.gyro_bias, suite.accel_bias]),
                      ekf.state)
        assert np.abs(e[0:3]).max() < 0.01        # a 10 m jump fused would move the estimate by metres
    assert {r: n for r, n in ekf.rejected.items() if n} == bad
    assert ekf.report().rejected_samples == sum(bad.values())
    assert ekf.report().solution_ok


def test_committed_generated_code_is_what_the_derivation_generates(tmp_path):
    pytest.importorskip("symforce")
    from pathlib import Path

    from flightstack.estimation.derivation.derive_ekf import OUT, generate

    for path in generate(tmp_path):
        assert path.read_text() == (Path(OUT) / path.name).read_text(), f"{path.name}: regenerate and commit"

