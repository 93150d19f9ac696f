"""Compiled kernels of the error-state EKF: quaternions, the nominal IMU step, covariance prediction,
the horizon replay and a gated vector fusion.

State x (16,): p (0:3) m world, v (3:6) m/s world, q (6:10) body -> world as (w, x, y, z),
b_g (10:13) rad/s, b_a (13:16) m/s^2. Error state dx (15,): dp, dv, dtheta (body, right
perturbation R = R_hat Exp(dtheta)), db_g, db_a. The Jacobians come from SymForce
(``generated/``, derived in ``derivation/derive_ekf.py``); the nominal step below is written by
hand, and the tests check the generated F and G against its finite differences.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from flightstack.estimation.generated.attitude_observation import attitude_observation
from flightstack.estimation.generated.imu_step_jacobians import imu_step_jacobians
from flightstack.estimation.generated.magnetometer_observation import magnetometer_observation
from flightstack.estimation.generated.position_observation import position_observation
from flightstack.jit import KERNEL

_JIT = dict(KERNEL, fastmath=False)

#: Slices of the nominal state and of the error state.
P_, V_, Q_, BG_, BA_ = slice(0, 3), slice(3, 6), slice(6, 10), slice(10, 13), slice(13, 16)
STATE_SIZE, ERROR_SIZE = 16, 15
#: Aid kinds as in flightstack.messages.AidKind (numba sees plain ints).
AID_POSITION, AID_VELOCITY, AID_ATTITUDE, AID_MAGNETOMETER = 0, 1, 2, 3
#: Packed aid value: (3,) vectors in [:3], a (3, 3) attitude row-major in [:9].
AID_VALUE_SIZE = 9
#: PX4's sym.epsilon (SymForce's default): keeps the generated Exp/Log finite at zero angle.
EPSILON = 2.220446049250313e-15


@njit(**_JIT)
def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of (w, x, y, z) quaternions."""
    return np.array([
        a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
        a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
        a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
        a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0]])


@njit(**_JIT)
def quat_from_rotation_vector(phi: np.ndarray) -> np.ndarray:
    """Exp(phi) as a unit quaternion (w, x, y, z)."""
    angle = np.sqrt(phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2])
    if angle < 1e-9:
        return np.array([1.0, 0.5 * phi[0], 0.5 * phi[1], 0.5 * phi[2]]) / np.sqrt(1.0 + 0.25 * angle * angle)
    s = np.sin(0.5 * angle) / angle
    return np.array([np.cos(0.5 * angle), s * phi[0], s * phi[1], s * phi[2]])


