"""The real-time budget's verdicts (tools/rt_budget.py) without the wall clock: the statistical test of
overruns against an independent computation and against simulated Poisson noise, the stack's-share
checks on reports built by hand, and the stall injector in a lockstep flight."""

import math
import sys

import numpy as np
import pytest

from repo import REPO

ROOT = REPO
sys.path.insert(0, str(ROOT / "tools"))

import rt_budget  # noqa: E402

from flightstack.runtime import TICK_STAGES  # noqa: E402
from flightstack.runtime.stall import STAGE_CALLS, inject_stall, parse_stall  # noqa: E402


def _binomial_tail(k: int, n: int, p: float) -> float:
    """P(X >= k), X ~ Binomial(n, p), summed term by term (independent of scipy)."""
    return sum(math.comb(n, i) * p ** i * (1 - p) ** (n - i) for i in range(k, n + 1))


@pytest.mark.parametrize("events, exposure, ref_events, ref_exposure",
                         [(10, 30000, 3, 15000), (1, 30000, 0, 15000), (7, 10000, 2, 30000), (40, 1000, 1, 1000)])
def test_excess_events_p_value_is_the_conditional_binomial_tail(events, exposure, ref_events, ref_exposure):
    expected = _binomial_tail(events, events + ref_events, exposure / (exposure + ref_exposure))
    assert rt_budget.excess_events_p_value(events, exposure, ref_events, ref_exposure) == pytest.approx(expected, rel=1e-9)


def test_no_events_never_fail():
    assert rt_budget.excess_events_p_value(0, 30000, 0, 15000) == 1.0
    assert rt_budget.excess_events_p_value(0, 30000, 9, 15000) == 1.0


def test_noise_alone_fails_the_overrun_test_at_most_alpha_and_a_real_excess_fails_it():
    """Equal Poisson rates (the platform's noise only): the false-failure rate is at most alpha (the
    conditional test is conservative for discrete counts). Six times the floor's rate: it fails nine runs
    in ten (its power; docs/performance.md gives the table)."""
    rng = np.random.default_rng(7)
    alpha, trials = 1e-3, 20000
    run_ticks, floor_ticks = 30000, 15000            # a 60 s run against a 30 s floor
    rate = 8 / 30000                                  # 8 overruns a minute, the high end seen on our VM
    run_counts = rng.poisson(rate * run_ticks, trials)
    floor_counts = rng.poisson(rate * floor_ticks, trials)
    p = np.array([rt_budget.excess_events_p_value(int(a), run_ticks, int(b), floor_ticks)
                  for a, b in zip(run_counts, floor_counts)])
    assert (p < alpha).mean() <= alpha + 3 * math.sqrt(alpha / trials)
    excess = rng.poisson(6 * rate * run_ticks, 400)
    floor = rng.poisson(rate * floor_ticks, 400)
    caught = np.mean([rt_budget.excess_events_p_value(int(a), run_ticks, int(b), floor_ticks) < alpha
                      for a, b in zip(excess, floor)])
    assert caught > 0.8


def _stage(p99_ms: float, count: int = 30000) -> dict:
    return {"count": count, "p50_ms": p99_ms / 3, "p99_ms": p99_ms, "max_ms": 3 * p99_ms, "p99_windowed_ms": p99_ms}


def _report(stall_stage: str | None = None, stall_ms: float = 0.5, planner: bool = True) -> dict:
    """A served CiLQR run whose stages cost what the paced-alone flight's do (plus a stall)."""
    paced = {"estimator": 0.02, "setpoint": 0.04, "controller": 0.03, "handoff": 0.05, "allocator": 0.08,
             "thrust_gain": 0.03, "tick": 0.25}
    run = dict(paced)
    if stall_stage is not None:
        run[stall_stage] += stall_ms
        run["tick"] += stall_ms
    planner_summary = {"planner_solve_ms_p99": 14.0, "planner_solve_ms_p99_windowed": 14.0,
                       "planner_solve_ms_max": 17.0, "planner_fallback_windows": 1,
                       "planner_windows": 1500, "fallback_rate": 1 / 1500}
    report = {
        "allocator": "cilqr", "ticks": 30000, "overruns": 6, "overrun_rate": 2e-4,
        "stages": {name: _stage(v) for name, v in run.items()},
        "paced_alone": {"stages": {name: _stage(v, 5000) for name, v in paced.items()}, "p50_ms": 0.08,
                        "p99_ms": 0.25, "max_ms": 1.0, "overruns": 1, "ticks": 5000},
        "platform_floor": {"ticks": 15000, "overruns": 4, "overrun_rate": 4 / 15000, "start_jitter_p99_ms": 0.6,
                           "start_jitter_max_ms": 12.0, "overruns_before_after": (2, 2),
                           "unit_p50_ms": 0.05, "unit_p99_ms": 0.1},
        "baseline": {"p50_ms": 0.04, "p99_ms": 0.07, "max_ms": 0.5},
        "start_jitter": {"p99_ms": 0.7}, "bridge": {"p99_ms": 3.0}, "bridge_cpu": _stage(0.4),
    }
    if planner:
        report["planner"] = dict(planner_summary)
        report["paced_alone"]["planner"] = dict(planner_summary, planner_windows=250, planner_fallback_windows=0)
    return report


