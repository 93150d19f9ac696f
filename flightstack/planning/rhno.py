"""The RHNO prediction model (paper Sec. IV) as a CiLQR problem.

The closed loop over one 2 ms step, with the very functions the flight stack and the plant run
(``equations.py``): controller (position PID + geometric attitude law) -> nominal allocation
u0 = A^+ w -> u_cmd = u0 + N X -> motor model -> rigid body. The decision variable is the nullspace
coordinate X (k,) of each step.

State x (nx = 21 + n): [p (3), v (3), R (9, row-major), w (3), e_int (3), u_act (n)], with u_act the
motor thrust *before* the step's command (the flight stack's motor-observer state).
Tangent dx (ndx = 15 + n): [dp, dv, dtheta (R = R_bar Exp(dtheta)), dw, de_int, du_act].
Stage row s (24): [p_r, v_r, a_r, R_r (9), w_r, dw_r] of the step's reference.

Cost per step (paper): |u_act,k - u_act,k-1|^2_W, W = diag(weights); optionally
+ rho |A (u_cmd,k - u_act,k)|^2, the wrench the motors fail to deliver (default rho = 0); and
+ rho_L sum_i sigma_i^2 (N X_k)_i^2 a_i^T W_L a_i, the expected squared wrench that moving along the
model's N leaks through motor gains still unknown by sigma_i (docs/thrust_estimation.md, "Planning
for what is still unknown"; rho_L = 0 or sigma = 0: the paper's cost).
Constraints per step: u_min + m <= u_cmd,k <= u_max (2n rows, c <= 0), m the thrust margin
(default 0: the paper's bounds).
Hessians are Gauss-Newton (exact for the residual forms above up to second-order model terms).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from numpy.lib.stride_tricks import as_strided

from flightstack import cilqr
from flightstack.model.equations import (attitude_torque_into, body_wrench_request_into, motor_step_into, motor_step_smooth_into,
                                         nominal_allocation_into, position_force_into, rigid_body_step_into, so3_log)
from flightstack.model.jacobians import (RIGID_BODY_JACOBIAN_WORK, attitude_torque_jacobian_into, motor_step_jacobian_into,
                                         position_force_jacobian_into, rigid_body_step_jacobian_into)
from flightstack.jit import KERNEL
from flightstack.messages import Reference
from flightstack.params import default
from flightstack.setpoint.sources import reference_row
from flightstack.model.smallmat import mm, mtm, mtv, mv, mv_into
from flightstack.vehicle.params import VehicleParams

STAGE_SIZE = 24

# -- The packed parameter vector P: pack_params writes it, the kernels read it by these names -------
# (numba reads module-level integers as compile-time constants: naming a slot costs nothing)
# The header, one number a slot:
ROTORS = 0                 # n
NULLSPACE_DIM = 1          # k = n - 6
MASS = 2                   # kg
GRAVITY = 3                # m/s^2
DT = 4                     # s, the prediction step
ALPHA_RISE = 5             # motor gain per step, rising (VehicleParams.motor_alphas)
ALPHA_FALL = 6             # motor gain per step, falling
SMOOTHING = 7              # N, eps of the smoothed motor kink (0: exact)
POSITION_ERROR_MAX = 8     # m, the controller's saturation of e_p
VELOCITY_ERROR_MAX = 9     # m/s, of e_v
WRENCH_WEIGHT = 10         # 1/N^2, rho of the realized-wrench cost term (0: the paper's cost)
LEAK_WEIGHT = 11           # 1/N^2, rho_L of the gain-leakage cost term (0: the paper's cost)
HEADER = 12
# Then the blocks, in order: the gains kp, kd, ki, kR, kw (3 each); J and J^-1 (9 each, row-major);
# A (6 x n), A+ (n x 6), N (n x k); the bounds u_min + margin and u_max, and the increment weights (n each);
# the leakage term's wrench weights W_L (6, the diagonal) and the motor gains' variances sigma_i^2 (n).
GAINS = HEADER
INERTIA = GAINS + 15
ALLOCATION = INERTIA + 18


def aux_size(n: int) -> int:
    """Auxiliary numbers per step (stage -> derivatives): u_cmd (n), u_act,k+1 (n), body wrench (6)."""
    return 2 * n + 6


@njit(**KERNEL)
def work_size(n: int) -> int:
    """Scratch numbers the model's stage and derivatives need (the solver passes them in ``work``).

    The layout, at the derivatives' start: dfb, dtau (3 x 15 each), the controller's partials
    (4 x 3 + 2 x 9), A u_act+ (6), gp (n), du0 (n x 15), dW/dx (6 x (15 + n)), dW/dX (sized 6 x n >=
    6 x k), the rigid-body Jacobian (12 x 18) and its scratch. The stage's 18 (f_w, A u_act+, Exp) fit in.
    """
    return 126 + n + 15 * n + 6 * (15 + n) + 6 * n + 216 + RIGID_BODY_JACOBIAN_WORK


def rotor_torque_arm(vehicle: VehicleParams) -> float:
    """The vehicle's torque per newton of rotor thrust [m]: sqrt(sum_i |a_t,i|^2 / sum_i |a_f,i|^2) over
    A's columns (force rows a_f, torque rows a_t); the omniocta's is 0.43 m."""
    A = vehicle.allocation_matrix
    return float(np.sqrt(np.sum(A[3:] ** 2) / np.sum(A[:3] ** 2)))


def leak_wrench_weights(vehicle: VehicleParams, options: "ModelOptions") -> np.ndarray:
    """W_L (6,), the diagonal that weighs a leaked force against a leaked torque: the inverse squares of
    their scales, normalized to the force's, diag(1, 1, 1, 1/L^2, 1/L^2, 1/L^2) with L the torque scale
    per newton (``ModelOptions.leak_torque_arm``; None: ``rotor_torque_arm``). A torque of L newton
    metres then weighs as much as one newton, and a_i^T W_L a_i is about 2 for every motor."""
    arm = rotor_torque_arm(vehicle) if options.leak_torque_arm is None else float(options.leak_torque_arm)
    return np.array([1.0, 1.0, 1.0, arm ** -2, arm ** -2, arm ** -2])


@dataclass(frozen=True)
class ModelOptions:
    """Options of the prediction model and its cost."""

    smoothing: float = default("RHNO_SMOOTH")          # N; eps of the smoothed motor gain; 0 = the exact kinked model
    wrench_weight: float = default("RHNO_WRENCH_W")      # 1/N^2; rho of the realized-wrench term (0: the paper's cost)
    increment_weights: tuple | None = None   # (n,) diag of R_du [1/N^2]; None: all ones
    thrust_margin: float = default("RHNO_THR_MARGIN")      # N; idle band above u_min the constraints keep u_cmd out of
                                    # (u_min + margin <= u_cmd); the allocator applies the same bound.
                                    # 0.5 N (0.9 % of u_max): the smallest margin of the measured
                                    # trade-off (docs/paper.md) that costs no tracking; 0 = the paper's bounds
    leak_weight: float = default("RHNO_LEAK_W")        # 1/N^2; rho_L of the gain-leakage term (0: the paper's cost)
    leak_torque_arm: float | None = None     # m; the torque that weighs as one newton of leaked force, per
                                    # newton (W_L, ``leak_wrench_weights``); None: the vehicle's rotor arm

    def __post_init__(self) -> None:
        if not (np.isfinite(self.thrust_margin) and self.thrust_margin >= 0.0):
            raise ValueError(f"thrust_margin must be a finite number >= 0 N, got {self.thrust_margin!r}")
        if not (np.isfinite(self.smoothing) and self.smoothing >= 0.0):
            raise ValueError(f"smoothing must be a finite number >= 0 N, got {self.smoothing!r}")
        if not (np.isfinite(self.wrench_weight) and self.wrench_weight >= 0.0):
            raise ValueError(f"wrench_weight must be a finite number >= 0, got {self.wrench_weight!r}")
        if not (np.isfinite(self.leak_weight) and self.leak_weight >= 0.0):
            raise ValueError(f"leak_weight must be a finite number >= 0, got {self.leak_weight!r}")
        if self.leak_torque_arm is not None and not (np.isfinite(self.leak_torque_arm) and self.leak_torque_arm > 0.0):
            raise ValueError(f"leak_torque_arm must be None or a finite number > 0 m, got {self.leak_torque_arm!r}")


def pack_params(vehicle: VehicleParams, options: ModelOptions, u_min: np.ndarray | None = None,
                u_max: np.ndarray | None = None, gain_variance: np.ndarray | None = None) -> np.ndarray:
    """Flatten everything the model needs into one float64 vector (the layout above: ROTORS .. ALLOCATION).

    u_min, u_max: per-motor bounds (n,) [N] (default the vehicle's); a failed motor has [0, 0]. The
    constraint rows keep u_min + margin <= u_cmd <= u_max, the margin never lifting a pinned motor
    (the allocator's rule): with a motor pinned at 0 its two rows make u_cmd,i = 0, a line in the
    2-D nullspace coordinates, so the problem keeps its dimensions and the solver the same kernels.
    gain_variance: sigma_i^2 (n,), what is still unknown of each motor's relative thrust gain (the
    leakage term's; default zeros: the model's gains are the truth). A motor pinned at [0, 0] leaks
    nothing whatever its gain: its variance is packed as 0.
    """
    n, k = vehicle.nullspace.shape
    u_min = vehicle.thrust_min if u_min is None else np.asarray(u_min, float)
    u_max = vehicle.thrust_max if u_max is None else np.asarray(u_max, float)
    if u_min.shape != (n,) or u_max.shape != (n,) or np.any(u_min > u_max):
        raise ValueError(f"motor bounds must be {n} values each with u_min <= u_max")
    g = vehicle.gains
    alpha_r, alpha_f = vehicle.motor_alphas()
    weights = np.ones(n) if options.increment_weights is None else np.asarray(options.increment_weights, float)
    if weights.shape != (n,) or np.any(weights <= 0):
        raise ValueError(f"increment_weights must be {n} positive numbers")
    header = np.empty(HEADER)
    header[[ROTORS, NULLSPACE_DIM, MASS, GRAVITY, DT]] = n, k, vehicle.mass, vehicle.gravity, vehicle.dt
    header[[ALPHA_RISE, ALPHA_FALL, SMOOTHING]] = alpha_r, alpha_f, options.smoothing
    header[[POSITION_ERROR_MAX, VELOCITY_ERROR_MAX, WRENCH_WEIGHT]] = (g.position_error_max, g.velocity_error_max,
                                                                       options.wrench_weight)
    header[LEAK_WEIGHT] = options.leak_weight
    variance = _checked_gain_variance(gain_variance, n)
    parts = [header, g.position_p, g.position_d, g.position_i, g.attitude_p, g.attitude_d,
             vehicle.inertia.ravel(), vehicle.inertia_inv.ravel(), vehicle.allocation_matrix.ravel(),
             vehicle.allocation_pinv.ravel(), vehicle.nullspace.ravel(),
             np.minimum(u_min + options.thrust_margin, u_max), u_max, weights,
             leak_wrench_weights(vehicle, options), np.where(u_max > 0.0, variance, 0.0)]
    return np.ascontiguousarray(np.concatenate(parts))


def _checked_gain_variance(gain_variance: np.ndarray | None, n: int) -> np.ndarray:
    variance = np.zeros(n) if gain_variance is None else np.array(gain_variance, dtype=float)
    if variance.shape != (n,) or not np.all(np.isfinite(variance)) or np.any(variance < 0.0):
        raise ValueError(f"gain_variance must be {n} finite numbers >= 0, got {gain_variance!r}")
    return variance


def with_gain_variance(P: np.ndarray, gain_variance: np.ndarray) -> np.ndarray:
    """A copy of the packed P with new motor-gain variances sigma_i^2 (n,) (a pinned motor's stay 0:
    ``pack_params``' rule). A copy: a handoff in flight keeps the P it was given."""
    n, k = int(P[ROTORS]), int(P[NULLSPACE_DIM])
    variance = _checked_gain_variance(gain_variance, n)
    out = P.copy()
    b = _bounds_start(n, k)
    upper = P[b + n:b + 2 * n]
    v = _leak_start(n, k) + 6
    out[v:v + n] = np.where(upper > 0.0, variance, 0.0)
    return out


def gain_variance_of(P: np.ndarray) -> np.ndarray:
    """The motor-gain variances sigma_i^2 (n,) packed in P (a copy)."""
    n, k = int(P[ROTORS]), int(P[NULLSPACE_DIM])
    v = _leak_start(n, k) + 6
    return P[v:v + n].copy()


@njit(**KERNEL, inline='always')
def _matrix(v, rows, cols):
    """The (rows, cols) row-major view of the contiguous vector v. Not v.reshape: numba's reshape
    calls a runtime helper (~70 ns), and a prediction step takes nine such views."""
    return as_strided(v, shape=(rows, cols), strides=(cols * v.itemsize, v.itemsize))


@njit(**KERNEL, inline='always')
def _bounds_start(n, k):
    """Where u_min + margin starts in P (then u_max, then the increment weights, n each)."""
    return ALLOCATION + 12 * n + n * k


@njit(**KERNEL, inline='always')
def _leak_start(n, k):
    """Where the leakage term's W_L diagonal starts in P (6, then the gain variances, n)."""
    return _bounds_start(n, k) + 3 * n


@njit(**KERNEL, inline='always')
def _unpack_leak(P, n, k):
    """The leakage term's data: its W_L diagonal (6,) and the motor-gain variances sigma_i^2 (n,)."""
    i = _leak_start(n, k)
    return P[i:i + 6], P[i + 6:i + 6 + n]


@njit(**KERNEL, inline='always')
def _leak_coefficient(A, leak_W, gain_variance, i):
    """sigma_i^2 a_i^T W_L a_i: the expected squared leak per squared newton along motor i."""
    q = 0.0
    for r in range(6):
        q += leak_W[r] * A[r, i] * A[r, i]
    return gain_variance[i] * q


@njit(**KERNEL, inline='always')
def _unpack(P):
    # Slices of a contiguous vector are contiguous views in numba: nothing is copied.
    n = int(P[ROTORS])
    k = int(P[NULLSPACE_DIM])
    kp = P[GAINS:GAINS + 3]
    kd = P[GAINS + 3:GAINS + 6]
    ki = P[GAINS + 6:GAINS + 9]
    kR = P[GAINS + 9:GAINS + 12]
    kw = P[GAINS + 12:GAINS + 15]
    J = _matrix(P[INERTIA:INERTIA + 9], 3, 3)
    Jinv = _matrix(P[INERTIA + 9:INERTIA + 18], 3, 3)
    i = ALLOCATION
    A = _matrix(P[i:i + 6 * n], 6, n)
    i += 6 * n
    Apinv = _matrix(P[i:i + 6 * n], n, 6)
    i += 6 * n
    N = _matrix(P[i:i + n * k], n, k)
    i = _bounds_start(n, k)
    lb = P[i:i + n]
    ub = P[i + n:i + 2 * n]
    W = P[i + 2 * n:i + 3 * n]
    return n, k, kp, kd, ki, kR, kw, J, Jinv, A, Apinv, N, lb, ub, W


@njit(**KERNEL, inline='always')
def _split(x, n):
    """Views of the parts of a state (not to be written to)."""
    return x[0:3], x[3:6], _matrix(x[6:15], 3, 3), x[15:18], x[18:21], x[21:21 + n]


@njit(**KERNEL, inline='always')
def _split_stage(s):
    return s[0:3], s[3:6], s[6:9], _matrix(s[9:18], 3, 3), s[18:21], s[21:24]


@njit(**KERNEL)
def closed_loop_step(x, X, s, P):
    """One prediction step. Returns (x_next (nx,), u_cmd (n,), u_act_next (n,), wrench_body (6,))."""
    n = int(P[ROTORS])
    x_next = np.empty_like(x)
    u_cmd = np.empty(n)
    u_act_next = np.empty(n)
    wrench_req = np.empty(6)
    closed_loop_step_into(x_next, u_cmd, u_act_next, wrench_req, x, X, s, P, np.empty(work_size(n)))
    return x_next, u_cmd, u_act_next, wrench_req


@njit(**KERNEL)
def closed_loop_step_into(x_next, u_cmd, u_act_next, wrench_req, x, X, s, P, work):
    """``closed_loop_step`` written into x_next (nx,), u_cmd (n,), u_act_next (n,), wrench_req (6,);
    work: scratch (``work_size``)."""
    n, k, kp, kd, ki, kR, kw, J, Jinv, A, Apinv, N, lb, ub, W = _unpack(P)
    mass, gravity, dt = P[MASS], P[GRAVITY], P[DT]
    alpha_r, alpha_f, smoothing = P[ALPHA_RISE], P[ALPHA_FALL], P[SMOOTHING]
    p, v, R, w, e_int, u_act = _split(x, n)
    p_r, v_r, a_r, R_r, w_r, dw_r = _split_stage(s)
    f_w = work[0:3]
    wrench_motors = work[3:9]
    E = _matrix(work[9:18], 3, 3)
    position_force_into(f_w, x_next[18:21], p, v, e_int, p_r, v_r, a_r, mass, gravity, kp, kd, ki, P[POSITION_ERROR_MAX], P[VELOCITY_ERROR_MAX], dt)
    attitude_torque_into(wrench_req[3:6], R, w, R_r, w_r, dw_r, J, kR, kw)
    body_wrench_request_into(wrench_req, R, f_w, wrench_req[3:6])
    nominal_allocation_into(u_cmd, wrench_req, Apinv)
    for i in range(n):
        for j in range(k):
            u_cmd[i] += N[i, j] * X[j]
    if smoothing > 0.0:
        motor_step_smooth_into(u_act_next, u_act, u_cmd, alpha_r, alpha_f, smoothing)
    else:
        motor_step_into(u_act_next, u_act, u_cmd, alpha_r, alpha_f)
    mv_into(wrench_motors, A, u_act_next)
    for i in range(18):                  # p, v, R, w: rigid_body_step_into advances them in place
        x_next[i] = x[i]
    for i in range(n):
        x_next[21 + i] = u_act_next[i]
    rigid_body_step_into(x_next[0:3], x_next[3:6], _matrix(x_next[6:15], 3, 3), x_next[15:18], wrench_motors, mass,
                         J, Jinv, gravity, dt, 1, E)


def _stage(x, u, k, s, P, c_out, aux_out, x_next, work):
    n = int(P[ROTORS])
    u_cmd = aux_out[0:n]
    u_act_next = aux_out[n:2 * n]
    closed_loop_step_into(x_next, u_cmd, u_act_next, aux_out[2 * n:2 * n + 6], x, u, s, P, work)
    b = _bounds_start(n, int(P[NULLSPACE_DIM]))
    lb, ub, weights = P[b:b + n], P[b + n:b + 2 * n], P[b + 2 * n:b + 3 * n]
    cost = 0.0
    for i in range(n):
        delta = u_act_next[i] - x[21 + i]
        cost += weights[i] * delta * delta
        c_out[i] = lb[i] - u_cmd[i]          # u_min - u_cmd <= 0
        c_out[n + i] = u_cmd[i] - ub[i]      # u_cmd - u_max <= 0
    rho = P[WRENCH_WEIGHT]
    if rho > 0.0:
        A = _matrix(P[ALLOCATION:ALLOCATION + 6 * n], 6, n)
        miss = mv(A, u_cmd - u_act_next)
        cost += rho * (miss @ miss)
    rho_leak = P[LEAK_WEIGHT]
    if rho_leak > 0.0:
        nk = int(P[NULLSPACE_DIM])
        A = _matrix(P[ALLOCATION:ALLOCATION + 6 * n], 6, n)
        N = _matrix(P[ALLOCATION + 12 * n:ALLOCATION + 12 * n + n * nk], n, nk)
        leak_W, gain_variance = _unpack_leak(P, n, nk)
        for i in range(n):
            along = 0.0                      # (N X)_i
            for j in range(nk):
                along += N[i, j] * u[j]
            cost += rho_leak * _leak_coefficient(A, leak_W, gain_variance, i) * along * along
    return cost


def _derivatives(x, u, k, s, P, aux, fx, fu, lx, lu, lxx, luu, lux, cx, cu, work):
    # Written as loops into the outputs and into views of work: this runs 300 times per iteration,
    # and numba heap-allocates every array (with its zeroing and reference counts, a third of the
    # time before). Block structure used: the nominal command u0 depends on (p, v, theta, w, e_int)
    # only (tangent columns 0:15), and the motor block of the tangent (columns 15:) enters only
    # through its own diagonal.
    n, nk, kp, kd, ki, kR, kw, J, Jinv, A, Apinv, N, lb, ub, W = _unpack(P)
    mass, gravity, dt = P[MASS], P[GRAVITY], P[DT]
    alpha_r, alpha_f, smoothing, rho = P[ALPHA_RISE], P[ALPHA_FALL], P[SMOOTHING], P[WRENCH_WEIGHT]
    ndx = 15 + n
    p, v, R, w, e_int, u_act = _split(x, n)
    p_r, v_r, a_r, R_r, w_r, dw_r = _split_stage(s)
    # What the step computed (stage's aux row): u_cmd, u_act,k+1, the requested body wrench.
    u_cmd = aux[0:n]
    u_act_next = aux[n:2 * n]
    wrench_req = aux[2 * n:2 * n + 6]
    # Scratch (layout: work_size).
    dfb = _matrix(work[0:45], 3, 15)                  # f_b = R^T f_w
    dtau = _matrix(work[45:90], 3, 15)
    dpos = _matrix(work[90:102], 4, 3)                # diagonals of df/dp, df/dv, df/de_int, de_int+/dp
    dtau_dth = _matrix(work[102:111], 3, 3)
    dtau_dw = _matrix(work[111:120], 3, 3)
    wrench_motors = work[120:126]                     # A u_act+
    o = 126
    gp = work[o:o + n]
    o += n
    du0 = _matrix(work[o:o + 15 * n], n, 15)          # d u0 / d x over columns 0:15
    o += 15 * n
    dW_dx = _matrix(work[o:o + 6 * ndx], 6, ndx)
    o += 6 * ndx
    dW_du = _matrix(work[o:o + 6 * nk], 6, nk)
    o += 6 * n
    Jrb = _matrix(work[o:o + 216], 12, 18)
    o += 216
    jac_work = work[o:o + RIGID_BODY_JACOBIAN_WORK]
    # Controller: d f_w and d tau over the tangent columns 0:15; d e_int+ (3, 3), all diagonal.
    position_force_jacobian_into(dpos, p, v, p_r, v_r, kp, kd, ki, P[POSITION_ERROR_MAX], P[VELOCITY_ERROR_MAX], dt)
    attitude_torque_jacobian_into(dtau_dth, dtau_dw, R, w, R_r, w_r, dw_r, J, kR, kw)
    f_b = wrench_req[:3]
    dfb[:, :] = 0.0
    dtau[:, :] = 0.0
    for i in range(3):
        for j in range(3):
            dfb[i, j] = R[j, i] * dpos[0, j]
            dfb[i, 3 + j] = R[j, i] * dpos[1, j]
            dfb[i, 12 + j] = R[j, i] * dpos[2, j]
            dtau[i, 6 + j] = dtau_dth[i, j]
            dtau[i, 9 + j] = dtau_dw[i, j]
    dfb[0, 7], dfb[0, 8] = -f_b[2], f_b[1]      # d(R^T f)/dtheta = hat(R^T f)
    dfb[1, 6], dfb[1, 8] = f_b[2], -f_b[0]
    dfb[2, 6], dfb[2, 7] = -f_b[1], f_b[0]
    du0[:, :] = 0.0
    for i in range(n):
        for j in range(3):
            af = Apinv[i, j]
            at = Apinv[i, 3 + j]
            for c in range(15):
                du0[i, c] += af * dfb[j, c] + at * dtau[j, c]
    # Motor: e = u_cmd - u_act; u_act+ = u_act + g(e); g' = gp. de/dx = [du0, -I].
    motor_step_jacobian_into(gp, u_act, u_cmd, alpha_r, alpha_f, smoothing)
    # Wrench of the motors: dW/dx = A du_act+/dx (6, ndx), dW/dX = A gp N (6, nk).
    dW_dx[:, :] = 0.0
    dW_du[:, :] = 0.0
    for r in range(6):
        for i in range(n):
            a = A[r, i] * gp[i]
            for c in range(15):
                dW_dx[r, c] += a * du0[i, c]
            dW_dx[r, 15 + i] = A[r, i] * (1.0 - gp[i])
            for j in range(nk):
                dW_du[r, j] += a * N[i, j]
    mv_into(wrench_motors, A, u_act_next)
    # Rigid body: fx[0:12] = Jrb[:, :12] (padded) + Jrb[:, 12:18] dW/dx.
    rigid_body_step_jacobian_into(Jrb, p, v, R, w, wrench_motors, mass, J, Jinv, gravity, dt, jac_work)
    fx[:, :] = 0.0
    fu[:, :] = 0.0
    for i in range(12):
        for c in range(12):
            fx[i, c] = Jrb[i, c]
        for r in range(6):
            a = Jrb[i, 12 + r]
            if a == 0.0:                 # translation rows see the force only, rotation the torque
                continue
            for c in range(ndx):
                fx[i, c] += a * dW_dx[r, c]
            for j in range(nk):
                fu[i, j] += a * dW_du[r, j]
    for i in range(3):
        fx[12 + i, i] = dpos[3, i]
        fx[12 + i, 12 + i] = 1.0
    for i in range(n):
        for c in range(15):
            fx[15 + i, c] = gp[i] * du0[i, c]
        fx[15 + i, 15 + i] = 1.0 - gp[i]
        for j in range(nk):
            fu[15 + i, j] = gp[i] * N[i, j]
    # Cost (Gauss-Newton): r1 = u_act+ - u_act = g(e), dr1/dx = gp [du0, -I], dr1/dX = gp N.
    lx[:] = 0.0
    lu[:] = 0.0
    lxx[:, :] = 0.0
    luu[:, :] = 0.0
    lux[:, :] = 0.0
    for i in range(n):
        g2w = 2.0 * W[i] * gp[i]
        gr = g2w * (u_act_next[i] - u_act[i])        # 2 W r1 gp
        h = g2w * gp[i]                              # 2 W gp^2
        for c in range(15):
            lx[c] += gr * du0[i, c]
        lx[15 + i] -= gr
        for a in range(15):
            ha = h * du0[i, a]
            if ha == 0.0:
                continue
            for b in range(a, 15):
                lxx[a, b] += ha * du0[i, b]
            lxx[a, 15 + i] -= ha
        lxx[15 + i, 15 + i] += h
        for j in range(nk):
            Nij = N[i, j]
            lu[j] += gr * Nij
            hj = h * Nij
            for c in range(15):
                lux[j, c] += hj * du0[i, c]
            lux[j, 15 + i] -= hj
            for m in range(nk):
                luu[j, m] += hj * N[i, m]
    for a in range(ndx):                 # the upper triangle was accumulated: mirror it
        for b in range(a + 1, ndx):
            lxx[b, a] = lxx[a, b]
    if rho > 0.0:
        # r2 = A (u_cmd - u_act+) = A (e - g(e)): dr2 = A (1 - gp) de.
        de_dx = np.zeros((n, ndx))
        for i in range(n):
            for c in range(15):
                de_dx[i, c] = du0[i, c]
            de_dx[i, 15 + i] = -1.0
        miss = mv(A, u_cmd - u_act_next)
        one_minus = (1.0 - gp).reshape(-1, 1)
        dr2_dx = mm(A, one_minus * de_dx)
        dr2_du = mm(A, one_minus * N)
        lx[:] += 2.0 * rho * mtv(dr2_dx, miss)
        lu[:] += 2.0 * rho * mtv(dr2_du, miss)
        lxx[:, :] += 2.0 * rho * mtm(dr2_dx, dr2_dx)
        luu[:, :] += 2.0 * rho * mtm(dr2_du, dr2_du)
        lux[:, :] += 2.0 * rho * mtm(dr2_du, dr2_dx)
    rho_leak = P[LEAK_WEIGHT]
    if rho_leak > 0.0:
        # rho_L sum_i c_i (N X)_i^2 is quadratic in X alone: exact gradient 2 rho_L N^T C N X and
        # Hessian 2 rho_L N^T C N (C = diag(c_i)); nothing in x.
        leak_W, gain_variance = _unpack_leak(P, n, nk)
        for i in range(n):
            c2 = 2.0 * rho_leak * _leak_coefficient(A, leak_W, gain_variance, i)
            if c2 == 0.0:
                continue
            along = 0.0
            for j in range(nk):
                along += N[i, j] * u[j]
            for j in range(nk):
                hj = c2 * N[i, j]
                lu[j] += hj * along
                for m in range(nk):
                    luu[j, m] += hj * N[i, m]
    # Constraints: c = [lb - u_cmd; u_cmd - ub], du_cmd/dx = [du0, 0], du_cmd/dX = N.
    cx[:, :] = 0.0
    for i in range(n):
        for c in range(15):
            cx[i, c] = -du0[i, c]
            cx[n + i, c] = du0[i, c]
        for j in range(nk):
            cu[i, j] = -N[i, j]
            cu[n + i, j] = N[i, j]


def _terminal(x, P, lx, lxx):
    lx[:] = 0.0
    lxx[:, :] = 0.0
    return 0.0


def _difference(xa, xb):
    n = xa.shape[0] - 21
    out = np.empty(15 + n)
    out[0:6] = xa[0:6] - xb[0:6]
    Ra = _matrix(xa[6:15], 3, 3)
    Rb = _matrix(xb[6:15], 3, 3)
    out[6:9] = so3_log(mtm(Rb, Ra))
    out[9:15 + n] = xa[15:21 + n] - xb[15:21 + n]
    return out


_compile = cilqr.compile_problem_function
from flightstack.model import equations as _equations, jacobians as _jacobians, smallmat as _smallmat  # noqa: E402
import sys as _sys  # noqa: E402
_VERSION = cilqr.source_version(_sys.modules[__name__], _equations, _jacobians, _smallmat)
#: The problem functions with their fixed signatures, compiled at their first use (``rhno.stage``,
#: ``problem()``), not at import: with an empty cache they take most of a minute, which an import
#: of the planner by a program that flies MBNO (``sitl serve``) must not pay.
_PROBLEM_FUNCTIONS = {"stage": (_stage, cilqr.STAGE_SIG), "derivatives": (_derivatives, cilqr.DERIVATIVES_SIG),
                      "terminal": (_terminal, cilqr.TERMINAL_SIG), "difference": (_difference, cilqr.DIFFERENCE_SIG)}


def __getattr__(name: str):
    """``rhno.stage``, ``rhno.derivatives``, ``rhno.terminal``, ``rhno.difference``: compiled on first access."""
    if name not in _PROBLEM_FUNCTIONS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    compiled = globals()[name] = _compile(*_PROBLEM_FUNCTIONS[name])
    return compiled


def problem(vehicle: VehicleParams) -> cilqr.Problem:
    """The RHNO problem for a vehicle (dimensions only: the data travel in pack_params)."""
    n, k = vehicle.nullspace.shape
    module = _sys.modules[__name__]
    stage, derivatives, terminal, difference = (getattr(module, name) for name in _PROBLEM_FUNCTIONS)
    return cilqr.make_problem("rhno", stage, derivatives, terminal, difference, nx=21 + n, ndx=15 + n, nu=k,
                              nc=2 * n, naux=aux_size(n), nwork=work_size(n), version=_VERSION)


def pack_state(position, velocity, attitude, angular_velocity, position_integral, motor_thrust) -> np.ndarray:
    """Prediction state (nx,) from its parts (see the module docstring)."""
    return np.concatenate([position, velocity, np.asarray(attitude).ravel(), angular_velocity,
                           position_integral, motor_thrust]).astype(float)


def pack_stage(references: list[Reference]) -> np.ndarray:
    """Stage rows (T, 24) from a list of references (the layout of ``setpoint.reference_row``)."""
    return np.array([reference_row(r) for r in references], dtype=float).reshape(len(references), STAGE_SIZE)


@njit(**KERNEL)
def simulate(x0, U, S, P):
    """Roll the prediction model over U (T, k): states (T+1, nx), u_cmd (T, n)."""
    T = U.shape[0]
    n = int(P[ROTORS])
    X = np.empty((T + 1, x0.shape[0]))
    Ucmd = np.empty((T, n))
    X[0] = x0
    for t in range(T):
        X[t + 1], Ucmd[t], _, _ = closed_loop_step(X[t], U[t], S[t], P)
    return X, Ucmd
