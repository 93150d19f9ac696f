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


@pytest.mark.skipif(not hasattr(os, "setpriority") or len(os.sched_getaffinity(0)) < 2,
                    reason="Linux, two cores")
def test_io_threads_share_the_planner_core_and_the_planner_yields_to_them():
    """Another thread placed by its native id: pinned to the last core and its nice raised, as the
    thread itself then reads them from the kernel; the calling thread untouched."""
    import threading

    from flightstack.runtime.threads import PLANNER_NICE, lower_thread_priority, pin_thread

    started, placed, release = threading.Event(), threading.Event(), threading.Event()
    ids = {}

    def worker():
        ids["tid"] = threading.get_native_id()
        started.set()
        placed.wait(5)
        ids["affinity"] = os.sched_getaffinity(0)
        ids["nice"] = os.getpriority(os.PRIO_PROCESS, ids["tid"])
        release.set()

    thread = threading.Thread(target=worker)
    thread.start()
    started.wait(5)
    own_affinity, own_nice = os.sched_getaffinity(0), os.getpriority(os.PRIO_PROCESS, 0)
    last = max(own_affinity)
    assert pin_thread("io", ids["tid"]) == last
    assert lower_thread_priority(PLANNER_NICE, ids["tid"])
    placed.set()
    release.wait(5)
    thread.join()
    assert ids["affinity"] == {last}
    assert ids["nice"] == PLANNER_NICE
    assert os.sched_getaffinity(0) == own_affinity and os.getpriority(os.PRIO_PROCESS, 0) == own_nice
