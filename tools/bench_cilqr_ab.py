#!/usr/bin/env python3
"""A/B of the CiLQR solve, interleaved: a baseline revision's solver against this tree's, on the
same OCP snapshots, alternately, each in a worker process of its own.

    python tools/bench_cilqr_ab.py [--baseline-rev main] [--snapshots 30,34] [--pairs 15] [--threads 1,2]
                                   [--dense-baseline] [--leak-weight 1] [--json FILE]

Baseline ("A"): git revision ``--baseline-rev``, exported with ``git archive`` (its flightstack
package, cached per commit under the temp dir), whole: its own model, problem contract and solver
with its default settings (``--dense-baseline``: its reference dense backward pass, where its
``Settings`` has ``dense_backward_pass``). Current ("B"): this tree's flightstack. Each worker runs
with ``cwd`` and ``PYTHONPATH`` at its tree, builds its own ``rhno.problem`` and ``rhno.pack_params``,
and answers JSON lines on stdin/stdout (request: snapshot, threads, converge; reply: per-iteration
ms and split, iterations, cost). Snapshots, built here once and handed over in an .npz: the stored
problem (tests/data, t = 34 s, thrust margin 0) and the planner's own at ``--snapshots`` times of a
lockstep paper run (default thrust margin). Per snapshot and thread count: ``--pairs`` A/B pairs of
the flight-budget solve (the planner's iteration budget), each pair in alternating order;
per-iteration time (compiled solve), its split, and the median of the per-pair ratios B/A (robust
to the load of a shared machine; ``uptime`` is printed before and after). Then both solve the
snapshot to convergence: the two converged costs and their difference.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import shutil
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from flightstack.planning.planner import PlannerSettings  # noqa: E402
from flightstack.vehicle.params import load_vehicle  # noqa: E402

STORED = ROOT / "tests" / "data" / "rhno_ocp_paper_t34s.npz"
SPLIT = ("linearize", "direction", "step", "multipliers")
OCP_FIELDS = ("x_start", "stage", "controls_init")
#: cilqr.Settings of the solve to convergence (the flight-budget one is the planner's budget).
CONVERGED = dict(max_iterations=300, max_outer=20, cost_tolerance=1e-10, constraint_tolerance=1e-6)

#: A worker, run as ``python -c WORKER CONFIG`` in its tree: imports that tree's flightstack only.
WORKER = r'''
import inspect, json, os, sys
from dataclasses import fields
from pathlib import Path

import numpy as np

replies = os.fdopen(os.dup(1), "w")     # the protocol's channel; stray prints of the tree go to stderr
os.dup2(2, 1)

import flightstack
from flightstack import cilqr
from flightstack.planning import rhno
from flightstack.vehicle.params import load_vehicle

if not Path(flightstack.__file__).resolve().is_relative_to(Path.cwd().resolve()):
    sys.exit(f"imported {flightstack.__file__}, not the flightstack of {Path.cwd()}")
config = json.loads(sys.argv[1])
data = np.load(config["snapshots"])
vehicle = load_vehicle()
problem = rhno.problem(vehicle)
# A tree whose model plans for unknown motor gains packs the planner's prior variances with the
# leakage weight --leak-weight (its term at work, as in flight before an estimate); an older tree
# has no such term.
pack_extra, option_extra = {}, {}
if "gain_variance" in inspect.signature(rhno.pack_params).parameters:
    from flightstack.estimation.thrust_gain import prior_gain_std
    pack_extra = {"gain_variance": prior_gain_std(vehicle.rotor_count) ** 2}
    option_extra = {"leak_weight": float(config.get("leak_weight", 0.0))}   # a config without it: the term off
ocps = [([data[f"{name}_{i}"] for name in config["ocp_fields"]],
         rhno.pack_params(vehicle, rhno.ModelOptions(thrust_margin=float(margin), **option_extra), **pack_extra))
        for i, margin in enumerate(data["thrust_margin"])]
dense = config["dense_backward_pass"] and "dense_backward_pass" in {f.name for f in fields(cilqr.Settings)}
extra = {"dense_backward_pass": True} if dense else {}

for line in sys.stdin:
    request = json.loads(line)
    (x_start, stage, controls_init), params = ocps[request["snapshot"]]
    settings = cilqr.Settings(**config["converged" if request["converge"] else "budget"],
                              threads=request["threads"], **extra)
    solver = cilqr.Solver(problem, stage.shape[0], settings)
    try:
        result = solver.solve(x_start, controls_init, stage, params)
    finally:
        solver.close()
    per_iteration = 1e3 / max(1, result.iterations)
    ms = {"total": per_iteration * result.profile["compiled_total"]}
    ms.update({k: per_iteration * result.profile[k] for k in config["split"]})
    replies.write(json.dumps({"ms": ms, "iterations": result.iterations, "cost": result.cost,
                              "dense_backward_pass": dense}) + "\n")
    replies.flush()
'''


class WorkerError(RuntimeError):
    """A worker died or answered nonsense."""


class Worker:
    """One side's solver: a ``python -c WORKER`` process importing the flightstack of ``tree``."""

    def __init__(self, name: str, tree: Path, config: dict) -> None:
        self.name, self.tree = name, tree
        self._stderr = tempfile.TemporaryFile("w+")        # a file, not a pipe: a chatty worker cannot block
        self._process = subprocess.Popen(
            [sys.executable, "-c", WORKER, json.dumps(config)], cwd=tree, env=dict(os.environ, PYTHONPATH=str(tree)),
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._stderr, text=True)

    def request(self, snapshot: int, threads: int, converge: bool) -> dict:
        """One solve: the worker's reply (ms per iteration and split, iterations, cost)."""
        with contextlib.suppress(BrokenPipeError):
            self._process.stdin.write(json.dumps({"snapshot": snapshot, "threads": threads, "converge": converge}) + "\n")
            self._process.stdin.flush()
        line = self._process.stdout.readline()
        if not line:
            raise WorkerError(self._failure(f"exited with code {self._process.wait()}"))
        try:
            return json.loads(line)
        except json.JSONDecodeError:
            raise WorkerError(self._failure(f"answered {line.strip()[:80]!r}")) from None

    def _failure(self, what: str) -> str:
        self._stderr.seek(0)
        tail = [line.strip() for line in self._stderr.read().splitlines() if line.strip()][-3:]
        return f"worker {self.name} ({self.tree}) {what}; stderr: {' | '.join(tail) or '(empty)'}"

    def close(self) -> None:
        """Close its stdin (the worker then exits) and wait for it."""
        with contextlib.suppress(BrokenPipeError):
            self._process.stdin.close()
        try:
            self._process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self._process.kill()
            self._process.wait()
        self._process.stdout.close()
        self._stderr.close()

    def __enter__(self) -> Worker:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def export_revision(rev: str) -> Path:
    """The flightstack package of git revision rev, exported once per commit under the temp dir."""
    found = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--verify", "--quiet", f"{rev}^{{commit}}"],
                           capture_output=True, text=True)
    if found.returncode:
        raise ValueError(f"--baseline-rev: {rev!r} is not a commit of {ROOT}")
    tree = Path(tempfile.gettempdir()) / "bench_cilqr_ab" / found.stdout.strip()
    if not (tree / "flightstack").is_dir():
        tree.parent.mkdir(parents=True, exist_ok=True)
        archive = subprocess.run(["git", "-C", str(ROOT), "archive", found.stdout.strip(), "flightstack"],
                                 check=True, capture_output=True).stdout
        staging = Path(tempfile.mkdtemp(dir=tree.parent))     # renamed when whole: a partial export is never reused
        with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
            tar.extractall(staging, filter="data")
        try:
            staging.rename(tree)
        except OSError:                                        # another run exported it meanwhile
            shutil.rmtree(staging)
    return tree


