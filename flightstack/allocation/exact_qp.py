"""Exact solver of the small nullspace QPs (k = 1 or 2 nullspace coordinates): no iterations.

    X* = argmin_X 1/2 X^T H X + g^T X   s.t.  lo <= N X <= hi        (H symmetric positive definite)

In two dimensions a convex QP attains its optimum at the unconstrained minimizer, at the minimizer
on one constraint line, or at a vertex (two lines). Each candidate is checked for feasibility and
for the sign of its KKT multipliers; the first one that satisfies both is the optimum (KKT is
sufficient for a convex problem), so the common cases (no bound active, one bound active) return
after a few candidates. A row with lo == hi (a failed motor held at [0, 0]) is an equality: its
multiplier may have either sign. When no candidate is feasible the polygon is empty.
In one dimension the feasible set is an interval and the optimum is a clip.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from flightstack.jit import KERNEL

_JIT = dict(KERNEL, fastmath=False)

#: feasibility slack of a candidate [N]: a vertex computed from two lines sits ~1e-15 off them.
FEASIBILITY_TOLERANCE = 1e-9
#: a multiplier above -this counts as >= 0 (candidates on a line through the optimum give ~1e-16).
MULTIPLIER_TOLERANCE = 1e-12
#: rows whose bounds differ by less than this [N] are equalities.
EQUALITY_TOLERANCE = 1e-12

SOLVED = 0
INFEASIBLE = 1


@njit(**_JIT)
def _feasible(N, lo, hi, x0, x1):
    for i in range(N.shape[0]):
        v = N[i, 0] * x0 + N[i, 1] * x1
        if v < lo[i] - FEASIBILITY_TOLERANCE or v > hi[i] + FEASIBILITY_TOLERANCE:
            return False
    return True


@njit(**_JIT)
def _side_sign(lo, hi, i, level_is_upper):
    """+1 for an upper bound, -1 for a lower bound, 0 for an equality row (either sign)."""
    if hi[i] - lo[i] < EQUALITY_TOLERANCE:
        return 0.0
    return 1.0 if level_is_upper else -1.0


@njit(**_JIT)
def _solve_2d(H, g, N, lo, hi, out):
    n = N.shape[0]
    h00, h01, h11 = H[0, 0], H[0, 1], H[1, 1]
    det = h00 * h11 - h01 * h01
    # 1. unconstrained minimizer
    x0 = (-h11 * g[0] + h01 * g[1]) / det
    x1 = (h01 * g[0] - h00 * g[1]) / det
    if _feasible(N, lo, hi, x0, x1):
        out[0], out[1] = x0, x1
        return SOLVED
    best = np.inf
    b0 = 0.0
    b1 = 0.0
    # 2. one active line a^T X = b: X = b a/|a|^2 + t d, d = (-a1, a0); KKT: H X + g + s lam a = 0
    for i in range(n):
        a0, a1 = N[i, 0], N[i, 1]
        aa = a0 * a0 + a1 * a1
        if aa < 1e-24:
            continue
        for side in range(2):
            if side == 1 and hi[i] - lo[i] < EQUALITY_TOLERANCE:
                break
            b = hi[i] if side == 1 else lo[i]
            p0, p1 = b * a0 / aa, b * a1 / aa
            d0, d1 = -a1, a0
            gp0 = h00 * p0 + h01 * p1 + g[0]
            gp1 = h01 * p0 + h11 * p1 + g[1]
            dHd = d0 * (h00 * d0 + h01 * d1) + d1 * (h01 * d0 + h11 * d1)
            t = -(d0 * gp0 + d1 * gp1) / dHd
            y0, y1 = p0 + t * d0, p1 + t * d1
            if not _feasible(N, lo, hi, y0, y1):
                continue
            grad0 = h00 * y0 + h01 * y1 + g[0]
            grad1 = h01 * y0 + h11 * y1 + g[1]
            sign = _side_sign(lo, hi, i, side == 1)
            lam = -(grad0 * a0 + grad1 * a1) / aa * sign       # s lam a = -grad, s = +1 upper / -1 lower
            if sign == 0.0 or lam >= -MULTIPLIER_TOLERANCE:
                out[0], out[1] = y0, y1
                return SOLVED
            f = 0.5 * (y0 * (h00 * y0 + h01 * y1) + y1 * (h01 * y0 + h11 * y1)) + g[0] * y0 + g[1] * y1
            if f < best:
                best, b0, b1 = f, y0, y1
    # 3. vertices: two active lines
    for i in range(n):
        for j in range(i + 1, n):
            m00, m01, m10, m11 = N[i, 0], N[i, 1], N[j, 0], N[j, 1]
            dm = m00 * m11 - m01 * m10
            if abs(dm) < 1e-12:
                continue
            for si in range(2):
                if si == 1 and hi[i] - lo[i] < EQUALITY_TOLERANCE:
                    break
                bi = hi[i] if si == 1 else lo[i]
                for sj in range(2):
                    if sj == 1 and hi[j] - lo[j] < EQUALITY_TOLERANCE:
                        break
                    bj = hi[j] if sj == 1 else lo[j]
                    y0 = (m11 * bi - m01 * bj) / dm
                    y1 = (-m10 * bi + m00 * bj) / dm
                    if not _feasible(N, lo, hi, y0, y1):
                        continue
                    grad0 = h00 * y0 + h01 * y1 + g[0]
                    grad1 = h01 * y0 + h11 * y1 + g[1]
                    # s_i lam_i a_i + s_j lam_j a_j = -grad  ->  M^T [s_i lam_i, s_j lam_j] = -grad
                    ci = (-m11 * grad0 + m10 * grad1) / dm
                    cj = (m01 * grad0 - m00 * grad1) / dm
                    s_i = _side_sign(lo, hi, i, si == 1)
                    s_j = _side_sign(lo, hi, j, sj == 1)
                    ok_i = s_i == 0.0 or ci * s_i >= -MULTIPLIER_TOLERANCE
                    ok_j = s_j == 0.0 or cj * s_j >= -MULTIPLIER_TOLERANCE
                    if ok_i and ok_j:
                        out[0], out[1] = y0, y1
                        return SOLVED
                    f = 0.5 * (y0 * (h00 * y0 + h01 * y1) + y1 * (h01 * y0 + h11 * y1)) + g[0] * y0 + g[1] * y1
                    if f < best:
                        best, b0, b1 = f, y0, y1
    if best < np.inf:
        # Degenerate KKT (e.g. three lines through the optimum): the best feasible candidate is it.
        out[0], out[1] = b0, b1
        return SOLVED
    return INFEASIBLE


@njit(**_JIT)
def _solve_1d(H, g, N, lo, hi, out):
    x_lo, x_hi = -np.inf, np.inf
    for i in range(N.shape[0]):
        a = N[i, 0]
        if abs(a) < 1e-12:
            if lo[i] > FEASIBILITY_TOLERANCE or hi[i] < -FEASIBILITY_TOLERANCE:
                return INFEASIBLE
            continue
        p, q = lo[i] / a, hi[i] / a
        if a < 0.0:
            p, q = q, p
        x_lo, x_hi = max(x_lo, p), min(x_hi, q)
    if x_lo > x_hi + FEASIBILITY_TOLERANCE:
        return INFEASIBLE
    out[0] = min(max(-g[0] / H[0, 0], x_lo), max(x_lo, x_hi))
    return SOLVED


@njit(**_JIT)
def solve_small_qp(H, g, N, lo, hi, out):
    """Solve the QP above for N (n, k), k in {1, 2}; writes X* into out (k,). Returns SOLVED or INFEASIBLE."""
    if N.shape[1] == 1:
        return _solve_1d(H, g, N, lo, hi, out)
    return _solve_2d(H, g, N, lo, hi, out)


@njit(**_JIT)
def nullspace_allocation(nominal, H, g, N, lower, upper):
    """u = u0 + N X* with X* the QP's optimum for bounds lower <= u <= upper (n,) [N].

    Returns (status, X (k,), u (n,)); on INFEASIBLE, X = 0 and u = u0."""
    n, k = N.shape
    lo = lower - nominal
    hi = upper - nominal
    x = np.zeros(k)
    status = solve_small_qp(H, g, N, lo, hi, x)
    if status != SOLVED:
        x[:] = 0.0
    return status, x, nominal + N @ x


@njit(**_JIT)
def least_distance_allocation(wrench, reference, pinv, N, A, lower, upper):
    """MBNO's whole tick in one call: u0 = A^+ w, X* = argmin 1/2 |X - X_ref|^2 in bounds, u = u0 + N X*
    (clipped against rounding), A u and w - A u. Returns (status, u, X, u0, allocated, unallocated)."""
    k = N.shape[1]
    nominal = pinv @ wrench
    H = np.eye(k)
    status, x, u = nullspace_allocation(nominal, H, -reference, N, lower, upper)
    for i in range(u.shape[0]):
        u[i] = min(max(u[i], lower[i]), upper[i])
    allocated = A @ u
    return status, u, x, nominal, allocated, wrench - allocated
