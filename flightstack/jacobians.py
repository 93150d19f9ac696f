"""Analytic Jacobians of the equations in ``equations.py``, one function per equation.

Attitude perturbations are right (body-frame) perturbations, R = R_bar Exp(dtheta), matching the
planner's tangent-space state. Each function is checked against finite differences of its equation
in ``tests/test_jacobians.py``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .equations import hat, heun_rates, identity_plus_hat, motor_gain_smooth, so3_exp
from .smallmat import mm, mtm, mtv, mv

_JIT = dict(cache=True, nogil=True)


@njit(**_JIT)
def so3_right_jacobian(phi):
    """J_r(phi) (3, 3): Exp(phi + dphi) ~= Exp(phi) Exp(J_r(phi) dphi).

    J_r = I - a K + b K^2 with K = hat(phi) (``equations.identity_plus_hat``).
    """
    x, y, z = phi[0], phi[1], phi[2]
    theta2 = x * x + y * y + z * z
    if theta2 < 1e-10:
        a = 0.5
        b = 1.0 / 6.0
    else:
        theta = np.sqrt(theta2)
        a = (1.0 - np.cos(theta)) / theta2
        b = (theta - np.sin(theta)) / (theta2 * theta)
    return identity_plus_hat(phi, -a, b)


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
    d(R^T R_ref dw_ref)/dtheta = hat(R^T R_ref dw_ref). So
    dtau/dtheta = -K_R de_R + K_w hat(w_d) + J (hat(y) - hat(w) hat(w_d)), y = R^T R_ref dw_ref;
    dtau/dw = -K_w + hat(w) J - hat(J w) + J hat(w_d).
    """
    Q = mtm(R_ref, R)
    w_d = mtv(Q, w_ref)             # Q^T w_ref = R^T R_ref w_ref
    y = mtv(Q, dw_ref)
    trace = Q[0, 0] + Q[1, 1] + Q[2, 2]
    Hwd = hat(w_d)
    # M = hat(y) - hat(w) hat(w_d) = hat(y) - (w_d w^T - (w . w_d) I)
    wwd = w[0] * w_d[0] + w[1] * w_d[1] + w[2] * w_d[2]
    M = hat(y)
    # dW = hat(w_d) J - hat(J w) enters dtau/dw with hat(w) J in front
    for i in range(3):
        for j in range(3):
            M[i, j] -= w_d[i] * w[j]
        M[i, i] += wwd
    dtau_dth = mm(inertia, M)
    dtau_dw = mm(inertia, Hwd)
    Jw = mv(inertia, w)
    HJw = hat(Jw)
    for i in range(3):
        for j in range(3):
            deR = 0.5 * ((trace if i == j else 0.0) - Q[j, i])
            dtau_dth[i, j] += -k_R[i] * deR + k_w[i] * Hwd[i, j]
            # (hat(w) J)[i, j] = (w x J[:, j])_i
            i1, i2 = (i + 1) % 3, (i + 2) % 3
            hwJ = w[i1] * inertia[i2, j] - w[i2] * inertia[i1, j]
            dtau_dw[i, j] += hwJ - HJw[i, j]
        dtau_dw[i, i] -= k_w[i]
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
def _gyro_rate_jacobian(w, inertia, inertia_inv):
    """G(w) = d/dw [J^-1 (tau - w x J w)] = -J^-1 (hat(w) J - hat(J w)) (3, 3)."""
    Jw = mv(inertia, w)
    M = np.empty((3, 3))
    for i in range(3):
        i1, i2 = (i + 1) % 3, (i + 2) % 3
        for j in range(3):
            M[i, j] = w[i1] * inertia[i2, j] - w[i2] * inertia[i1, j]     # (hat(w) J)[i, j]
    M[0, 1] += Jw[2]      # - hat(J w)
    M[0, 2] -= Jw[1]
    M[1, 0] -= Jw[2]
    M[1, 2] += Jw[0]
    M[2, 0] += Jw[1]
    M[2, 1] -= Jw[0]
    G = mm(inertia_inv, M)
    for i in range(3):
        for j in range(3):
            G[i, j] = -G[i, j]
    return G


