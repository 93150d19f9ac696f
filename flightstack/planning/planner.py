"""The receding-horizon CiLQR planner as a nullspace reference source (docs/design.md, section 3).

Real-time contract, handoff mode (the default). Ticks are grouped in windows of h_c ticks (40 ms).
At the first tick k_j of window j:

1. the plan solved for window j, if it arrived, is finite, did not fail and meets the constraints,
   becomes the allocator's X_ref for ticks k_j .. k_j + h_c - 1; otherwise MBNO runs the window
   (a *fallback window*), and a late plan is thrown away;
2. a solve for window j + 1 starts: the prediction model carries the current state over window j
   with the X in force (the plan, or the last applied X held where MBNO runs), and CiLQR optimizes
   the h steps from k_j + h_c on.

On the loop thread a handoff only copies (the state, the X in force over window j, a snapshot of
the setpoint source, the previous plan); the planner thread computes the reference rows, the
predicted start state and the warm start, then runs the whole solve in one compiled ``nogil`` call.
Each plan carries the id of the window it was solved for, and is applied to that window only.

In lockstep the loop waits for the solve at each handoff, so runs are deterministic; in real time it
never waits. The paper's idealized zero-latency mode solves at k_j from the state at k_j and applies
the plan at once (lockstep only: a real vehicle cannot do this). Whatever the source of X_ref, the
allocator's nullspace QP enforces the motor bounds on every tick.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from flightstack import cilqr
from flightstack.estimation.thrust_gain import prior_gain_std
from flightstack.planning import rhno
from flightstack.messages import ActuatorCommand, StateEstimate
from flightstack.params import ParamBinding, default
from flightstack.runtime.perf import SampleRing
from flightstack.runtime.threads import pin_thread
from flightstack.setpoint.sources import ReferencePreview, SetpointSource
from flightstack.vehicle.params import VehicleParams

LATENCY_MODES = ("handoff", "zero")
WARM_STARTS = ("paper", "shifted")


@dataclass
class PlannerSettings:
    horizon: int = 300                  # h, prediction steps (0.6 s = 4 max(tau))
    control_horizon: int = 20           # h_c, ticks per window (40 ms)
    latency: str = "handoff"            # "handoff" (real-time contract) | "zero" (the paper's ideal)
    warm_start: str = "paper"           # "paper": last applied X replicated + noise | "shifted"
    warm_start_noise: float = 0.01      # sigma of the paper's warm-start noise [N]
    seed: int = 0
    max_iterations: int = int(default("RHNO_MAX_ITER"))   # inner iLQR iterations per solve (measured: 3 reach the
                                        # smoothness of 8 on the paper scenario at a third of the time)
    max_outer: int = 4
    time_budget: float | None = None    # s per solve; None: 0.019 s in real time (half the cadence,
                                        # less a margin), none in lockstep (keeps runs deterministic)
    threads: int | None = None          # threads sharing the linearization (numba's pool, inside the
                                        # compiled solve); None: 2 in lockstep (the loop waits anyway),
                                        # 1 in real time (the loop keeps its core to itself)
    violation_tolerance: float = 0.5    # N; a plan whose u_cmd leaves the bounds by more is "failed"
    snapshot_windows: tuple = ()        # windows whose OCP (start state, stage rows, initial guess) to keep
    keep_predictions: bool = False      # keep every plan's predicted trajectory (CiLQRPlanner.predictions;
                                        # the 3D view of a run, sitl/viz.py); the latest is always kept
    model: rhno.ModelOptions = field(default_factory=rhno.ModelOptions)

    def __post_init__(self) -> None:
        if self.latency not in LATENCY_MODES:
            raise ValueError(f"latency must be one of {LATENCY_MODES}, got {self.latency!r}")
        if self.warm_start not in WARM_STARTS:
            raise ValueError(f"warm_start must be one of {WARM_STARTS}, got {self.warm_start!r}")
        if not (1 <= self.control_horizon <= self.horizon):
            raise ValueError("need 1 <= control_horizon <= horizon")


@dataclass(frozen=True, slots=True)
class PlannerStatus:
    """The planner's counters as they stood at one handoff (the loop thread takes it after the plan for
    the window is collected and before the next solve starts: in lockstep, the same in every run)."""

    tick: int
    windows: int
    plan_windows: int
    fallback_windows: int
    unplanned_windows: int
    solves: int
    late_plans: int
    skipped_solves: int
    failed_plans: int
    last_solve_ms: float          # wall clock: differs between identical runs
    last_iterations: int
    last_slack_ms: float          # wall clock
    plan_window: int              # the window whose plan runs from this handoff on; -1: MBNO


@dataclass
class PlannerStats:
    """Counters of the planner (PX4-style perf counters)."""

    windows: int = 0              # windows handed off
    plan_windows: int = 0         # windows run from a plan
    fallback_windows: int = 0     # windows run by MBNO because their plan was late, failed or skipped
    unplanned_windows: int = 0    # windows run by MBNO by design: no solve was due for them (the
                                  # first window, and the first after idle ticks on the ground)
    solves: int = 0
    late_plans: int = 0           # plans not ready at their window's handoff (real time only)
    skipped_solves: int = 0       # handoffs replaced by a newer one before their solve could start
    failed_plans: int = 0         # raised, not finite, solver failure, or constraint violation
    # Preallocated rings, so that a vehicle served for hours keeps flat memory: the last 131,072
    # solves (~87 min at 25 solves/s), 1 MiB each.
    solve_times: SampleRing = field(default_factory=SampleRing)    # s
    iterations: SampleRing = field(default_factory=SampleRing)
    errors: list = field(default_factory=list)          # messages of raised solves (first 100)
    # Slack of each plan collected at its handoff: handoff time minus the time the plan was ready [s]
    # (real time; negative would be late, and such plans are discarded instead).
    slack: SampleRing = field(default_factory=SampleRing)
    # Time the planner thread held the GIL per window: its Python work around the compiled calls [s].
    gil_hold: SampleRing = field(default_factory=SampleRing)
    # Where the solves spent their time, summed [s] (cilqr.Result.profile), and their iterations.
    profile: dict = field(default_factory=dict)
    profiled_iterations: int = 0

    def status(self, tick: int, plan_window: int) -> PlannerStatus:
        return PlannerStatus(tick, self.windows, self.plan_windows, self.fallback_windows, self.unplanned_windows,
                             self.solves, self.late_plans, self.skipped_solves, self.failed_plans,
                             self.solve_times.last() * 1e3 if self.solve_times else float("nan"),
                             int(self.iterations.last()) if self.iterations else 0,
                             self.slack.last() * 1e3 if self.slack else float("nan"), plan_window)

    def summary(self) -> dict:
        t = self.solve_times.values() * 1e3
        it = self.iterations.values()
        slack = self.slack.values()
        gil = self.gil_hold.values()
        return {
            "planner_windows": self.windows, "planner_plan_windows": self.plan_windows,
            "planner_fallback_windows": self.fallback_windows, "planner_solves": self.solves,
            "planner_unplanned_windows": self.unplanned_windows,
            "planner_late_plans": self.late_plans, "planner_failed_plans": self.failed_plans,
            "planner_skipped_solves": self.skipped_solves,
            "planner_solve_ms_p50": float(np.percentile(t, 50)) if t.size else None,
            "planner_solve_ms_p99": float(np.percentile(t, 99)) if t.size else None,
            "planner_solve_ms_max": float(t.max()) if t.size else None,
            "planner_iterations_mean": float(it.mean()) if it.size else None,
            "planner_slack_ms_min": float(slack.min() * 1e3) if slack.size else None,
            "planner_gil_hold_us_p50": float(np.percentile(gil, 50) * 1e6) if gil.size else None,
            "planner_gil_hold_us_p99": float(np.percentile(gil, 99) * 1e6) if gil.size else None,
        }


@dataclass(frozen=True)
class Prediction:
    """A valid plan's predicted trajectory: the positions the prediction model expects over the
    horizon from the plan's first tick (what the 3D view draws; sitl/viz.py)."""

    window: int                  # the window the plan was solved for
    start_tick: int              # the tick the predicted trajectory starts at (the window's first)
    positions: np.ndarray        # (h + 1, 3) m, world
    solve_time_s: float          # s, the solve's wall time
    iterations: int


