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
+ rho |A (u_cmd,k - u_act,k)|^2, the wrench the motors fail to deliver (default rho = 0).
Constraints per step: u_min <= u_cmd,k <= u_max (2n rows, c <= 0).
Hessians are Gauss-Newton (exact for the residual forms above up to second-order model terms).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from . import cilqr
from .equations import (attitude_torque, body_wrench_request, motor_step, motor_step_smooth,
                        nominal_allocation, position_force, rigid_body_step, so3_log)
from .jacobians import (attitude_torque_jacobian, motor_step_jacobian, position_force_jacobian,
                        rigid_body_step_jacobian)
from .messages import Reference
from .smallmat import mm, mtm, mtv, mv
from .vehicle import VehicleParams

STAGE_SIZE = 24
HEADER = 11


@dataclass(frozen=True)
class ModelOptions:
    """Options of the prediction model and its cost."""

    smoothing: float = 0.5          # N; eps of the smoothed motor gain; 0 = the exact kinked model
    wrench_weight: float = 0.0      # 1/N^2; rho of the realized-wrench term (0: the paper's cost)
    increment_weights: tuple | None = None   # (n,) diag of R_du [1/N^2]; None: all ones


def pack_params(vehicle: VehicleParams, options: ModelOptions) -> np.ndarray:
    """Flatten everything the model needs into one float64 vector (layout: ``_unpack``)."""
    n, k = vehicle.nullspace.shape
    g = vehicle.gains
    alpha_r, alpha_f = vehicle.motor_alphas()
    weights = np.ones(n) if options.increment_weights is None else np.asarray(options.increment_weights, float)
    if weights.shape != (n,) or np.any(weights <= 0):
        raise ValueError(f"increment_weights must be {n} positive numbers")
    header = [n, k, vehicle.mass, vehicle.gravity, vehicle.dt, alpha_r, alpha_f, options.smoothing,
              g.position_error_max, g.velocity_error_max, options.wrench_weight]
    parts = [np.array(header, float), g.position_p, g.position_d, g.position_i, g.attitude_p, g.attitude_d,
             vehicle.inertia.ravel(), vehicle.inertia_inv.ravel(), vehicle.allocation_matrix.ravel(),
             vehicle.allocation_pinv.ravel(), vehicle.nullspace.ravel(), vehicle.thrust_min,
             vehicle.thrust_max, weights]
    return np.ascontiguousarray(np.concatenate(parts))


@njit(cache=True, nogil=True)
def _unpack(P):
    # Slices of a contiguous vector are contiguous views in numba: nothing is copied.
    n = int(P[0])
    k = int(P[1])
    i = HEADER
    kp = P[i:i + 3]
    kd = P[i + 3:i + 6]
    ki = P[i + 6:i + 9]
    kR = P[i + 9:i + 12]
    kw = P[i + 12:i + 15]
    i += 15
    J = P[i:i + 9].reshape((3, 3))
    Jinv = P[i + 9:i + 18].reshape((3, 3))
    i += 18
    A = P[i:i + 6 * n].reshape((6, n))
    i += 6 * n
    Apinv = P[i:i + 6 * n].reshape((n, 6))
    i += 6 * n
    N = P[i:i + n * k].reshape((n, k))
    i += n * k
    lb = P[i:i + n]
    ub = P[i + n:i + 2 * n]
    W = P[i + 2 * n:i + 3 * n]
    return n, k, kp, kd, ki, kR, kw, J, Jinv, A, Apinv, N, lb, ub, W


@njit(cache=True, nogil=True)
def _split(x, n):
    """Views of the parts of a state (not to be written to)."""
    return x[0:3], x[3:6], x[6:15].reshape((3, 3)), x[15:18], x[18:21], x[21:21 + n]


@njit(cache=True, nogil=True)
def _split_stage(s):
    return s[0:3], s[3:6], s[6:9], s[9:18].reshape((3, 3)), s[18:21], s[21:24]


