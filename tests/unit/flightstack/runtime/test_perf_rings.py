"""Perf rings: what they keep is the newest samples in order, and their memory does not grow."""

import numpy as np
import pytest

from flightstack.planning.planner import PlannerStats
from flightstack.runtime.perf import PerfCounters, SampleRing


def test_sample_ring_keeps_the_newest_in_order_against_a_list():
    ring, reference = SampleRing(8), []
    assert not ring and len(ring) == 0 and ring.values().size == 0
    with pytest.raises(IndexError):
        ring.last()
    for value in np.random.default_rng(0).normal(size=29):
        ring.append(value)
        reference.append(value)
        np.testing.assert_array_equal(ring.values(), reference[-8:])
        assert ring.last() == reference[-1]
    assert ring.count == 29 and len(ring) == 8


def test_sample_ring_memory_is_fixed_at_construction():
    ring = SampleRing(1 << 10)
    buffer = ring._data
    for value in range(5000):
        ring.append(float(value))
    assert ring._data is buffer and buffer.nbytes == 8 << 10      # no reallocation, 8 bytes a sample
    assert ring.values()[0] == 5000 - 1024


@pytest.mark.parametrize("capacity", [0, 3, 1000])
def test_capacity_must_be_a_power_of_two(capacity):
    with pytest.raises(ValueError, match="power of two"):
        SampleRing(capacity)
    with pytest.raises(ValueError, match="power of two"):
        PerfCounters(("a",), capacity)


def test_planner_stats_summary_from_rings():
    stats = PlannerStats()
    for ms in (10.0, 20.0, 30.0):
        stats.solve_times.append(ms / 1e3)
        stats.iterations.append(2)
        stats.gil_hold.append(ms / 1e6)
        stats.slack.append(ms / 1e3)
    summary = stats.summary()
    assert summary["planner_solve_ms_p50"] == pytest.approx(20.0)
    assert summary["planner_solve_ms_max"] == pytest.approx(30.0)
    assert summary["planner_iterations_mean"] == 2.0
    assert summary["planner_slack_ms_min"] == pytest.approx(10.0)
    assert summary["planner_gil_hold_us_p50"] == pytest.approx(20.0)
    empty = PlannerStats().summary()
    assert empty["planner_solve_ms_p50"] is None and empty["planner_slack_ms_min"] is None