@dataclass
class _Handoff:
    """What the loop thread hands over at the first tick of window j: copies and a snapshot only."""

    window: int                  # the window the solve is for (j + 1; j in zero-latency mode)
    tick: int                    # k_j
    x_now: np.ndarray            # (nx,) prediction state at k_j
    gap_controls: np.ndarray     # (h_c, k) X in force over window j (handoff mode)
    last_x: np.ndarray           # (k,) the last applied X
    preview: ReferencePreview
    previous: "_Plan | None"     # the latest plan collected (for a shifted warm start)
    params: np.ndarray           # the model's data at the handoff (bounds may change later)


@dataclass
class _Request:
    window: int
    start_tick: int
    x_start: np.ndarray          # (nx,)
    stage: np.ndarray            # (h, 24)
    controls_init: np.ndarray    # (h, k)
    multipliers: np.ndarray | None
    params: np.ndarray           # the model's data for this solve (its handoff's)
    kernel_cpu: float = 0.0      # s of thread CPU time in the compiled row and prediction kernels

@dataclass
class _Plan:
    window: int
    controls: np.ndarray         # (h, k), the whole solution (for a shifted warm start)
    multipliers: np.ndarray
    valid: bool
    ready_at: float = 0.0        # time.perf_counter() when the solve finished
    gil_time: float = 0.0        # s the planner thread ran Python (held the GIL) for this window
    compiled_cpu: float = 0.0    # s of thread CPU time inside the compiled solve