@njit(cache=True, nogil=True)
def closed_loop_step(x, X, s, P):
    """One prediction step. Returns (x_next (nx,), u_cmd (n,), u_act_next (n,), wrench_body (6,))."""
    n, k, kp, kd, ki, kR, kw, J, Jinv, A, Apinv, N, lb, ub, W = _unpack(P)
    mass, gravity, dt = P[2], P[3], P[4]
    alpha_r, alpha_f, smoothing = P[5], P[6], P[7]
    p, v, R, w, e_int, u_act = _split(x, n)
    p_r, v_r, a_r, R_r, w_r, dw_r = _split_stage(s)
    f_w, e_int_next = position_force(p, v, e_int, p_r, v_r, a_r, mass, gravity, kp, kd, ki, P[8], P[9], dt)
    tau = attitude_torque(R, w, R_r, w_r, dw_r, J, kR, kw)
    wrench_req = body_wrench_request(R, f_w, tau)
    u_cmd = nominal_allocation(wrench_req, Apinv) + mv(N, X)
    if smoothing > 0.0:
        u_act_next = motor_step_smooth(u_act, u_cmd, alpha_r, alpha_f, smoothing)
    else:
        u_act_next = motor_step(u_act, u_cmd, alpha_r, alpha_f)
    p_n, v_n, R_n, w_n = rigid_body_step(p, v, R, w, mv(A, u_act_next), mass, J, Jinv, gravity, dt, 1)
    x_next = np.empty_like(x)
    x_next[0:3] = p_n
    x_next[3:6] = v_n
    x_next[6:15] = R_n.ravel()
    x_next[15:18] = w_n
    x_next[18:21] = e_int_next
    x_next[21:21 + n] = u_act_next
    return x_next, u_cmd, u_act_next, wrench_req


def _stage(x, u, k, s, P, c_out):
    n = int(P[0])
    x_next, u_cmd, u_act_next, _ = closed_loop_step(x, u, s, P)
    end = P.shape[0]
    weights = P[end - n:]
    cost = 0.0
    for i in range(n):
        delta = u_act_next[i] - x[21 + i]
        cost += weights[i] * delta * delta
        c_out[i] = P[end - 3 * n + i] - u_cmd[i]          # u_min - u_cmd <= 0
        c_out[n + i] = u_cmd[i] - P[end - 2 * n + i]      # u_cmd - u_max <= 0
    if P[10] > 0.0:
        A = P[HEADER + 33:HEADER + 33 + 6 * n].reshape((6, n))
        miss = mv(A, u_cmd - u_act_next)
        cost += P[10] * (miss @ miss)
    return x_next, cost


def _derivatives(x, u, k, s, P, fx, fu, lx, lu, lxx, luu, lux, cx, cu):
    n, nk, kp, kd, ki, kR, kw, J, Jinv, A, Apinv, N, lb, ub, W = _unpack(P)
    mass, gravity, dt = P[2], P[3], P[4]
    alpha_r, alpha_f, smoothing, rho = P[5], P[6], P[7], P[10]
    ndx = 15 + n
    p, v, R, w, e_int, u_act = _split(x, n)
    p_r, v_r, a_r, R_r, w_r, dw_r = _split_stage(s)
    x_next, u_cmd, u_act_next, wrench_req = closed_loop_step(x, u, s, P)
    # Controller: d f_w and d tau (3, ndx); d e_int+ (3, ndx).
    df_dp, df_dv, df_di, di_dp = position_force_jacobian(p, v, p_r, v_r, kp, kd, ki, P[8], P[9], dt)
    dtau_dth, dtau_dw = attitude_torque_jacobian(R, w, R_r, w_r, dw_r, J, kR, kw)
    f_b = wrench_req[:3]
    dfb = np.zeros((3, ndx))            # f_b = R^T f_w
    dfb[:, 0:3] = mtm(R, df_dp)
    dfb[:, 3:6] = mtm(R, df_dv)
    dfb[:, 6:9] = np.array([[0.0, -f_b[2], f_b[1]], [f_b[2], 0.0, -f_b[0]], [-f_b[1], f_b[0], 0.0]])
    dfb[:, 12:15] = mtm(R, df_di)
    dtau = np.zeros((3, ndx))
    dtau[:, 6:9] = dtau_dth
    dtau[:, 9:12] = dtau_dw
    du0 = mm(Apinv[:, 0:3], dfb) + mm(Apinv[:, 3:6], dtau)   # (n, ndx)
    # Motor: e = u_cmd - u_act; u_act+ = u_act + g(e).
    gp = motor_step_jacobian(u_act, u_cmd, alpha_r, alpha_f, smoothing)
    de_dx = du0.copy()
    for i in range(n):
        de_dx[i, 15 + i] -= 1.0
    dua_dx = gp.reshape(-1, 1) * de_dx
    for i in range(n):
        dua_dx[i, 15 + i] += 1.0
    dua_du = gp.reshape(-1, 1) * N
    dW_dx = mm(A, dua_dx)
    dW_du = mm(A, dua_du)
    # Rigid body.
    Jrb = rigid_body_step_jacobian(p, v, R, w, mv(A, u_act_next), mass, J, Jinv, gravity, dt)
    fx[:, :] = 0.0
    fx[0:12, 0:12] = Jrb[:, 0:12]
    fx[0:12, :] += mm(Jrb[:, 12:18], dW_dx)
    fu[:, :] = 0.0
    fu[0:12, :] = mm(Jrb[:, 12:18], dW_du)
    fx[12:15, 0:3] = di_dp
    for i in range(3):
        fx[12 + i, 12 + i] = 1.0
    fx[15:15 + n, :] = dua_dx
    fu[15:15 + n, :] = dua_du
    # Cost (Gauss-Newton): r1 = u_act+ - u_act = g(e), dr1 = g' de; r2 = A (u_cmd - u_act+) = A (e - g(e)).
    delta = u_act_next - u_act
    dr1_dx = gp.reshape(-1, 1) * de_dx
    dr1_du = dua_du
    Wr = W.reshape(-1, 1)
    lx[:] = 2.0 * mtv(dr1_dx, W * delta)
    lu[:] = 2.0 * mtv(dr1_du, W * delta)
    lxx[:, :] = 2.0 * mtm(dr1_dx, Wr * dr1_dx)
    luu[:, :] = 2.0 * mtm(dr1_du, Wr * dr1_du)
    lux[:, :] = 2.0 * mtm(dr1_du, Wr * dr1_dx)
    if rho > 0.0:
        miss = mv(A, u_cmd - u_act_next)
        one_minus = (1.0 - gp).reshape(-1, 1)
        dr2_dx = mm(A, one_minus * de_dx)
        dr2_du = mm(A, one_minus * N)
        lx[:] += 2.0 * rho * mtv(dr2_dx, miss)
        lu[:] += 2.0 * rho * mtv(dr2_du, miss)
        lxx[:, :] += 2.0 * rho * mtm(dr2_dx, dr2_dx)
        luu[:, :] += 2.0 * rho * mtm(dr2_du, dr2_du)
        lux[:, :] += 2.0 * rho * mtm(dr2_du, dr2_dx)
    # Constraints: c = [lb - u_cmd; u_cmd - ub], du_cmd/dx = du0/dx, du_cmd/dX = N.
    cx[0:n, :] = -du0
    cx[n:2 * n, :] = du0
    cu[0:n, :] = -N
    cu[n:2 * n, :] = N


