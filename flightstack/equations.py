"""Every equation of docs/design.md, section 2, written once.

These are plain functions of float64 arrays, compiled with numba, so that the 500 Hz loop (through
the stages in ``controller.py``, ``allocator.py``, ``sitl/plant.py``) and the planner's compiled
prediction model call the very same code. Nothing here holds state: every input is an argument and
every output a return value.

Conventions: SI units; world frame z up (gravity along -z); body frame of the allocation matrix;
``R`` maps body to world. Shapes are given as (rows,) or (rows, cols).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .smallmat import mm, mtm, mtv, mv

_JIT = dict(cache=True, nogil=True, fastmath=False)


# --------------------------------------------------------------------------------------------
# SO(3) helpers
# --------------------------------------------------------------------------------------------
@njit(**_JIT)
def hat(w: np.ndarray) -> np.ndarray:
    """Skew matrix of w (3,): hat(w) @ x == cross(w, x). Returns (3, 3)."""
    out = np.zeros((3, 3))
    out[0, 1] = -w[2]
    out[0, 2] = w[1]
    out[1, 0] = w[2]
    out[1, 2] = -w[0]
    out[2, 0] = -w[1]
    out[2, 1] = w[0]
    return out


@njit(**_JIT)
def vee(m: np.ndarray) -> np.ndarray:
    """Inverse of hat for a skew matrix m (3, 3). Returns (3,)."""
    out = np.empty(3)
    out[0] = m[2, 1]
    out[1] = m[0, 2]
    out[2] = m[1, 0]
    return out


@njit(**_JIT)
def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of two (3,) vectors."""
    out = np.empty(3)
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]
    return out


@njit(**_JIT)
def so3_exp(phi: np.ndarray) -> np.ndarray:
    """Exponential map: rotation vector phi (3,) [rad] -> rotation matrix (3, 3) (Rodrigues).

    R = I + a K + b K^2, K = hat(phi) (``identity_plus_hat``; the planner calls this 300 times per
    rollout, so it allocates nothing but the result).
    """
    x, y, z = phi[0], phi[1], phi[2]
    theta2 = x * x + y * y + z * z
    if theta2 < 1e-12:
        # Taylor terms keep full precision near zero, where sin(t)/t and (1-cos t)/t^2 cancel.
        a = 1.0 - theta2 / 6.0
        b = 0.5 - theta2 / 24.0
    else:
        theta = np.sqrt(theta2)
        a = np.sin(theta) / theta
        b = (1.0 - np.cos(theta)) / theta2
    return identity_plus_hat(phi, a, b)


@njit(**_JIT)
def identity_plus_hat(phi, a, b):
    """I + a K + b K^2 (3, 3) with K = hat(phi), written out with K^2 = phi phi^T - |phi|^2 I so that
    the only allocation is the result. so3_exp and the SO(3) Jacobians are of this form."""
    x, y, z = phi[0], phi[1], phi[2]
    theta2 = x * x + y * y + z * z
    out = np.empty((3, 3))
    d = 1.0 - b * theta2
    out[0, 0] = d + b * x * x
    out[1, 1] = d + b * y * y
    out[2, 2] = d + b * z * z
    bxy, bxz, byz = b * x * y, b * x * z, b * y * z
    out[0, 1] = bxy - a * z
    out[1, 0] = bxy + a * z
    out[0, 2] = bxz + a * y
    out[2, 0] = bxz - a * y
    out[1, 2] = byz - a * x
    out[2, 1] = byz + a * x
    return out


@njit(**_JIT)
def so3_log(R: np.ndarray) -> np.ndarray:
    """Logarithm map: rotation matrix (3, 3) -> rotation vector (3,) [rad], angle in [0, pi]."""
    c = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    c = min(1.0, max(-1.0, c))
    theta = np.arccos(c)
    w = np.empty(3)
    w[0] = R[2, 1] - R[1, 2]
    w[1] = R[0, 2] - R[2, 0]
    w[2] = R[1, 0] - R[0, 1]
    if theta < 1e-6:
        return 0.5 * w
    if np.pi - theta < 1e-4:
        # Near pi the antisymmetric part vanishes; take the axis from the symmetric part.
        B = 0.5 * (R + np.eye(3))
        i = 0
        for j in range(1, 3):
            if B[j, j] > B[i, i]:
                i = j
        axis = B[:, i] / np.sqrt(max(B[i, i], 1e-300))
        if axis[0] * w[0] + axis[1] * w[1] + axis[2] * w[2] < 0.0:
            axis = -axis
        return theta * axis
    return theta / (2.0 * np.sin(theta)) * w


