"""A general constrained iLQR solver: augmented Lagrangian around iLQR (ALTRO-style CiLQR).

Vehicle-independent. A problem is four compiled functions with fixed signatures (``*_SIG``);
:func:`make_problem` binds the kernels below (``_rollout``, ``_linearize``, ``_improve``, written
once) to them: each kernel is re-created with the problem's functions as its globals and compiled
under a name of its own, so calls are direct, the kernels are cached on disk per problem, and they
run without the GIL. (Passing the functions as numba first-class function values instead makes
every call go through a wrapper that takes the GIL, so that a planner thread stalls the 500 Hz loop;
passing them as dispatcher arguments embeds object pointers, which cannot be cached.)
States may live on a manifold: the problem
gives a ``difference`` x_a (-) x_b in the tangent space (dimension ndx), and its Jacobians are taken
in that tangent space.

Problem, for a horizon of T steps, stage data s_k (one row per step) and parameters P::

    min_U  sum_k l(x_k, u_k; s_k, P) + l_T(x_T; P)
    s.t.   x_{k+1} = f(x_k, u_k; s_k, P),   c(x_k, u_k; s_k, P) <= 0   (k = 0..T-1).

Algorithm (Howell, Jackson, Manchester, "ALTRO", IROS 2019): the inner loop runs iLQR on the
augmented Lagrangian L_A = sum l + lambda^T c + 1/2 c^T I_mu c (I_mu = mu on constraints that are
violated or have lambda > 0), with a Levenberg-Marquardt regularized backward pass and a
backtracking line search on the expected decrease; the outer loop updates lambda <- max(0,
lambda + mu c) and mu <- phi mu. Each inner iteration is two compiled ``nogil`` calls (linearize, which
may be split over threads; backward pass and line search), so a planner thread never holds the GIL for longer than the Python glue
between iterations; the Python driver enforces the iteration and time budgets.
"""

from __future__ import annotations

import hashlib
import math
import re
import time
import types as pytypes
from pathlib import Path
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
from numba import njit, types

_f8v = types.float64[::1]
_f8m = types.float64[:, ::1]

#: Signatures of the four problem functions (x, u, k, stage row, params, ...).
#: stage: one step -> (x_next (nx,), l); fills c_out (nc,) with the constraints, feasible c <= 0.
#: One function for all three so that a rollout evaluates the model once per step.
STAGE_SIG = types.Tuple((_f8v, types.float64))(_f8v, _f8v, types.int64, _f8v, _f8v, _f8v)
# Fills fx (ndx, ndx), fu (ndx, nu), lx (ndx,), lu (nu,), lxx, luu (nu, nu), lux (nu, ndx),
# cx (nc, ndx), cu (nc, nu) at (x, u); l's Hessians may be Gauss-Newton approximations.
DERIVATIVES_SIG = types.none(_f8v, _f8v, types.int64, _f8v, _f8v, _f8m, _f8m, _f8v, _f8v, _f8m, _f8m,
                             _f8m, _f8m, _f8m)
TERMINAL_SIG = types.float64(_f8v, _f8v, _f8v, _f8m)                            # x, P, lx out, lxx out -> l_T
DIFFERENCE_SIG = _f8v(_f8v, _f8v)                                               # x_a (-) x_b -> (ndx,)



_JIT = dict(cache=True, nogil=True)


@dataclass(frozen=True)
class Problem:
    """A trajectory-optimization problem: compiled functions, bound kernels and dimensions."""

    stage: object
    derivatives: object
    terminal: object
    difference: object
    rollout: object      # rollout(x0, U_ref, S, P, lam, mu, X_ref, K, d, alpha, U, X, C, lxT, lxxT)
    linearize: object    # linearize(X, U, S, P, lam, mu, C, fx, fu, lx, lu, lxx, luu, lux, cx, cu, k0, k1)
    improve: object      # improve(x0, U, S, P, lam, mu, X, C, Un, Xn, Cn, fx, ..., reg, settings, J0, Ja0)
    nx: int       # stored state size
    ndx: int      # tangent state size
    nu: int       # control size
    nc: int       # constraints per step