@njit(**_JIT)
def quat_to_rotation(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q[0], q[1], q[2], q[3]
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


@njit(**_JIT)
def rotation_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w >= 0, of a rotation matrix (Shepperd's method)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    q = np.empty(4)
    if tr > max(R[0, 0], R[1, 1], R[2, 2]):
        s = 2.0 * np.sqrt(1.0 + tr)
        q[0] = 0.25 * s
        q[1] = (R[2, 1] - R[1, 2]) / s
        q[2] = (R[0, 2] - R[2, 0]) / s
        q[3] = (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] >= R[1, 1] and R[0, 0] >= R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q[0] = (R[2, 1] - R[1, 2]) / s
        q[1] = 0.25 * s
        q[2] = (R[0, 1] + R[1, 0]) / s
        q[3] = (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] >= R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q[0] = (R[0, 2] - R[2, 0]) / s
        q[1] = (R[0, 1] + R[1, 0]) / s
        q[2] = 0.25 * s
        q[3] = (R[1, 2] + R[2, 1]) / s
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q[0] = (R[1, 0] - R[0, 1]) / s
        q[1] = (R[0, 2] + R[2, 0]) / s
        q[2] = (R[1, 2] + R[2, 1]) / s
        q[3] = 0.25 * s
    if q[0] < 0.0:
        q = -q
    return q / np.sqrt(np.sum(q * q))


@njit(**_JIT)
def predict_nominal(x: np.ndarray, gyro: np.ndarray, accel: np.ndarray, dt: float, gravity: float) -> np.ndarray:
    """One IMU step of the nominal state: a = R (f - b_a) - g e3; p, v exact for a held over dt;
    q <- q Exp((w - b_g) dt). The biases are constant (their random walk is in the covariance)."""
    out = x.copy()
    R = quat_to_rotation(x[Q_])
    f = accel - x[BA_]
    a = R @ f
    a[2] -= gravity
    out[P_] = x[P_] + x[V_] * dt + 0.5 * dt * dt * a
    out[V_] = x[V_] + a * dt
    q = quat_multiply(x[Q_], quat_from_rotation_vector((gyro - x[BG_]) * dt))
    out[Q_] = q / np.sqrt(np.sum(q * q))
    return out


@njit(**_JIT)
def predict(x: np.ndarray, P: np.ndarray, gyro: np.ndarray, accel: np.ndarray, dt: float, gravity: float,
            imu_variance: np.ndarray, bias_variance: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nominal step and P <- F P F^T + G diag(imu_variance) G^T + diag(0, 0, 0, bias_variance).

    imu_variance (6,): per-sample variance of gyro [rad^2/s^2] and accel [m^2/s^4] white noise;
    bias_variance (6,): per-step variance of the gyro and accel bias random walks.
    """
    F, G = imu_step_jacobians(x[P_].copy(), x[V_].copy(), x[Q_].copy(), x[BG_].copy(), x[BA_].copy(),
                              gyro.copy(), accel.copy(), dt, gravity, EPSILON)
    Pn = F @ P @ F.T
    for i in range(ERROR_SIZE):
        for j in range(ERROR_SIZE):
            s = 0.0
            for k in range(6):
                s += G[i, k] * imu_variance[k] * G[j, k]
            Pn[i, j] += s
    for k in range(6):
        Pn[9 + k, 9 + k] += bias_variance[k]
    Pn = 0.5 * (Pn + Pn.T)
    return predict_nominal(x, gyro, accel, dt, gravity), Pn


@njit(**_JIT)
def inject(x: np.ndarray, dx: np.ndarray) -> np.ndarray:
    """x <- x [+] dx (the error state folded into the nominal state)."""
    out = x.copy()
    out[P_] += dx[0:3]
    out[V_] += dx[3:6]
    q = quat_multiply(x[Q_], quat_from_rotation_vector(dx[6:9]))
    out[Q_] = q / np.sqrt(np.sum(q * q))
    out[BG_] += dx[9:12]
    out[BA_] += dx[12:15]
    return out


@njit(**_JIT)
def fuse(x: np.ndarray, P: np.ndarray, innovation: np.ndarray, H: np.ndarray, variance: np.ndarray,
         gate: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, bool]:
    """Gated fusion of an m-vector measurement with innovation r = z - h(x), Jacobian H (m, 15) and
    noise variance (m,).

    Per axis, EKF2's test ratio r_i^2 / (gate^2 S_ii) (1.0 = at the gate); the sample is fused only
    if every ratio is <= 1 (Joseph-form update). Returns (x, P, test_ratios, S, accepted).
    """
    m = innovation.shape[0]
    S = H @ P @ H.T
    for i in range(m):
        S[i, i] += variance[i]
    ratios = np.empty(m)
    for i in range(m):
        ratios[i] = innovation[i] * innovation[i] / (gate * gate * S[i, i])
    if not np.all(ratios <= 1.0):
        return x, P, ratios, S, False
    PHt = P @ H.T
    K = np.linalg.solve(S, PHt.T).T          # K = P H^T S^-1 (S symmetric)
    dx = K @ innovation
    IKH = np.eye(ERROR_SIZE) - K @ H
    Pn = IKH @ P @ IKH.T
    for i in range(ERROR_SIZE):
        for j in range(ERROR_SIZE):
            s = 0.0
            for k in range(m):
                s += K[i, k] * variance[k] * K[j, k]
            Pn[i, j] += s
    Pn = 0.5 * (Pn + Pn.T)
    return inject(x, dx), Pn, ratios, S, True


@njit(**_JIT)
def observe(kind: int, x: np.ndarray, value: np.ndarray, lever_arm: np.ndarray,
            field_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Innovation r = z - h(x) and H (3, 15) of an aid (packed value). An if-chain, not a table:
    numba dispatches on the kind inside compiled code."""
    if kind == AID_POSITION:
        h, H = position_observation(x[P_].copy(), x[Q_].copy(), lever_arm, EPSILON)
        return value[:3] - h, H
    if kind == AID_VELOCITY:
        H = np.zeros((3, ERROR_SIZE))
        for i in range(3):
            H[i, 3 + i] = 1.0
        return value[:3] - x[V_], H
    if kind == AID_ATTITUDE:
        q_meas = rotation_to_quat(value.copy().reshape(3, 3))
        return attitude_observation(x[Q_].copy(), q_meas, EPSILON)
    h, H = magnetometer_observation(x[Q_].copy(), field_world, EPSILON)
    return value[:3] - h, H


@njit(**_JIT)
def refuse(x: np.ndarray, P: np.ndarray, kinds: np.ndarray, values: np.ndarray, variance: np.ndarray,
           lever_arm: np.ndarray, field_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fuse again, ungated, the aids accepted at this tick before (kinds -1: empty)."""
    for a in range(kinds.shape[0]):
        kind = kinds[a]
        if kind < 0:
            continue
        r, H = observe(kind, x, values[a], lever_arm, field_world)
        x, P, _, _, _ = fuse(x, P, r, H, variance[kind], np.inf)
    return x, P


@njit(**_JIT)
def replay(x_prior, P_prior, x_post, P_post, imu_hist, aid_kind, aid_value, first_tick: int, last_tick: int,
           dt: float, gravity: float, imu_variance, bias_variance, aid_variance, lever_arm, field_world) -> None:
    """Re-propagate the ring buffers from the posterior of first_tick to last_tick: for each tick,
    predict with its stored IMU sample (the one that ended there), then fuse again the aids accepted
    at that tick. Slot of a tick = tick mod horizon."""
    horizon = x_prior.shape[0]
    for k in range(first_tick + 1, last_tick + 1):
        a, b = (k - 1) % horizon, k % horizon
        x_prior[b], P_prior[b] = predict(x_post[a], P_post[a], imu_hist[b, :3], imu_hist[b, 3:], dt, gravity,
                                         imu_variance, bias_variance)
        x_post[b], P_post[b] = refuse(x_prior[b], P_prior[b], aid_kind[b], aid_value[b], aid_variance,
                                      lever_arm, field_world)
