"""Opt-in real-time budget check (wall-clock dependent): ``pytest -m realtime``.

Runs the served vehicle in real time with CiLQR and the MAVLink bridge for a short flight and
checks the default budget file (tools/budgets/default.toml), ratio limits included (each real-
time tick figure against the same run's lockstep MBNO tick on this machine). Not part of the default suite:
CI machines are noisy, and a budget is a property of the machine, not of the code.
"""

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))


@pytest.mark.realtime
@pytest.mark.parametrize("allocator", ["mbno", "cilqr"])
def test_short_flight_fits_the_default_budget(allocator):
    import rt_budget
    report, rows = rt_budget.run(allocator, 15.0, ROOT / "tools" / "budgets" / "default.toml")
    failed = [(what, measured, budget) for what, measured, budget, ok in rows if not ok]
    assert report["ticks"] > 7000
    # The ratio budgets (against this run's own lockstep baseline) are among the checks.
    assert any(what.startswith("tick p99 / lockstep") for what, *_ in rows)
    assert not failed, f"over budget: {failed}"
