#!/usr/bin/env python3
"""Check a configuration against a real-time budget, as PX4's perf counters would tell you.

    python tools/rt_budget.py --allocator {mbno,cilqr} --duration S --budget FILE [--client] [--load]
                              [--low-latency-idle] [--plot FILE] [--json FILE]

Runs the served vehicle (plant + flight stack + MAVLink bridge streaming telemetry) in real time:
it arms, takes off to 2 m and flies back and forth with full-pose turns for ``--duration`` seconds.
``--client`` attaches a pymavlink ground station, in a process of its own, that streams 6-DoF
offboard setpoints at 50 Hz (the vehicle then flies offboard); ``--load`` keeps one core busy with a second process (a loaded
companion computer). Prints, per stage, median / p99 / max against its budget with a verdict; tick
overruns and start jitter; planner solve p50/p99/max against its cadence and fallback windows; the
bridge's work per iteration. Saves a latency histogram, and exits 1 when a budget is exceeded.

Budgets that travel between machines: before the real-time run, the same process measures this
machine's lockstep MBNO tick (the paper scenario, ``--baseline-seconds``, no pacing, no neighbours),
and every real-time tick figure is reported also as a ratio to it. The budget's [ratios] section
limits those ratios; the absolute 2 ms period limits stay. It also flies the same MBNO flight
paced by the real-time clock with no neighbours: the ratio that pacing alone costs on this machine
(a tick after a sleep runs on cold caches), printed beside the real-time run's own.

The platform's own floor, also in the same run (``--floor-seconds``): the loop's clock pacing
empty ticks. On a VM the hypervisor can stop the vCPU for tens of ms, which no code can avoid;
the overruns of that empty loop say how many of the flight stack's overruns the machine would
cause anyway.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import multiprocessing
import os
import sys
import tempfile
import time
import tomllib
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from flightstack.planner import CiLQRPlanner  # noqa: E402
from flightstack.runtime import TICK_STAGES, low_latency_idle  # noqa: E402
from flightstack.vehicle import load_vehicle  # noqa: E402
from mavlink_bridge.client import free_udp_ports  # noqa: E402
from sitl.serve import ServeConfig, SitlServer  # noqa: E402

DEFAULT_BUDGET = ROOT / "tools" / "budgets" / "default.toml"


def _burn(stop_at: float) -> None:
    x = 0
    while time.time() < stop_at:
        x += 1


def fly(server: SitlServer, duration: float, client: "OffboardClient | None" = None) -> None:
    """Arm, take off, then alternate full-pose repositions (or let the client fly offboard)."""
    c = server.commander
    while server.telemetry() is None:
        time.sleep(0.01)
    c.arm()
    c.takeoff(2.0)
    end = time.monotonic() + duration
    if client is not None:
        client.start(duration)
        while time.monotonic() < end:
            time.sleep(0.1)
        client.stop()
        return
    leg = 0
    next_leg = time.monotonic() + 5.0
    while time.monotonic() < end:
        if time.monotonic() >= next_leg:
            target = np.array([0.8 if leg % 2 == 0 else -0.8, 0.0, 2.0])
            c.reposition(target, np.array([0.0, 0.0, math.pi / 2 if leg % 2 == 0 else -math.pi / 2]))
            next_leg = time.monotonic() + 6.0
            leg += 1
        else:
            time.sleep(0.05)


def _offboard_client(api_port: int, duration: float, stop) -> None:
    """A pymavlink ground station in a process of its own (as a real one is): 6-DoF offboard
    setpoints at 50 Hz on the API link, OFFBOARD requested once the vehicle is airborne, a step of
    the setpoint every 6 s."""
    from pymavlink import mavutil
    from pymavlink.dialects.v20 import common as ML

    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{api_port}", source_system=254, dialect="common")
    start = time.monotonic()
    mode_requested = False
    while not stop.is_set() and time.monotonic() - start < duration + 5.0:
        t = time.monotonic() - start
        leg = int(t // 6.0)
        x = 0.5 if leg % 2 == 0 else -0.5
        conn.mav.set_position_target_local_ned_send(0, 1, 1, ML.MAV_FRAME_LOCAL_NED, 0b110111111000,
                                                    x, 0.0, -2.0, 0, 0, 0, 0, 0, 0, 0, 0)
        half = 0.25 if leg % 2 == 0 else -0.25
        conn.mav.set_attitude_target_send(0, 1, 1, 0b111, [math.cos(half), 0.0, math.sin(half), 0.0], 0, 0, 0, 0.5)
        while (msg := conn.recv_match(blocking=False)) is not None:
            if not mode_requested and msg.get_type() == "EXTENDED_SYS_STATE" and \
                    msg.landed_state == ML.MAV_LANDED_STATE_IN_AIR:
                conn.mav.command_long_send(1, 1, ML.MAV_CMD_DO_SET_MODE, 0, ML.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                           6, 0, 0, 0, 0, 0)           # PX4 main mode 6: OFFBOARD
                mode_requested = True
        time.sleep(0.02)
    conn.close()


class OffboardClient:
    """Runs ``_offboard_client`` in a separate process, so that the measured vehicle does not share
    its interpreter (and GIL) with the client, as with any real ground station."""

    def __init__(self, server: SitlServer) -> None:
        self.api_port = server.config.api_port
        self._stop = multiprocessing.Event()
        self._process: multiprocessing.Process | None = None

    def start(self, duration: float) -> None:
        self._process = multiprocessing.Process(target=_offboard_client, args=(self.api_port, duration, self._stop),
                                                daemon=True)
        self._process.start()

    def stop(self) -> None:
        self._stop.set()
        if self._process is not None:
            self._process.join(timeout=5.0)
            if self._process.is_alive():
                self._process.terminate()


class GcMonitor:
    """Garbage collections during the run: count and longest pause per generation (a collection
    stops every Python thread, the loop's included)."""

    def __init__(self) -> None:
        import gc
        self._gc = gc
        self._start = 0.0
        self.pauses = {0: [], 1: [], 2: []}

    def __enter__(self):
        self._gc.callbacks.append(self._callback)
        return self

    def __exit__(self, *exc):
        self._gc.callbacks.remove(self._callback)

    def _callback(self, phase, info):
        if phase == "start":
            self._start = time.perf_counter()
        else:
            self.pauses[info["generation"]].append(time.perf_counter() - self._start)

    def summary(self) -> dict:
        return {f"gen{g}": {"count": len(p), "max_ms": 1e3 * max(p) if p else 0.0} for g, p in self.pauses.items()}


@contextlib.contextmanager
def switch_interval_kept():
    """Restore the GIL switch interval after a block that builds a RealTimeClock (it sets its own)."""
    previous = sys.getswitchinterval()
    try:
        yield
    finally:
        sys.setswitchinterval(previous)


def mbno_tick_baseline(vehicle, seconds: float, realtime: bool) -> dict:
    """p50 / p99 / max [ms] of the flight-stack tick alone on the lockstep MBNO paper flight.

    realtime=False: ticks back to back, this machine's lockstep tick. realtime=True: the same flight
    paced by the real-time clock with no bridge, planner or client, i.e. what pacing by itself costs a
    tick here: between ticks the core sleeps, and a tick after a sleep runs on cold caches (on a VM
    the vCPU may have been halted); measured on our 2-core VM, 3.0-5.1x the lockstep p99. The
    real-time run's ratio to it is what its neighbours add."""
    from sitl.runner import run_scenario

    with switch_interval_kept():
        result = run_scenario("paper", "mbno", vehicle=vehicle, duration=seconds, realtime=realtime)
    t = result.log["tick_compute_s"][50:] * 1e3          # the first ticks load caches
    return {"seconds": seconds, "p50_ms": float(np.percentile(t, 50)), "p99_ms": float(np.percentile(t, 99)),
            "max_ms": float(t.max())}


def platform_floor(period: float, seconds: float) -> dict:
    """This machine's own real-time floor, measured in the same run: the loop's clock
    (RealTimeClock, the loop thread's pinning and SCHED_FIFO where granted) pacing empty ticks for
    ``seconds``. Its overruns are the kernel's and the hypervisor's (a VM's vCPU can be stopped for
    tens of ms), not the flight stack's; ``tools/platform_jitter.c`` measures the same in C."""
    from flightstack.runtime import RealTimeClock, loop_thread_scope

    ticks = int(seconds / period)
    with switch_interval_kept():
        clock = RealTimeClock(period)
        with loop_thread_scope() as scheduling:
            for tick in range(ticks):
                clock.wait_for_tick(tick)
    jitter = clock.perf.summary("start_jitter")
    return {"seconds": seconds, "ticks": ticks, "overruns": clock.overruns, "overrun_rate": clock.overruns / max(1, ticks),
            "start_jitter_p99_ms": jitter.get("p99_ms"), "start_jitter_max_ms": jitter.get("max_ms"),
            "scheduling": scheduling.policy}


def evaluate(report: dict, budget: dict) -> list[tuple[str, float, float, bool]]:
    """(what, measured, budget, ok) rows."""
    rows = []
    base = report.get("baseline")
    ratios = budget.get("ratios", {})
    if base:
        tick = report["stages"]["tick"]
        limit = ratios.get(f"tick_p99_{report['allocator']}")
        if limit is not None:
            rows.append(("tick p99 / lockstep p99", tick["p99_ms"] / base["p99_ms"], limit))
        limit = ratios.get(f"tick_p50_{report['allocator']}")
        if limit is not None:
            rows.append(("tick p50 / lockstep p50", tick["p50_ms"] / base["p50_ms"], limit))
    for stage in ("estimator", "setpoint", "controller", "handoff", "allocator"):
        if stage in budget.get("stages", {}) and report["stages"][stage].get("count"):
            rows.append((f"{stage} p99 [ms]", report["stages"][stage]["p99_ms"], budget["stages"][stage]))
    tick = budget["tick"]
    rows.append(("tick p99 [ms]", report["stages"]["tick"]["p99_ms"], tick["p99_ms"]))
    rows.append(("tick max [ms]", report["stages"]["tick"]["max_ms"], tick["max_ms"]))
    rows.append(("tick overrun rate", report["overrun_rate"], tick["max_overrun_rate"]))
    rows.append(("tick start jitter p99 [ms]", report["start_jitter"]["p99_ms"], tick["start_jitter_p99_ms"]))
    if report.get("planner"):
        p, b = report["planner"], budget["planner"]
        rows.append(("planner solve p99 [ms]", p["planner_solve_ms_p99"] or 0.0, b["solve_p99_ms"]))
        rows.append(("planner solve max [ms]", p["planner_solve_ms_max"] or 0.0, b["cadence_ms"]))
        rows.append(("planner fallback rate", p["fallback_rate"], b["max_fallback_rate"]))
    rows.append(("bridge work p99 [ms]", report["bridge"]["p99_ms"], budget["bridge"]["work_p99_ms"]))
    return [(what, float(v), float(lim), float(v) <= float(lim)) for what, v, lim in rows]


def run(allocator: str, duration: float, budget_path: Path, client: bool = False, load: bool = False,
        plot: Path | None = None, baseline_seconds: float = 10.0, bridge: str = "thread",
        floor_seconds: float = 30.0) -> tuple[dict, list]:
    budget = tomllib.loads(Path(budget_path).read_text())
    vehicle = load_vehicle()
    if abs(budget["tick"]["period_ms"] - vehicle.dt * 1e3) > 1e-9:
        raise SystemExit(f"error: budget tick period {budget['tick']['period_ms']} ms, vehicle's is {vehicle.dt * 1e3} ms")
    baseline = mbno_tick_baseline(vehicle, baseline_seconds, realtime=False) if baseline_seconds > 0 else None
    paced = mbno_tick_baseline(vehicle, baseline_seconds, realtime=True) if baseline_seconds > 0 else None
    floor = platform_floor(vehicle.dt, floor_seconds) if floor_seconds > 0 else None
    gcs, gcs_local, api, api_local = free_udp_ports(4)
    cfg = ServeConfig(allocator=allocator, gcs_port=gcs, gcs_local_port=gcs_local, api_port=api,
                      api_local_port=api_local, tlog=str(Path(tempfile.mkdtemp()) / "rt_budget.tlog"), bridge=bridge)
    burner = None
    if load:
        burner = multiprocessing.Process(target=_burn, args=(time.time() + duration + 30,), daemon=True)
        burner.start()
    server = SitlServer(vehicle, cfg)
    server.start()
    try:
        with GcMonitor() as gc_monitor:
            fly(server, duration, OffboardClient(server) if client else None)
    finally:
        server.stop()
        if burner is not None:
            burner.terminate()
    perf = server.stack.perf
    report = {"allocator": allocator, "duration_s": duration, "client": client, "load": load, "bridge_kind": bridge,
              "baseline": baseline, "paced_baseline": paced, "platform_floor": floor,
              "loop_scheduling": server.scheduling.policy if server.scheduling else None,
              "ticks": server.tick, "overruns": server.clock.overruns,
              "overrun_rate": server.clock.overruns / max(1, server.tick),
              "stages": {name: perf.summary(name) for name in TICK_STAGES},
              "start_jitter": server.clock.perf.summary("start_jitter"),
              "bridge": server.bridge.perf.summary("bridge_work"),
              "bridge_counters": dict(server.bridge.counters),
              "garbage_collections": gc_monitor.summary(),
              "final_mode": server.commander.mode.name}
    planner = server.stack.reference_source
    if isinstance(planner, CiLQRPlanner):
        summary = planner.stats.summary()
        summary["fallback_rate"] = summary["planner_fallback_windows"] / max(1, summary["planner_windows"])
        report["planner"] = summary
    rows = evaluate(report, budget)
    if plot is not None:
        _plot(server, planner, plot, budget)
    return report, rows


def _plot(server, planner, path: Path, budget: dict) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    panels = 3 if isinstance(planner, CiLQRPlanner) else 2
    fig, axes = plt.subplots(1, panels, figsize=(4.5 * panels, 3.6))
    tick = server.stack.perf.samples("tick") * 1e3
    axes[0].hist(tick, bins=np.logspace(-2.5, 1, 60), color="tab:blue")
    axes[0].set_xscale("log")
    axes[0].axvline(budget["tick"]["p99_ms"], color="r", ls=":", label="p99 budget")
    axes[0].axvline(budget["tick"]["period_ms"], color="k", ls="--", label="period")
    axes[0].set_xlabel("flight-stack tick [ms]")
    axes[0].legend(fontsize=8)
    jitter = server.clock.perf.samples("start_jitter") * 1e3
    axes[1].hist(jitter, bins=60, color="tab:green")
    axes[1].set_xlabel("tick start jitter [ms]")
    if panels == 3:
        solves = planner.stats.solve_times.values() * 1e3
        axes[2].hist(solves, bins=40, color="tab:orange")
        axes[2].axvline(budget["planner"]["solve_p99_ms"], color="r", ls=":", label="p99 budget")
        axes[2].axvline(budget["planner"]["cadence_ms"], color="k", ls="--", label="cadence")
        axes[2].set_xlabel("CiLQR solve [ms]")
        axes[2].legend(fontsize=8)
    for ax in axes:
        ax.set_ylabel("count")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def print_report(report: dict, rows: list) -> None:
    print(f"real-time budget: allocator {report['allocator']}, {report['duration_s']:g} s, "
          f"client {'attached' if report['client'] else 'none'}, load {'one core busy' if report['load'] else 'none'}")
    base = report.get("baseline")
    if base:
        print(f"lockstep MBNO baseline ({base['seconds']:g} s, this machine, this run): tick p50 {base['p50_ms']:.4f} "
              f"p99 {base['p99_ms']:.4f} max {base['max_ms']:.3f} ms")
    paced = report.get("paced_baseline")
    if base and paced:
        print(f"the same flight paced in real time, alone ({paced['seconds']:g} s, this run): tick p50 {paced['p50_ms']:.4f} "
              f"p99 {paced['p99_ms']:.4f} max {paced['max_ms']:.3f} ms; pacing alone: p50 / p99 x baseline "
              f"{paced['p50_ms'] / base['p50_ms']:.2f} / {paced['p99_ms'] / base['p99_ms']:.2f}")
    floor = report.get("platform_floor")
    if floor:
        print(f"platform floor (empty ticks on the loop's clock, {floor['seconds']:g} s, {floor['scheduling']}, this run): "
              f"overruns {floor['overruns']} ({60 * floor['overruns'] / floor['seconds']:.1f} per minute), start jitter "
              f"p99 {floor['start_jitter_p99_ms']:.3f} max {floor['start_jitter_max_ms']:.1f} ms")
    print(f"loop thread scheduling: {report.get('loop_scheduling')}; idle CPUs "
          f"{'kept polling (--low-latency-idle)' if report.get('low_latency_idle') else 'may halt'}")
    print(f"{'stage':<12} {'p50 [ms]':>9} {'p99 [ms]':>9} {'max [ms]':>9}" + ("   p50 / p99 x baseline" if base else ""))
    for name, s in report["stages"].items():
        if s.get("count"):
            ratio = f"   {s['p50_ms'] / base['p50_ms']:5.2f} / {s['p99_ms'] / base['p99_ms']:5.2f}" \
                if base and name == "tick" else ""
            if ratio and paced:
                ratio += f"   ({s['p50_ms'] / paced['p50_ms']:.2f} / {s['p99_ms'] / paced['p99_ms']:.2f} x paced alone)"
            print(f"{name:<12} {s['p50_ms']:9.4f} {s['p99_ms']:9.4f} {s['max_ms']:9.3f}{ratio}")
    per_minute = 60 * report["overruns"] / report["duration_s"]
    print(f"ticks {report['ticks']}, overruns {report['overruns']} ({per_minute:.1f} per minute); start jitter p99 {report['start_jitter']['p99_ms']:.3f} ms; "
          f"flight mode at the end: {report.get('final_mode')}")
    if "planner" in report:
        p = report["planner"]
        print(f"planner: solves {p['planner_solves']}, solve p50/p99/max {p['planner_solve_ms_p50']:.1f}/"
              f"{p['planner_solve_ms_p99']:.1f}/{p['planner_solve_ms_max']:.1f} ms, late {p['planner_late_plans']}, "
              f"fallback windows {p['planner_fallback_windows']} of {p['planner_windows']}")
    print(f"bridge ({report['bridge_kind']}): work p99 {report['bridge']['p99_ms']:.3f} ms, {report['bridge_counters'].get('tx_packets', 0)} packets out")
    print("garbage collections: " + ", ".join(f"{g} {v['count']} (max {v['max_ms']:.2f} ms)"
                                              for g, v in report["garbage_collections"].items()))
    print(f"{'check':<30} {'measured':>10} {'budget':>10}  verdict")
    for what, v, lim, ok in rows:
        print(f"{what:<30} {v:10.4f} {lim:10.4f}  {'PASS' if ok else 'FAIL'}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--allocator", choices=("mbno", "cilqr"), default="cilqr")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--budget", default=str(DEFAULT_BUDGET))
    ap.add_argument("--client", action="store_true", help="attach a pymavlink client streaming offboard setpoints")
    ap.add_argument("--load", action="store_true", help="keep one core busy with a second process")
    ap.add_argument("--bridge", choices=("thread", "process"), default="thread",
                    help="the MAVLink bridge in a thread of the flight-stack process or in its own process")
    ap.add_argument("--low-latency-idle", action="store_true",
                    help="keep idle CPUs polling for the whole run, baselines and floor included "
                         "(flightstack.runtime.low_latency_idle; root)")
    ap.add_argument("--plot", default="runs/rt_budget.png")
    ap.add_argument("--json", default=None)
    ap.add_argument("--baseline-seconds", type=float, default=10.0,
                    help="seconds of lockstep MBNO measured first as this machine's baseline (0: skip)")
    ap.add_argument("--floor-seconds", type=float, default=30.0,
                    help="seconds of empty ticks on the loop's clock measured first as this machine's own "
                         "real-time floor (its overruns are the platform's; 0: skip)")
    args = ap.parse_args(argv)
    if not args.duration >= 10:
        print("error: --duration must be >= 10 s (take-off takes about 5 s)", file=sys.stderr)
        return 2
    if not Path(args.budget).exists():
        print(f"error: no budget file {args.budget}", file=sys.stderr)
        return 2
    plot = Path(args.plot) if args.plot else None
    if plot is not None:
        plot.parent.mkdir(parents=True, exist_ok=True)
    with contextlib.ExitStack() as scopes:
        idle = scopes.enter_context(low_latency_idle()) if args.low_latency_idle else None
        report, rows = run(args.allocator, args.duration, Path(args.budget), args.client, args.load, plot,
                           args.baseline_seconds, args.bridge, args.floor_seconds)
    report["low_latency_idle"] = bool(idle is not None and idle.granted)
    print_report(report, rows)
    if args.json:
        Path(args.json).write_text(json.dumps({"report": report, "checks": [
            {"check": w, "measured": v, "budget": b, "ok": ok} for w, v, b, ok in rows]}, indent=2))
    if plot is not None:
        print(f"histograms: {plot}")
    return 0 if all(ok for *_, ok in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