# --------------------------------------------------------------------------------------------
# Controller (paper Sec. III-B, with the consistent attitude law of docs/design.md, section 2.2)
# --------------------------------------------------------------------------------------------
@njit(**_JIT)
def saturate(x: np.ndarray, limit: float) -> np.ndarray:
    """Component-wise magnitude saturation of x to [-limit, limit]."""
    out = np.empty_like(x)
    for i in range(x.shape[0]):
        out[i] = min(limit, max(-limit, x[i]))
    return out


@njit(**_JIT)
def position_force(p, v, e_int, p_ref, v_ref, a_ref, mass, gravity, k_p, k_d, k_i,
                   position_error_max, velocity_error_max, dt):
    """Desired world-frame force of the position PID.

    e_p = sat(p_ref - p), e_v = sat(v_ref - v), e_int+ = e_int + e_p dt,
    f_w* = m (a_ref + g e3) + K_p e_p + K_d e_v + K_i e_int+.

    Inputs: p, v, p_ref, v_ref, a_ref (3,) [m, m/s, m/s^2]; e_int (3,) [m s] integrator state;
    mass [kg]; gravity [m/s^2]; k_p, k_d, k_i (3,) diagonal gains; saturations [m], [m/s]; dt [s].
    Returns (f_world (3,) [N], e_int_next (3,) [m s]). The updated integrator enters the force, so
    the current error acts at once.
    """
    f = np.empty(3)
    e_int_next = np.empty(3)
    for i in range(3):
        e_p = min(position_error_max, max(-position_error_max, p_ref[i] - p[i]))
        e_v = min(velocity_error_max, max(-velocity_error_max, v_ref[i] - v[i]))
        e_int_next[i] = e_int[i] + e_p * dt
        f[i] = mass * a_ref[i] + k_p[i] * e_p + k_d[i] * e_v + k_i[i] * e_int_next[i]
    f[2] += mass * gravity
    return f, e_int_next


@njit(**_JIT)
def attitude_torque(R, w, R_ref, w_ref, dw_ref, inertia, k_R, k_w):
    """Desired body torque of the geometric attitude law (Lee, Leok, McClamroch 2010).

    e_R = 1/2 (R_ref^T R - R^T R_ref)^vee, w_d = R^T R_ref w_ref, e_w = w - w_d,
    tau_b* = -K_R e_R - K_w e_w + w x (J w) - J (hat(w) w_d - R^T R_ref dw_ref).

    The paper prints this law with mixed signs (docs/design.md, section 2.2); this is the consistent one.
    Inputs: R, R_ref (3, 3); w, w_ref, dw_ref (3,) body rates [rad/s, rad/s^2] (w_ref, dw_ref in
    the reference body frame); inertia (3, 3) [kg m^2]; k_R, k_w (3,) diagonal gains.
    Returns tau_body (3,) [N m]. Written with scalar temporaries: the loop and the planner's
    prediction call it every step, and numba does not elide the small arrays of vector expressions.
    """
    Q = mtm(R, R_ref)                                  # R^T R_ref
    e_R0 = 0.5 * (Q[1, 2] - Q[2, 1])                   # 1/2 (Q^T - Q)^vee
    e_R1 = 0.5 * (Q[2, 0] - Q[0, 2])
    e_R2 = 0.5 * (Q[0, 1] - Q[1, 0])
    wd = np.empty(3)
    y = np.empty(3)                                    # R^T R_ref dw_ref
    for i in range(3):
        wd[i] = Q[i, 0] * w_ref[0] + Q[i, 1] * w_ref[1] + Q[i, 2] * w_ref[2]
        y[i] = Q[i, 0] * dw_ref[0] + Q[i, 1] * dw_ref[1] + Q[i, 2] * dw_ref[2]
    # z = w x w_d - y ; Jw = J w
    z0 = w[1] * wd[2] - w[2] * wd[1] - y[0]
    z1 = w[2] * wd[0] - w[0] * wd[2] - y[1]
    z2 = w[0] * wd[1] - w[1] * wd[0] - y[2]
    Jw0 = inertia[0, 0] * w[0] + inertia[0, 1] * w[1] + inertia[0, 2] * w[2]
    Jw1 = inertia[1, 0] * w[0] + inertia[1, 1] * w[1] + inertia[1, 2] * w[2]
    Jw2 = inertia[2, 0] * w[0] + inertia[2, 1] * w[1] + inertia[2, 2] * w[2]
    gyro0 = w[1] * Jw2 - w[2] * Jw1
    gyro1 = w[2] * Jw0 - w[0] * Jw2
    gyro2 = w[0] * Jw1 - w[1] * Jw0
    out = np.empty(3)
    e_R = (e_R0, e_R1, e_R2)
    gyro = (gyro0, gyro1, gyro2)
    for i in range(3):
        feedforward = inertia[i, 0] * z0 + inertia[i, 1] * z1 + inertia[i, 2] * z2
        out[i] = -k_R[i] * e_R[i] - k_w[i] * (w[i] - wd[i]) + gyro[i] - feedforward
    return out