@njit(**_JIT)
def rigid_body_step_jacobian(p, v, R, w, wrench_body, mass, inertia, inertia_inv, gravity, dt):
    """Jacobian (12, 18) of one ``rigid_body_step`` (substeps = 1).

    Rows: d[p+, v+, theta+, w+]; columns: d[p, v, theta, w, f_B, tau_B] (theta: right perturbation).
    """
    h = dt
    f0, f1, f2 = wrench_body[0], wrench_body[1], wrench_body[2]
    tau_b = wrench_body[3:]
    out = np.zeros((12, 18))
    # Translation: a = R f_B / m - g e3; p+ = p + h v + h^2/2 a; v+ = v + h a;
    # da/dtheta = -R hat(f_B) / m, da/df_B = R / m.
    for i in range(3):
        out[i, i] = 1.0
        out[i, 3 + i] = h
        out[3 + i, 3 + i] = 1.0
        rh = ((R[i, 1] * f2 - R[i, 2] * f1), (R[i, 2] * f0 - R[i, 0] * f2), (R[i, 0] * f1 - R[i, 1] * f0))
        for j in range(3):
            da_dth = -rh[j] / mass
            da_df = R[i, j] / mass
            out[i, 6 + j] = 0.5 * h * h * da_dth
            out[i, 12 + j] = 0.5 * h * h * da_df
            out[3 + i, 6 + j] = h * da_dth
            out[3 + i, 12 + j] = h * da_df
    # Rotation, Heun: w1 = w + h g(w), w+ = w + h/2 (g(w) + g(w1)), G = dg/dw.
    G0 = _gyro_rate_jacobian(w, inertia, inertia_inv)
    w_pred = np.empty(3)
    Jw = mv(inertia, w)
    r = np.empty(3)
    r[0] = tau_b[0] - (w[1] * Jw[2] - w[2] * Jw[1])
    r[1] = tau_b[1] - (w[2] * Jw[0] - w[0] * Jw[2])
    r[2] = tau_b[2] - (w[0] * Jw[1] - w[1] * Jw[0])
    wdot0 = mv(inertia_inv, r)
    for i in range(3):
        w_pred[i] = w[i] + h * wdot0[i]
    G1 = _gyro_rate_jacobian(w_pred, inertia, inertia_inv)
    w_next = heun_rates(w, tau_b, inertia, inertia_inv, h)
    dw1_dw = h * G0
    for i in range(3):
        dw1_dw[i, i] += 1.0
    G1_dw1 = mm(G1, dw1_dw)
    G1_Jinv = mm(G1, inertia_inv)
    # dw+/dw = I + h/2 (G0 + G1 dw1/dw); dw+/dtau = h/2 (2 J^-1 + h G1 J^-1)
    dwn_dw = np.empty((3, 3))
    dwn_dt = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            dwn_dw[i, j] = (1.0 if i == j else 0.0) + 0.5 * h * (G0[i, j] + G1_dw1[i, j])
            dwn_dt[i, j] = 0.5 * h * (2.0 * inertia_inv[i, j] + h * G1_Jinv[i, j])
            out[9 + i, 9 + j] = dwn_dw[i, j]
            out[9 + i, 15 + j] = dwn_dt[i, j]
    # R+ = R Exp(phi), phi = h/2 (w + w+): dtheta+ = Exp(phi)^T dtheta + J_r(phi) dphi.
    phi = np.empty(3)
    for i in range(3):
        phi[i] = 0.5 * h * (w[i] + w_next[i])
    Jr = so3_right_jacobian(phi)
    E = so3_exp(phi)
    for i in range(3):
        for j in range(3):
            out[6 + i, 6 + j] = E[j, i]
            s_w = 0.0
            s_t = 0.0
            for m in range(3):
                s_w += Jr[i, m] * 0.5 * h * ((1.0 if m == j else 0.0) + dwn_dw[m, j])
                s_t += Jr[i, m] * 0.5 * h * dwn_dt[m, j]
            out[6 + i, 9 + j] = s_w
            out[6 + i, 15 + j] = s_t
    return out
