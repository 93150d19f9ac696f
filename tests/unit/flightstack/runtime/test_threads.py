"""A real-time run on a thread that lives on leaves that thread as it found it (affinity, policy)."""

from __future__ import annotations

import os
import struct

import pytest

from flightstack.runtime import loop_thread_scope, low_latency_idle
from flightstack.runtime.threads import CPU_LATENCY_QOS_PATH, LOW_LATENCY_IDLE_US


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


def _read_int32(path: str) -> int:
    fd = os.open(path, os.O_RDONLY)
    try:
        return struct.unpack("i", os.read(fd, 4))[0]
    finally:
        os.close(fd)


def _open_fds() -> set[str]:
    return set(os.listdir("/proc/self/fd"))


def test_low_latency_idle_writes_the_request_and_withdraws_it(tmp_path):
    # A stand-in for /dev/cpu_dma_latency: the request is one native int32, held while the file is open.
    target = tmp_path / "cpu_dma_latency"
    target.write_bytes(b"")
    before = _open_fds()
    with low_latency_idle(str(target), latency_us=7) as result:
        assert result.granted and result.notice == ""
        assert target.read_bytes() == struct.pack("i", 7)
        assert len(_open_fds() - before) == 1          # held open: closing it would withdraw the request
    assert _open_fds() == before


def test_low_latency_idle_without_permission_says_so_and_changes_nothing(tmp_path, capsys):
    missing = tmp_path / "no" / "such" / "device"
    with low_latency_idle(str(missing)) as result:
        assert not result.granted
        assert str(missing) in result.notice and "\n" not in result.notice
    assert capsys.readouterr().err == result.notice + "\n"         # said once, on stderr
    assert not missing.exists()


@pytest.mark.skipif(not (os.path.exists(CPU_LATENCY_QOS_PATH) and os.access(CPU_LATENCY_QOS_PATH, os.W_OK)),
                    reason="needs write access to /dev/cpu_dma_latency (root)")
def test_low_latency_idle_sets_the_kernels_cpu_latency_target():
    # Reading the device gives the kernel's aggregated target over all requests (independent of us).
    before = _read_int32(CPU_LATENCY_QOS_PATH)
    with low_latency_idle() as result:
        assert result.granted
        assert _read_int32(CPU_LATENCY_QOS_PATH) == LOW_LATENCY_IDLE_US
    assert _read_int32(CPU_LATENCY_QOS_PATH) == before         # withdrawn on exit
