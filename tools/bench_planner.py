#!/usr/bin/env python3
"""Benchmark the CiLQR planner: solve-time distribution, and optimality against IPOPT.

    python tools/bench_planner.py [--out DIR] [--realtime-seconds 20] [--snapshots 10,30,34,50] [--no-ipopt]
                                  [--thrust-margin N] [--threads K] [--low-latency-idle]

1. Solve times over the whole paper scenario in lockstep (the loop waits for each plan), and over
   ``--realtime-seconds`` of it in real time (the 500 Hz loop runs beside the planner; late plans
   and tick overruns counted). Percentiles, iterations, time per iteration, where the time goes
   (linearization, backward pass, line search with its rollouts, multiplier updates, and the
   Python around them), the planner thread's GIL hold per window, and a histogram.
2. OCP snapshots of a few windows (start state, references, initial guess, as the planner had them)
   solved by: CiLQR with the flight budget, CiLQR to convergence, and IPOPT (CasADi; single shooting
   over the same 600 variables and 4800 bound constraints, exact first derivatives from the same
   analytic Jacobians, limited-memory Hessian). Reports cost, constraint violation, time.

IPOPT comes with ``pip install casadi`` (not a dependency of the flight stack; the tool says so if
it is missing).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flightstack import cilqr
from flightstack.planning import rhno  # noqa: E402
from flightstack.planning.planner import PlannerSettings  # noqa: E402
from flightstack.vehicle.params import load_vehicle  # noqa: E402
from sitl.runner import run_scenario  # noqa: E402


def percentiles(x: np.ndarray) -> dict:
    x = np.asarray(x, float)
    return {"p50": float(np.percentile(x, 50)), "p90": float(np.percentile(x, 90)),
            "p99": float(np.percentile(x, 99)), "max": float(x.max()), "mean": float(x.mean())}


class ShootingNLP:
    """The RHNO OCP of a snapshot as a single-shooting NLP in U (T*k), with exact first derivatives."""

    def __init__(self, vehicle, params, request):
        self.P = params
        self.x0 = request.x_start
        self.S = request.stage
        self.T, self.k = request.controls_init.shape
        self.n = vehicle.rotor_count
        self.prob = rhno.problem(vehicle)

    rows: np.ndarray | None = None      # indices of the bound rows kept (None: all T*n)

    def evaluate(self, U_flat, jacobian=False):
        T, k, n, p = self.T, self.k, self.n, self.prob
        U = np.ascontiguousarray(U_flat.reshape(T, k))
        x = self.x0.copy()
        f = 0.0
        g = np.empty(T * n)
        c = np.empty(p.nc)
        aux = np.empty(p.naux)
        work = np.empty(p.nwork)
        x_next = np.empty_like(x)
        if jacobian:
            S = np.zeros((p.ndx, T * k))           # d x_k / d U (tangent)
            df = np.zeros(T * k)
            dg = np.zeros((T * n, T * k))
            fx, fu = np.zeros((p.ndx, p.ndx)), np.zeros((p.ndx, k))
            lx, lu = np.zeros(p.ndx), np.zeros(k)
            lxx, luu, lux = np.zeros((p.ndx, p.ndx)), np.zeros((k, k)), np.zeros((k, p.ndx))
            cx, cu = np.zeros((p.nc, p.ndx)), np.zeros((p.nc, k))
        for t in range(T):
            l = rhno.stage(x, U[t], t, self.S[t], self.P, c, aux, x_next, work)
            f += l
            g[t * n:(t + 1) * n] = c[n:] + self.P[-2 * n:-n]      # u_cmd = (u_cmd - u_max) + u_max
            if jacobian:
                rhno.derivatives(x, U[t], t, self.S[t], self.P, aux, fx, fu, lx, lu, lxx, luu, lux, cx, cu, work)
                df += lx @ S
                df[t * k:(t + 1) * k] += lu
                dg[t * n:(t + 1) * n] = cx[n:] @ S
                dg[t * n:(t + 1) * n, t * k:(t + 1) * k] += cu[n:]
                S = fx @ S
                S[:, t * k:(t + 1) * k] += fu
            x, x_next = x_next, x
        if self.rows is not None:
            g = g[self.rows]
            if jacobian:
                dg = dg[self.rows]
        return (f, g, df, dg) if jacobian else (f, g)


def solve_ipopt(nlp: ShootingNLP, U0: np.ndarray, lb: np.ndarray, ub: np.ndarray,
                guesses: list[np.ndarray] = (), margin: float = 5.0) -> dict:
    """IPOPT on the shooting NLP.

    The single-shooting constraint Jacobian is dense (4800 x 600), which makes IPOPT's sparse KKT
    factorization take seconds per iteration. Bound rows that stay more than ``margin`` N inside
    their bounds at U0 and at every guess are screened out; the solution is then checked against
    all 4800 rows, and violated rows are added back and the NLP solved again.
    """
    nlp.rows = None
    lo_all, hi_all = np.tile(lb, nlp.T), np.tile(ub, nlp.T)
    near = np.zeros(lo_all.size, dtype=bool)
    for U in [U0, *guesses]:
        _, g = nlp.evaluate(np.asarray(U).ravel())
        near |= (g - lo_all < margin) | (hi_all - g < margin)
    total_time, total_iter, x_start = 0.0, 0, U0.ravel()
    for _ in range(3):
        nlp.rows = np.nonzero(near)[0]
        result, U = _ipopt_once(nlp, x_start, lo_all[nlp.rows], hi_all[nlp.rows])
        total_time += result["time_s"]
        total_iter += result["iterations"]
        nlp.rows = None
        f, g = nlp.evaluate(U)
        violated = (g < lo_all - 1e-6) | (g > hi_all + 1e-6)
        if not violated[~near].any():
            break
        near |= violated
        x_start = U
    viol = float(max(np.max(lo_all - g), np.max(g - hi_all), 0.0))
    result.update({"cost": f, "max_violation_N": viol, "time_s": total_time, "iterations": total_iter,
                   "constraint_rows": int(near.sum())})
    return result


def _ipopt_once(nlp: ShootingNLP, U0: np.ndarray, lbg: np.ndarray, ubg: np.ndarray):
    import casadi as ca

    nv, ng = U0.size, lbg.size

    class Jac(ca.Callback):
        def __init__(self, name, opts={}):
            ca.Callback.__init__(self)
            self.construct(name, opts)

        def get_n_in(self): return 3
        def get_n_out(self): return 2
        def get_sparsity_in(self, i): return [ca.Sparsity.dense(nv, 1), ca.Sparsity.dense(1, 1), ca.Sparsity.dense(ng, 1)][i]
        def get_sparsity_out(self, i): return [ca.Sparsity.dense(1, nv), ca.Sparsity.dense(ng, nv)][i]

        def eval(self, arg):
            _, _, df, dg = nlp.evaluate(np.array(arg[0]).ravel(), jacobian=True)
            return [df[None, :], dg]

    class F(ca.Callback):
        def __init__(self, name, opts={}):
            ca.Callback.__init__(self)
            self.construct(name, opts)

        def get_n_in(self): return 1
        def get_n_out(self): return 2
        def get_sparsity_in(self, i): return ca.Sparsity.dense(nv, 1)
        def get_sparsity_out(self, i): return [ca.Sparsity.dense(1, 1), ca.Sparsity.dense(ng, 1)][i]

        def eval(self, arg):
            f, g = nlp.evaluate(np.array(arg[0]).ravel())
            return [f, g]

        def has_jacobian(self): return True

        def get_jacobian(self, name, inames, onames, opts):
            self._jac = Jac(name, opts)
            return self._jac

    F_cb = F("rhno_ocp")
    x = ca.MX.sym("U", nv)
    out = F_cb(x)
    solver = ca.nlpsol("ipopt_rhno", "ipopt", {"x": x, "f": out[0], "g": out[1]},
                       {"ipopt.hessian_approximation": "limited-memory", "ipopt.print_level": 0,
                        "print_time": 0, "ipopt.tol": 1e-9, "ipopt.max_iter": 500,
                        "ipopt.constr_viol_tol": 1e-6})
    t0 = time.perf_counter()
    sol = solver(x0=U0.ravel(), lbg=lbg, ubg=ubg)
    elapsed = time.perf_counter() - t0
    stats = solver.stats()
    return ({"time_s": elapsed, "iterations": int(stats["iter_count"]), "status": stats["return_status"]},
            np.array(sol["x"]).ravel())


def per_iteration(stats) -> dict:
    """Mean time per inner iteration [ms], total and split by solver step (and the Python around)."""
    it = max(1, stats.profiled_iterations)
    p = stats.profile
    total = float(stats.solve_times.values().sum()) if len(stats.solve_times) == stats.solves else None
    steps = {k: 1e3 * p.get(k, 0.0) / it for k in ("linearize", "direction", "step", "multipliers")}
    out = {"total": 1e3 * p.get("compiled_total", 0.0) / it, **steps}
    if total is not None:
        out["python_outside_compiled"] = 1e3 * (total - p.get("compiled_total", 0.0)) / it
    return {k: round(v, 4) for k, v in out.items()}


def _solve_snapshot(planner, request, settings: cilqr.Settings) -> cilqr.Result:
    solver = cilqr.Solver(planner.problem, planner.settings.horizon, settings)
    return solver.solve(request.x_start, request.controls_init, request.stage, planner.params)


def _row(r: cilqr.Result) -> dict:
    return {"cost": r.cost, "max_violation_N": max(r.max_violation, 0.0), "time_s": r.solve_time,
            "iterations": r.iterations}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="runs/bench_planner")
    ap.add_argument("--realtime-seconds", type=float, default=20.0, help="0 skips the real-time part")
    ap.add_argument("--snapshots", default="30,34", help="times [s] of the OCP snapshots (IPOPT: ~4 min each)")
    ap.add_argument("--no-ipopt", action="store_true")
    ap.add_argument("--low-latency-idle", action="store_true",
                    help="the real-time part with idle CPUs kept polling (flightstack.runtime.low_latency_idle; root)")
    ap.add_argument("--threads", type=int, default=None, help="default 1 (one compiled call per solve)")
    ap.add_argument("--thrust-margin", type=float, default=None,
                    help="planner thrust margin [N] (default: the planner's; 0 compares with the paper's bounds)")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    vehicle = load_vehicle()
    snap_times = [float(s) for s in args.snapshots.split(",") if s]
    windows = tuple(int(round(t / (vehicle.dt * PlannerSettings.control_horizon))) for t in snap_times)
    model = rhno.ModelOptions() if args.thrust_margin is None else rhno.ModelOptions(thrust_margin=args.thrust_margin)
    settings = PlannerSettings(threads=args.threads, snapshot_windows=windows, model=model)
    report: dict = {"planner": {"horizon": settings.horizon, "control_horizon": settings.control_horizon,
                                "max_iterations": settings.max_iterations,
                                "threads": settings.threads or "2 lockstep / 1 real time"}}

    print("lockstep: the paper scenario with CiLQR ...", flush=True)
    lock = run_scenario("paper", "cilqr", vehicle=vehicle, planner=settings, progress=True)
    planner = lock.flight_stack.reference_source
    solve_ms = planner.stats.solve_times.values()[1:] * 1e3      # the first solve compiles nothing but warms caches
    report["lockstep"] = {"solve_ms": percentiles(solve_ms), "iterations": percentiles(planner.stats.iterations.values()),
                          "real_time_factor": lock.metrics["real_time_factor"],
                          "fallback_windows": lock.metrics["planner_fallback_windows"],
                          "per_iteration_ms": per_iteration(planner.stats),
                          "gil_hold_us": {"p50": lock.metrics["planner_gil_hold_us_p50"],
                                          "p99": lock.metrics["planner_gil_hold_us_p99"]}}
    print(f"  solve ms: {report['lockstep']['solve_ms']}")
    print(f"  per iteration ms: {report['lockstep']['per_iteration_ms']}")
    print(f"  real-time factor {lock.metrics['real_time_factor']:.2f}, GIL hold per window us {report['lockstep']['gil_hold_us']}")
    rt_ms = None
    if args.realtime_seconds > 0:
        print(f"real time: {args.realtime_seconds:g} s of the paper scenario with CiLQR beside the loop ...", flush=True)
        rt = run_scenario("paper", "cilqr", vehicle=vehicle, duration=args.realtime_seconds, realtime=True,
                          planner=PlannerSettings(threads=args.threads), progress=True,
                          low_latency_idle=args.low_latency_idle)
        rt_planner = rt.flight_stack.reference_source
        rt_ms = rt_planner.stats.solve_times.values()[1:] * 1e3
        compute = rt.log["tick_compute_s"] * 1e3
        report["realtime"] = {
            "seconds": args.realtime_seconds, "solve_ms": percentiles(rt_ms),
            "late_plans": rt.metrics["planner_late_plans"], "fallback_windows": rt.metrics["planner_fallback_windows"],
            "tick_overruns": rt.metrics["tick_overruns"], "tick_compute_ms": percentiles(compute),
            "iterations_mean": rt.metrics["planner_iterations_mean"], "per_iteration_ms": per_iteration(rt_planner.stats),
            "gil_hold_us": {"p50": rt.metrics["planner_gil_hold_us_p50"], "p99": rt.metrics["planner_gil_hold_us_p99"]}}
        print(f"  solve ms: {report['realtime']['solve_ms']}, iterations {rt.metrics['planner_iterations_mean']:.2f}")
        print(f"  per iteration ms: {report['realtime']['per_iteration_ms']}, GIL hold us {report['realtime']['gil_hold_us']}")
        print(f"  late plans {report['realtime']['late_plans']}, tick overruns {report['realtime']['tick_overruns']}")

    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, ax = plt.subplots(figsize=(7, 4))
        bins = np.linspace(0, max(40.0, solve_ms.max()), 60)
        ax.hist(solve_ms, bins=bins, alpha=0.6, label="lockstep")
        if rt_ms is not None and rt_ms.size:
            ax.hist(rt_ms, bins=bins, alpha=0.6, label="real time, loop running")
        ax.axvline(40.0, color="k", ls="--", lw=1, label="cadence (40 ms)")
        ax.axvline(20.0, color="r", ls=":", lw=1, label="target p99 (20 ms)")
        ax.set_xlabel("CiLQR solve time [ms]")
        ax.set_ylabel("solves")
        ax.legend()
        fig.tight_layout()
        fig.savefig(out / "solve_times.png", dpi=120)
    except Exception as exc:  # noqa: BLE001: the plot is a convenience
        print(f"  (no histogram: {exc})")

    snapshots = []
    for t_snap, window in zip(snap_times, windows):
        request = planner.snapshots.get(window)
        if request is None:
            continue
        row = {"t_s": t_snap, "window": window}
        r = _solve_snapshot(planner, request, cilqr.Settings(max_iterations=settings.max_iterations,
                                                             max_outer=settings.max_outer))
        row["cilqr_budget"] = _row(r)
        r = _solve_snapshot(planner, request, cilqr.Settings(max_iterations=300, max_outer=20, cost_tolerance=1e-10,
                                                             constraint_tolerance=1e-6))
        converged_controls = r.controls
        row["cilqr_converged"] = _row(r) | {"status": r.status_name}
        nlp = ShootingNLP(vehicle, planner.params, request)
        row["initial_guess_cost"] = nlp.evaluate(request.controls_init.ravel())[0]
        if not args.no_ipopt:
            try:
                row["ipopt"] = solve_ipopt(nlp, request.controls_init, vehicle.thrust_min, vehicle.thrust_max,
                                           guesses=[converged_controls])
                ipopt = row["ipopt"]
                row["converged_cost_rel_diff_to_ipopt"] = abs(row["cilqr_converged"]["cost"] - ipopt["cost"]) / abs(ipopt["cost"])
                row["ipopt_time_over_cilqr_converged_time"] = ipopt["time_s"] / row["cilqr_converged"]["time_s"]
            except ImportError:
                row["ipopt"] = "casadi not installed (pip install casadi)"
        snapshots.append(row)
        print(f"  snapshot t={t_snap:g} s: " + json.dumps({k: v for k, v in row.items() if k not in ("t_s", "window")}))
    report["snapshots"] = snapshots
    (out / "bench_planner.json").write_text(json.dumps(report, indent=2))
    print(f"wrote {out / 'bench_planner.json'} and {out / 'solve_times.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
