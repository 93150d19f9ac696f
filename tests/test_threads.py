"""A real-time run on a thread that lives on leaves that thread as it found it (affinity, policy)."""

from __future__ import annotations

import os

import pytest

from flightstack.runtime import loop_thread_scope


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity"), reason="Linux affinity API")
def test_loop_thread_scope_restores_affinity_and_policy():
    affinity, policy = os.sched_getaffinity(0), os.sched_getscheduler(0)
    with loop_thread_scope() as scheduling:
        if len(affinity) > 1:
            assert len(os.sched_getaffinity(0)) == 1            # pinned inside
        if scheduling.granted:
            assert os.sched_getscheduler(0) == os.SCHED_FIFO
    assert os.sched_getaffinity(0) == affinity
    assert os.sched_getscheduler(0) == policy


def test_realtime_run_leaves_the_main_thread_unpinned():
    from sitl.runner import run_scenario
    affinity, policy = os.sched_getaffinity(0), os.sched_getscheduler(0)
    run_scenario("hover", "mbno", duration=0.2, realtime=True)
    assert os.sched_getaffinity(0) == affinity and os.sched_getscheduler(0) == policy
