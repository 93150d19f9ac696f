"""The clocks that pace the loop: lockstep (simulated time only) and real time (wall clock)."""

from __future__ import annotations

import sys
import time
from typing import Callable

from flightstack.runtime.perf import PerfCounters


class LockstepClock:
    """Simulated time only: each tick starts as soon as the previous one is done."""

    realtime = False

    def __init__(self, dt: float) -> None:
        self.dt = dt
        self.overruns = 0
        self.slip = 0.0

    def wait_for_tick(self, tick: int) -> None:
        return None


class RealTimeClock:
    """Paces ticks by the wall clock (monotonic). A tick that starts past its deadline is an overrun.

    Args:
        dt: tick period [s]. speed: simulated seconds per wall second (1.0 = real time).
        now, sleep: the time source and the sleep function (injectable: tests drive a fake clock).
    """

    realtime = True

    #: GIL switch interval while a real-time clock runs [s]. Python's default (5 ms) would let a
    #: planner thread's Python glue keep the loop waiting for more than two ticks.
    switch_interval = 2e-4
    #: Sleep until this close to the due time, then spin [s]: sleep() overshoots by ~0.06 ms on
    #: Linux (timer slack), and spinning longer takes CPU from the planner.
    spin_window = 1.5e-4
    sleep_margin = 1e-4

    def __init__(self, dt: float, speed: float = 1.0, now: Callable[[], float] = time.perf_counter,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        sys.setswitchinterval(self.switch_interval)
        self.dt = dt
        self.period = dt / speed
        self.overruns = 0
        self.slip = 0.0                 # s the schedule was re-anchored by, in all
        self.start_jitter_max = 0.0
        self.perf = PerfCounters(("start_jitter",))     # tick start minus its due time [s]
        self._now = now
        self._sleep = sleep
        self._t0: float | None = None

    def wait_for_tick(self, tick: int) -> None:
        now = self._now()
        if self._t0 is None:
            self._t0 = now - tick * self.period
        due = self._t0 + tick * self.period
        if now > due + self.period:
            # Started more than one period late: the previous tick missed its deadline. Count it
            # once and re-anchor the schedule here (the simulation slips behind the wall clock),
            # rather than rushing a burst of late ticks to catch up.
            self.overruns += 1
            self.slip += now - due
            self._t0 = now - tick * self.period
            due = now
        while True:
            remaining = due - self._now()
            if remaining <= 0:
                break
            if remaining > self.spin_window:
                self._sleep(remaining - self.sleep_margin)
        jitter = self._now() - due
        self.start_jitter_max = max(self.start_jitter_max, jitter)
        self.perf.record(0, jitter)
