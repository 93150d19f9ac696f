"""Analytic Jacobians of the equations in ``equations.py``, one function per equation.

Attitude perturbations are right (body-frame) perturbations, R = R_bar Exp(dtheta), matching the
planner's tangent-space state. Each function is checked against finite differences of its equation
in ``tests/test_jacobians.py``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .equations import cross, hat, motor_gain_smooth, so3_exp
from .smallmat import mm, mtm, mv

_JIT = dict(cache=True, nogil=True)


@njit(**_JIT)
def so3_right_jacobian(phi):
    """J_r(phi) (3, 3): Exp(phi + dphi) ~= Exp(phi) Exp(J_r(phi) dphi)."""
    theta2 = phi @ phi
    K = hat(phi)
    if theta2 < 1e-10:
        return np.eye(3) - 0.5 * K + mm(K, K) / 6.0
    theta = np.sqrt(theta2)
    a = (1.0 - np.cos(theta)) / theta2
    b = (theta - np.sin(theta)) / (theta2 * theta)
    return np.eye(3) - a * K + b * mm(K, K)


@njit(**_JIT)
def position_force_jacobian(p, v, p_ref, v_ref, k_p, k_d, k_i, position_error_max, velocity_error_max, dt):
    """Partials of ``position_force``: (df/dp, df/dv, df/de_int, de_int_next/dp), each (3, 3).

    de_int_next/de_int is the identity. A saturated error component has zero derivative.
    """
    df_dp = np.zeros((3, 3))
    df_dv = np.zeros((3, 3))
    df_di = np.zeros((3, 3))
    di_dp = np.zeros((3, 3))
    for i in range(3):
        sp = 1.0 if abs(p_ref[i] - p[i]) < position_error_max else 0.0
        sv = 1.0 if abs(v_ref[i] - v[i]) < velocity_error_max else 0.0
        df_dp[i, i] = -(k_p[i] + k_i[i] * dt) * sp
        df_dv[i, i] = -k_d[i] * sv
        df_di[i, i] = k_i[i]
        di_dp[i, i] = -dt * sp
    return df_dp, df_dv, df_di, di_dp


@njit(**_JIT)
def attitude_torque_jacobian(R, w, R_ref, w_ref, dw_ref, inertia, k_R, k_w):
    """Partials of ``attitude_torque``: (dtau/dtheta, dtau/dw), each (3, 3).

    With Q = R_ref^T R: de_R/dtheta = 1/2 (tr(Q) I - Q^T); dw_d/dtheta = hat(w_d);
    d(R^T R_ref dw_ref)/dtheta = hat(R^T R_ref dw_ref).
    """
    Q = mtm(R_ref, R)
    Rt_Rr = Q.T
    w_d = mv(Rt_Rr, w_ref)
    y = mv(Rt_Rr, dw_ref)
    deR = 0.5 * (np.trace(Q) * np.eye(3) - Q.T)
    Hwd = hat(w_d)
    Hw = hat(w)
    dtau_dth = -(k_R.reshape(3, 1) * deR) + k_w.reshape(3, 1) * Hwd - mm(inertia, mm(Hw, Hwd)) + mm(inertia, hat(y))
    dtau_dw = -np.diag(k_w) + mm(Hw, inertia) - hat(mv(inertia, w)) + mm(inertia, Hwd)
    return dtau_dth, dtau_dw


@njit(**_JIT)
def motor_step_jacobian(u_act_prev, u_cmd, alpha_rise, alpha_fall, smoothing):
    """d u_act,k / d u_cmd,k (n,) of ``motor_step`` (smoothing = 0) or ``motor_step_smooth``.

    The model is u+ = u + g(e), e = u_cmd - u; this returns g'(e). d u+/d u_prev is 1 - g'(e).
    The exact model's derivative at the kink e = 0 is taken from the rise side, as motor_step does.
    """
    n = u_act_prev.shape[0]
    gp = np.empty(n)
    for i in range(n):
        e = u_cmd[i] - u_act_prev[i]
        if smoothing > 0.0:
            alpha, dalpha = motor_gain_smooth(e, alpha_rise, alpha_fall, smoothing)
            gp[i] = alpha + dalpha * e
        else:
            gp[i] = alpha_rise if e >= 0.0 else alpha_fall
    return gp


@njit(**_JIT)
def rigid_body_step_jacobian(p, v, R, w, wrench_body, mass, inertia, inertia_inv, gravity, dt):
    """Jacobian (12, 18) of one ``rigid_body_step`` (substeps = 1).

    Rows: d[p+, v+, theta+, w+]; columns: d[p, v, theta, w, f_B, tau_B] (theta: right perturbation).
    """
    h = dt
    f_b = wrench_body[:3]
    tau_b = wrench_body[3:]
    out = np.zeros((12, 18))
    # Translation: a = R f_B / m - g e3; p+ = p + h v + h^2/2 a; v+ = v + h a.
    da_dth = -mm(R, hat(f_b)) / mass
    da_df = R / mass
    for i in range(3):
        out[i, i] = 1.0
        out[i, 3 + i] = h
        out[3 + i, 3 + i] = 1.0
    out[0:3, 6:9] = 0.5 * h * h * da_dth
    out[0:3, 12:15] = 0.5 * h * h * da_df
    out[3:6, 6:9] = h * da_dth
    out[3:6, 12:15] = h * da_df
    # Rotation, Heun: g(w) = J^-1 (tau - w x J w), G(w) = dg/dw = -J^-1 (hat(w) J - hat(J w)).
    G0 = -mm(inertia_inv, mm(hat(w), inertia) - hat(mv(inertia, w)))
    wdot0 = mv(inertia_inv, tau_b - cross(w, mv(inertia, w)))
    w1 = w + h * wdot0
    G1 = -mm(inertia_inv, mm(hat(w1), inertia) - hat(mv(inertia, w1)))
    dw1_dw = np.eye(3) + h * G0
    dw1_dt = h * inertia_inv
    dwn_dw = np.eye(3) + 0.5 * h * (G0 + mm(G1, dw1_dw))
    dwn_dt = 0.5 * h * (inertia_inv + mm(G1, dw1_dt) + inertia_inv)
    w_next = w + 0.5 * h * (wdot0 + mv(inertia_inv, tau_b - cross(w1, mv(inertia, w1))))
    out[9:12, 9:12] = dwn_dw
    out[9:12, 15:18] = dwn_dt
    # R+ = R Exp(phi), phi = h/2 (w + w+): dtheta+ = Exp(phi)^T dtheta + J_r(phi) dphi.
    phi = 0.5 * h * (w + w_next)
    Jr = so3_right_jacobian(phi)
    out[6:9, 6:9] = so3_exp(phi).T
    out[6:9, 9:12] = mm(Jr, 0.5 * h * (np.eye(3) + dwn_dw))
    out[6:9, 15:18] = mm(Jr, 0.5 * h * dwn_dt)
    return out