def _budgets():
    import tomllib
    return (tomllib.loads((ROOT / "tools" / "budgets" / "default.toml").read_text()),
            tomllib.loads((ROOT / "tools" / "budgets" / "absolute.toml").read_text()))


def test_a_clean_run_passes_the_stack_share_and_the_platform_explains_its_absolute_failures():
    budget, absolute = _budgets()
    report = _report()
    assert not rt_budget.verdict(rt_budget.stack_share_checks(report, budget), rt_budget.STACK)
    platform = rt_budget.platform_checks(report, absolute)
    failed = rt_budget.verdict(platform, rt_budget.PLATFORM)
    assert {c.what for c in failed} >= {"tick overrun rate", "tick start jitter p99 [ms]"}
    assert all("platform floor explains it" in c.note for c in failed if c.what != "bridge work p99 [ms]")


@pytest.mark.parametrize("stage", list(STAGE_CALLS))
def test_a_half_millisecond_stall_in_any_stage_fails_that_stage_and_the_tick(stage):
    budget, _ = _budgets()
    failed = {c.what for c in rt_budget.verdict(rt_budget.stack_share_checks(_report(stage), budget), rt_budget.STACK)}
    assert failed == {f"{stage} p99 [ms]", "tick p99 [ms]", f"{stage} p99 in platform units",
                      "tick p99 in platform units"}


@pytest.mark.parametrize("stage", list(STAGE_CALLS))
def test_a_stage_twice_as_slow_in_both_flights_fails_in_platform_units_only(stage):
    """A regression in the stack's own code slows the paced-alone reference too: the ratio to it stays
    1, the platform units see it."""
    budget, _ = _budgets()
    report = _report()
    units = budget["stack"]["stage_p99_units"][stage]
    slow = units * report["platform_floor"]["unit_p99_ms"] * 1.2
    for stages in (report["stages"], report["paced_alone"]["stages"]):
        stages[stage] = _stage(slow, stages[stage]["count"])
    failed = {c.what for c in rt_budget.verdict(rt_budget.stack_share_checks(report, budget), rt_budget.STACK)}
    assert failed == {f"{stage} p99 in platform units"}


def test_overruns_beyond_the_floor_fail_and_the_headroom_of_a_stage_is_the_stall_it_tolerates():
    budget, _ = _budgets()
    report = _report()
    report["overruns"] = 40
    failed = rt_budget.verdict(rt_budget.stack_share_checks(report, budget), rt_budget.STACK)
    assert [c.what for c in failed] == ["tick overruns beyond the floor"]
    check = next(c for c in rt_budget.stack_share_checks(_report(), budget) if c.what == "controller p99 [ms]")
    ratio, slack = budget["stack"]["stage_p99_ratio"]["controller"], budget["stack"]["stage_slack_ms"]
    assert check.headroom == pytest.approx(max(ratio * 0.03, 0.03 + slack) - 0.03)
    just_over = _report("controller", check.headroom * 1.01)
    assert "controller p99 [ms]" in {c.what for c in rt_budget.verdict(rt_budget.stack_share_checks(just_over, budget),
                                                                       rt_budget.STACK)}


