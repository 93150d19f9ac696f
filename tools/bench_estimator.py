#!/usr/bin/env python3
"""Benchmark the estimator stage per tick: truth pass-through vs the EKF with mocap and GNSS aids.

    python tools/bench_estimator.py [--seconds 10] [--json FILE]

Runs the hover scenario's flight stack in lockstep (plant, sensors, EKF, controller, allocator)
and reads the stack's "estimator" perf counter (the update() call: IMU prediction, fusion, and for
delayed aids the replay of the fusion horizon). Reports p50/p99/max per configuration and the
EKF/truth ratio of the medians (a ratio within one run is robust to a loaded machine). The first,
warm-up run (numba cache) is not counted.

Then the EKF alone on the recorded sensor stream, timed per step in wall time and in the thread's
CPU time (CPU time leaves out preemption by other processes, which dominates the wall-clock tail
on a loaded machine), split into ticks with an IMU sample only and ticks where aids arrive.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sitl.runner import run_scenario  # noqa: E402
from sitl.sensors import load_sensor_spec  # noqa: E402

CONFIGS = {"truth": ("truth", None), "ekf+mocap": ("ekf", "mocap"), "ekf+gnss": ("ekf", "gnss")}


def _ekf_alone(sensors: str, seconds: float) -> dict:
    import time

    from flightstack.estimation import ErrorStateEKF
    from sitl.sensors import SensorSuite, ekf_params

    spec = load_sensor_spec(sensors)
    dt, g = 0.002, 9.81
    suite = SensorSuite(spec, dt, g, 0)
    ticks = int(seconds / dt)
    stream = []
    for k in range(ticks):
        t = k * dt
        p = np.array([0.5 * np.sin(t), 0.0, 3.0])
        v = np.array([0.5 * np.cos(t), 0.0, 0.0])
        stream.append(suite.sample(k, p, v, np.eye(3)))
    ekf = ErrorStateEKF(ekf_params(spec, dt), dt, g, np.array([0.0, 0.0, 3.0]),
                        np.array([0.5, 0.0, 0.0]), np.eye(3))
    wall, cpu, with_aids = np.zeros(ticks), np.zeros(ticks), np.zeros(ticks, bool)
    for k, data in enumerate(stream):
        w0, c0 = time.perf_counter(), time.thread_time()
        ekf.step(k, data.imu, data.aids)
        cpu[k], wall[k] = time.thread_time() - c0, time.perf_counter() - w0
        with_aids[k] = bool(data.aids)
    out = {}
    for label, sel in (("imu_only", ~with_aids), ("with_aids", with_aids)):
        out[f"{label}_cpu_ms_p50"] = float(np.percentile(cpu[sel], 50) * 1e3)
        out[f"{label}_cpu_ms_p99"] = float(np.percentile(cpu[sel], 99) * 1e3)
        out[f"{label}_wall_ms_p99"] = float(np.percentile(wall[sel], 99) * 1e3)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=10.0, help="simulated seconds per configuration")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    rows = {}
    for name, (estimator, sensors) in CONFIGS.items():
        spec = None if sensors is None else load_sensor_spec(sensors)
        run_scenario("hover", "mbno", duration=0.5, estimator=estimator, sensors=spec)     # warm-up
        r = run_scenario("hover", "mbno", duration=args.seconds, estimator=estimator, sensors=spec)
        x = r.flight_stack.perf.samples("estimator") * 1e3
        tick = r.flight_stack.perf.samples("tick") * 1e3
        rows[name] = {"estimator_ms_p50": float(np.percentile(x, 50)), "estimator_ms_p99": float(np.percentile(x, 99)),
                      "estimator_ms_max": float(x.max()), "tick_ms_p50": float(np.percentile(tick, 50)),
                      "ticks": int(x.size)}
    for sensors in ("mocap", "gnss"):
        rows[f"ekf+{sensors} alone"] = _ekf_alone(sensors, args.seconds)
    base = rows["truth"]["estimator_ms_p50"]
    for name, row in rows.items():
        if "estimator_ms_p50" not in row:
            print(f"{name:<16} " + "  ".join(f"{k} {v:.4f}" for k, v in row.items()))
            continue
        row["p50_vs_truth"] = row["estimator_ms_p50"] / base
        print(f"{name:<10} estimator p50 {row['estimator_ms_p50']:.4f} ms  p99 {row['estimator_ms_p99']:.4f} ms  "
              f"max {row['estimator_ms_max']:.3f} ms  (x{row['p50_vs_truth']:.0f} truth)   whole tick p50 "
              f"{row['tick_ms_p50']:.3f} ms")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