#: The planner's model options the RHNO_* parameters set (declared in flightstack/params/planner.py).
MODEL_PARAM_FIELDS = {"RHNO_SMOOTH": "smoothing", "RHNO_WRENCH_W": "wrench_weight", "RHNO_LEAK_W": "leak_weight",
                      "RHNO_THR_MARGIN": "thrust_margin"}


def planner_param_bindings(settings: Callable[[], PlannerSettings], set_model: Callable[..., None] | None = None,
                           set_max_iterations: Callable[[int], None] | None = None) -> list[ParamBinding]:
    """RHNO_MAX_ITER and the model's RHNO_* from ``settings()``. A planner is rebuilt when the
    allocator switches, so the settings outlive it: ``set_model(**changes)`` and
    ``set_max_iterations(n)`` are the owner's (the server's), which pass them on to the live planner
    (None: read only)."""
    def model(name: str, attr: str) -> ParamBinding:
        apply = None if set_model is None else (lambda v: set_model(**{attr: float(v)}))
        return ParamBinding(name, lambda: float(getattr(settings().model, attr)), apply)
    iterations = None if set_max_iterations is None else (lambda v: set_max_iterations(int(v)))
    return [ParamBinding("RHNO_MAX_ITER", lambda: float(settings().max_iterations), iterations),
            *(model(name, attr) for name, attr in MODEL_PARAM_FIELDS.items())]


