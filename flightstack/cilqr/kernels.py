"""The solver's named steps, compiled (numba, ``nogil``, cached), and ``solve`` composing them.

Algorithm (Howell, Jackson, Manchester, "ALTRO", IROS 2019): the inner loop runs iLQR on the
augmented Lagrangian L_A = sum l + lambda^T c + 1/2 c^T I_mu c (I_mu = mu on constraints that are
violated or have lambda > 0), with a Levenberg-Marquardt regularized backward pass and a
backtracking line search on the expected decrease; the outer loop updates lambda <- max(0,
lambda + mu c) and mu <- phi mu.

Kernels written in upper case (``ROLLOUT``, ``STAGE``, ...) are globals that ``make_problem``
binds per problem (``BOUND_KERNELS``, in dependency order), with the problem's sizes ``NDX``, ``NU``
as compile-time constants; the others are problem-independent.
Settings reach the kernels as one float vector indexed by ``Cfg``.
"""

from __future__ import annotations

import math
import time
from enum import IntEnum

import numpy as np
from numba import njit, prange, types

from flightstack.jit import PLANNER_KERNEL

_JIT = PLANNER_KERNEL


class Status(IntEnum):
    """Outcome of a solve."""

    CONVERGED = 0        # inner loop converged and constraints satisfied
    MAX_ITERATIONS = 1   # iteration budget spent; the best iterate is returned
    TIME_BUDGET = 2      # time budget or deadline reached; the best iterate is returned
    FAILED = 3           # backward pass or line search failed beyond regularization's reach
    NON_FINITE = 4       # a rollout produced NaN/inf


class Cfg(IntEnum):
    """Indices of the settings vector the compiled solve reads (built by ``Settings.vector``)."""

    MAX_ITERATIONS = 0
    MAX_OUTER = 1
    COST_TOLERANCE = 2
    CONSTRAINT_TOLERANCE = 3
    PENALTY_INITIAL = 4
    PENALTY_SCALING = 5
    PENALTY_MAX = 6
    REG_INITIAL = 7
    REG_MIN = 8
    REG_MAX = 9
    REG_FACTOR = 10
    REG_STALL = 11
    STEP_MIN = 12
    STEP_FACTOR = 13
    ARMIJO = 14
    MIN_PIVOT = 15
    PARALLEL = 16        # > 0: linearize over numba's thread pool (numba.set_num_threads in the caller)
    DENSE_BACKWARD = 17  # > 0: the reference backward pass (backward_pass_dense) instead of the bound one
    SIZE = 18


class Out(IntEnum):
    """Indices of the statistics vector a solve fills."""

    COST = 0
    AUGMENTED_COST = 1
    MAX_VIOLATION = 2
    ITERATIONS = 3
    OUTER_ITERATIONS = 4
    STATUS = 5
    REGULARIZATION = 6
    T_LINEARIZE = 7      # s spent in each step, summed over the solve (the profile split)
    T_DIRECTION = 8
    T_STEP = 9
    T_MULTIPLIERS = 10
    T_TOTAL = 11
    CPU_TOTAL = 12       # s of this thread's CPU time in the solve (for GIL accounting by callers)
    SIZE = 13


# Plain ints: numba freezes module globals as constants.
_CONVERGED, _MAX_ITERATIONS, _TIME_BUDGET, _FAILED, _NON_FINITE = (int(s) for s in Status)
(C_MAX_IT, C_MAX_OUTER, C_COST_TOL, C_CON_TOL, C_MU0, C_MU_SCALE, C_MU_MAX, C_REG0, C_REG_MIN, C_REG_MAX,
 C_REG_FACTOR, C_REG_STALL, C_STEP_MIN, C_STEP_FACTOR, C_ARMIJO, C_MIN_PIVOT, C_PARALLEL,
 C_DENSE_BACKWARD) = range(int(Cfg.SIZE))
(O_J, O_JA, O_VMAX, O_IT, O_OUTER, O_STATUS, O_REG, O_T_LIN, O_T_DIR, O_T_STEP, O_T_MULT,
 O_T_TOTAL, O_CPU_TOTAL) = range(int(Out.SIZE))
OUT_SIZE = int(Out.SIZE)

# The problem's tangent-state, control and scratch sizes, constants of the kernels bound by
# ``make_problem`` (it replaces these placeholders in each bound kernel's globals).
NDX = 0
NU = 0
NWORK = 1

#: Steps per chunk of ``linearize_and_direction``'s overlap: a phase costs one launch of the
#: thread pool (microseconds), the last phase is the Riccati steps of one chunk alone.
OVERLAP_CHUNK = 25
#: A phase longer than OVERLAP_STALL_FACTOR times its tasks' own time plus OVERLAP_STALL_MIN [s]
#: waited for a descheduled thread: the solve goes on serially (a pool barrier per phase would
#: otherwise cost up to an OS time slice each on an oversubscribed machine).
OVERLAP_STALL_FACTOR = 3.0
OVERLAP_STALL_MIN = 0.5e-3