# --------------------------------------------------------------------------------------------
# Allocation (docs/design.md, section 2.3: the full pseudo-inverse, not the paper's block pseudo-inverses)
# --------------------------------------------------------------------------------------------
@njit(**_JIT)
def body_wrench_request(R, f_world, tau_body):
    """Requested body wrench [R^T f_w*; tau_b*] (6,) [N, N m] from the controller's outputs."""
    out = np.empty(6)
    out[:3] = mtv(R, f_world)
    out[3:] = tau_body
    return out


@njit(**_JIT)
def nominal_allocation(wrench_body, allocation_pinv):
    """u0 = A^+ [f_b; tau_b]: minimum-norm thrusts (n,) [N] that make the body wrench (6,) exactly.

    allocation_pinv is A^+ (n, 6). u0 may be negative or above the bounds; the nullspace QP fixes it.
    """
    return mv(allocation_pinv, wrench_body)


# --------------------------------------------------------------------------------------------
# Motors (paper Sec. II-B): asymmetric first order, discretized with per-direction gains alpha
# --------------------------------------------------------------------------------------------
@njit(**_JIT)
def motor_step(u_act_prev, u_cmd, alpha_rise, alpha_fall):
    """u_act,k = u_act,k-1 + alpha(e) e, e = u_cmd,k - u_act,k-1; alpha_rise if e >= 0 else alpha_fall.

    Inputs (n,) [N]; alpha = dt/tau (Euler, the paper's) or 1 - exp(-dt/tau) (exact), chosen by the
    vehicle file. Returns u_act,k (n,) [N].
    """
    out = np.empty_like(u_act_prev)
    for i in range(u_act_prev.shape[0]):
        e = u_cmd[i] - u_act_prev[i]
        out[i] = u_act_prev[i] + (alpha_rise if e >= 0.0 else alpha_fall) * e
    return out


@njit(**_JIT)
def motor_gain_smooth(e, alpha_rise, alpha_fall, smoothing):
    """Smoothed per-direction gain alpha(e) = a_f + (a_r - a_f) sigmoid(e / eps), and d alpha/de.

    For the planner's prediction model only (docs/design.md, section 2.4): the exact model's kink at e = 0,
    where every motor sits at steady state, stalls iLQR's line search. The sigmoid blend of the two
    gains, u+ = u + alpha(e) e, is smooth, tends to the exact model for |e| >> eps, and, unlike the
    softplus form u + a_f e + (a_r - a_f) eps log(1 + exp(e / eps)), leaves a motor at rest
    (e = 0) exactly at rest instead of biasing it by (a_r - a_f) eps log 2 per step.
    Inputs: e [N], gains [-], smoothing eps [N] > 0. Returns (alpha, d alpha / de [1/N]).
    """
    z = e / smoothing
    if z >= 0.0:
        ez = np.exp(-z)
        sig = 1.0 / (1.0 + ez)
    else:
        ez = np.exp(z)
        sig = ez / (1.0 + ez)
    alpha = alpha_fall + (alpha_rise - alpha_fall) * sig
    return alpha, (alpha_rise - alpha_fall) * sig * (1.0 - sig) / smoothing


@njit(**_JIT)
def motor_step_smooth(u_act_prev, u_cmd, alpha_rise, alpha_fall, smoothing):
    """The motor model with the smoothed gain of ``motor_gain_smooth`` (planner only); (n,) [N]."""
    out = np.empty_like(u_act_prev)
    for i in range(u_act_prev.shape[0]):
        e = u_cmd[i] - u_act_prev[i]
        alpha, _ = motor_gain_smooth(e, alpha_rise, alpha_fall, smoothing)
        out[i] = u_act_prev[i] + alpha * e
    return out