def snapshots(vehicle, times: list[float]) -> list[tuple[str, dict, float]]:
    """(name, OCP, thrust margin) of the stored problem and of a lockstep run's windows at times."""
    data = np.load(STORED)
    out = [("stored t=34 s, margin 0", {k: data[k] for k in OCP_FIELDS}, 0.0)]
    if times:
        from sitl.runner import run_scenario

        settings = PlannerSettings(snapshot_windows=tuple(
            int(round(t / (vehicle.dt * PlannerSettings.control_horizon))) for t in times))
        run = run_scenario("paper", "cilqr", vehicle=vehicle, duration=max(times) + 0.5, planner=settings)
        planner = run.flight_stack.reference_source
        for t, window in zip(times, settings.snapshot_windows):
            request = planner.snapshots[window]
            out.append((f"lockstep t={t:g} s", {k: getattr(request, k) for k in OCP_FIELDS},
                        settings.model.thrust_margin))
    return out


def save_snapshots(path: Path, shots: list[tuple[str, dict, float]]) -> None:
    np.savez(path, thrust_margin=np.array([margin for _, _, margin in shots]),
             **{f"{k}_{i}": ocp[k] for i, (_, ocp, _) in enumerate(shots) for k in OCP_FIELDS})


def uptime() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise ValueError(text)
    return value


