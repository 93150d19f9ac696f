"""The planner's real-time contract: a late plan costs exactly its own window, a plan is only ever
applied to the window it was solved for, and the thrust margin holds on every tick."""

import threading

import numpy as np
import pytest

from flightstack.messages import AllocationSource, AllocationStatus
from flightstack.planning.planner import PlannerSettings
from flightstack.planning.rhno import ModelOptions
from sitl.runner import build, run_scenario
from sitl.scenarios import get_scenario


def _fly(stack, plant, ticks, before_tick=None):
    """Drive the loop by hand; returns (source, plan_window) per tick."""
    planner = stack.reference_source
    sources, windows = np.empty(ticks, int), np.empty(ticks, int)
    for k in range(ticks):
        if before_tick is not None:
            before_tick(k)
        out = stack.tick(plant.sensors(k))
        plant.step(out.command.thrust)
        sources[k], windows[k] = out.command.source, planner.plan_window
    return sources, windows


def test_a_late_plan_costs_exactly_its_own_window(vehicle):
    """Real-time planner (the loop never waits), solve of window LATE held back past its handoff:
    exactly the ticks of window LATE run MBNO; every other window runs its own plan."""
    settings = PlannerSettings(horizon=60, control_horizon=20)
    stack, plant = build(vehicle, get_scenario("paper"), "cilqr", planner=settings, realtime=True)
    planner = stack.reference_source
    hc, late_window, windows = settings.control_horizon, 5, 9
    release = threading.Event()
    solve = planner.run_solver

    def run_solver(request):
        if request.window == late_window:
            release.wait(10.0)
        return solve(request)

    planner.run_solver = run_solver

    def before_tick(k):
        if k % hc == 0 and k // hc != late_window:
            planner.wait_idle(10.0)       # a punctual plan: its solve is done before the handoff
        if k == late_window * hc + 1:
            release.set()                 # the late solve ends inside its own window

    try:
        sources, plan_windows = _fly(stack, plant, windows * hc, before_tick)
    finally:
        planner.close()
    window_of_tick = np.arange(windows * hc) // hc
    from_plan = sources == AllocationSource.PLAN
    # Never a plan on a window other than its own.
    assert np.array_equal(plan_windows[from_plan], window_of_tick[from_plan])
    assert np.all(plan_windows[~from_plan] == -1)
    # MBNO exactly on the late window (and on window 0, for which no solve was due).
    expected_mbno = (window_of_tick == late_window) | (window_of_tick == 0)
    assert np.array_equal(~from_plan, expected_mbno)
    assert planner.stats.late_plans == 1 and planner.stats.fallback_windows == 1
    assert planner.stats.failed_plans == 0


def test_a_stale_plan_is_never_applied(vehicle):
    """A plan that arrives after its window is discarded, even when it is the latest result."""
    settings = PlannerSettings(horizon=60, control_horizon=20)
    stack, plant = build(vehicle, get_scenario("paper"), "cilqr", planner=settings, realtime=True)
    planner = stack.reference_source
    hc = settings.control_horizon
    gate = {2: threading.Event(), 3: threading.Event()}
    started_3 = threading.Event()
    solve = planner.run_solver

    def run_solver(request):
        if request.window == 3:
            started_3.set()           # plan 2 is stored by now: the worker took the next handoff
        if request.window in gate:
            gate[request.window].wait(10.0)
        return solve(request)

    planner.run_solver = run_solver

    def before_tick(k):
        if k % hc == 0 and k // hc not in gate:
            planner.wait_idle(10.0)
        if k == 2 * hc + 1:
            gate[2].set()             # plan 2 ends during window 2: too late
        if k == 3 * hc:
            started_3.wait(10.0)      # at this handoff plan 2 is the latest result: not for window 3
        if k == 3 * hc + 1:
            gate[3].set()

    try:
        sources, plan_windows = _fly(stack, plant, 6 * hc, before_tick)
    finally:
        planner.close()
    window_of_tick = np.arange(6 * hc) // hc
    from_plan = sources == AllocationSource.PLAN
    assert np.array_equal(plan_windows[from_plan], window_of_tick[from_plan])
    assert np.array_equal(~from_plan, np.isin(window_of_tick, [0, 2, 3]))


@pytest.mark.parametrize("margin", [ModelOptions.thrust_margin])
def test_thrust_margin_holds_on_every_tick_with_exact_wrench(vehicle, margin):
    """With margin m, no CiLQR tick of a paper segment (30-31 s, where motors rest on zero without
    it) commands a motor below m, and the wrench is still reproduced exactly."""
    settings = PlannerSettings(model=ModelOptions(thrust_margin=margin))
    result = run_scenario("paper", "cilqr", vehicle=vehicle, duration=31.0, planner=settings)
    log = result.log
    segment = log["t"] >= 30.0
    u = log["u_cmd"][segment]
    status = log["alloc_status"][segment]
    assert np.all(status == AllocationStatus.OK)
    assert u.min() >= vehicle.thrust_min[0] + margin - 1e-9
    made = u @ vehicle.allocation_matrix.T
    assert np.max(np.abs(made - log["wrench_request"][segment])) < 1e-8
    # Without the margin the same segment does rest a motor on zero (the test is not vacuous).
    plain = run_scenario("paper", "cilqr", vehicle=vehicle, duration=31.0,
                         planner=PlannerSettings(model=ModelOptions(thrust_margin=0.0)))
    assert plain.log["u_cmd"][plain.log["t"] >= 30.0].min() <= 1e-6