@dataclass
class Settings:
    max_iterations: int = 50            # inner iLQR iterations, all outer loops together
    max_outer: int = 8                  # augmented-Lagrangian updates
    cost_tolerance: float = 1e-6        # relative decrease that ends an inner loop
    constraint_tolerance: float = 1e-4  # max c for "feasible" (units of c)
    penalty_initial: float = 10.0
    penalty_scaling: float = 10.0
    penalty_max: float = 1e8
    regularization_initial: float = 1e-6
    regularization_min: float = 1e-8
    regularization_max: float = 1e8
    line_search_min_step: float = 1e-3
    time_budget: float | None = None    # s; no iteration starts that would likely end past it
    threads: int = 1                    # threads that share the linearization


STATUS_CONVERGED = 0         # inner converged and constraints satisfied
STATUS_MAX_ITERATIONS = 1    # iteration budget spent; the best iterate is returned
STATUS_TIME_BUDGET = 2       # time budget spent
STATUS_FAILED = 3            # backward pass or line search failed beyond regularization's reach
STATUS_NON_FINITE = 4        # a rollout produced NaN/inf

STATUS_NAMES = {STATUS_CONVERGED: "converged", STATUS_MAX_ITERATIONS: "max_iterations",
                STATUS_TIME_BUDGET: "time_budget", STATUS_FAILED: "failed",
                STATUS_NON_FINITE: "non_finite"}


@dataclass
class Result:
    controls: np.ndarray       # (T, nu)
    states: np.ndarray         # (T + 1, nx)
    cost: float                # objective (without augmented terms)
    max_violation: float       # max over k, i of c_i(x_k, u_k)
    iterations: int
    outer_iterations: int
    status: int
    solve_time: float          # s
    multipliers: np.ndarray = field(repr=False, default=None)

    @property
    def status_name(self) -> str:
        return STATUS_NAMES[self.status]

    @property
    def ok(self) -> bool:
        """Usable: finite, and feasible to the tolerance (converged or a good enough iterate)."""
        return self.status in (STATUS_CONVERGED, STATUS_MAX_ITERATIONS, STATUS_TIME_BUDGET) and \
            np.all(np.isfinite(self.controls))


# ----------------------------------------------------------------------------------------------
# Compiled kernels
# ----------------------------------------------------------------------------------------------
@njit(**_JIT)
def _al_stage(c, lam, mu):
    """Augmented-Lagrangian terms of one step: value, gradient weights, active penalties."""
    value = 0.0
    nc = c.shape[0]
    grad_w = np.empty(nc)
    act = np.empty(nc)
    for i in range(nc):
        active = c[i] > 0.0 or lam[i] > 0.0
        m = mu[i] if active else 0.0
        value += lam[i] * c[i] + 0.5 * m * c[i] * c[i]
        grad_w[i] = lam[i] + m * c[i]
        act[i] = m
    return value, grad_w, act


def _rollout(x0, U_ref, S, P, lam, mu, X_ref, K, d, alpha, U, X, C, lxT, lxxT):
    """Simulate from x0 under the policy u_k = U_ref,k + alpha d_k + K_k (x_k (-) X_ref,k).

    With alpha = 0 and K = 0 it is the open-loop rollout of U_ref. Writes U (T, nu), X (T+1, nx),
    C (T, nc). Returns (objective, augmented objective, max violation, finite).
    """
    T = U.shape[0]
    X[0] = x0
    J = 0.0
    Ja = 0.0
    vmax = -np.inf
    for k in range(T):
        if alpha != 0.0 or K.shape[0] > 0:
            U[k] = U_ref[k] + alpha * d[k] + K[k] @ DIFFERENCE(X[k], X_ref[k])
        else:
            U[k] = U_ref[k]
        x_next, l = STAGE(X[k], U[k], k, S[k], P, C[k])
        X[k + 1] = x_next
        J += l
        al, _, _ = _al_stage(C[k], lam[k], mu[k])
        Ja += al
        for i in range(C.shape[1]):
            if C[k, i] > vmax:
                vmax = C[k, i]
    J += TERMINAL(X[T], P, lxT, lxxT)
    finite = np.isfinite(J) and np.isfinite(Ja)
    if finite:
        for k in range(T + 1):
            for j in range(X.shape[1]):
                if not np.isfinite(X[k, j]):
                    finite = False
    return J, J + Ja, vmax, finite