def positive_ints(text: str) -> list[int]:
    return [positive_int(t) for t in text.split(",")]


def times_list(text: str) -> list[float]:
    values = [float(t) for t in text.split(",") if t.strip()]
    if not all(np.isfinite(values)) or any(t <= 0.0 for t in values):
        raise ValueError(text)
    return values


def median_row(replies: list[dict]) -> dict:
    return {k: round(float(np.median([r["ms"][k] for r in replies])), 4) for k in ("total", *SPLIT)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--baseline-rev", default="main")
    ap.add_argument("--snapshots", type=times_list, default="30,34",
                    help="lockstep window times [s]; empty: the stored one only")
    ap.add_argument("--pairs", type=positive_int, default=15)
    ap.add_argument("--threads", type=positive_ints, default="1,2")
    ap.add_argument("--dense-baseline", action="store_true",
                    help="A uses its reference dense backward pass (if its Settings has one)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--leak-weight", type=float, default=1.0,
                    help="RHNO_LEAK_W of a side whose model has the gain-leakage term, at the prior's variances "
                         "(default 1: the term at work; 0: off)")
    args = ap.parse_args()
    try:
        baseline = export_revision(args.baseline_rev)
    except ValueError as exc:
        ap.error(str(exc))
    vehicle = load_vehicle()
    budget = PlannerSettings()
    report = {"baseline_rev": args.baseline_rev, "load_before": uptime(), "snapshots": []}
    print(f"load average before: {report['load_before']}", flush=True)
    shots = snapshots(vehicle, args.snapshots)
    with tempfile.TemporaryDirectory(prefix="bench_cilqr_ab_") as scratch, contextlib.ExitStack() as stack:
        save_snapshots(Path(scratch) / "snapshots.npz", shots)
        config = {"snapshots": str(Path(scratch) / "snapshots.npz"), "ocp_fields": OCP_FIELDS, "split": SPLIT,
                  "budget": {"max_iterations": budget.max_iterations, "max_outer": budget.max_outer},
                  "converged": CONVERGED, "leak_weight": args.leak_weight}
        workers = {v: stack.enter_context(Worker(v, tree, config | {"dense_backward_pass": dense}))
                   for v, tree, dense in (("A", baseline, args.dense_baseline), ("B", ROOT, False))}
        try:
            for index, (name, _, _) in enumerate(shots):
                row = {"snapshot": name}
                for threads in args.threads:
                    replies = {v: [] for v in workers}
                    for pair in range(args.pairs + 1):                  # pair 0 warms both up, not counted
                        for v in (("A", "B") if pair % 2 else ("B", "A")):
                            reply = workers[v].request(index, threads, converge=False)
                            if pair:
                                replies[v].append(reply)
                    report.setdefault("dense_baseline", replies["A"][0]["dense_backward_pass"])
                    ratio = [b["ms"]["total"] / a["ms"]["total"] for a, b in zip(replies["A"], replies["B"])]
                    row[f"threads_{threads}"] = {v: median_row(replies[v]) for v in workers} | {
                        "ratio_B_over_A_median": round(float(np.median(ratio)), 4),
                        "ratio_B_over_A_p10_p90": [round(float(np.percentile(ratio, q)), 4) for q in (10, 90)]}
                    print(f"{name}, {threads} thread(s): per iteration ms {row[f'threads_{threads}']}", flush=True)
                costs = {v: worker.request(index, 1, converge=True)["cost"] for v, worker in workers.items()}
                row["converged_cost"] = costs | {"rel_diff": abs(costs["B"] - costs["A"]) / abs(costs["A"])}
                print(f"{name}: converged cost {row['converged_cost']}", flush=True)
                report["snapshots"].append(row)
        except WorkerError as exc:
            print(f"bench_cilqr_ab: error: {exc}", file=sys.stderr)
            return 1
    if args.dense_baseline and not report["dense_baseline"]:
        print(f"note: {args.baseline_rev}'s cilqr.Settings has no dense_backward_pass; A ran its default")
    report["load_after"] = uptime()
    print(f"load average after: {report['load_after']}")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