# The solver's clock inside compiled code: the same clock as time.perf_counter() on Linux
# (CLOCK_MONOTONIC), so that deadlines set in Python hold inside the solve.
_clock_gettime = types.ExternalFunction("clock_gettime", types.int32(types.int32, types.voidptr))
_CLOCK_ID = time.CLOCK_MONOTONIC
_THREAD_CPU_CLOCK_ID = time.CLOCK_THREAD_CPUTIME_ID


@njit(**_JIT)
def clock() -> float:
    """Seconds of the monotonic clock (time.perf_counter's), callable without the GIL."""
    ts = np.zeros(2, dtype=np.int64)
    _clock_gettime(_CLOCK_ID, ts.ctypes.data)
    return ts[0] + 1e-9 * ts[1]


@njit(**_JIT)
def thread_cpu_clock() -> float:
    """Seconds of CPU time of the calling thread (time.thread_time's clock)."""
    ts = np.zeros(2, dtype=np.int64)
    _clock_gettime(_THREAD_CPU_CLOCK_ID, ts.ctypes.data)
    return ts[0] + 1e-9 * ts[1]


# ----------------------------------------------------------------------------------------------
# Problem-independent steps
# ----------------------------------------------------------------------------------------------
@njit(**_JIT, inline="always")
def al_weights(c, lam, mu):
    """One constraint's augmented-Lagrangian terms: (gradient weight lam + I_mu c, active penalty I_mu),
    I_mu = mu when the constraint is violated or its multiplier positive, else 0."""
    m = mu if (c > 0.0 or lam > 0.0) else 0.0
    return lam + m * c, m


@njit(**_JIT)
def al_value(c, lam, mu):
    """The augmented-Lagrangian value of one step, sum lam c + 1/2 I_mu c^2 (the rollout needs only this)."""
    value = 0.0
    for i in range(c.shape[0]):
        _, m = al_weights(c[i], lam[i], mu[i])
        value += lam[i] * c[i] + 0.5 * m * c[i] * c[i]
    return value


@njit(**_JIT)
def augment(c, lam, mu, cx, cu, lx, lu, lxx, luu, lux):
    """Add one step's constraint terms: grad += J_c^T (lam + I_mu c), hess += J_c^T I_mu J_c.

    Only constraints with a non-zero weight contribute, usually a handful of the nc rows, so the
    rank-one updates are done row by row (indexed in place: a row view costs two reference counts).
    """
    nc, ndx = cx.shape
    nu = cu.shape[1]
    for i in range(nc):
        g, m = al_weights(c[i], lam[i], mu[i])
        if g == 0.0 and m == 0.0:
            continue
        for a in range(ndx):
            lx[a] += cx[i, a] * g
        for a in range(nu):
            lu[a] += cu[i, a] * g
        if m == 0.0:
            continue
        for a in range(ndx):
            ma = m * cx[i, a]
            if ma == 0.0:
                continue
            for b in range(ndx):
                lxx[a, b] += ma * cx[i, b]
        for a in range(nu):
            ma = m * cu[i, a]
            for b in range(nu):
                luu[a, b] += ma * cu[i, b]
            for b in range(ndx):
                lux[a, b] += ma * cx[i, b]