@njit(**_JIT)
def _augment(cx, cu, grad_w, act, lx, lu, lxx, luu, lux):
    """Add the constraint terms: grad += J_c^T (lam + I_mu c), hess += J_c^T I_mu J_c.

    Only constraints with a non-zero weight contribute, usually a handful of the nc rows, so the
    rank-one updates are done row by row.
    """
    nc, ndx = cx.shape
    nu = cu.shape[1]
    for i in range(nc):
        g = grad_w[i]
        m = act[i]
        if g == 0.0 and m == 0.0:
            continue
        cxi = cx[i]
        cui = cu[i]
        for a in range(ndx):
            lx[a] += cxi[a] * g
        for a in range(nu):
            lu[a] += cui[a] * g
        if m == 0.0:
            continue
        for a in range(ndx):
            ma = m * cxi[a]
            if ma == 0.0:
                continue
            for b in range(ndx):
                lxx[a, b] += ma * cxi[b]
        for a in range(nu):
            ma = m * cui[a]
            for b in range(nu):
                luu[a, b] += ma * cui[b]
            for b in range(ndx):
                lux[a, b] += ma * cxi[b]


@njit(**_JIT)
def _backward_pass(fx, fu, lx, lu, lxx, luu, lux, lxT, lxxT, rho, K, d):
    """Riccati recursion on the quadratized augmented Lagrangian. Returns (ok, dV1, dV2)."""
    T = fx.shape[0]
    nu = fu.shape[2]
    Vx = lxT.copy()
    Vxx = lxxT.copy()
    dV1 = 0.0
    dV2 = 0.0
    for k in range(T - 1, -1, -1):
        A = fx[k]
        B = fu[k]
        VxxA = Vxx @ A
        VxxB = Vxx @ B
        Qx = lx[k] + A.T @ Vx
        Qu = lu[k] + B.T @ Vx
        Qxx = lxx[k] + A.T @ VxxA
        Quu = luu[k] + B.T @ VxxB
        Qux = lux[k] + B.T @ VxxA
        Quu_reg = Quu + rho * np.eye(nu)
        # Cholesky by hand (nu is tiny); failure means Quu_reg is not positive definite.
        L = np.zeros((nu, nu))
        for i in range(nu):
            for j in range(i + 1):
                s = Quu_reg[i, j]
                for m in range(j):
                    s -= L[i, m] * L[j, m]
                if i == j:
                    if s <= 1e-14:
                        return False, 0.0, 0.0
                    L[i, i] = math.sqrt(s)
                else:
                    L[i, j] = s / L[j, j]
        # Solve Quu_reg [K d] = -[Qux Qu]
        rhs = np.empty((nu, Qux.shape[1] + 1))
        rhs[:, :-1] = -Qux
        rhs[:, -1] = -Qu
        for col in range(rhs.shape[1]):
            for i in range(nu):
                s = rhs[i, col]
                for m in range(i):
                    s -= L[i, m] * rhs[m, col]
                rhs[i, col] = s / L[i, i]
            for i in range(nu - 1, -1, -1):
                s = rhs[i, col]
                for m in range(i + 1, nu):
                    s -= L[m, i] * rhs[m, col]
                rhs[i, col] = s / L[i, i]
        ndx = Qx.shape[0]
        for i in range(nu):
            d[k, i] = rhs[i, -1]
            for j in range(ndx):
                K[k, i, j] = rhs[i, j]
        Kk = K[k]
        dk = d[k]
        # M = Quu K + Qux and m = Quu d + Qu give V = Q + K^T m + Qux^T d and
        # Vxx = Qxx + K^T M + Qux^T K (the standard update, grouped for small nu).
        M = Qux.copy()
        m = Qu.copy()
        for i in range(nu):
            for a in range(nu):
                q = Quu[i, a]
                m[i] += q * dk[a]
                for j in range(ndx):
                    M[i, j] += q * Kk[a, j]
        for i in range(nu):
            dV1 += dk[i] * Qu[i]
            dV2 += 0.5 * dk[i] * (m[i] - Qu[i])
        Vx = Qx.copy()
        for i in range(nu):
            for j in range(ndx):
                Vx[j] += Kk[i, j] * m[i] + Qux[i, j] * dk[i]
        Vxx = Qxx.copy()
        for i in range(nu):
            for a in range(ndx):
                ka = Kk[i, a]
                qa = Qux[i, a]
                for b in range(ndx):
                    Vxx[a, b] += ka * M[i, b] + qa * Kk[i, b]
        for a in range(ndx):
            for b in range(a + 1, ndx):
                avg = 0.5 * (Vxx[a, b] + Vxx[b, a])
                Vxx[a, b] = avg
                Vxx[b, a] = avg
    return True, dV1, dV2


