"""Opt-in real-time budget checks (wall-clock dependent): ``pytest -m realtime``.

Runs the served vehicle in real time with the MAVLink bridge and checks the stack's share of the budget
(tools/budgets/default.toml): each stage and the tick against the same run's paced-alone flight, the
overruns against the same run's platform floor. It passes on an ordinary VM when the stack adds nothing,
and a 0.5 ms stall injected in any one stage fails it, naming the stage. The platform's absolute figures
(tools/budgets/absolute.toml) are a property of the machine, so they are printed by tools/rt_budget.py
and enforced only there, with --absolute. Not part of the default suite: it takes minutes of wall time.
"""

import sys

import pytest

from repo import REPO

ROOT = REPO
sys.path.insert(0, str(ROOT / "tools"))

from flightstack.runtime.stall import STAGE_CALLS  # noqa: E402


@pytest.mark.realtime
@pytest.mark.parametrize("allocator", ["mbno", "cilqr"])
def test_the_stack_adds_nothing_beyond_the_platform(allocator):
    import rt_budget
    report, checks = rt_budget.run(allocator, 15.0)
    assert report["ticks"] > 7000
    assert any(c.what == "tick p99 [ms]" for c in checks if c.verdict == rt_budget.STACK)
    failed = rt_budget.verdict(checks, rt_budget.STACK)
    assert not failed, "over the stack's share: " + "; ".join(f"{c.what} {c.measured:.4g} > {c.limit:.4g} ({c.note})"
                                                              for c in failed)


@pytest.mark.realtime
@pytest.mark.parametrize("stage", list(STAGE_CALLS))
def test_a_half_millisecond_stall_in_any_stage_fails_it_naming_the_stage(stage):
    """Shorter references than the default (a 0.5 ms stall is many times the noise of a p99)."""
    import rt_budget
    report, checks = rt_budget.run("cilqr", 10.0, baseline_seconds=3.0, floor_seconds=5.0, paced_seconds=20.0,
                                   stall=(stage, 5e-4))
    failed = {c.what for c in rt_budget.verdict(checks, rt_budget.STACK)}
    assert f"{stage} p99 [ms]" in failed, failed
