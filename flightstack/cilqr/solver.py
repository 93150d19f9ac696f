"""The solver's driver: settings, status, result, and ``Solver`` (one compiled call per solve)."""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Callable

import numba
import numpy as np

from flightstack.cilqr import kernels
from flightstack.cilqr.kernels import Cfg, Out, Status, clock
from flightstack.cilqr.problem import Problem

__all__ = ["IterationInfo", "Result", "Settings", "Solver", "Status", "clock"]


@dataclass
class Settings:
    """Every threshold of the solver, named (units: those of the cost and constraints)."""

    max_iterations: int = 50            # inner iLQR iterations, all outer loops together
    max_outer: int = 8                  # augmented-Lagrangian updates
    cost_tolerance: float = 1e-6        # relative decrease that ends an inner loop
    constraint_tolerance: float = 1e-4  # max c for "feasible" (units of c)
    penalty_initial: float = 10.0       # mu at the start of a solve
    penalty_scaling: float = 10.0       # mu <- phi mu at each outer update
    penalty_max: float = 1e8
    regularization_initial: float = 1e-6   # Levenberg-Marquardt reg on Quu, and its floor when raised
    regularization_min: float = 1e-8
    regularization_max: float = 1e8     # beyond it the backward pass has failed
    regularization_factor: float = 10.0  # reg is multiplied / divided by it
    regularization_stall: float = 1e2   # a rejected step with reg this high ends the inner loop
    line_search_min_step: float = 1e-3  # smallest alpha tried
    line_search_factor: float = 0.5     # alpha <- factor alpha after a rejected trial
    line_search_armijo: float = 1e-4    # accepted when actual / expected decrease exceeds it
    cholesky_min_pivot: float = 1e-14   # a smaller pivot of Quu + reg I means not positive definite
    time_budget: float | None = None    # s; no iteration starts that would likely end past it
    threads: int = 1                    # threads of the compiled solve (numba's pool): with 2, the
                                        # linearization and the backward pass overlap (kernels.
                                        # linearize_and_direction); the Python-driven path shares
                                        # the linearization over a thread pool
    dense_backward_pass: bool = False   # the reference backward pass (kernels.backward_pass_dense), for
                                        # tests and A/B timing; same result to rounding, slower

    def vector(self) -> np.ndarray:
        """The settings as the compiled solve reads them (indexed by ``Cfg``)."""
        v = np.empty(int(Cfg.SIZE))
        for index, name in _CFG_FIELDS:
            v[index] = getattr(self, name)
        v[Cfg.PARALLEL] = 1.0 if self.threads > 1 else 0.0
        v[Cfg.DENSE_BACKWARD] = 1.0 if self.dense_backward_pass else 0.0
        return v


#: Cfg index -> Settings field.
_CFG_FIELDS = tuple((int(Cfg[key]), name) for key, name in (
    ("MAX_ITERATIONS", "max_iterations"), ("MAX_OUTER", "max_outer"), ("COST_TOLERANCE", "cost_tolerance"),
    ("CONSTRAINT_TOLERANCE", "constraint_tolerance"), ("PENALTY_INITIAL", "penalty_initial"),
    ("PENALTY_SCALING", "penalty_scaling"), ("PENALTY_MAX", "penalty_max"),
    ("REG_INITIAL", "regularization_initial"), ("REG_MIN", "regularization_min"), ("REG_MAX", "regularization_max"),
    ("REG_FACTOR", "regularization_factor"), ("REG_STALL", "regularization_stall"),
    ("STEP_MIN", "line_search_min_step"), ("STEP_FACTOR", "line_search_factor"),
    ("ARMIJO", "line_search_armijo"), ("MIN_PIVOT", "cholesky_min_pivot")))


@dataclass
class Result:
    controls: np.ndarray       # (T, nu)
    states: np.ndarray         # (T + 1, nx)
    cost: float                # objective (without augmented terms)
    max_violation: float       # max over k, i of c_i(x_k, u_k)
    iterations: int
    outer_iterations: int
    status: Status
    solve_time: float          # s
    multipliers: np.ndarray = field(repr=False, default=None)
    profile: dict = field(default_factory=dict)    # s per step: linearize, direction, step, multipliers

    @property
    def status_name(self) -> str:
        return self.status.name.lower()

    @property
    def ok(self) -> bool:
        """Usable: finite, and feasible to the tolerance (converged or a good enough iterate)."""
        return self.status in (Status.CONVERGED, Status.MAX_ITERATIONS, Status.TIME_BUDGET) and \
            bool(np.all(np.isfinite(self.controls)))