def _linearize(X, U, S, P, lam, mu, C, fx, fu, lx, lu, lxx, luu, lux, cx, cu, k_begin, k_end):
    """Derivatives of the augmented Lagrangian at (X, U) for steps k_begin <= k < k_end.

    Steps are independent, so disjoint ranges may run on several threads at once.
    """
    for k in range(k_begin, k_end):
        _, grad_w, act = _al_stage(C[k], lam[k], mu[k])
        DERIVATIVES(X[k], U[k], k, S[k], P, fx[k], fu[k], lx[k], lu[k], lxx[k], luu[k], lux[k], cx[k], cu[k])
        _augment(cx[k], cu[k], grad_w, act, lx[k], lu[k], lxx[k], luu[k], lux[k])


def _improve(x0, U, S, P, lam, mu, X, C, Un, Xn, Cn, fx, fu, lx, lu, lxx, luu, lux,
             K, d, lxT, lxxT, reg, settings, J0, Ja0):
    """Backward pass and line search from a linearization at (X, U) (X is U's rollout, with
    objective J0, augmented objective Ja0 and constraints C).

    settings: [reg_min, reg_max, min_step]. On an accepted step, U, X, C hold the new iterate.
    Returns (accepted, objective, augmented objective, max violation, new regularization,
    expected decrease, status) where status is 0 ok, 3 failed, 4 non-finite.
    """
    T = U.shape[0]
    reg_min, reg_max, min_step = settings[0], settings[1], settings[2]
    TERMINAL(X[T], P, lxT, lxxT)
    while True:
        ok, dV1, dV2 = _backward_pass(fx, fu, lx, lu, lxx, luu, lux, lxT, lxxT, reg, K, d)
        if ok:
            break
        reg = max(reg * 10.0, 1e-6)
        if reg > reg_max:
            return False, J0, Ja0, 0.0, reg, 0.0, 3
    alpha = 1.0
    while alpha >= min_step:
        J, Ja, vmax, finite = ROLLOUT(x0, U, S, P, lam, mu, X, K, d, alpha, Un, Xn, Cn, lxT, lxxT)
        expected = -(alpha * dV1 + alpha * alpha * dV2)
        if finite and Ja < Ja0 and (expected <= 0.0 or (Ja0 - Ja) / expected > 1e-4):
            U[:] = Un
            X[:] = Xn
            C[:] = Cn
            reg = max(reg / 10.0, reg_min)
            return True, J, Ja, vmax, reg, Ja0 - Ja, 0
        alpha *= 0.5
    # No decrease along the Newton direction: ask for a more conservative step next time.
    reg = min(max(reg * 10.0, 1e-6), reg_max * 10.0)
    vmax = -np.inf
    for k in range(T):
        for i in range(C.shape[1]):
            vmax = max(vmax, C[k, i])
    return False, J0, Ja0, vmax, reg, 0.0, 0


@njit(**_JIT)
def update_multipliers(C, lam, mu, scaling, mu_max):
    """lambda <- max(0, lambda + mu c); mu <- min(phi mu, mu_max)."""
    for k in range(C.shape[0]):
        for i in range(C.shape[1]):
            lam[k, i] = max(0.0, lam[k, i] + mu[k, i] * C[k, i])
            mu[k, i] = min(mu[k, i] * scaling, mu_max)


