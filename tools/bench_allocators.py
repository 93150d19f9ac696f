#!/usr/bin/env python3
"""Benchmark every allocator: allocate() latency and the lockstep paper-scenario real-time factor.

    python tools/bench_allocators.py [--allocators mbno,pinv,...] [--calls 4000] [--record 12]
                                     [--duration 3] [--repeats 1] [--json FILE]

allocate(): the wrench requests (and motor states) a closed loop really sends, recorded from the
first --record seconds of an MBNO paper-scenario run, replayed --calls times per allocator after
a warm-up; p50 / p99 in microseconds. Real-time factor: ``run_scenario("paper", NAME,
duration=--duration)`` in lockstep (simulated seconds per wall second, the whole loop: plant, estimator, controller, allocator), and
the same per second of this process's CPU time (threads included), which a loaded machine disturbs
less than the wall clock.
Allocators are measured interleaved, --repeats rounds, so that on a loaded machine the ratios
between them are fairer than the absolute figures; the median round is reported.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from flightstack.allocation import ALLOCATOR_NAMES, allocator_spec  # noqa: E402
from flightstack.planning.planner import PlannerSettings  # noqa: E402
from flightstack.vehicle.params import load_vehicle  # noqa: E402
from sitl.runner import run_scenario  # noqa: E402


def recorded_requests(vehicle, seconds: float) -> tuple[np.ndarray, np.ndarray]:
    """(wrench requests (T, 6), motor states (T, n)) of a lockstep MBNO paper-scenario run."""
    log = run_scenario("paper", "mbno", vehicle=vehicle, duration=seconds).log
    return log["wrench_request"], log["u_act"]


def allocate_latency_us(name: str, vehicle, wrenches: np.ndarray, motors: np.ndarray, calls: int) -> tuple[float, float]:
    algorithm = allocator_spec(name).build(vehicle, PlannerSettings().model.thrust_margin)
    for i in range(min(200, len(wrenches))):
        algorithm.allocate(wrenches[i], motor_thrust=motors[i])
    times = np.empty(calls)
    clock = time.perf_counter
    for c in range(calls):
        i = c % len(wrenches)
        w, m = wrenches[i], motors[i]
        t0 = clock()
        algorithm.allocate(w, motor_thrust=m)
        times[c] = clock() - t0
    return float(np.percentile(times, 50) * 1e6), float(np.percentile(times, 99) * 1e6)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--allocators", default=",".join(ALLOCATOR_NAMES))
    parser.add_argument("--calls", type=int, default=4000, help="allocate() calls per allocator")
    parser.add_argument("--duration", type=float, default=3.0, help="simulated seconds of the paper scenario per run")
    parser.add_argument("--record", type=float, default=12.0, help="seconds of recorded requests for allocate()")
    parser.add_argument("--repeats", type=int, default=1, help="interleaved rounds (median reported)")
    parser.add_argument("--json", default=None, help="write the figures here")
    args = parser.parse_args(argv)
    names = [n.strip() for n in args.allocators.split(",") if n.strip()]
    try:
        for name in names:
            allocator_spec(name)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.calls < 1 or args.duration <= 0 or args.repeats < 1 or args.record <= 0:
        print("error: --calls, --duration, --record and --repeats must be positive", file=sys.stderr)
        return 2

    vehicle = load_vehicle()
    wrenches, motors = recorded_requests(vehicle, args.record)   # also compiles/loads the kernels
    latency = {n: [] for n in names}
    factor = {n: [] for n in names}
    cpu = {n: [] for n in names}
    for _ in range(args.repeats):
        for name in names:
            latency[name].append(allocate_latency_us(name, vehicle, wrenches, motors, args.calls))
            cpu0 = time.process_time()
            metrics = run_scenario("paper", name, vehicle=vehicle, duration=args.duration).metrics
            cpu[name].append(args.duration / (time.process_time() - cpu0))
            factor[name].append(metrics["real_time_factor"])
    rows = {}
    print(f"{'allocator':<10} {'allocate p50 [us]':>18} {'p99 [us]':>10} {'paper RTF (lockstep)':>22} "
          f"{'RTF / mbno':>11} {'sim s / CPU s':>14}")
    for name in names:
        p50 = float(np.median([a for a, _ in latency[name]]))
        p99 = float(np.median([b for _, b in latency[name]]))
        rows[name] = {"allocate_p50_us": p50, "allocate_p99_us": p99, "real_time_factor": float(np.median(factor[name])),
                      "cpu_real_time_factor": float(np.median(cpu[name]))}
    base = rows.get("mbno", {}).get("real_time_factor")
    for name, row in rows.items():
        ratio = f"{row['real_time_factor'] / base:11.2f}" if base else f"{'-':>11}"
        print(f"{name:<10} {row['allocate_p50_us']:18.1f} {row['allocate_p99_us']:10.1f} {row['real_time_factor']:22.1f} "
              f"{ratio} {row['cpu_real_time_factor']:14.1f}")
    if args.json:
        Path(args.json).write_text(json.dumps({"duration_s": args.duration, "calls": args.calls,
                                               "repeats": args.repeats, "allocators": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