@dataclass
class IterationInfo:
    """What a callback sees after each inner iteration (Crocoddyl's CallbackVerbose fields)."""

    iteration: int
    outer: int
    cost: float
    augmented_cost: float
    max_violation: float
    regularization: float
    step: float                 # accepted alpha, 0 when the line search failed
    decrease: float


class Solver:
    """Preallocated AL-iLQR solver for one problem and horizon.

    ``solve`` may be called repeatedly (receding horizon). Without a callback a solve is one
    compiled ``nogil`` call (``kernels.solve``; with threads > 1 its linearization and backward pass
    overlap on numba's thread pool). With a callback the same compiled steps are driven from Python: the reference
    path, identical in result.
    """

    # Without a callback, threads > 1 overlap linearization and backward pass on numba's thread
    # pool, inside the one compiled call; with a callback, the Python-driven path splits the
    # linearization over a thread pool.
    def __init__(self, problem: Problem, horizon: int, settings: Settings | None = None) -> None:
        self.problem = problem
        self.horizon = T = horizon
        self.settings = settings or Settings()
        nx, ndx, nu, nc, na = problem.nx, problem.ndx, problem.nu, problem.nc, problem.naux
        # One flat buffer holds every array of the solver; the attributes below are views of it, and
        # a compiled solve receives the buffer alone (numba unboxes each argument with the GIL held).
        self.dims = np.array([T, nx, ndx, nu, nc, na], dtype=np.int64)
        self.ws = np.zeros(kernels.workspace_size(T, nx, ndx, nu, nc, na))
        (self.traj, self.trial, self.lq, self.K, self.d, self.lxT, self.lxxT, self.lam, self.mu,
         self.out) = kernels.workspace_views(self.ws, T, nx, ndx, nu, nc, na)
        end = self.out.__array_interface__["data"][0] + self.out.nbytes
        if end != self.ws.__array_interface__["data"][0] + self.ws.nbytes:
            raise AssertionError("cilqr workspace layout and size disagree")
        self._solve_entry = None
        self._pool = None
        if self.settings.threads > 1:
            self._pool = ThreadPoolExecutor(max_workers=self.settings.threads - 1, thread_name_prefix="cilqr-linearize")

    @property
    def U(self) -> np.ndarray:
        return self.traj[0]

    @property
    def X(self) -> np.ndarray:
        return self.traj[1]

    def solve(self, x0: np.ndarray, U0: np.ndarray, stage: np.ndarray, params: np.ndarray,
              multipliers: np.ndarray | None = None, deadline: float | None = None,
              callback: Callable[[IterationInfo], None] | None = None) -> Result:
        """Solve from x0 (nx,) with initial controls U0 (T, nu), stage data (T, ns), params (np,).

        multipliers: optional warm start of lambda (T, nc). deadline: a ``clock()`` (=
        time.perf_counter()) value past which no iteration starts; settings.time_budget sets one
        relative to now. callback: called with an ``IterationInfo`` after every inner iteration.
        """
        s = self.settings
        t_start = clock()
        deadline = math.inf if deadline is None else deadline
        if s.time_budget is not None:
            deadline = min(deadline, t_start + s.time_budget)
        x0, stage, params = (np.ascontiguousarray(a, dtype=float) for a in (x0, stage, params))
        self.traj[0][:] = U0
        self.lam[:] = 0.0 if multipliers is None else multipliers
        self.mu[:] = s.penalty_initial
        cfg = s.vector()
        if callback is None:
            if s.threads > 1:
                numba.set_num_threads(min(s.threads, numba.config.NUMBA_NUM_THREADS))    # per calling thread
            self._compiled_solve(x0, stage, params, self.ws, self.dims, cfg, float(deadline))
        else:
            self._solve_stepwise(x0, stage, params, cfg, deadline, callback)
        return self._result(clock() - t_start)

    def _compiled_solve(self, *args) -> None:
        """Call the compiled solve. After the first call, through its entry point: numba's dispatch
        types every argument on each call (~0.1 ms for the thirty arrays a solve used to take, all
        of it holding the GIL); the entry point only unboxes them."""
        if self._solve_entry is None:
            kernel = self.problem.kernels["SOLVE_WORKSPACE"]
            kernel(*args)
            self._solve_entry = kernel.overloads[tuple(kernel.typeof_pyval(a) for a in args)].entry_point
            return
        self._solve_entry(*args)

    # -- the reference path: the compiled steps, driven from Python ----------------------------
    def _solve_stepwise(self, x0, stage, params, cfg, deadline, callback) -> None:
        k = self.problem.kernels
        U, X, C, AUX = self.traj
        out = self.out
        out[:] = 0.0
        no_gain = np.zeros((0,) + self.K.shape[1:])
        rollout_args = (x0, U, stage, params, self.lam, self.mu, X, no_gain, self.d, 0.0, U, X, C, AUX,
                        self.lxT, self.lxxT)
        J, Ja, vmax, finite = k["ROLLOUT"](*rollout_args)
        status = Status.MAX_ITERATIONS if finite else Status.NON_FINITE
        reg = cfg[Cfg.REG_INITIAL]
        iterations = outer = 0
        last_iteration = 0.0
        while finite and iterations < self.settings.max_iterations:
            t0 = clock()
            if t0 + last_iteration > deadline:
                status = Status.TIME_BUDGET
                break
            self._linearize(stage, params)
            t1 = clock()
            ok, reg, dV1, dV2 = k["COMPUTE_DIRECTION"](*self.lq[:7], self.lxT, self.lxxT, reg, cfg, self.K, self.d)
            t2 = clock()
            iterations += 1
            out[Out.T_LINEARIZE] += t1 - t0
            out[Out.T_DIRECTION] += t2 - t1
            if not ok:
                status = Status.FAILED
                break
            accepted, J, Ja, vmax, decrease, alpha = k["TRY_STEP"](
                x0, stage, params, self.lam, self.mu, self.traj, self.trial, self.K, self.d, self.lxT, self.lxxT,
                dV1, dV2, J, Ja, cfg)
            reg = kernels.update_regularization(reg, accepted, cfg)
            t3 = clock()
            out[Out.T_STEP] += t3 - t2
            last_iteration = t3 - t0
            if callback is not None:
                callback(IterationInfo(iterations, outer, J, Ja, vmax, reg, alpha, decrease))
            if not kernels.stopping_criteria(accepted, decrease, Ja, reg, cfg):
                continue
            if vmax <= cfg[Cfg.CONSTRAINT_TOLERANCE]:
                status = Status.CONVERGED
                break
            if outer >= self.settings.max_outer:
                break
            kernels.update_multipliers(C, self.lam, self.mu, cfg[Cfg.PENALTY_SCALING], cfg[Cfg.PENALTY_MAX])
            outer += 1
            reg = cfg[Cfg.REG_INITIAL]
            J, Ja, vmax, finite = k["ROLLOUT"](*rollout_args)
            out[Out.T_MULTIPLIERS] += clock() - t3
            if not finite:
                status = Status.NON_FINITE
        if status == Status.MAX_ITERATIONS and vmax > cfg[Cfg.CONSTRAINT_TOLERANCE] and \
                iterations < self.settings.max_iterations:
            status = Status.FAILED
        out[Out.COST], out[Out.AUGMENTED_COST], out[Out.MAX_VIOLATION] = J, Ja, vmax
        out[Out.ITERATIONS], out[Out.OUTER_ITERATIONS], out[Out.STATUS] = iterations, outer, status
        out[Out.REGULARIZATION] = reg

    def _linearize(self, stage, params) -> None:
        """Linearize every step, split over ``settings.threads`` threads (all release the GIL)."""
        T = self.horizon
        kernel = self.problem.kernels["LINEARIZE"]
        U, X, C, AUX = self.traj
        args = (X, U, stage, params, self.lam, self.mu, C, AUX, *self.lq, self.lxT, self.lxxT)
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

    def _result(self, solve_time: float) -> Result:
        o = self.out
        profile = {"linearize": o[Out.T_LINEARIZE], "direction": o[Out.T_DIRECTION], "step": o[Out.T_STEP],
                   "multipliers": o[Out.T_MULTIPLIERS], "compiled_total": o[Out.T_TOTAL],
                   "compiled_cpu": o[Out.CPU_TOTAL]}
        return Result(self.traj[0].copy(), self.traj[1].copy(), float(o[Out.COST]), float(o[Out.MAX_VIOLATION]),
                      int(o[Out.ITERATIONS]), int(o[Out.OUTER_ITERATIONS]), Status(int(o[Out.STATUS])), solve_time,
                      self.lam.copy(), profile)