@njit(**_JIT)
def backward_pass_dense(fx, fu, lx, lu, lxx, luu, lux, lxT, lxxT, reg, min_pivot, K, d):
    """Riccati recursion on the quadratized augmented Lagrangian. Returns (ok, dV1, dV2).

    The reference implementation (any sizes, not bound to a problem; ``backward_pass`` is the one
    the solve runs, tested equal to this one). Allocation-free per step; Vxx is built on its upper
    triangle and mirrored.
    """
    T = fx.shape[0]
    ndx = fx.shape[1]
    nu = fu.shape[2]
    Vx = lxT.copy()
    Vxx = lxxT.copy()
    F = np.empty((ndx, ndx + nu))
    VF = np.empty((ndx, ndx + nu))
    Q = np.empty((ndx + nu, ndx + nu))
    qv = np.empty(ndx + nu)
    Qx = np.empty(ndx)
    Qu = np.empty(nu)
    Qxx = np.empty((ndx, ndx))
    Quu = np.empty((nu, nu))
    Qux = np.empty((nu, ndx))
    L = np.empty((nu, nu))
    rhs = np.empty((nu, ndx + 1))
    M = np.empty((nu, ndx))
    m = np.empty(nu)
    dV1 = 0.0
    dV2 = 0.0
    for k in range(T - 1, -1, -1):
        A = fx[k]
        B = fu[k]
        # Q terms from F = [A B]: [Qxx Qxu; Qux Quu] = l'' + F^T Vxx F, [Qx; Qu] = l' + F^T Vx. Two
        # BLAS products into preallocated arrays (at this size BLAS is ~5x faster than numba loops,
        # and one call on [A B] costs less than six on the blocks).
        for i in range(ndx):
            for j in range(ndx):
                F[i, j] = A[i, j]
            for j in range(nu):
                F[i, ndx + j] = B[i, j]
        np.dot(Vxx, F, VF)
        np.dot(F.T, VF, Q)
        np.dot(F.T, Vx, qv)
        lxx_k = lxx[k]
        for i in range(ndx):
            Qx[i] = lx[k, i] + qv[i]
            for j in range(ndx):
                Qxx[i, j] = lxx_k[i, j] + Q[i, j]
        for i in range(nu):
            Qu[i] = lu[k, i] + qv[ndx + i]
            for j in range(nu):
                Quu[i, j] = luu[k, i, j] + Q[ndx + i, ndx + j]
            for j in range(ndx):
                Qux[i, j] = lux[k, i, j] + Q[ndx + i, j]
        # Cholesky of Quu + reg I by hand (nu is tiny); a pivot below min_pivot: not positive definite.
        for i in range(nu):
            for j in range(i + 1):
                s = Quu[i, j] + (reg if i == j else 0.0)
                for c in range(j):
                    s -= L[i, c] * L[j, c]
                if i == j:
                    if s <= min_pivot:
                        return False, 0.0, 0.0
                    L[i, i] = math.sqrt(s)
                else:
                    L[i, j] = s / L[j, j]
        # Solve (Quu + reg I) [K d] = -[Qux Qu]
        for i in range(nu):
            for j in range(ndx):
                rhs[i, j] = -Qux[i, j]
            rhs[i, ndx] = -Qu[i]
        for col in range(ndx + 1):
            for i in range(nu):
                s = rhs[i, col]
                for c in range(i):
                    s -= L[i, c] * rhs[c, col]
                rhs[i, col] = s / L[i, i]
            for i in range(nu - 1, -1, -1):
                s = rhs[i, col]
                for c in range(i + 1, nu):
                    s -= L[c, i] * rhs[c, col]
                rhs[i, col] = s / L[i, i]
        Kk = K[k]
        dk = d[k]
        for i in range(nu):
            dk[i] = rhs[i, ndx]
            for j in range(ndx):
                Kk[i, j] = rhs[i, j]
        # M = Quu K + Qux and m = Quu d + Qu give Vx = Qx + K^T m + Qux^T d and
        # Vxx = Qxx + K^T M + Qux^T K (the standard update, grouped for small nu).
        for i in range(nu):
            m[i] = Qu[i]
            for j in range(ndx):
                M[i, j] = Qux[i, j]
            for a in range(nu):
                q = Quu[i, a]
                m[i] += q * dk[a]
                for j in range(ndx):
                    M[i, j] += q * Kk[a, j]
        for i in range(nu):
            dV1 += dk[i] * Qu[i]
            dV2 += 0.5 * dk[i] * (m[i] - Qu[i])
        for j in range(ndx):
            Vx[j] = Qx[j]
        for i in range(nu):
            for j in range(ndx):
                Vx[j] += Kk[i, j] * m[i] + Qux[i, j] * dk[i]
        for a in range(ndx):
            for b in range(a, ndx):
                Vxx[a, b] = 0.5 * (Qxx[a, b] + Qxx[b, a])     # Qxx is symmetric up to rounding
        for i in range(nu):
            for a in range(ndx):
                ka = Kk[i, a]
                qa = Qux[i, a]
                for b in range(a, ndx):
                    Vxx[a, b] += ka * M[i, b] + qa * Kk[i, b]
        for a in range(ndx):
            for b in range(a + 1, ndx):
                Vxx[b, a] = Vxx[a, b]
    return True, dV1, dV2


@njit(**_JIT)
def update_regularization(reg, accepted, cfg):
    """Levenberg-Marquardt: relax after an accepted step, stiffen after a rejected one."""
    if accepted:
        return max(reg / cfg[C_REG_FACTOR], cfg[C_REG_MIN])
    return min(max(reg * cfg[C_REG_FACTOR], cfg[C_REG0]), cfg[C_REG_MAX] * cfg[C_REG_FACTOR])


@njit(**_JIT)
def stopping_criteria(accepted, decrease, augmented_cost, reg, cfg):
    """End of an inner (iLQR) loop: converged, or no progress within regularization's reach."""
    if accepted:
        return decrease <= cfg[C_COST_TOL] * max(1.0, abs(augmented_cost))
    return reg > cfg[C_REG_MAX] or reg >= cfg[C_REG_STALL]


@njit(**_JIT)
def update_multipliers(C, lam, mu, scaling, mu_max):
    """lambda <- max(0, lambda + mu c); mu <- min(phi mu, mu_max)."""
    for k in range(C.shape[0]):
        for i in range(C.shape[1]):
            lam[k, i] = max(0.0, lam[k, i] + mu[k, i] * C[k, i])
            mu[k, i] = min(mu[k, i] * scaling, mu_max)


@njit(**_JIT)
def max_violation(C):
    vmax = -np.inf
    for k in range(C.shape[0]):
        for i in range(C.shape[1]):
            vmax = max(vmax, C[k, i])
    return vmax


@njit(**_JIT)
def _take2(ws, i, a, b):
    """The (a, b) view of ws starting at i, and the offset after it."""
    return ws[i:i + a * b].reshape((a, b)), i + a * b


