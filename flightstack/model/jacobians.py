"""Analytic Jacobians of the equations in ``equations.py``, one function per equation.

Attitude perturbations are right (body-frame) perturbations, R = R_bar Exp(dtheta), matching the
planner's tangent-space state. The model's derivatives (``rhno``) call these 300 times per
linearization, so they write into arrays the caller owns (``*_into``) and allocate nothing; the
small (3, 3) temporaries they need come from a caller's scratch vector ``work``. The whole model's
derivatives are checked against finite differences in ``tests/unit/flightstack/model/test_jacobians.py``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from numpy.lib.stride_tricks import as_strided

from flightstack.model.equations import euler_rate, heun_rates_into, identity_plus_hat, identity_plus_hat_xyz_into, \
    motor_gain_smooth, mtm3, so3_exp_xyz_into
from flightstack.jit import KERNEL

_JIT = KERNEL

#: Scratch numbers ``rigid_body_step_jacobian_into`` needs in ``work``.
RIGID_BODY_JACOBIAN_WORK = 5 * 9


@njit(**_JIT, inline="always")
def _mat3(work, i):
    """The (3, 3) row-major view of work[i:i + 9] (as_strided: numba's reshape calls a runtime helper)."""
    v = work[i:i + 9]
    return as_strided(v, shape=(3, 3), strides=(3 * v.itemsize, v.itemsize))


@njit(**_JIT)
def so3_right_jacobian(phi):
    """J_r(phi) (3, 3): Exp(phi + dphi) ~= Exp(phi) Exp(J_r(phi) dphi).

    J_r = I - a K + b K^2 with K = hat(phi) (``equations.identity_plus_hat``).
    """
    x, y, z = phi[0], phi[1], phi[2]
    a, b = _right_jacobian_coefficients(x, y, z)
    return identity_plus_hat(phi, -a, b)


@njit(**_JIT, inline="always")
def _right_jacobian_coefficients(x, y, z):
    theta2 = x * x + y * y + z * z
    if theta2 < 1e-10:
        return 0.5, 1.0 / 6.0
    theta = np.sqrt(theta2)
    return (1.0 - np.cos(theta)) / theta2, (theta - np.sin(theta)) / (theta2 * theta)


@njit(**_JIT)
def so3_right_jacobian_xyz_into(out, x, y, z):
    """``so3_right_jacobian`` of phi = (x, y, z) written into out (3, 3)."""
    a, b = _right_jacobian_coefficients(x, y, z)
    identity_plus_hat_xyz_into(out, x, y, z, -a, b)


@njit(**_JIT)
def position_force_jacobian_into(out, p, v, p_ref, v_ref, k_p, k_d, k_i, position_error_max,
                                 velocity_error_max, dt):
    """Partials of ``position_force``, all diagonal: out (4, 3) holds the diagonals of df/dp,
    df/dv, df/de_int and de_int_next/dp, row by row.

    de_int_next/de_int is the identity. A saturated error component has zero derivative.
    """
    for i in range(3):
        sp = 1.0 if abs(p_ref[i] - p[i]) < position_error_max else 0.0
        sv = 1.0 if abs(v_ref[i] - v[i]) < velocity_error_max else 0.0
        out[0, i] = -(k_p[i] + k_i[i] * dt) * sp
        out[1, i] = -k_d[i] * sv
        out[2, i] = k_i[i]
        out[3, i] = -dt * sp


@njit(**_JIT)
def attitude_torque_jacobian_into(dtau_dth, dtau_dw, R, w, R_ref, w_ref, dw_ref, inertia, k_R, k_w):
    """Partials of ``attitude_torque`` written into dtau_dth and dtau_dw (3, 3).

    With Q = R_ref^T R: de_R/dtheta = 1/2 (tr(Q) I - Q^T); dw_d/dtheta = hat(w_d);
    d(R^T R_ref dw_ref)/dtheta = hat(R^T R_ref dw_ref). So
    dtau/dtheta = -K_R de_R + K_w hat(w_d) + J (hat(y) - hat(w) hat(w_d)), y = R^T R_ref dw_ref;
    dtau/dw = -K_w + hat(w) J - hat(J w) + J hat(w_d).
    """
    # Q = R_ref^T R; w_d = Q^T w_ref; y = Q^T dw_ref (all scalars)
    q00, q01, q02 = mtm3(R_ref, R, 0, 0), mtm3(R_ref, R, 0, 1), mtm3(R_ref, R, 0, 2)
    q10, q11, q12 = mtm3(R_ref, R, 1, 0), mtm3(R_ref, R, 1, 1), mtm3(R_ref, R, 1, 2)
    q20, q21, q22 = mtm3(R_ref, R, 2, 0), mtm3(R_ref, R, 2, 1), mtm3(R_ref, R, 2, 2)
    wd0 = q00 * w_ref[0] + q10 * w_ref[1] + q20 * w_ref[2]
    wd1 = q01 * w_ref[0] + q11 * w_ref[1] + q21 * w_ref[2]
    wd2 = q02 * w_ref[0] + q12 * w_ref[1] + q22 * w_ref[2]
    y0 = q00 * dw_ref[0] + q10 * dw_ref[1] + q20 * dw_ref[2]
    y1 = q01 * dw_ref[0] + q11 * dw_ref[1] + q21 * dw_ref[2]
    y2 = q02 * dw_ref[0] + q12 * dw_ref[1] + q22 * dw_ref[2]
    trace = q00 + q11 + q22
    w_d = (wd0, wd1, wd2)
    # hat(w_d) and M = hat(y) - hat(w) hat(w_d) = hat(y) - (w_d w^T - (w . w_d) I), by rows
    wwd = w[0] * wd0 + w[1] * wd1 + w[2] * wd2
    Hwd = ((0.0, -wd2, wd1), (wd2, 0.0, -wd0), (-wd1, wd0, 0.0))
    Hy = ((0.0, -y2, y1), (y2, 0.0, -y0), (-y1, y0, 0.0))
    Q = ((q00, q01, q02), (q10, q11, q12), (q20, q21, q22))
    Jw0 = inertia[0, 0] * w[0] + inertia[0, 1] * w[1] + inertia[0, 2] * w[2]
    Jw1 = inertia[1, 0] * w[0] + inertia[1, 1] * w[1] + inertia[1, 2] * w[2]
    Jw2 = inertia[2, 0] * w[0] + inertia[2, 1] * w[1] + inertia[2, 2] * w[2]
    HJw = ((0.0, -Jw2, Jw1), (Jw2, 0.0, -Jw0), (-Jw1, Jw0, 0.0))
    for i in range(3):
        for j in range(3):
            s_th = 0.0                     # (J M)[i, j]
            s_w = 0.0                      # (J hat(w_d))[i, j]
            for m in range(3):
                M_mj = Hy[m][j] - w_d[m] * w[j] + (wwd if m == j else 0.0)
                s_th += inertia[i, m] * M_mj
                s_w += inertia[i, m] * Hwd[m][j]
            deR = 0.5 * ((trace if i == j else 0.0) - Q[j][i])
            dtau_dth[i, j] = s_th + (-k_R[i] * deR + k_w[i] * Hwd[i][j])
            # (hat(w) J)[i, j] = (w x J[:, j])_i
            i1, i2 = (i + 1) % 3, (i + 2) % 3
            hwJ = w[i1] * inertia[i2, j] - w[i2] * inertia[i1, j]
            dtau_dw[i, j] = s_w + (hwJ - HJw[i][j])
        dtau_dw[i, i] -= k_w[i]


@njit(**_JIT)
def motor_step_jacobian_into(gp, u_act_prev, u_cmd, alpha_rise, alpha_fall, smoothing):
    """d u_act,k / d u_cmd,k (n,) of ``motor_step`` (smoothing = 0) or ``motor_step_smooth``, into gp.

    The model is u+ = u + g(e), e = u_cmd - u; this returns g'(e). d u+/d u_prev is 1 - g'(e).
    The exact model's derivative at the kink e = 0 is taken from the rise side, as motor_step does.
    """
    for i in range(u_act_prev.shape[0]):
        e = u_cmd[i] - u_act_prev[i]
        if smoothing > 0.0:
            alpha, dalpha = motor_gain_smooth(e, alpha_rise, alpha_fall, smoothing)
            gp[i] = alpha + dalpha * e
        else:
            gp[i] = alpha_rise if e >= 0.0 else alpha_fall


@njit(**_JIT, inline="always")
def _gyro_rate_jacobian_into(G, w0, w1, w2, inertia, inertia_inv):
    """G(w) = d/dw [J^-1 (tau - w x J w)] = -J^-1 (hat(w) J - hat(J w)) written into G (3, 3)."""
    w = (w0, w1, w2)
    Jw0 = inertia[0, 0] * w0 + inertia[0, 1] * w1 + inertia[0, 2] * w2
    Jw1 = inertia[1, 0] * w0 + inertia[1, 1] * w1 + inertia[1, 2] * w2
    Jw2 = inertia[2, 0] * w0 + inertia[2, 1] * w1 + inertia[2, 2] * w2
    HJw = ((0.0, -Jw2, Jw1), (Jw2, 0.0, -Jw0), (-Jw1, Jw0, 0.0))
    for i in range(3):
        for j in range(3):
            s = 0.0
            for m in range(3):
                m1, m2 = (m + 1) % 3, (m + 2) % 3
                M_mj = w[m1] * inertia[m2, j] - w[m2] * inertia[m1, j] - HJw[m][j]   # hat(w) J - hat(J w)
                s += inertia_inv[i, m] * M_mj
            G[i, j] = -s


@njit(**_JIT)
def rigid_body_step_jacobian_into(out, p, v, R, w, wrench_body, mass, inertia, inertia_inv, gravity, dt, work):
    """Jacobian (12, 18) of one ``rigid_body_step`` (substeps = 1), written into out.

    Rows: d[p+, v+, theta+, w+]; columns: d[p, v, theta, w, f_B, tau_B] (theta: right perturbation).
    work: RIGID_BODY_JACOBIAN_WORK numbers of scratch.
    """
    h = dt
    f0, f1, f2 = wrench_body[0], wrench_body[1], wrench_body[2]
    tau_b = wrench_body[3:]
    out[:, :] = 0.0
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
    G0 = _mat3(work, 0)
    G1 = _mat3(work, 9)
    dw1_dw = _mat3(work, 18)
    Jr = _mat3(work, 27)
    E = _mat3(work, 36)
    w0, w1, w2 = w[0], w[1], w[2]
    _gyro_rate_jacobian_into(G0, w0, w1, w2, inertia, inertia_inv)
    a0, a1, a2 = euler_rate(w0, w1, w2, tau_b, inertia, inertia_inv)
    _gyro_rate_jacobian_into(G1, w0 + h * a0, w1 + h * a1, w2 + h * a2, inertia, inertia_inv)
    heun_rates_into(E[0], w, tau_b, inertia, inertia_inv, h)      # w+ (E's first row as scratch)
    phi_x, phi_y, phi_z = 0.5 * h * (w0 + E[0, 0]), 0.5 * h * (w1 + E[0, 1]), 0.5 * h * (w2 + E[0, 2])
    for i in range(3):
        for j in range(3):
            dw1_dw[i, j] = h * G0[i, j] + (1.0 if i == j else 0.0)
    # dw+/dw = I + h/2 (G0 + G1 dw1/dw); dw+/dtau = h/2 (2 J^-1 + h G1 J^-1)
    for i in range(3):
        for j in range(3):
            g1_dw1 = 0.0
            g1_jinv = 0.0
            for m in range(3):
                g1_dw1 += G1[i, m] * dw1_dw[m, j]
                g1_jinv += G1[i, m] * inertia_inv[m, j]
            out[9 + i, 9 + j] = (1.0 if i == j else 0.0) + 0.5 * h * (G0[i, j] + g1_dw1)
            out[9 + i, 15 + j] = 0.5 * h * (2.0 * inertia_inv[i, j] + h * g1_jinv)
    # R+ = R Exp(phi), phi = h/2 (w + w+): dtheta+ = Exp(phi)^T dtheta + J_r(phi) dphi.
    so3_right_jacobian_xyz_into(Jr, phi_x, phi_y, phi_z)
    so3_exp_xyz_into(E, phi_x, phi_y, phi_z)
    for i in range(3):
        for j in range(3):
            out[6 + i, 6 + j] = E[j, i]
            s_w = 0.0
            s_t = 0.0
            for m in range(3):
                s_w += Jr[i, m] * 0.5 * h * ((1.0 if m == j else 0.0) + out[9 + m, 9 + j])
                s_t += Jr[i, m] * 0.5 * h * out[9 + m, 15 + j]
            out[6 + i, 9 + j] = s_w
            out[6 + i, 15 + j] = s_t
