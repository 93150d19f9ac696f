"""What ULog logging costs the 500 Hz loop thread, and how big the files get.

Runs the paper scenario in lockstep (MBNO) per log profile and times every ``FlightLogger.record``
call on the loop thread (the timer's own cost, measured on an empty call, is subtracted), twice:

* ``inline``: the writer's work runs on the same thread between ticks, untimed: the copy alone;
* ``thread``: the writer thread runs, with the GIL switch interval the real-time clock sets; a
  lockstep loop never sleeps, so every writer wake-up lands inside some tick: the worst case.

Prints per profile and way: the mean cost per tick (and without the top 0.1 %, which on a loaded
machine are preemptions of the process, not logging), the median on the ticks that copy nothing,
the cost on the ticks that copy a row (p50, p99, max), the writer's CPU time per simulated second, and the file size per minute of flight.

    python tools/bench_ulog.py [--seconds 20]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from flightstack.runtime import LockstepClock, RealTimeClock
from flightstack.vehicle.params import load_vehicle
from flightstack.logging.logger import WRITE_PERIOD_S, FlightLogConfig, FlightLogger, LogMode
from flightstack.logging.topics import SCENARIO_MODE, LogProfile
from sitl.loop import SimulationLoop
from sitl.runner import build
from sitl.scenarios import get_scenario


def _timer_overhead(n: int = 20000) -> float:
    perf = time.perf_counter
    samples = np.empty(n)
    noop = lambda *a: None
    for i in range(n):
        t0 = perf()
        noop(i, None, True, SCENARIO_MODE, False, 0.0, -1)
        samples[i] = perf() - t0
    return float(np.median(samples))


def bench(profile: LogProfile, seconds: float, out_dir: Path, threaded: bool) -> dict:
    vehicle = load_vehicle()
    scenario = get_scenario("paper")
    stack, plant = build(vehicle, scenario, "mbno")
    path = out_dir / f"{profile.name.lower()}-{threaded}.ulg"
    logger = FlightLogger(FlightLogConfig(vehicle, LogMode.ALWAYS, profile, path=path))
    writer_time = [0.0]
    drain = logger.drain

    def timed_drain() -> None:
        t0 = time.thread_time()
        drain()
        writer_time[0] += time.thread_time() - t0

    logger.drain = timed_drain                    # the writer thread calls self.drain
    ticks = int(round(seconds * vehicle.rate_hz))
    cost = np.empty(ticks)
    perf = time.perf_counter
    record = logger.record

    every = int(round(WRITE_PERIOD_S / vehicle.dt))

    def on_tick(k, out, compute):
        t0 = perf()
        record(k, out, True, SCENARIO_MODE, False, compute, -1)
        cost[k] = perf() - t0
        if not threaded and k % every == every - 1:
            logger.drain()

    switch = sys.getswitchinterval()
    if threaded:
        sys.setswitchinterval(RealTimeClock.switch_interval)
        logger.start()
    try:
        SimulationLoop(stack, plant, LockstepClock(vehicle.dt), on_tick).run(ticks)
    finally:
        logger.stop()
        sys.setswitchinterval(switch)
    overhead = _timer_overhead()
    cost = np.maximum(cost - overhead, 0.0) * 1e6
    copies = np.arange(ticks) % logger._row_every == 0
    copying, skipping = cost[copies], cost[~copies]
    trimmed = cost[cost <= np.percentile(cost, 99.9)]     # without the loaded machine's preemptions
    size = path.stat().st_size
    return {"profile": profile.name.lower(), "way": "thread" if threaded else "inline", "ticks": ticks,
            "mean_us_per_tick": cost.mean(), "trimmed_mean_us": trimmed.mean(),
            "skip_p50_us": float(np.percentile(skipping, 50)) if skipping.size else float("nan"),
            "copy_p50_us": float(np.percentile(copying, 50)), "copy_p99_us": float(np.percentile(copying, 99)),
            "max_us": float(cost.max()), "writer_ms_per_sim_s": writer_time[0] / seconds * 1e3,
            "bytes": size, "mb_per_min": size / seconds * 60 / 1e6, "rows_dropped": logger.rows_dropped,
            "error": logger.error}


def isolated_copy_cost(n: int = 20000) -> tuple[float, float]:
    """(p10, p50) [us] of one row copy, the same tick output recorded n times: no simulation in
    between, so the least disturbed number this machine gives."""
    vehicle = load_vehicle()
    stack, plant = build(vehicle, get_scenario("paper"), "mbno")
    out = stack.tick(plant.sensors(0))
    with tempfile.TemporaryDirectory() as tmp:
        logger = FlightLogger(FlightLogConfig(vehicle, LogMode.ALWAYS, LogProfile.HIGH_RATE, path=Path(tmp) / "x.ulg"))
        perf, cost = time.perf_counter, np.empty(n)
        for i in range(n):
            t0 = perf()
            logger.record(i, out, True, SCENARIO_MODE, False, 0.001, -1)
            cost[i] = perf() - t0
        overhead = _timer_overhead()
    cost = (cost - overhead) * 1e6
    return float(np.percentile(cost, 10)), float(np.percentile(cost, 50))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=20.0, help="simulated seconds per profile")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        rows = [bench(profile, args.seconds, Path(tmp), threaded) for profile in LogProfile
                for threaded in (False, True)]
    print(f"{'profile':<10} {'way':<7} {'mean/tick':>10} {'trimmed':>9} {'skip p50':>9} {'copy p50':>9} {'copy p99':>9} {'max':>8} "
          f"{'writer':>12} {'file':>10} {'per minute':>11}")
    for r in rows:
        print(f"{r['profile']:<10} {r['way']:<7} {r['mean_us_per_tick']:>8.2f}us {r['trimmed_mean_us']:>7.2f}us {r['skip_p50_us']:>7.2f}us {r['copy_p50_us']:>7.2f}us "
              f"{r['copy_p99_us']:>7.2f}us {r['max_us']:>6.1f}us {r['writer_ms_per_sim_s']:>7.1f}ms/s "
              f"{r['bytes'] / 1e3:>8.0f}kB {r['mb_per_min']:>8.2f}MB"
              + (f"  dropped {r['rows_dropped']}" if r["rows_dropped"] else "")
              + (f"  ERROR {r['error']}" if r["error"] else ""))
    p10, p50 = isolated_copy_cost()
    print(f"one row copy, isolated (high-rate profile, every tick): p10 {p10:.2f} us, p50 {p50:.2f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main())