@njit(**_JIT)
def _take3(ws, i, a, b, c):
    return ws[i:i + a * b * c].reshape((a, b, c)), i + a * b * c


@njit(**_JIT)
def workspace_views(ws, T, nx, ndx, nu, nc, na):
    """The solver's arrays as views of one flat buffer ws, so that a solve hands one array to the
    compiled code instead of thirty (numba unboxes each argument, with the GIL held).
    Returns (traj, trial, lq, K, d, lxT, lxxT, lam, mu, out), traj = trial = (U, X, C, AUX) shapes,
    lq = (fx, fu, lx, lu, lxx, luu, lux, cx, cu). ws holds ``workspace_size`` numbers; ``Solver``
    checks that the last view ends where the buffer does (the two are written side by side)."""
    i = 0
    U, i = _take2(ws, i, T, nu)
    X, i = _take2(ws, i, T + 1, nx)
    C, i = _take2(ws, i, T, nc)
    AUX, i = _take2(ws, i, T, na)
    Un, i = _take2(ws, i, T, nu)
    Xn, i = _take2(ws, i, T + 1, nx)
    Cn, i = _take2(ws, i, T, nc)
    AUXn, i = _take2(ws, i, T, na)
    fx, i = _take3(ws, i, T, ndx, ndx)
    fu, i = _take3(ws, i, T, ndx, nu)
    lx, i = _take2(ws, i, T, ndx)
    lu, i = _take2(ws, i, T, nu)
    lxx, i = _take3(ws, i, T, ndx, ndx)
    luu, i = _take3(ws, i, T, nu, nu)
    lux, i = _take3(ws, i, T, nu, ndx)
    cx, i = _take3(ws, i, T, nc, ndx)
    cu, i = _take3(ws, i, T, nc, nu)
    K, i = _take3(ws, i, T, nu, ndx)
    d, i = _take2(ws, i, T, nu)
    lxT = ws[i:i + ndx]
    i += ndx
    lxxT, i = _take2(ws, i, ndx, ndx)
    lam, i = _take2(ws, i, T, nc)
    mu, i = _take2(ws, i, T, nc)
    out = ws[i:i + OUT_SIZE]
    return ((U, X, C, AUX), (Un, Xn, Cn, AUXn), (fx, fu, lx, lu, lxx, luu, lux, cx, cu), K, d, lxT, lxxT,
            lam, mu, out)


@njit(**_JIT)
def workspace_size(T, nx, ndx, nu, nc, na):
    """Numbers in the flat buffer of ``workspace_views``."""
    return (2 * (T * nu + (T + 1) * nx + T * nc + T * na) + T * (2 * ndx * ndx + ndx * nu + ndx + nu + nu * nu
            + 2 * nu * ndx + nc * ndx + nc * nu + nu + 2 * nc) + ndx + ndx * ndx + OUT_SIZE)


