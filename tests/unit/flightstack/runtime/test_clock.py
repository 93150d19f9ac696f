"""The real-time clock with an injected fake time source: overrun counting and re-anchoring are
deterministic functions of when each tick starts."""

import pytest

from flightstack.runtime import RealTimeClock


class FakeTime:
    """A monotonic clock that advances only when slept on or told to."""

    def __init__(self, start: float = 100.0) -> None:
        self.t = start
        self.sleeps = []

    def now(self) -> float:
        return self.t

    def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        self.t += seconds + RealTimeClock.sleep_margin     # the OS wakes us a little late, at the due time

    def advance(self, seconds: float) -> None:
        self.t += seconds


def _run(compute_times, period=0.002):
    """Tick once per compute time; returns (clock, start time of each tick)."""
    fake = FakeTime()
    clock = RealTimeClock(period, now=fake.now, sleep=fake.sleep)
    starts = []
    for k, busy in enumerate(compute_times):
        clock.wait_for_tick(k)
        starts.append(fake.t)
        fake.advance(busy)
    return clock, starts


def test_ticks_start_on_their_schedule_when_work_fits():
    clock, starts = _run([0.0005] * 50)
    assert clock.overruns == 0 and clock.slip == 0.0
    for k, t in enumerate(starts):
        assert t == pytest.approx(starts[0] + 0.002 * k, abs=1e-12)


def test_one_long_tick_is_one_overrun_and_the_schedule_re_anchors():
    work = [0.0005] * 10 + [0.0073] + [0.0005] * 10      # tick 10 takes 7.3 ms: ticks 11-13 missed
    clock, starts = _run(work)
    assert clock.overruns == 1
    # Tick 11 starts at once (7.3 ms after tick 10), late by 5.3 ms against the old schedule ...
    assert starts[11] - starts[10] == pytest.approx(0.0073)
    assert clock.slip == pytest.approx(starts[11] - (starts[0] + 11 * 0.002))
    # ... and the schedule is re-anchored there: no burst of catch-up ticks, the period holds after.
    for k in range(12, 21):
        assert starts[k] - starts[k - 1] == pytest.approx(0.002)


def test_a_tick_late_by_less_than_a_period_is_not_an_overrun():
    clock, starts = _run([0.0005] * 5 + [0.0035] + [0.0005] * 5)    # 3.5 ms: late by 1.5 ms < 2 ms
    assert clock.overruns == 0
    assert starts[6] - starts[5] == pytest.approx(0.0035)           # starts late, at once ...
    # ... and the next tick is back on the original schedule (no re-anchoring, no slip).
    assert starts[7] == pytest.approx(starts[0] + 7 * 0.002)
    assert clock.slip == 0.0


def test_each_missed_deadline_counts_once():
    work = ([0.0005] * 5 + [0.005]) * 4 + [0.0005]       # an overrun shows at the next tick's start
    clock, _ = _run(work)
    assert clock.overruns == 4


def test_speed_scales_the_period():
    fake = FakeTime()
    clock = RealTimeClock(0.002, speed=4.0, now=fake.now, sleep=fake.sleep)
    clock.wait_for_tick(0)
    t0 = fake.t
    clock.wait_for_tick(1)
    assert fake.t - t0 == pytest.approx(0.0005)