# ----------------------------------------------------------------------------------------------
# Driver
# ----------------------------------------------------------------------------------------------
class Solver:
    """Preallocated AL-iLQR solver for one problem and horizon.

    Args: problem; horizon T; settings. ``solve`` may be called repeatedly (receding horizon).
    """

    def __init__(self, problem: Problem, horizon: int, settings: Settings | None = None) -> None:
        self.problem = problem
        self.horizon = T = horizon
        self.settings = settings or Settings()
        nx, ndx, nu, nc = problem.nx, problem.ndx, problem.nu, problem.nc
        z = np.zeros
        self.X, self.Xn = z((T + 1, nx)), z((T + 1, nx))
        self.U, self.Un = z((T, nu)), z((T, nu))
        self.C, self.Cn = z((T, nc)), z((T, nc))
        self.fx, self.fu = z((T, ndx, ndx)), z((T, ndx, nu))
        self.lx, self.lu = z((T, ndx)), z((T, nu))
        self.lxx, self.luu, self.lux = z((T, ndx, ndx)), z((T, nu, nu)), z((T, nu, ndx))
        self.cx, self.cu = z((T, nc, ndx)), z((T, nc, nu))
        self.K, self.d = z((T, nu, ndx)), z((T, nu))
        self.lxT, self.lxxT = z(ndx), z((ndx, ndx))
        self.lam, self.mu = z((T, nc)), z((T, nc))
        self._no_gain = z((0, nu, ndx))
        self._pool = ThreadPoolExecutor(max_workers=self.settings.threads - 1,
                                        thread_name_prefix="cilqr-linearize") if self.settings.threads > 1 else None

    def solve(self, x0: np.ndarray, U0: np.ndarray, stage: np.ndarray, params: np.ndarray,
              multipliers: np.ndarray | None = None, deadline: float | None = None) -> Result:
        """Solve from x0 (nx,) with initial controls U0 (T, nu), stage data (T, ns), params (np,).

        multipliers: optional warm start of lambda (T, nc). deadline: time.perf_counter() value past
        which the solve stops; settings.time_budget sets one relative to now.
        """
        p, s = self.problem, self.settings
        t_start = time.perf_counter()
        if s.time_budget is not None:
            budget_deadline = t_start + s.time_budget
            deadline = budget_deadline if deadline is None else min(deadline, budget_deadline)
        x0 = np.ascontiguousarray(x0, dtype=float)
        stage = np.ascontiguousarray(stage, dtype=float)
        params = np.ascontiguousarray(params, dtype=float)
        self.U[:] = U0
        self.lam[:] = 0.0 if multipliers is None else multipliers
        self.mu[:] = s.penalty_initial
        J, Ja, vmax, finite = self._rollout(x0, stage, params)
        if not finite:
            return self._result(J, vmax, 0, 0, STATUS_NON_FINITE, t_start)
        ls_settings = np.array([s.regularization_min, s.regularization_max, s.line_search_min_step])
        reg = s.regularization_initial
        iterations = outer = 0
        status = STATUS_MAX_ITERATIONS
        last_iteration = 0.0
        while iterations < s.max_iterations:
            now = time.perf_counter()
            # Deadline-aware: do not start an iteration that would likely end past the deadline
            # (the last one's duration predicts the next), so the budget bounds the solve time.
            if deadline is not None and now + last_iteration > deadline:
                status = STATUS_TIME_BUDGET
                break
            self._linearize(stage, params)
            accepted, J_new, Ja_new, vmax, reg, decrease, kstatus = p.improve(
                x0, self.U, stage, params, self.lam, self.mu, self.X,
                self.C, self.Un, self.Xn, self.Cn, self.fx, self.fu, self.lx, self.lu, self.lxx, self.luu,
                self.lux, self.K, self.d, self.lxT, self.lxxT, reg, ls_settings, J, Ja)
            iterations += 1
            last_iteration = time.perf_counter() - now
            if kstatus != 0:
                status = kstatus
                break
            inner_done = (not accepted and reg > s.regularization_max) or \
                (accepted and decrease <= s.cost_tolerance * max(1.0, abs(Ja_new))) or \
                (not accepted and reg >= 1e2)
            J, Ja = J_new, Ja_new
            if not inner_done:
                continue
            if vmax <= s.constraint_tolerance:
                status = STATUS_CONVERGED
                break
            if outer >= s.max_outer:
                break
            update_multipliers(self.C, self.lam, self.mu, s.penalty_scaling, s.penalty_max)
            outer += 1
            reg = s.regularization_initial
            # The multipliers changed the augmented objective: re-evaluate it at the current iterate.
            J, Ja, vmax, finite = self._rollout(x0, stage, params)
        if status == STATUS_MAX_ITERATIONS and vmax > s.constraint_tolerance and iterations < s.max_iterations:
            status = STATUS_FAILED
        return self._result(J, vmax, iterations, outer, status, t_start)

    def _linearize(self, stage, params) -> None:
        """Linearize every step, split over ``settings.threads`` threads (all release the GIL)."""
        T = self.horizon
        kernel = self.problem.linearize
        args = (self.X, self.U, stage, params, self.lam, self.mu, self.C,
                self.fx, self.fu, self.lx, self.lu, self.lxx, self.luu, self.lux, self.cx, self.cu)
        if self._pool is None:
            kernel(*args, 0, T)
            return
        bounds = np.linspace(0, T, self.settings.threads + 1).astype(int)
        futures = [self._pool.submit(kernel, *args, int(a), int(b)) for a, b in zip(bounds[1:-1], bounds[2:])]
        kernel(*args, 0, int(bounds[1]))
        for f in futures:
            f.result()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def _rollout(self, x0, stage, params):
        """Open-loop rollout of self.U into self.X, self.C."""
        return self.problem.rollout(x0, self.U.copy(), stage, params, self.lam, self.mu, self.X, self._no_gain,
                                    self.d, 0.0, self.U, self.X, self.C, self.lxT, self.lxxT)

    def _result(self, J, vmax, iterations, outer, status, t_start) -> Result:
        return Result(self.U.copy(), self.X.copy(), float(J), float(vmax), iterations, outer, status,
                      time.perf_counter() - t_start, self.lam.copy())