# ----------------------------------------------------------------------------------------------
# Steps bound to a problem (globals in upper case are the problem's functions or bound kernels)
# ----------------------------------------------------------------------------------------------
def backward_steps(k_end, k_begin, fx, fu, lx, lu, lxx, luu, lux, reg, min_pivot, K, d, Vx, Vxx, dV):
    """Steps k = k_end - 1 down to k_begin of ``backward_pass_dense``'s recursion, compiled for the
    problem's sizes: (Vx, Vxx), the value function at k_end, become the one at k_begin (in place);
    dV (2,) accumulates the expected decrease. Returns False if Quu + reg I is not positive definite.

    NDX and NU are constants of the bound kernel, so LLVM unrolls every loop over the controls and
    the (nu = 2) Cholesky factor and solves become straight-line code; the work after the two BLAS
    products is fused into one pass over the control rows of Q and one over the triangle of Vxx,
    which writes both halves (no Qxx, no mirror pass). The operations and their order are those of
    the dense reference, so the two agree to rounding (bit for bit on the tests' problems).
    """
    F = np.empty((NDX, NDX + NU))
    VF = np.empty((NDX, NDX + NU))
    Q = np.empty((NDX + NU, NDX + NU))
    qv = np.empty(NDX + NU)
    Qu = np.empty(NU)
    Quu = np.empty((NU, NU))
    Qux = np.empty((NU, NDX))
    L = np.empty((NU, NU))
    rhs = np.empty((NU, NDX + 1))
    M = np.empty((NU, NDX))
    m = np.empty(NU)
    for k in range(k_end - 1, k_begin - 1, -1):
        A = fx[k]
        B = fu[k]
        for i in range(NDX):
            for j in range(NDX):
                F[i, j] = A[i, j]
            for j in range(NU):
                F[i, NDX + j] = B[i, j]
        np.dot(Vxx, F, VF)
        np.dot(F.T, VF, Q)
        np.dot(F.T, Vx, qv)
        # The control rows of Q, and (Quu + reg I) [K d] = -[Qux Qu] by Cholesky.
        for i in range(NU):
            Qu[i] = lu[k, i] + qv[NDX + i]
            for j in range(NU):
                Quu[i, j] = luu[k, i, j] + Q[NDX + i, NDX + j]
            for j in range(NDX):
                Qux[i, j] = lux[k, i, j] + Q[NDX + i, j]
                rhs[i, j] = -Qux[i, j]
            rhs[i, NDX] = -Qu[i]
        for i in range(NU):
            for j in range(i + 1):
                s = Quu[i, j] + (reg if i == j else 0.0)
                for c in range(j):
                    s -= L[i, c] * L[j, c]
                if i == j:
                    if s <= min_pivot:
                        return False
                    L[i, i] = math.sqrt(s)
                else:
                    L[i, j] = s / L[j, j]
        for col in range(NDX + 1):
            for i in range(NU):
                s = rhs[i, col]
                for c in range(i):
                    s -= L[i, c] * rhs[c, col]
                rhs[i, col] = s / L[i, i]
            for i in range(NU - 1, -1, -1):
                s = rhs[i, col]
                for c in range(i + 1, NU):
                    s -= L[c, i] * rhs[c, col]
                rhs[i, col] = s / L[i, i]
        Kk = K[k]
        dk = d[k]
        for i in range(NU):
            dk[i] = rhs[i, NDX]
            for j in range(NDX):
                Kk[i, j] = rhs[i, j]
        # M = Quu K + Qux, m = Quu d + Qu; Vx = Qx + K^T m + Qux^T d; Vxx = Qxx + K^T M + Qux^T K.
        for i in range(NU):
            m[i] = Qu[i]
            for j in range(NDX):
                M[i, j] = Qux[i, j]
            for a in range(NU):
                q = Quu[i, a]
                m[i] += q * dk[a]
                for j in range(NDX):
                    M[i, j] += q * Kk[a, j]
        for i in range(NU):
            dV[0] += dk[i] * Qu[i]
            dV[1] += 0.5 * dk[i] * (m[i] - Qu[i])
        lxx_k = lxx[k]
        for j in range(NDX):
            v = lx[k, j] + qv[j]
            for i in range(NU):
                v += Kk[i, j] * m[i] + Qux[i, j] * dk[i]
            Vx[j] = v
        for a in range(NDX):
            for b in range(a, NDX):
                v = 0.5 * ((lxx_k[a, b] + Q[a, b]) + (lxx_k[b, a] + Q[b, a]))     # Qxx, symmetric up to rounding
                for i in range(NU):
                    v += Kk[i, a] * M[i, b] + Qux[i, a] * Kk[i, b]
                Vxx[a, b] = v
                Vxx[b, a] = v
    return True


def backward_pass(fx, fu, lx, lu, lxx, luu, lux, lxT, lxxT, reg, min_pivot, K, d):
    """The whole recursion by ``BACKWARD_STEPS``, from the terminal value function. Returns (ok, dV1, dV2)."""
    Vx = lxT.copy()
    Vxx = lxxT.copy()
    dV = np.zeros(2)
    if not BACKWARD_STEPS(fx.shape[0], 0, fx, fu, lx, lu, lxx, luu, lux, reg, min_pivot, K, d, Vx, Vxx, dV):  # noqa: F821
        return False, 0.0, 0.0
    return True, dV[0], dV[1]


