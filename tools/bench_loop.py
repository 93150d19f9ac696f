#!/usr/bin/env python3
"""Benchmark the lockstep loop: wall time, real-time factor and per-tick compute time.

    python tools/bench_loop.py [--scenario paper] [--allocator mbno] [--repeat 3] [--json FILE]

Per-tick compute is the flight-stack tick alone (estimator, setpoint, controller, allocator);
"loop" adds the plant and the log. The first, warm-up run (numba cache, piqp set-up) is not counted.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sitl.runner import run_scenario  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--allocator", default="mbno")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", default=None, help="write the numbers to this file")
    args = ap.parse_args()
    run_scenario(args.scenario, args.allocator, duration=1.0)       # warm-up
    rows = []
    for i in range(args.repeat):
        r = run_scenario(args.scenario, args.allocator)
        compute = r.log["tick_compute_s"] * 1e3
        rows.append({
            "wall_time_s": r.metrics["wall_time_s"], "real_time_factor": r.metrics["real_time_factor"],
            "ticks": r.metrics["ticks"],
            "tick_compute_ms_p50": float(np.percentile(compute, 50)),
            "tick_compute_ms_p99": float(np.percentile(compute, 99)),
            "tick_compute_ms_max": float(compute.max()),
            "loop_ms_mean": r.metrics["wall_time_s"] / r.metrics["ticks"] * 1e3,
        })
        row = rows[-1]
        print(f"run {i + 1}: {row['ticks']} ticks in {row['wall_time_s']:.2f} s, real-time factor "
              f"{row['real_time_factor']:.1f}, tick compute p50 {row['tick_compute_ms_p50']:.4f} ms, "
              f"p99 {row['tick_compute_ms_p99']:.4f} ms, max {row['tick_compute_ms_max']:.3f} ms, "
              f"loop mean {row['loop_ms_mean']:.4f} ms")
    best = max(rows, key=lambda r: r["real_time_factor"])
    print(f"best of {args.repeat}: real-time factor {best['real_time_factor']:.1f} "
          f"(target >= 30), tick compute p99 {best['tick_compute_ms_p99']:.4f} ms (target < 0.3)")
    if args.json:
        Path(args.json).write_text(json.dumps({"scenario": args.scenario, "allocator": args.allocator,
                                               "runs": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
