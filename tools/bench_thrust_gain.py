#!/usr/bin/env python3
"""Benchmark the motor-gain estimator's stage per tick (issue 21's budget: p99 <= 20 us).

    python tools/bench_thrust_gain.py [--seconds 20] [--json FILE]

Runs the paper scenario's flight stack in lockstep (MBNO, a +-5 % thrust spread, seed 2) for
``--seconds`` and reads the stack's "thrust_gain" perf counter: the whole stage of a tick (the
estimator's update, the rate-limited gains at their cadence with the allocator's and planner's
reconfiguration, the output message). Then the compiled update alone, on the same estimates
replayed, timed per call in wall time and in the thread's CPU time (CPU time leaves out preemption
by other processes, which dominates the wall-clock tail on a loaded machine), split into ticks
that update the estimate and the others. The first run loads the numba cache and is not counted.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flightstack.estimation.thrust_gain import SampleOutcome, ThrustGainEstimator  # noqa: E402
from sitl.mismatch import load_mismatch, realize  # noqa: E402
from sitl.runner import run_scenario  # noqa: E402


def _stats(samples_s: np.ndarray) -> dict:
    us = np.asarray(samples_s) * 1e6
    if us.size == 0:
        return {"count": 0}
    return {"count": int(us.size), "p50_us": float(np.percentile(us, 50)), "p99_us": float(np.percentile(us, 99)),
            "max_us": float(us.max())}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    run_scenario("paper", "mbno", duration=0.2)                       # warm-up (numba cache)
    from flightstack.vehicle.params import load_vehicle
    vehicle = load_vehicle()
    mismatch = realize(load_mismatch("thrust_gain = {uniform = [-0.05, 0.05]}"), vehicle, 2)
    result = run_scenario("paper", "mbno", vehicle=vehicle, duration=args.seconds, mismatch=mismatch)
    stage = _stats(result.flight_stack.perf.samples("thrust_gain"))

    # the update alone, replayed on the run's estimates (rebuilt from the log: truth estimator)
    log = result.log
    from flightstack.messages import StateEstimate
    n = len(log["t"])
    estimates = [StateEstimate(i, log["position"][i], log["velocity"][i], log["attitude"][i],
                               log["angular_velocity"][i], log["u_act"][i - 1] if i else log["u_act"][0])
                 for i in range(n)]
    est = ThrustGainEstimator(vehicle)
    wall = {True: [], False: []}
    cpu = {True: [], False: []}
    for e in estimates:
        w0, c0 = time.perf_counter(), time.thread_time()
        outcome = est.update(e, True, False)
        c1, w1 = time.thread_time(), time.perf_counter()
        updated = outcome == SampleOutcome.UPDATED
        wall[updated].append(w1 - w0)
        cpu[updated].append(c1 - c0)
    report = {"stage": stage,
              "update_wall_updating": _stats(np.array(wall[True])), "update_wall_other": _stats(np.array(wall[False])),
              "update_cpu_updating": _stats(np.array(cpu[True])), "update_cpu_other": _stats(np.array(cpu[False])),
              "all_wall": _stats(np.array(wall[True] + wall[False]))}
    for name, s in report.items():
        if s["count"]:
            print(f"{name:<22} n={s['count']:>6}  p50 {s['p50_us']:7.2f} us  p99 {s['p99_us']:7.2f} us  "
                  f"max {s['max_us']:8.1f} us")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
