"""Where and how the real-time threads run: core pinning and real-time scheduling (Linux)."""

from __future__ import annotations

import contextlib
import gc
import os
import struct
import sys
from dataclasses import dataclass
from typing import Iterator

#: SCHED_FIFO priority of the 500 Hz loop thread (1..99). Above the default of kernel threads that
#: matter little here, below the kernel's own real-time work (watchdogs and migration run at 99).
LOOP_FIFO_PRIORITY = 50


def pin_thread(role: str) -> int | None:
    """Pin the calling thread to a core of its own: "loop" to the first allowed CPU, "planner" to
    the last. Returns the CPU, or None where there is one CPU or no affinity API.

    Measured here: unpinned, a planner thread that wakes every 40 ms sometimes lands on the loop's
    core, and the scheduler then delays the loop's wake-up by one or two scheduler ticks (1.9 and
    3.9 ms late starts, 1-2 % of ticks); pinned, the worst start was 2 us late.
    """
    try:
        allowed = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return None
    if len(allowed) < 2:
        return None
    cpu = allowed[0] if role == "loop" else allowed[-1]
    try:
        os.sched_setaffinity(0, {cpu})        # 0: the calling thread (Linux affinity is per thread)
    except OSError:
        return None
    return cpu


@dataclass(frozen=True)
class SchedulingResult:
    policy: str          # "SCHED_FIFO" or "SCHED_OTHER"
    priority: int
    granted: bool
    notice: str          # one line for the user ("" when granted)


def request_realtime_priority(priority: int = LOOP_FIFO_PRIORITY) -> SchedulingResult:
    """Put the calling thread under SCHED_FIFO at ``priority`` where the OS permits it (root or
    CAP_SYS_NICE, or an RLIMIT_RTPRIO that allows it); otherwise leave it under the default policy
    and say so in one line. On Linux sched_setscheduler(0, ...) applies to the calling thread only.

    Why: under the default policy a busy neighbour (a second process, a compiler, the planner's
    helper work) shares the loop's core by time slices of milliseconds; a SCHED_FIFO thread is run
    the moment it wakes.
    """
    if not hasattr(os, "sched_setscheduler") or not hasattr(os, "SCHED_FIFO"):
        return SchedulingResult("SCHED_OTHER", 0, False,
                                "real-time scheduling: not available on this OS; the loop runs under the default policy")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, OSError) as exc:
        return SchedulingResult("SCHED_OTHER", 0, False,
                                f"real-time scheduling: SCHED_FIFO not permitted ({exc.strerror or exc}); the loop "
                                f"runs under the default policy (run as root, or grant CAP_SYS_NICE / rtprio)")
    return SchedulingResult("SCHED_FIFO", priority, True, "")


def become_loop_thread() -> SchedulingResult:
    """Make the calling thread the real-time loop thread: pinned to its core, under SCHED_FIFO
    where permitted, and a one-line notice on stderr where not. Returns what was granted."""
    pin_thread("loop")
    scheduling = request_realtime_priority()
    if not scheduling.granted:
        print(scheduling.notice, file=sys.stderr, flush=True)
    return scheduling


@contextlib.contextmanager
def loop_thread_scope() -> Iterator[SchedulingResult]:
    """``become_loop_thread()`` for the duration of a ``with`` block, then the calling thread's
    affinity and scheduling policy as they were. For a real-time loop run on a thread that lives on
    (``sitl run --realtime`` on the main thread, a test): left under SCHED_FIFO on one core, that
    thread would later spin in BLAS calls waiting for worker threads pinned to the same core that it
    never lets run (seen: a 2x2 matrix exponential taking 200 s after a real-time run)."""
    affinity = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    policy = os.sched_getscheduler(0) if hasattr(os, "sched_getscheduler") else None
    param = os.sched_getparam(0) if policy is not None else None
    try:
        yield become_loop_thread()
    finally:
        if policy is not None:
            try:
                os.sched_setscheduler(0, policy, param)
            except OSError:
                pass
        if affinity is not None:
            try:
                os.sched_setaffinity(0, affinity)
            except OSError:
                pass


#: Where Linux takes PM QoS requests for the CPUs' idle exit latency (an int32 in us, in force while
#: the file stays open), and the latency the loop asks for: 0 leaves idle CPUs only the polling state.
CPU_LATENCY_QOS_PATH = "/dev/cpu_dma_latency"
LOW_LATENCY_IDLE_US = 0


@dataclass(frozen=True)
class IdleLatencyResult:
    granted: bool
    notice: str          # one line for the user


@contextlib.contextmanager
def low_latency_idle(path: str = CPU_LATENCY_QOS_PATH, latency_us: int = LOW_LATENCY_IDLE_US
                     ) -> Iterator[IdleLatencyResult]:
    """For the duration of a ``with`` block, ask the kernel to keep idle CPUs out of idle states that
    take longer than ``latency_us`` to leave (Linux PM QoS; cyclictest makes the same request). With
    0 an idle CPU polls instead of halting.

    Why: a halted CPU (on a VM, a vCPU handed back to the hypervisor) wakes up slowly and on cold
    caches. Measured on a 2-core VM: the MBNO loop paced in real time with nothing beside it ran its
    tick in 0.06-0.11 ms (p50) and 0.19-0.22 ms (p99), against 0.039-0.041 / 0.12-0.15 ms with this
    request. The cost: idle CPUs burn their time polling, machine-wide, while the request is held
    (more power; a hypervisor sees busy vCPUs). So it is opt-in (``--low-latency-idle``).
    Needs write access to ``path`` (root); otherwise the one-line notice goes to stderr (as
    ``become_loop_thread``'s does) and nothing changes.
    """
    try:
        fd = os.open(path, os.O_WRONLY)
    except OSError as exc:
        result = IdleLatencyResult(False, f"low-latency idle: {path} not writable ({exc.strerror or exc}); idle "
                                          f"CPUs may halt (run as root to keep them polling)")
        print(result.notice, file=sys.stderr, flush=True)
        yield result
        return
    try:
        os.write(fd, struct.pack("i", latency_us))
        yield IdleLatencyResult(True, "")
    finally:
        os.close(fd)                  # closing the file withdraws the request


def freeze_heap() -> int:
    """Collect once, then move every object alive now (modules, compiled kernels, the vehicle, the
    stages) to the interpreter's permanent generation, so that later garbage collections, which
    stop every thread while they walk the heap, walk only what was created since. Called after
    warm-up, before a real-time loop starts. Returns the number of objects frozen."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()