def compile_problem_function(py_func, signature):
    """Compile a problem function with its fixed signature (cached on disk, releases the GIL)."""
    return njit(signature, **_JIT)(py_func)


def make_problem(name: str, stage, derivatives, terminal, difference, nx: int, ndx: int, nu: int, nc: int,
                 version: str = "") -> Problem:
    """Bind the solver's kernels to a problem's compiled functions.

    name: identifies the problem in the kernels' cache; version: a string that changes whenever the
    problem's code does (numba's cache does not notice changes in called functions), e.g. a hash of
    the problem's source files.
    """
    tag = re.sub(r"\W", "_", f"{name}_{version}")
    key = (tag, stage, derivatives, terminal, difference)
    if key not in _BOUND:
        namespace = dict(globals())
        namespace.update(STAGE=stage, DERIVATIVES=derivatives, TERMINAL=terminal, DIFFERENCE=difference)
        bound = {}
        for kernel in (_rollout, _linearize, _improve):      # _improve calls ROLLOUT: bind it first
            fn = pytypes.FunctionType(kernel.__code__, namespace, f"{kernel.__name__}__{tag}")
            fn.__qualname__ = fn.__name__
            fn.__doc__ = kernel.__doc__
            bound[kernel.__name__] = njit(**_JIT)(fn)
            if kernel is _rollout:
                namespace["ROLLOUT"] = bound["_rollout"]
        _BOUND[key] = bound
    b = _BOUND[key]
    return Problem(stage, derivatives, terminal, difference, b["_rollout"], b["_linearize"], b["_improve"],
                   nx=nx, ndx=ndx, nu=nu, nc=nc)


_BOUND: dict = {}


def source_version(*modules) -> str:
    """A short hash of the source files of modules (for ``make_problem``'s version)."""
    h = hashlib.sha1()
    for module in modules:
        h.update(Path(module.__file__).read_bytes())
    return h.hexdigest()[:12]