def _terminal(x, P, lx, lxx):
    lx[:] = 0.0
    lxx[:, :] = 0.0
    return 0.0


def _difference(xa, xb):
    n = xa.shape[0] - 21
    out = np.empty(15 + n)
    out[0:6] = xa[0:6] - xb[0:6]
    Ra = xa[6:15].reshape((3, 3))
    Rb = xb[6:15].reshape((3, 3))
    out[6:9] = so3_log(mtm(Rb, Ra))
    out[9:15 + n] = xa[15:21 + n] - xb[15:21 + n]
    return out


_compile = cilqr.compile_problem_function
from . import equations as _equations, jacobians as _jacobians, smallmat as _smallmat  # noqa: E402
import sys as _sys  # noqa: E402
_VERSION = cilqr.source_version(_sys.modules[__name__], _equations, _jacobians, _smallmat)
stage = _compile(_stage, cilqr.STAGE_SIG)
derivatives = _compile(_derivatives, cilqr.DERIVATIVES_SIG)
terminal = _compile(_terminal, cilqr.TERMINAL_SIG)
difference = _compile(_difference, cilqr.DIFFERENCE_SIG)


def problem(vehicle: VehicleParams) -> cilqr.Problem:
    """The RHNO problem for a vehicle (dimensions only: the data travel in pack_params)."""
    n, k = vehicle.nullspace.shape
    return cilqr.make_problem("rhno", stage, derivatives, terminal, difference, nx=21 + n, ndx=15 + n, nu=k,
                              nc=2 * n, version=_VERSION)


def pack_state(position, velocity, attitude, angular_velocity, position_integral, motor_thrust) -> np.ndarray:
    """Prediction state (nx,) from its parts (see the module docstring)."""
    return np.concatenate([position, velocity, np.asarray(attitude).ravel(), angular_velocity,
                           position_integral, motor_thrust]).astype(float)


def pack_stage(references: list[Reference]) -> np.ndarray:
    """Stage rows (T, 24) from a list of references."""
    out = np.empty((len(references), STAGE_SIZE))
    for i, r in enumerate(references):
        out[i, 0:3] = r.position
        out[i, 3:6] = r.velocity
        out[i, 6:9] = r.acceleration
        out[i, 9:18] = r.attitude.ravel()
        out[i, 18:21] = r.angular_velocity
        out[i, 21:24] = r.angular_acceleration
    return out


@njit(cache=True, nogil=True)
def simulate(x0, U, S, P):
    """Roll the prediction model over U (T, k): states (T+1, nx), u_cmd (T, n)."""
    T = U.shape[0]
    n = int(P[0])
    X = np.empty((T + 1, x0.shape[0]))
    Ucmd = np.empty((T, n))
    X[0] = x0
    for t in range(T):
        X[t + 1], Ucmd[t], _, _ = closed_loop_step(X[t], U[t], S[t], P)
    return X, Ucmd