def linearize_and_direction(X, U, S, P, lam, mu, C, AUX, fx, fu, lx, lu, lxx, luu, lux, cx, cu, lxT, lxxT,
                            reg, min_pivot, K, d, busy):
    """LINEARIZE then BACKWARD_PASS, overlapped on two threads (numba's pool; bound with parallel=True).

    The horizon is cut into chunks of OVERLAP_CHUNK steps from its end. While thread 0 runs the
    Riccati steps of chunk j (linearized in the phase before), thread 1 linearizes chunk j + 1, and
    thread 0 takes the first n0 steps of that linearization too, n0 set after each phase from the
    measured times so that both threads end a phase together. Every step is computed as in the
    serial kernels, only the schedule differs: the results are the same bit for bit.

    A phase that lasts much longer than its two tasks' own times waited for a thread the OS had
    taken away (a loaded machine: each phase ends on a barrier); then this and the solve's later
    calls finish on the calling thread alone, as ``LINEARIZE`` and ``BACKWARD_STEPS`` would.
    busy (2,): busy[0] += the time in the Riccati steps (the profile's "direction"); busy[1] > 0:
    serial (set on a stall, kept for the solve). Returns (ok, dV1, dV2).
    """
    T = U.shape[0]
    Vx = np.empty(NDX)
    Vxx = np.empty((NDX, NDX))
    dV = np.zeros(2)
    flags = np.ones(1)                   # flags[0] = 0: a Riccati step failed (the rest only linearizes)
    t = np.zeros(3)                      # this phase: thread 0's Riccati, its linearization; thread 1's
    n0 = OVERLAP_CHUNK // 4              # thread 0's share of a chunk's linearization (adapted)
    lin_lo = T                           # steps >= lin_lo are linearized (and the terminal, once < T)
    bp_lo = T                            # (Vx, Vxx) is the value function at step bp_lo
    while busy[1] == 0.0 and bp_lo > 0:
        first = lin_lo == T              # the first phase only linearizes (the terminal with it)
        lin_begin = max(0, lin_lo - OVERLAP_CHUNK)
        split = lin_begin + ((lin_lo - lin_begin) // 2 if first else min(n0, lin_lo - lin_begin))
        t_phase = clock()
        for task in prange(2):
            if task == 0:
                t0 = clock()
                if not first and flags[0] > 0.0:
                    if not BACKWARD_STEPS(bp_lo, lin_lo, fx, fu, lx, lu, lxx, luu, lux, reg, min_pivot, K, d,  # noqa: F821
                                          Vx, Vxx, dV):
                        flags[0] = 0.0
                t1 = clock()
                LINEARIZE(X, U, S, P, lam, mu, C, AUX, fx, fu, lx, lu, lxx, luu, lux, cx, cu, lxT, lxxT,  # noqa: F821
                          lin_begin, split)
                t[0] = t1 - t0
                t[1] = clock() - t1
            else:
                t2 = clock()
                LINEARIZE(X, U, S, P, lam, mu, C, AUX, fx, fu, lx, lu, lxx, luu, lux, cx, cu, lxT, lxxT,  # noqa: F821
                          split, lin_lo)
                t[2] = clock() - t2
        wall = clock() - t_phase
        busy[0] += t[0]
        if first:                        # the terminal derivatives are in: start the recursion there
            Vx[:] = lxT
            Vxx[:, :] = lxxT
        else:
            bp_lo = lin_lo
            # Per-step linearization time from this phase; the share that evens the two threads out.
            done = lin_lo - lin_begin
            if done > 0:
                per_step = (t[1] + t[2]) / done
                if per_step > 0.0:
                    n0 = max(0, min(OVERLAP_CHUNK, int(round((done * per_step - t[0]) / (2.0 * per_step)))))
        lin_lo = lin_begin
        if wall > OVERLAP_STALL_FACTOR * max(t[0] + t[1], t[2]) + OVERLAP_STALL_MIN:
            busy[1] = 1.0
    # What the phases left (nothing unless a stall or busy[1] made this call serial), on this thread.
    if lin_lo == T:
        LINEARIZE(X, U, S, P, lam, mu, C, AUX, fx, fu, lx, lu, lxx, luu, lux, cx, cu, lxT, lxxT, 0, T)  # noqa: F821
        lin_lo = 0
        Vx[:] = lxT
        Vxx[:, :] = lxxT
    if lin_lo > 0:
        LINEARIZE(X, U, S, P, lam, mu, C, AUX, fx, fu, lx, lu, lxx, luu, lux, cx, cu, lxT, lxxT, 0, lin_lo)  # noqa: F821
    if bp_lo > 0 and flags[0] > 0.0:
        t0 = clock()
        if not BACKWARD_STEPS(bp_lo, 0, fx, fu, lx, lu, lxx, luu, lux, reg, min_pivot, K, d, Vx, Vxx, dV):  # noqa: F821
            flags[0] = 0.0
        busy[0] += clock() - t0
    if flags[0] == 0.0:
        return False, 0.0, 0.0
    return True, dV[0], dV[1]


def compute_direction(fx, fu, lx, lu, lxx, luu, lux, lxT, lxxT, reg, cfg, K, d):
    """The search direction: the backward pass, regularization raised until Quu + reg I is
    positive definite. Returns (ok, reg, dV1, dV2); not ok when reg passed its maximum.
    cfg[DENSE_BACKWARD] > 0 runs the reference ``backward_pass_dense`` instead of ``BACKWARD_PASS``."""
    dense = cfg[C_DENSE_BACKWARD] > 0.0
    while True:
        if dense:
            ok, dV1, dV2 = backward_pass_dense(fx, fu, lx, lu, lxx, luu, lux, lxT, lxxT, reg, cfg[C_MIN_PIVOT], K, d)
        else:
            ok, dV1, dV2 = BACKWARD_PASS(fx, fu, lx, lu, lxx, luu, lux, lxT, lxxT, reg, cfg[C_MIN_PIVOT], K, d)  # noqa: F821
        if ok:
            return True, reg, dV1, dV2
        reg = max(reg * cfg[C_REG_FACTOR], cfg[C_REG0])
        if reg > cfg[C_REG_MAX]:
            return False, reg, 0.0, 0.0


def rollout(x0, U_ref, S, P, lam, mu, X_ref, K, d, alpha, U, X, C, AUX, lxT, lxxT):
    """Simulate from x0 under the policy u_k = U_ref,k + alpha d_k + K_k (x_k (-) X_ref,k).

    With alpha = 0 and K empty it is the open-loop rollout of U_ref (U_ref may be U itself). Writes
    U (T, nu), X (T+1, nx), C (T, nc), AUX (T, naux) and the terminal derivatives lxT, lxxT.
    Returns (objective, augmented objective, max violation, finite).
    """
    T = U.shape[0]
    X[0] = x0
    J = 0.0
    Ja = 0.0
    vmax = -np.inf
    work = np.empty(NWORK)               # the problem's scratch, one vector for the whole rollout
    closed_loop = alpha != 0.0 or K.shape[0] > 0
    for k in range(T):
        if closed_loop:
            dx = DIFFERENCE(X[k], X_ref[k])  # noqa: F821
            for i in range(U.shape[1]):
                u = U_ref[k, i] + alpha * d[k, i]
                for j in range(dx.shape[0]):
                    u += K[k, i, j] * dx[j]
                U[k, i] = u
        else:
            U[k] = U_ref[k]
        J += STAGE(X[k], U[k], k, S[k], P, C[k], AUX[k], X[k + 1], work)  # noqa: F821
        Ja += al_value(C[k], lam[k], mu[k])
        for i in range(C.shape[1]):
            if C[k, i] > vmax:
                vmax = C[k, i]
    J += TERMINAL(X[T], P, lxT, lxxT)  # noqa: F821
    finite = np.isfinite(J) and np.isfinite(Ja)
    if finite:
        for k in range(T + 1):
            for j in range(X.shape[1]):
                if not np.isfinite(X[k, j]):
                    finite = False
    return J, J + Ja, vmax, finite


def linearize(X, U, S, P, lam, mu, C, AUX, fx, fu, lx, lu, lxx, luu, lux, cx, cu, lxT, lxxT, k_begin, k_end):
    """Derivatives of the augmented Lagrangian at (X, U) for steps k_begin <= k < k_end, and the
    terminal ones when the range ends at T. Disjoint ranges may run on several threads at once.
    Bound twice: as LINEARIZE (serial: prange is range) and LINEARIZE_PARALLEL (numba parallel=True,
    the steps shared by the thread pool; they are independent)."""
    T = U.shape[0]
    for k in prange(k_begin, k_end):
        work = np.empty(NWORK)           # the problem's scratch (per step: prange's steps share no state)
        DERIVATIVES(X[k], U[k], k, S[k], P, AUX[k], fx[k], fu[k], lx[k], lu[k], lxx[k], luu[k],  # noqa: F821
                    lux[k], cx[k], cu[k], work)
        augment(C[k], lam[k], mu[k], cx[k], cu[k], lx[k], lu[k], lxx[k], luu[k], lux[k])
    if k_end == T:
        TERMINAL(X[T], P, lxT, lxxT)  # noqa: F821


def try_step(x0, S, P, lam, mu, traj, trial, K, d, lxT, lxxT, dV1, dV2, J0, Ja0, cfg):
    """Backtracking line search along the direction (K, d) on the augmented objective.

    traj = (U, X, C, AUX) is the current iterate, trial the same shapes for candidates. On an
    accepted step traj holds the new iterate. Returns (accepted, J, Ja, max violation, decrease, alpha).
    """
    U, X, C, AUX = traj
    Un, Xn, Cn, AUXn = trial
    alpha = 1.0
    while alpha >= cfg[C_STEP_MIN]:
        J, Ja, vmax, finite = ROLLOUT(x0, U, S, P, lam, mu, X, K, d, alpha, Un, Xn, Cn, AUXn, lxT, lxxT)  # noqa: F821
        expected = -(alpha * dV1 + alpha * alpha * dV2)
        if finite and Ja < Ja0 and (expected <= 0.0 or (Ja0 - Ja) / expected > cfg[C_ARMIJO]):
            U[:] = Un
            X[:] = Xn
            C[:] = Cn
            AUX[:] = AUXn
            return True, J, Ja, vmax, Ja0 - Ja, alpha
        alpha *= cfg[C_STEP_FACTOR]
    return False, J0, Ja0, max_violation(C), 0.0, 0.0


def solve(x0, S, P, lam, mu, traj, trial, lq, K, d, lxT, lxxT, cfg, deadline, out):
    """A whole solve, without the GIL: rollout of the initial controls in traj[0], then inner iLQR
    iterations (linearize, compute_direction, try_step, stopping_criteria) inside outer
    augmented-Lagrangian updates, within cfg's iteration budget and the deadline (clock() seconds;
    inf for none): no iteration starts that the last one's duration says would end past it.

    lq = (fx, fu, lx, lu, lxx, luu, lux, cx, cu). Fills out (Out); returns the status.
    """
    t_start = clock()
    cpu_start = thread_cpu_clock()
    U, X, C, AUX = traj
    fx, fu, lx, lu, lxx, luu, lux, cx, cu = lq
    T = U.shape[0]
    for i in range(out.shape[0]):
        out[i] = 0.0
    no_gain = np.zeros((0, K.shape[1], K.shape[2]))
    busy = np.zeros(2)                   # linearize_and_direction's time in the Riccati steps; serial flag
    J, Ja, vmax, finite = ROLLOUT(x0, U, S, P, lam, mu, X, no_gain, d, 0.0, U, X, C, AUX, lxT, lxxT)  # noqa: F821
    status = _MAX_ITERATIONS
    reg = cfg[C_REG0]
    iterations = 0
    outer = 0
    if not finite:
        status = _NON_FINITE
    last_iteration = 0.0
    max_iterations = int(cfg[C_MAX_IT])
    while finite and iterations < max_iterations:
        t0 = clock()
        if t0 + last_iteration > deadline:
            status = _TIME_BUDGET
            break
        if cfg[C_PARALLEL] > 0.0 and cfg[C_DENSE_BACKWARD] == 0.0:
            # Linearization and backward pass overlapped on two threads; on a failed Riccati step
            # the regularization goes up as in compute_direction, and the plain backward pass retries.
            busy[0] = 0.0
            ok, dV1, dV2 = LINEARIZE_AND_DIRECTION(X, U, S, P, lam, mu, C, AUX, fx, fu, lx, lu, lxx, luu, lux,  # noqa: F821
                                                   cx, cu, lxT, lxxT, reg, cfg[C_MIN_PIVOT], K, d, busy)
            if not ok:
                reg = max(reg * cfg[C_REG_FACTOR], cfg[C_REG0])
                if reg <= cfg[C_REG_MAX]:
                    ok, reg, dV1, dV2 = COMPUTE_DIRECTION(fx, fu, lx, lu, lxx, luu, lux, lxT, lxxT, reg, cfg, K, d)  # noqa: F821
            t2 = clock()
            t1 = t2 - busy[0]            # the profile: the Riccati steps' own time is "direction"
        else:
            if cfg[C_PARALLEL] > 0.0:
                LINEARIZE_PARALLEL(X, U, S, P, lam, mu, C, AUX, fx, fu, lx, lu, lxx, luu, lux, cx, cu, lxT, lxxT,  # noqa: F821
                                   0, T)
            else:
                LINEARIZE(X, U, S, P, lam, mu, C, AUX, fx, fu, lx, lu, lxx, luu, lux, cx, cu, lxT, lxxT, 0, T)  # noqa: F821
            t1 = clock()
            ok, reg, dV1, dV2 = COMPUTE_DIRECTION(fx, fu, lx, lu, lxx, luu, lux, lxT, lxxT, reg, cfg, K, d)  # noqa: F821
            t2 = clock()
        iterations += 1
        out[O_T_LIN] += t1 - t0
        out[O_T_DIR] += t2 - t1
        if not ok:
            status = _FAILED
            last_iteration = t2 - t0
            break
        accepted, J_new, Ja_new, vmax, decrease, alpha = TRY_STEP(  # noqa: F821
            x0, S, P, lam, mu, traj, trial, K, d, lxT, lxxT, dV1, dV2, J, Ja, cfg)
        reg = update_regularization(reg, accepted, cfg)
        t3 = clock()
        out[O_T_STEP] += t3 - t2
        last_iteration = t3 - t0
        J, Ja = J_new, Ja_new
        if not stopping_criteria(accepted, decrease, Ja, reg, cfg):
            continue
        if vmax <= cfg[C_CON_TOL]:
            status = _CONVERGED
            break
        if outer >= int(cfg[C_MAX_OUTER]):
            break
        update_multipliers(C, lam, mu, cfg[C_MU_SCALE], cfg[C_MU_MAX])
        outer += 1
        reg = cfg[C_REG0]
        # The multipliers changed the augmented objective: re-evaluate it at the current iterate.
        J, Ja, vmax, finite = ROLLOUT(x0, U, S, P, lam, mu, X, no_gain, d, 0.0, U, X, C, AUX, lxT, lxxT)  # noqa: F821
        out[O_T_MULT] += clock() - t3
        if not finite:
            status = _NON_FINITE
    if status == _MAX_ITERATIONS and vmax > cfg[C_CON_TOL] and iterations < max_iterations:
        status = _FAILED          # the outer-loop budget ran out with the constraints violated
    out[O_J] = J
    out[O_JA] = Ja
    out[O_VMAX] = vmax
    out[O_IT] = iterations
    out[O_OUTER] = outer
    out[O_STATUS] = status
    out[O_REG] = reg
    out[O_T_TOTAL] = clock() - t_start
    out[O_CPU_TOTAL] = thread_cpu_clock() - cpu_start
    return status


def solve_workspace(x0, S, P, ws, dims, cfg, deadline):
    """``solve`` on the views of one flat workspace (dims = [T, nx, ndx, nu, nc, naux])."""
    traj, trial, lq, K, d, lxT, lxxT, lam, mu, out = workspace_views(ws, dims[0], dims[1], dims[2], dims[3],
                                                                     dims[4], dims[5])
    return SOLVE(x0, S, P, lam, mu, traj, trial, lq, K, d, lxT, lxxT, cfg, deadline, out)  # noqa: F821


#: (global name, kernel, parallel) in dependency order, bound per problem by ``make_problem``.
BOUND_KERNELS = (("BACKWARD_STEPS", backward_steps, False), ("BACKWARD_PASS", backward_pass, False),
                 ("COMPUTE_DIRECTION", compute_direction, False),
                 ("ROLLOUT", rollout, False), ("LINEARIZE", linearize, False), ("LINEARIZE_PARALLEL", linearize, True),
                 ("LINEARIZE_AND_DIRECTION", linearize_and_direction, True),
                 ("TRY_STEP", try_step, False), ("SOLVE", solve, False), ("SOLVE_WORKSPACE", solve_workspace, False))
