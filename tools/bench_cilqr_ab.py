#!/usr/bin/env python3
"""A/B of the CiLQR solve, interleaved in one process: a baseline model and backward pass against
the current ones, on the same OCP snapshots, alternately.

    python tools/bench_cilqr_ab.py [--baseline-rev main] [--snapshots 30,34] [--pairs 15] [--threads 1,2]
                                   [--json FILE]

Baseline ("A"): the RHNO model of git revision ``--baseline-rev`` (its flightstack/rhno.py, loaded
as a module of its own and bound as a problem of its own) with the reference dense backward pass
(``Settings.dense_backward_pass``). Current ("B"): this tree's model and bound backward pass.
Snapshots: the stored problem (tests/data, t = 34 s, thrust margin 0) and the planner's own at
``--snapshots`` times of a lockstep paper run (default thrust margin). Per snapshot and thread
count: ``--pairs`` A/B pairs of the flight-budget solve (the planner's iteration budget), each pair
in alternating order; per-iteration time (compiled solve), its split, and the median of the
per-pair ratios B/A (robust to the load of a shared machine; ``uptime`` is printed before and
after). Then both solve the snapshot to convergence: the two converged costs and their difference.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from flightstack import cilqr, rhno  # noqa: E402
from flightstack.planner import PlannerSettings  # noqa: E402
from flightstack.vehicle import load_vehicle  # noqa: E402

STORED = ROOT / "tests" / "data" / "rhno_ocp_paper_t34s.npz"
SPLIT = ("linearize", "direction", "step", "multipliers")


def load_baseline_model(rev: str):
    """flightstack/rhno.py of git revision rev, imported as the module ``rhno_baseline`` (its relative
    imports pointed at this tree's flightstack package)."""
    source = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:flightstack/rhno.py"], check=True,
                            capture_output=True, text=True).stdout
    source = re.sub(r"^from \.(\w*) import", lambda m: f"from flightstack{'.' + m.group(1) if m.group(1) else ''} import",
                    source, flags=re.M)
    folder = Path(tempfile.gettempdir()) / f"bench_cilqr_ab_{re.sub(r'[^0-9A-Za-z]', '_', rev)}"
    folder.mkdir(exist_ok=True)
    path = folder / "rhno_baseline.py"
    if not path.exists() or path.read_text() != source:     # numba's disk cache keys on the file's stamp
        path.write_text(source)
    spec = importlib.util.spec_from_file_location("rhno_baseline", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules["rhno_baseline"] = module
    spec.loader.exec_module(module)
    return module


def snapshots(vehicle, times: list[float]) -> list[tuple[str, dict, rhno.ModelOptions]]:
    """(name, OCP, model options) of the stored problem and of a lockstep run's windows at times."""
    data = np.load(STORED)
    out = [("stored t=34 s, margin 0", {k: data[k] for k in ("x_start", "stage", "controls_init")},
            rhno.ModelOptions(thrust_margin=0.0))]
    if times:
        from sitl.runner import run_scenario

        settings = PlannerSettings(snapshot_windows=tuple(
            int(round(t / (vehicle.dt * PlannerSettings.control_horizon))) for t in times))
        run = run_scenario("paper", "cilqr", vehicle=vehicle, duration=max(times) + 0.5, planner=settings)
        planner = run.flight_stack.reference_source
        for t, window in zip(times, settings.snapshot_windows):
            request = planner.snapshots[window]
            out.append((f"lockstep t={t:g} s", {"x_start": request.x_start, "stage": request.stage,
                                                 "controls_init": request.controls_init}, settings.model))
    return out


def solve(problem, params, ocp, settings: cilqr.Settings) -> cilqr.Result:
    solver = cilqr.Solver(problem, ocp["stage"].shape[0], settings)
    try:
        return solver.solve(ocp["x_start"], ocp["controls_init"], ocp["stage"], params)
    finally:
        solver.close()


def per_iteration_ms(result: cilqr.Result) -> dict:
    it = max(1, result.iterations)
    row = {"total": 1e3 * result.profile["compiled_total"] / it}
    row.update({k: 1e3 * result.profile[k] / it for k in SPLIT})
    return row


def uptime() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--baseline-rev", default="main")
    ap.add_argument("--snapshots", default="30,34", help="lockstep window times [s]; empty: the stored one only")
    ap.add_argument("--pairs", type=int, default=15)
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    vehicle = load_vehicle()
    baseline = load_baseline_model(args.baseline_rev)
    variants = {"A": (baseline, True), "B": (rhno, False)}      # model module, dense backward pass
    budget = PlannerSettings()
    report = {"baseline_rev": args.baseline_rev, "load_before": uptime(), "snapshots": []}
    print(f"load average before: {report['load_before']}", flush=True)
    for name, ocp, options in snapshots(vehicle, [float(t) for t in args.snapshots.split(",") if t]):
        row = {"snapshot": name}
        problems = {v: (mod.problem(vehicle), mod.pack_params(vehicle, options)) for v, (mod, _) in variants.items()}
        for threads in (int(t) for t in args.threads.split(",")):
            times = {v: [] for v in variants}
            for pair in range(args.pairs + 1):                  # pair 0 warms both up, not counted
                for v in (("A", "B") if pair % 2 else ("B", "A")):
                    settings = cilqr.Settings(max_iterations=budget.max_iterations, max_outer=budget.max_outer,
                                              threads=threads, dense_backward_pass=variants[v][1])
                    result = solve(*problems[v], ocp, settings)
                    if pair:
                        times[v].append(per_iteration_ms(result))
            ratio = [b["total"] / a["total"] for a, b in zip(times["A"], times["B"])]
            row[f"threads_{threads}"] = {
                v: {k: round(float(np.median([t[k] for t in times[v]])), 4) for k in ("total", *SPLIT)}
                for v in variants} | {"ratio_B_over_A_median": round(float(np.median(ratio)), 4),
                                      "ratio_B_over_A_p10_p90": [round(float(np.percentile(ratio, q)), 4) for q in (10, 90)]}
            print(f"{name}, {threads} thread(s): per iteration ms {row[f'threads_{threads}']}", flush=True)
        converged = cilqr.Settings(max_iterations=300, max_outer=20, cost_tolerance=1e-10, constraint_tolerance=1e-6)
        costs = {}
        for v, (_, dense) in variants.items():
            converged.dense_backward_pass = dense
            costs[v] = solve(*problems[v], ocp, converged).cost
        row["converged_cost"] = costs | {"rel_diff": abs(costs["B"] - costs["A"]) / abs(costs["A"])}
        print(f"{name}: converged cost {row['converged_cost']}", flush=True)
        report["snapshots"].append(row)
    report["load_after"] = uptime()
    print(f"load average after: {report['load_after']}")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