class CiLQRPlanner:
    """Implements ``runtime.NullspaceReferenceSource`` with the CiLQR planner.

    Args:
        vehicle: vehicle parameters (the prediction model's data).
        setpoint_source: the source the controller tracks (its preview feeds the prediction).
        settings: planner settings.
        realtime: True when the loop is paced by the wall clock (never wait for a plan).
        report: callable(str) for messages (plan failures).
    """

    def __init__(self, vehicle: VehicleParams, setpoint_source: SetpointSource,
                 settings: PlannerSettings | None = None, realtime: bool = False, report=None) -> None:
        self.vehicle = vehicle
        self.setpoints = setpoint_source
        self.settings = s = settings or PlannerSettings()
        if realtime and s.latency == "zero":
            raise ValueError("zero-latency mode needs lockstep: it stops the loop for every solve")
        self.realtime = realtime
        self.report = report or (lambda message: None)
        self.u_min = np.array(vehicle.thrust_min, float)      # per-motor bounds [N] (a failed motor: [0, 0])
        self.u_max = np.array(vehicle.thrust_max, float)
        # What is still unknown of each motor's gain (sigma_i^2, the leakage term's): the estimator's
        # prior until the stack shares its variance (set_gain_variance).
        self.gain_variance = prior_gain_std(vehicle.rotor_count) ** 2
        self.params = rhno.pack_params(vehicle, s.model, gain_variance=self.gain_variance)
        self.problem = rhno.problem(vehicle)
        self.solver = cilqr.Solver(self.problem, s.horizon, cilqr.Settings(
            max_iterations=s.max_iterations, max_outer=s.max_outer,
            time_budget=s.time_budget if s.time_budget is not None else (0.019 if realtime else None),
            threads=s.threads or (1 if realtime else 2)))
        self.stats = PlannerStats()
        #: The counters at the latest handoff (the flight log's rhno_planner_status), or None before one.
        self.status: PlannerStatus | None = None
        self.snapshots: dict[int, _Request] = {}    # window -> the OCP solved for it (benchmarks)
        k = vehicle.nullspace.shape[1]
        self._last_applied = np.zeros(k)
        self._window_controls: np.ndarray | None = None   # X_ref for the current window, or None
        self._window_start = 0
        self._window_plan_id = -1
        self.plan_window = -1        # id of the window whose plan runs this tick; -1: MBNO
        # The latest valid plan's trajectory (replaced whole by the planner thread, so any thread
        # may read it), and with settings.keep_predictions all of them.
        self.prediction: Prediction | None = None
        self.predictions: list[Prediction] | None = [] if s.keep_predictions else None
        self._previous: _Plan | None = None
        self._due_windows: set[int] = set()             # windows a solve was started (or skipped) for
        # Worker thread: one request at a time, handed over under a condition variable.
        self._cv = threading.Condition()
        self._pending: _Handoff | None = None
        self._busy = False
        self._result: _Plan | None = None
        self._stop = False
        self._warm_up()
        self._thread = threading.Thread(target=self._worker, name="cilqr-planner", daemon=True)
        self._thread.start()

    def _warm_up(self) -> None:
        """Load every compiled kernel (one short solve at hover) so the first real solve is not late."""
        v, s = self.vehicle, self.settings
        hover = cilqr.Solver(self.problem, 2 * s.control_horizon, cilqr.Settings(max_iterations=1, threads=1))
        u_hover = v.allocation_pinv @ v.hover_wrench_body()
        x = rhno.pack_state(np.zeros(3), np.zeros(3), np.eye(3), np.zeros(3), np.zeros(3), np.clip(u_hover, 0, None))
        stage = np.ascontiguousarray(self.setpoints.preview_source(0).rows(0, 2 * s.control_horizon))
        k = v.nullspace.shape[1]
        rhno.simulate(x, np.zeros((s.control_horizon, k)), np.ascontiguousarray(stage[:s.control_horizon]), self.params)
        hover.solve(x, np.zeros((2 * s.control_horizon, k)), stage, self.params)

    # -- bounds and model (loop or bridge thread) ------------------------------------------------
    def set_actuator_bounds(self, u_min: np.ndarray, u_max: np.ndarray) -> None:
        """Per-motor bounds (n,) [N] for the solves handed off from now on (a failed motor: [0, 0]).
        A solve in progress keeps the bounds it started with (each handoff carries its params); the
        plan-tracking QP enforces the new bounds on every tick meanwhile."""
        params = rhno.pack_params(self.vehicle, self.settings.model, u_min, u_max, self.gain_variance)
        self.u_min, self.u_max = np.array(u_min, float), np.array(u_max, float)
        self.params = params

    def set_gain_variance(self, variance: np.ndarray) -> None:
        """sigma_i^2 (n,), what is still unknown of each motor's thrust gain relative to the gains the
        allocator uses (``ThrustGainEstimator.allocation_error_variance``), for the solves handed off
        from now on (as ``set_actuator_bounds``: each handoff carries its params)."""
        variance = np.array(variance, float)
        if np.array_equal(variance, self.gain_variance):
            return
        self.params = rhno.with_gain_variance(self.params, variance)
        self.gain_variance = variance

    def repack(self, vehicle: VehicleParams, model: rhno.ModelOptions) -> None:
        """New gains or model options (parameters set in flight), keeping the motor bounds and gain variances."""
        self.vehicle = vehicle
        self.params = rhno.pack_params(vehicle, model, self.u_min, self.u_max, self.gain_variance)

    # -- NullspaceReferenceSource ------------------------------------------------------------
    def reference(self, tick: int, estimate: StateEstimate, controller_integral: np.ndarray) -> np.ndarray | None:
        hc = self.settings.control_horizon
        if tick % hc == 0:
            self._handoff(tick, estimate, controller_integral)
        offset = tick - self._window_start
        if self._window_controls is None or not 0 <= offset < len(self._window_controls):
            self.plan_window = -1
            return None          # no plan, or the loop skipped a handoff (idle ticks): MBNO
        self.plan_window = self._window_plan_id
        return self._window_controls[offset]

    def after_tick(self, tick: int, command: ActuatorCommand) -> None:
        self._last_applied = command.nullspace_coordinates

    # -- handoff (loop thread: copies only) ----------------------------------------------------
    def _handoff(self, tick: int, estimate: StateEstimate, integral: np.ndarray) -> None:
        s = self.settings
        hc = s.control_horizon
        window = tick // hc
        self.stats.windows += 1
        x_now = rhno.pack_state(estimate.position, estimate.velocity, estimate.attitude,
                                estimate.angular_velocity, integral, estimate.motor_thrust)
        preview = self.setpoints.preview_source(tick)
        if s.latency == "zero":
            handoff = _Handoff(window, tick, x_now, None, self._last_applied.copy(), preview, self._previous,
                               self.params)
            self._install(tick, window, self._solve(self._prepare(handoff)))
            self._publish_status(tick)
            return
        self._install(tick, window, self._collect(window))
        self._publish_status(tick)
        # The solve for window j + 1 starts from the state predicted over window j with the X in
        # force there: the plan's rows, or the last applied X held where MBNO runs.
        if self._window_controls is not None:
            gap_controls = self._window_controls.copy()
        else:
            gap_controls = np.tile(self._last_applied, (hc, 1))
        self._submit(_Handoff(window + 1, tick, x_now, gap_controls, gap_controls[-1].copy(), preview,
                              self._previous, self.params))

    def _publish_status(self, tick: int) -> None:
        """Between the collected plan and the next solve's start, so that no planner-thread update can
        fall on either side of it in lockstep."""
        self.status = self.stats.status(tick, self._window_plan_id if self._window_controls is not None else -1)

    def _install(self, tick: int, window: int, plan: _Plan | None) -> None:
        self._window_start = tick
        if plan is not None and plan.window == window and plan.valid:
            self._window_controls = plan.controls[:self.settings.control_horizon]
            self._window_plan_id = plan.window
            self.stats.plan_windows += 1
        else:
            self._window_controls = None
            if window in self._due_windows or self.settings.latency == "zero":
                self.stats.fallback_windows += 1
            else:
                self.stats.unplanned_windows += 1
        self._due_windows.discard(window)
        if plan is not None:
            self._previous = plan

    # -- planner thread ------------------------------------------------------------------------
    def _prepare(self, handoff: _Handoff) -> _Request:
        """Reference rows over the horizon, the predicted start state and the warm start."""
        s = self.settings
        h, hc = s.horizon, s.control_horizon
        cpu0 = time.thread_time()
        params = handoff.params
        if s.latency == "zero":
            stage = handoff.preview.rows(handoff.tick, h)
            x_start, start_tick = handoff.x_now, handoff.tick
        else:
            rows = handoff.preview.rows(handoff.tick, hc + h)
            states, _ = rhno.simulate(handoff.x_now, handoff.gap_controls, np.ascontiguousarray(rows[:hc]),
                                      params)
            stage, x_start, start_tick = rows[hc:], states[-1], handoff.tick + hc
        kernel_cpu = time.thread_time() - cpu0           # rows and prediction, not the warm start
        request = self._make_request(handoff.window, start_tick, x_start, stage, handoff.last_x, handoff.previous,
                                     params)
        request.kernel_cpu = kernel_cpu
        return request

    def _make_request(self, window, start_tick, x_start, stage, last_x, prev, params) -> _Request:
        s = self.settings
        h, hc = s.horizon, s.control_horizon
        multipliers = None
        if s.warm_start == "shifted" and prev is not None and prev.valid and prev.window == window - 1:
            controls = np.vstack([prev.controls[hc:], np.tile(prev.controls[-1], (hc, 1))])
            multipliers = np.vstack([prev.multipliers[hc:], np.tile(prev.multipliers[-1], (hc, 1))])
        else:
            rng = np.random.default_rng([s.seed, window])
            controls = np.tile(last_x, (h, 1)) + rng.normal(0.0, s.warm_start_noise, (h, len(last_x)))
        return _Request(window, start_tick, np.ascontiguousarray(x_start), np.ascontiguousarray(stage),
                        np.ascontiguousarray(controls), multipliers, params)

    def _submit(self, handoff: _Handoff) -> None:
        self._due_windows.add(handoff.window)          # from here on, a missing plan is a fallback
        with self._cv:
            if self._pending is not None:
                # Never started (the worker is still on a late solve): the newer handoff replaces it.
                self.stats.skipped_solves += 1
            # While a late solve finishes, this one waits as pending and starts right after it, so
            # that one late plan costs its own window only, not the next one too.
            self._pending = handoff
            self._cv.notify_all()

    def _collect(self, window: int) -> _Plan | None:
        with self._cv:
            if not self.realtime:
                while self._pending is not None or self._busy:
                    self._cv.wait()
            result = self._result
            if result is not None and result.window < window:
                self._result = result = None      # a late plan: its window is gone, never apply it
            if result is None or result.window != window:
                if window >= 1 and (self._busy or self._pending is not None):
                    self.stats.late_plans += 1
                return None
            self._result = None
            self.stats.slack.append(time.perf_counter() - result.ready_at)
            self.stats.gil_hold.append(result.gil_time)
            return result

    def _worker(self) -> None:
        if self.realtime and self.solver.settings.threads == 1:
            # One solver thread: a core of its own. With more, the thread pool it launches inherits
            # this thread's affinity, so it stays unpinned (the loop thread keeps its pin and, where
            # granted, SCHED_FIFO priority over them).
            pin_thread("planner")
        while True:
            with self._cv:
                while self._pending is None and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                handoff, self._pending = self._pending, None
                self._busy = True
            cpu_wake = time.thread_time()
            request = self._prepare(handoff)
            plan = self._solve(request)
            plan.ready_at = time.perf_counter()
            # GIL hold of this window: the thread's CPU time outside the compiled kernels (the
            # solve, the reference rows, the prediction), i.e. its Python work. CPU time, not wall
            # time, so that waiting for the GIL does not count as holding it.
            plan.gil_time = max(0.0, time.thread_time() - cpu_wake - plan.compiled_cpu - request.kernel_cpu)
            with self._cv:
                self._busy = False
                self._result = plan
                self._cv.notify_all()

    def _solve(self, request: _Request) -> _Plan:
        """Run CiLQR on a request; never raises (a raising solve is a failed plan)."""
        self.stats.solves += 1
        if request.window in self.settings.snapshot_windows:
            self.snapshots[request.window] = request
        k = self.vehicle.nullspace.shape[1]
        try:
            result = self.run_solver(request)
        except Exception as exc:                       # noqa: BLE001: any solver fault is a failed plan
            self.stats.failed_plans += 1
            if len(self.stats.errors) < 100:
                self.stats.errors.append(f"window {request.window}: {type(exc).__name__}: {exc}")
            self.report(f"planner: solve for window {request.window} raised {type(exc).__name__}: {exc}")
            return _Plan(request.window, np.zeros((self.settings.horizon, k)), np.zeros((1, 1)), False)
        for step, seconds in result.profile.items():
            self.stats.profile[step] = self.stats.profile.get(step, 0.0) + seconds
        self.stats.profiled_iterations += result.iterations
        self.stats.solve_times.append(result.solve_time)
        self.stats.iterations.append(result.iterations)
        valid = (result.status not in (cilqr.Status.FAILED, cilqr.Status.NON_FINITE)
                 and bool(np.all(np.isfinite(result.controls)))
                 and result.max_violation <= self.settings.violation_tolerance)
        if not valid:
            self.stats.failed_plans += 1
            self.report(f"planner: plan for window {request.window} rejected "
                        f"({result.status_name}, max violation {result.max_violation:.3g} N)")
        if valid:
            self._keep_prediction(request, result)
        return _Plan(request.window, result.controls, result.multipliers, valid,
                     compiled_cpu=result.profile.get("compiled_cpu", 0.0))

    def _keep_prediction(self, request: _Request, result: cilqr.Result) -> None:
        prediction = Prediction(request.window, request.start_tick, result.states[:, :3].copy(),
                                result.solve_time, result.iterations)
        self.prediction = prediction
        if self.predictions is not None:
            self.predictions.append(prediction)

    def run_solver(self, request: _Request) -> cilqr.Result:
        """The solve itself (a separate method so that tests can inject faults)."""
        return self.solver.solve(request.x_start, request.controls_init, request.stage, request.params,
                                 multipliers=request.multipliers)

    def wait_idle(self, timeout: float | None = None) -> bool:
        """Block until no solve is pending or running (tests, and lockstep harnesses)."""
        with self._cv:
            return self._cv.wait_for(lambda: self._pending is None and not self._busy, timeout)

    def close(self) -> None:
        """Finish the solve in progress (so that the counters are final), then stop the worker."""
        with self._cv:
            while self._pending is not None or self._busy:
                self._cv.wait(timeout=1.0)
            self._stop = True
            self._cv.notify_all()
        self._thread.join(timeout=5.0)
        self.solver.close()