# --------------------------------------------------------------------------------------------
# Rigid body (paper eqs. 1-2) on SO(3)
# --------------------------------------------------------------------------------------------
@njit(**_JIT)
def heun_rates(w, tau_b, inertia, inertia_inv, h):
    """w+ of Heun's method for J dw/dt = tau - w x (J w) over h (scalar temporaries, one allocation)."""
    w_next = np.empty(3)
    wdot1 = np.empty(3)
    r = np.empty(3)
    for stage in range(2):
        src = w if stage == 0 else w_next
        Jw0 = inertia[0, 0] * src[0] + inertia[0, 1] * src[1] + inertia[0, 2] * src[2]
        Jw1 = inertia[1, 0] * src[0] + inertia[1, 1] * src[1] + inertia[1, 2] * src[2]
        Jw2 = inertia[2, 0] * src[0] + inertia[2, 1] * src[1] + inertia[2, 2] * src[2]
        r[0] = tau_b[0] - (src[1] * Jw2 - src[2] * Jw1)
        r[1] = tau_b[1] - (src[2] * Jw0 - src[0] * Jw2)
        r[2] = tau_b[2] - (src[0] * Jw1 - src[1] * Jw0)
        if stage == 0:
            for i in range(3):
                wdot1[i] = inertia_inv[i, 0] * r[0] + inertia_inv[i, 1] * r[1] + inertia_inv[i, 2] * r[2]
                w_next[i] = w[i] + h * wdot1[i]            # the predictor
        else:
            for i in range(3):
                wdot2 = inertia_inv[i, 0] * r[0] + inertia_inv[i, 1] * r[1] + inertia_inv[i, 2] * r[2]
                w_next[i] = w[i] + 0.5 * h * (wdot1[i] + wdot2)
    return w_next


@njit(**_JIT)
def rigid_body_step(p, v, R, w, wrench_body, mass, inertia, inertia_inv, gravity, dt, substeps):
    """Advance the rigid body by dt [s] under a body wrench held constant over the step.

    m dv/dt = -m g e3 + R f_B;  J dw/dt = -w x (J w) + tau_B;  dR/dt = R hat(w).

    Each of the ``substeps`` sub-steps of h = dt/substeps: translation exact for the force held over
    the sub-step; w by Heun's method (second order, so torque-free energy drift is O(h^2));
    R <- R Exp(h (w + w+)/2), which stays on SO(3) by construction.
    Inputs: p, v (3,) world [m, m/s]; R (3, 3); w (3,) body [rad/s]; wrench_body (6,) [N, N m];
    mass [kg]; inertia, inertia_inv (3, 3); gravity [m/s^2]; substeps >= 1.
    Returns (p, v, R, w) after the step.
    """
    h = dt / substeps
    tau_b = wrench_body[3:]
    p = p.copy()
    v = v.copy()
    R = R.copy()
    w = w.copy()
    phi = np.empty(3)
    for _ in range(substeps):
        for i in range(3):
            a = (R[i, 0] * wrench_body[0] + R[i, 1] * wrench_body[1] + R[i, 2] * wrench_body[2]) / mass
            if i == 2:
                a -= gravity
            p[i] += v[i] * h + 0.5 * h * h * a
            v[i] += a * h
        w_next = heun_rates(w, tau_b, inertia, inertia_inv, h)
        for i in range(3):
            phi[i] = 0.5 * h * (w[i] + w_next[i])
        R = mm(R, so3_exp(phi))
        w = w_next
    return p, v, R, w


@njit(**_JIT)
def implied_body_wrench(v_prev, v, R_prev, w_prev, w, mass, inertia, gravity, dt):
    """The body wrench (6,) [N, N m] that moved the rigid body from (v_prev, R_prev, w_prev) to
    (v, w) over one step dt: the inverse of ``rigid_body_step`` (one sub-step).

    Force: exact for the translation step, f_B = R_prev^T m ((v - v_prev) / dt + g e3).
    Torque: Heun's step inverted with the predictor's rate replaced by w (error O(dt^2) of the
    gyroscopic term), tau_B = J (w - w_prev) / dt + ((w_prev x J w_prev) + (w x J w)) / 2.
    The motor-failure detector compares it with the wrench the motor observer says was made.
    """
    out = np.empty(6)
    a = np.empty(3)
    for i in range(3):
        a[i] = mass * (v[i] - v_prev[i]) / dt
    a[2] += mass * gravity
    for i in range(3):
        out[i] = R_prev[0, i] * a[0] + R_prev[1, i] * a[1] + R_prev[2, i] * a[2]
    Jw0 = mv(inertia, w_prev)
    Jw1 = mv(inertia, w)
    g0 = cross(w_prev, Jw0)
    g1 = cross(w, Jw1)
    for i in range(3):
        acc = 0.0
        for j in range(3):
            acc += inertia[i, j] * (w[j] - w_prev[j]) / dt
        out[3 + i] = acc + 0.5 * (g0[i] + g1[i])
    return out