def test_parse_stall_and_the_cli_reject_bad_specs_with_exit_code_2(capsys):
    assert parse_stall("controller:0.5") == ("controller", 0.0005)
    for bad in ("controller", "pilot:0.5", "controller:x", "controller:-1"):
        with pytest.raises(ValueError):
            parse_stall(bad)
        assert rt_budget.main(["--inject-stall", bad]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: --inject-stall")
    assert rt_budget.main(["--allocator", "mbno", "--inject-stall", "handoff:0.5"]) == 2
    assert "needs --allocator cilqr" in capsys.readouterr().err


def test_every_timed_stage_has_a_stall_target():
    assert set(STAGE_CALLS) | {"tick"} == set(TICK_STAGES)


@pytest.mark.parametrize("stage", list(STAGE_CALLS))
def test_an_injected_stall_is_timed_in_its_own_stage_only(stage):
    """In a lockstep CiLQR flight, the stall shows in that stage's perf counter and the tick's, not in
    the others' (busy waiting 2 ms is far above any stage's own time)."""
    from sitl.loop import SimulationLoop
    from sitl.runner import build
    from sitl.scenarios import get_scenario
    from flightstack.runtime import LockstepClock
    from flightstack.vehicle.params import load_vehicle

    vehicle = load_vehicle()
    stack, plant = build(vehicle, get_scenario("paper"), "cilqr")
    inject_stall(stack, stage, 2e-3)
    try:
        SimulationLoop(stack, plant, LockstepClock(vehicle.dt), lambda *a: None, lambda k: None).run(60)
    finally:
        stack.reference_source.close()
    for name in STAGE_CALLS:
        summary = stack.perf.summary(name)
        if name == stage:
            assert summary["p50_ms"] >= 2.0
        else:
            assert summary["p50_ms"] < 1.0, name
    assert stack.perf.summary("tick")["p50_ms"] >= 2.0


def test_the_handoff_stall_needs_a_planner():
    from sitl.runner import build
    from sitl.scenarios import get_scenario
    from flightstack.vehicle.params import load_vehicle

    vehicle = load_vehicle()
    stack, _ = build(vehicle, get_scenario("paper"), "mbno")
    with pytest.raises(ValueError, match="needs a planning allocator"):
        inject_stall(stack, "handoff", 1e-3)


def _paced_tick_samples(rng, windows: int, per_window: int = 500, burst_windows: int = 0, burst: float = 4.0,
                        stall_ms: float = 0.0) -> np.ndarray:
    """A stage's samples [ms]: log-normal around 0.05 ms, the first ``burst_windows`` windows slowed
    ``burst`` times (a platform burst), every call + ``stall_ms`` (a slower stage)."""
    x = 0.05 * rng.lognormal(0.0, 0.3, (windows, per_window))
    x[:burst_windows] *= burst
    return (x + stall_ms).ravel()


def test_windowed_p99_is_the_median_of_the_windows_p99():
    rng = np.random.default_rng(3)
    x = _paced_tick_samples(rng, 15)
    expected = np.median([np.percentile(w, 99) for w in x.reshape(15, -1)])
    assert rt_budget.windowed_p99(x, 15) == pytest.approx(expected, rel=1e-12)
    assert math.isnan(rt_budget.windowed_p99(np.array([]), 15))
    assert rt_budget.windowed_p99(np.array([0.2]), 15) == 0.2


def test_windowed_p99_ignores_bursts_in_fewer_than_half_the_windows_and_sees_a_stall_in_every_one():
    rng = np.random.default_rng(4)
    clean = rt_budget.windowed_p99(_paced_tick_samples(rng, 15), 15)
    bursty = _paced_tick_samples(rng, 15, burst_windows=6)
    assert np.percentile(bursty, 99) > 2.5 * clean, "the plain p99 is the burst's"
    assert rt_budget.windowed_p99(bursty, 15) == pytest.approx(clean, rel=0.15)
    assert rt_budget.windowed_p99(_paced_tick_samples(rng, 15, burst_windows=9), 15) > 2.5 * clean
    stalled = rt_budget.windowed_p99(_paced_tick_samples(rng, 15, stall_ms=0.5), 15)
    assert stalled == pytest.approx(clean + 0.5, rel=0.05)


def test_the_paced_reference_is_the_worse_half_per_stage_with_events_summed():
    def half(scale: float, overruns: int, fallbacks: int) -> dict:
        stages = {name: _stage(p99 * scale, 5000) for name, p99 in
                  {"estimator": 0.02, "controller": 0.03, "tick": 0.25}.items()}
        stages["handoff"] = {"count": 0}
        return {"seconds": 15.0, "allocator": "cilqr", "ticks": 7500, "overruns": overruns, "stages": stages,
                "p50_ms": 0.08 * scale, "p99_ms": 0.25 * scale, "max_ms": 1.0,
                "planner": {"planner_solve_ms_p99_windowed": 14.0 * scale, "planner_windows": 375,
                            "planner_fallback_windows": fallbacks, "planner_solves": 375}}
    before, after = half(1.0, 2, 1), half(1.5, 3, 0)
    after["stages"]["estimator"] = _stage(0.01, 5000)            # quieter after, for this stage only
    merged = rt_budget.merged_paced(before, after)
    assert merged["stages"]["controller"] is after["stages"]["controller"]
    assert merged["stages"]["estimator"] is before["stages"]["estimator"]
    assert merged["stages"]["handoff"] == {"count": 0}
    assert (merged["ticks"], merged["overruns"], merged["seconds"]) == (15000, 5, 30.0)
    assert merged["p99_ms"] == pytest.approx(0.375)
    p = merged["planner"]
    assert p["planner_solve_ms_p99_windowed"] == pytest.approx(21.0)
    assert (p["planner_windows"], p["planner_fallback_windows"]) == (750, 1)
    assert merged["drift_after_before"]["controller"] == pytest.approx(1.5)
    assert merged["drift_after_before"]["estimator"] == pytest.approx(0.5)
