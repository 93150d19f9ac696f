#!/usr/bin/env python3
"""Check a configuration against a real-time budget, as PX4's perf counters would tell you.

    python tools/rt_budget.py --allocator {mbno,cilqr} --duration S [--client] [--load] [--absolute]
                              [--inject-stall STAGE:MS] [--budget FILE] [--absolute-budget FILE]
                              [--low-latency-idle] [--plot FILE] [--json FILE]

Runs the served vehicle (plant + flight stack + MAVLink bridge streaming telemetry) in real time:
it arms, takes off to 2 m and flies back and forth with full-pose turns for ``--duration`` seconds.
``--client`` attaches a pymavlink ground station, in a process of its own, that streams 6-DoF
offboard setpoints at 50 Hz (the vehicle then flies offboard); ``--load`` keeps one core busy with a
second process (a loaded companion computer).

Two verdicts, both printed:

- **the stack's share** (enforced by default; tools/budgets/default.toml): what the flight stack adds on
  this machine. Before the served run the same process measures its references: the lockstep MBNO
  tick (this machine's speed), the same served vehicle and allocator flying the same program paced by
  the real-time clock with no bridge and no client (what pacing alone costs: a tick after a sleep runs on
  cold caches),
  and the platform floor (the loop's clock pacing ticks of a fixed reference work only: the kernel's and
  hypervisor's overruns, and the unit a paced stage is measured in).
  Each stage's p99 and the tick's must stay within a ratio of the paced-alone flight's; the overruns
  beyond the floor and the planner's fallback windows beyond the paced-alone flight's are judged by an
  exact one-sided test of two Poisson rates at alpha = 0.001 (a clean run on a stationary platform fails
  it with probability 0.001); the bridge's CPU time per iteration against the lockstep tick. Each row's
  headroom is the least stall that would fail it.
- **the platform's absolute figures** against the 2 ms period (tools/budgets/absolute.toml; enforced with
  ``--absolute``, for a real-time machine such as PREEMPT_RT with isolated cores). Each failure says
  whether the platform alone (paced-alone flight, floor) fails it too.

Exits 1 only when the enforced verdict fails, and says which checks. ``--inject-stall STAGE:MS``
busy-waits MS ms in every call of one loop stage (flightstack/runtime/stall.py): a test of the test.
Saves a latency histogram.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import multiprocessing
import os
import sys
import tempfile
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from flightstack.navigation.status import NavMode  # noqa: E402
from flightstack.planning.planner import CiLQRPlanner  # noqa: E402
from flightstack.runtime import TICK_STAGES, low_latency_idle  # noqa: E402
from flightstack.runtime.stall import STAGE_CALLS, inject_stall, parse_stall  # noqa: E402
from flightstack.vehicle.params import load_vehicle  # noqa: E402
from mavlink_bridge.client import free_udp_ports  # noqa: E402
from sitl.serve import ServeConfig, SitlServer  # noqa: E402

DEFAULT_BUDGET = ROOT / "tools" / "budgets" / "default.toml"         # the stack's share
ABSOLUTE_BUDGET = ROOT / "tools" / "budgets" / "absolute.toml"       # the platform's, against the period


#: Both flights start once the boot's background work is done (the other allocators' kernels, the
#: recovery's capability surveys: about a minute of CPU on a machine's first serve, sitl/boot.py): the
#: budget is the running vehicle's, not its first minute's.
BOOT_BACKGROUND_TIMEOUT_S = 300.0

def _burn(stop_at: float) -> None:
    x = 0
    while time.time() < stop_at:
        x += 1


def offboard_leg(t: float) -> tuple[float, float]:
    """The offboard client's program, t s after it starts: the north position [m, NED, at 2 m height]
    and half the pitch angle [rad] of the attitude setpoint; a step of both every 6 s."""
    first = int(t // 6.0) % 2 == 0
    return (0.5, 0.25) if first else (-0.5, -0.25)


def _stream_offboard_in_process(server: SitlServer, end: float) -> None:
    """The client's program fed to the commander directly at 50 Hz (no MAVLink), OFFBOARD requested once
    airborne: the paced-alone flight of a ``--client`` run flies what the client flies."""
    from flightstack.model import frames

    c = server.commander
    start = time.monotonic()
    requested = False
    while time.monotonic() < end:
        north, half = offboard_leg(time.monotonic() - start)
        attitude = frames.attitude_from_ned(frames.quaternion_to_rotation([math.cos(half), 0.0, math.sin(half), 0.0]))
        c.offboard_setpoint(frames.ned_to_enu(np.array([north, 0.0, -2.0])) + c.home, attitude)
        if not requested and not c.landed:
            c.set_mode(NavMode.OFFBOARD)
            requested = True
        time.sleep(0.02)


def fly(server: SitlServer, duration: float, client: "OffboardClient | None" = None,
        offboard_in_process: bool = False) -> None:
    """Arm, take off, then alternate full-pose repositions, or let the client fly offboard (or, with
    ``offboard_in_process``, feed its program to the commander directly)."""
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
    if offboard_in_process:
        _stream_offboard_in_process(server, end)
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
        x, half = offboard_leg(time.monotonic() - start)
        conn.mav.set_position_target_local_ned_send(0, 1, 1, ML.MAV_FRAME_LOCAL_NED, 0b110111111000,
                                                    x, 0.0, -2.0, 0, 0, 0, 0, 0, 0, 0, 0)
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


def mbno_tick_baseline(vehicle, seconds: float) -> dict:
    """p50 / p99 / max [ms] of the flight-stack tick alone on the lockstep MBNO paper flight: ticks
    back to back, no pacing, no neighbours; this machine's speed, the unit of the ratios that travel."""
    from sitl.runner import run_scenario

    with switch_interval_kept():
        result = run_scenario("paper", "mbno", vehicle=vehicle, duration=seconds, realtime=False)
    t = result.log["tick_compute_s"][WARM_TICKS:] * 1e3
    return {"seconds": seconds, "p50_ms": float(np.percentile(t, 50)), "p99_ms": float(np.percentile(t, 99)),
            "max_ms": float(t.max())}


#: The first ticks of a flight load caches; the baselines leave them out.
WARM_TICKS = 50
#: Shortest half of the paced-alone flight [s] (take-off takes about 5 s).
MIN_PACED_S = 10.0


#: Length of the windows of the robust p99 [s]: a platform burst lasts one to a few seconds on our VM.
WINDOW_S = 1.0


def windowed_p99(samples_ms: np.ndarray, windows: int) -> float:
    """The median over ``windows`` consecutive windows of each window's p99: a stage that is slower is
    slower in every window, a burst of the platform's (a neighbour VM, the hypervisor) lifts a few of
    them, so this moves with the first and not with the second, as long as the bursts cover fewer than
    half of the windows. NaN without samples."""
    x = np.asarray(samples_ms, float)
    if x.size == 0:
        return math.nan
    chunks = [c for c in np.array_split(x, max(1, min(windows, x.size))) if c.size]
    return float(np.median([np.percentile(c, 99) for c in chunks]))


def _windows(seconds: float) -> int:
    """How many WINDOW_S windows a flight of ``seconds`` has (samples come at a fixed cadence, one per
    call, so equal counts are equal times)."""
    return max(1, int(seconds / WINDOW_S))


def _stage_summaries(perf, seconds: float) -> dict:
    """perf.summary of every stage, with ``p99_windowed_ms`` (:func:`windowed_p99` over the flight's
    windows)."""
    windows = _windows(seconds)
    out = {}
    for name in TICK_STAGES:
        summary = perf.summary(name)
        if summary.get("count"):
            summary["p99_windowed_ms"] = windowed_p99(perf.samples(name) * 1e3, windows)
        out[name] = summary
    return out


def paced_alone(vehicle, allocator: str, seconds: float, offboard: bool = False) -> dict:
    """The served vehicle with the same allocator flying the same flight program (take-off, then
    full-pose repositions, or with ``offboard`` the client's setpoints fed to the commander directly)
    on the same real-time clock, with no MAVLink bridge and no client: what the
    loop costs here with nothing beside it (between ticks the core sleeps, and a tick after a sleep runs
    on cold caches; on our 2-core VM 3.0-5.1x the lockstep p99). The served run's ratio to it is what
    its neighbours, and any slower code, add. Per stage summaries, overruns and the planner's."""
    server = SitlServer(vehicle, ServeConfig(allocator=allocator, bridge="none"))
    with switch_interval_kept():
        server.start()
        server.boot.wait_background(BOOT_BACKGROUND_TIMEOUT_S)
        try:
            fly(server, seconds, offboard_in_process=offboard)
        finally:
            server.stop()
    t = server.tick_compute[WARM_TICKS:min(server.tick, server.tick_compute.size)] * 1e3
    out = {"seconds": seconds, "allocator": allocator, "ticks": server.tick, "overruns": server.clock.overruns,
           "stages": _stage_summaries(server.stack.perf, seconds),
           "p50_ms": float(np.percentile(t, 50)), "p99_ms": float(np.percentile(t, 99)), "max_ms": float(t.max())}
    planner = server.stack.reference_source
    if isinstance(planner, CiLQRPlanner):
        out["planner"] = _planner_summary(planner, seconds)
    return out


def merged_paced(before: dict, after: dict) -> dict:
    """The paced-alone flights before and after the served run as one reference: per stage the half with
    the larger windowed p99 (a platform that got noisier during the run is not blamed on the stack),
    events and exposures summed, and the drift (after / before) of each stage for the report."""
    def worse(a: dict, b: dict) -> dict:
        if not a.get("count"):
            return b
        if not b.get("count"):
            return a
        return a if a["p99_windowed_ms"] >= b["p99_windowed_ms"] else b

    stages = {name: worse(before["stages"].get(name, {}), after["stages"].get(name, {})) for name in before["stages"]}
    drift = {name: after["stages"][name]["p99_windowed_ms"] / before["stages"][name]["p99_windowed_ms"]
             for name in before["stages"] if before["stages"][name].get("count") and after["stages"][name].get("count")}
    out = {"seconds": before["seconds"] + after["seconds"], "allocator": before["allocator"],
           "ticks": before["ticks"] + after["ticks"], "overruns": before["overruns"] + after["overruns"],
           "stages": stages, "drift_after_before": drift,
           "halves": {"before": {k: v for k, v in before.items() if k != "stages"},
                      "after": {k: v for k, v in after.items() if k != "stages"}},
           **{k: max(before[k], after[k]) for k in ("p50_ms", "p99_ms", "max_ms")}}
    if "planner" in before and "planner" in after:
        a, b = before["planner"], after["planner"]
        planner = dict(a if (a["planner_solve_ms_p99_windowed"] or 0) >= (b["planner_solve_ms_p99_windowed"] or 0)
                       else b)
        for key in ("planner_windows", "planner_fallback_windows", "planner_solves"):
            planner[key] = a[key] + b[key]
        planner["fallback_rate"] = planner["planner_fallback_windows"] / max(1, planner["planner_windows"])
        out["planner"] = planner
    return out


def _planner_summary(planner: CiLQRPlanner, seconds: float) -> dict:
    summary = planner.stats.summary()
    summary["fallback_rate"] = summary["planner_fallback_windows"] / max(1, summary["planner_windows"])
    solves = planner.stats.solve_times.values() * 1e3
    summary["planner_solve_ms_p99_windowed"] = windowed_p99(solves, _windows(seconds)) if solves.size else None
    return summary


_REFERENCE_MATRIX = np.linspace(-1.0, 1.0, 64).reshape(8, 8)


def reference_work() -> float:
    """A fixed piece of work in the shape of a loop stage (small numpy arrays and Python glue, about
    20-60 us), none of it the flight stack's code: timed on every tick of the platform floor, it is this
    machine's unit for a paced stage, cold caches after each sleep included. A stage that really gets
    slower moves against it; a slower machine moves both."""
    x = np.ones(8)
    for _ in range(10):
        x = _REFERENCE_MATRIX @ x
        x = x / (1.0 + np.abs(x).max())
    return float(x[0])


def platform_floor(period: float, seconds: float) -> dict:
    """This machine's own real-time floor, measured in the same run: the loop's clock
    (RealTimeClock, the loop thread's pinning and SCHED_FIFO where granted) pacing ticks that do only
    ``reference_work`` for ``seconds``. Its overruns are the kernel's and the hypervisor's (a VM's vCPU
    can be stopped for tens of ms), not the flight stack's (``tools/platform_jitter.c`` measures the same
    in C); the reference work's time per tick is the platform's unit for the stages."""
    from flightstack.runtime import RealTimeClock, loop_thread_scope

    ticks = int(seconds / period)
    work = np.zeros(ticks)
    clock_now = time.perf_counter
    with switch_interval_kept():
        clock = RealTimeClock(period)
        with loop_thread_scope() as scheduling:
            for tick in range(ticks):
                clock.wait_for_tick(tick)
                t0 = clock_now()
                reference_work()
                work[tick] = clock_now() - t0
    jitter = clock.perf.summary("start_jitter")
    work_ms = work[WARM_TICKS:] * 1e3
    return {"seconds": seconds, "ticks": ticks, "overruns": clock.overruns, "overrun_rate": clock.overruns / max(1, ticks),
            "start_jitter_p99_ms": jitter.get("p99_ms"), "start_jitter_max_ms": jitter.get("max_ms"),
            "scheduling": scheduling.policy, "unit_p50_ms": float(np.percentile(work_ms, 50)),
            "unit_p99_ms": float(np.percentile(work_ms, 99))}


def merged_floor(a: dict, b: dict) -> dict:
    """Two floor measurements as one: counts summed, jitter the worse of the two."""
    ticks, overruns = a["ticks"] + b["ticks"], a["overruns"] + b["overruns"]
    return {"seconds": a["seconds"] + b["seconds"], "ticks": ticks, "overruns": overruns,
            "overrun_rate": overruns / max(1, ticks), "overruns_before_after": (a["overruns"], b["overruns"]),
            "start_jitter_p99_ms": max(a["start_jitter_p99_ms"] or 0.0, b["start_jitter_p99_ms"] or 0.0),
            "start_jitter_max_ms": max(a["start_jitter_max_ms"] or 0.0, b["start_jitter_max_ms"] or 0.0),
            "scheduling": a["scheduling"], "unit_p50_ms": 0.5 * (a["unit_p50_ms"] + b["unit_p50_ms"]),
            "unit_p99_ms": 0.5 * (a["unit_p99_ms"] + b["unit_p99_ms"])}


@dataclass(frozen=True)
class Check:
    """One row of a verdict. ``headroom`` is how much more the measured figure may grow before the check
    fails, in its unit (for a stage, the least stall per call that fails it [ms]); ``note`` says why."""

    verdict: str            # STACK or PLATFORM
    what: str
    measured: float
    limit: float
    ok: bool
    note: str = ""

    @property
    def headroom(self) -> float:
        return self.limit - self.measured


STACK, PLATFORM = "stack's share", "platform (absolute)"


def excess_events_p_value(events: int, exposure: float, reference_events: int, reference_exposure: float) -> float:
    """One-sided p-value that ``events`` in ``exposure`` come at a higher rate than ``reference_events`` in
    ``reference_exposure``, both Poisson: conditional on the total k, the run's count is Binomial(k,
    exposure / (exposure + reference_exposure)) under equal rates (the exact conditional test of two
    Poisson rates, Przyborowski and Wilenski 1940). 1.0 when there are no events at all."""
    from scipy.stats import binomtest

    total = events + reference_events
    if total == 0 or events == 0:
        return 1.0
    share = exposure / (exposure + reference_exposure)
    return float(binomtest(events, total, share, alternative="greater").pvalue)


def _ratio_check(what: str, measured_ms: float, reference_ms: float, ratio: float, slack_ms: float = 0.0) -> Check:
    """measured <= max(ratio x reference, reference + slack), shown in ms, so that its headroom is a
    stall; the slack keeps microsecond-scale noise of a tiny stage from failing it."""
    limit = max(ratio * reference_ms, reference_ms + slack_ms)
    return Check(STACK, what, measured_ms, limit, measured_ms <= limit,
                 f"{measured_ms / reference_ms:.2f}x paced alone (budget {ratio:g}x or +{slack_ms:g} ms)"
                 if reference_ms > 0 else "")


def _events_check(what: str, events: int, exposure: float, ref_events: int, ref_exposure: float, alpha: float,
                  reference: str) -> Check:
    p = excess_events_p_value(events, exposure, ref_events, ref_exposure)
    return Check(STACK, what, events, float("nan"), p >= alpha,
                 f"{events} in {exposure:g} against {ref_events} in {ref_exposure:g} ({reference}): "
                 f"p = {p:.2g} (fails below alpha {alpha:g})")


def stack_share_checks(report: dict, budget: dict) -> list[Check]:
    """The stack's share: each stage, the tick, the overruns, the planner and the bridge against the same
    run's paced-alone flight, platform floor and lockstep tick."""
    share = budget["stack"]
    alpha = float(share["alpha"])
    paced = report["paced_alone"]
    rows = []
    slack = float(share["stage_slack_ms"])
    for stage, ratio in share["stage_p99_ratio"].items():
        run_stage, ref_stage = report["stages"].get(stage, {}), paced["stages"].get(stage, {})
        if run_stage.get("count") and ref_stage.get("count"):
            rows.append(_ratio_check(f"{stage} p99 [ms]", run_stage["p99_windowed_ms"], ref_stage["p99_windowed_ms"],
                                     float(ratio), slack))
    floor = report["platform_floor"]
    unit = floor["unit_p99_ms"]
    for stage, units in share.get("stage_p99_units", {}).items():
        run_stage = report["stages"].get(stage, {})
        if run_stage.get("count"):
            limit, measured = float(units) * unit, run_stage["p99_windowed_ms"]
            rows.append(Check(STACK, f"{stage} p99 in platform units", measured, limit, measured <= limit,
                              f"{measured / unit:.2f} units of {unit:.4f} ms (budget {float(units):g})"))
    rows.append(_events_check("tick overruns beyond the floor", report["overruns"], report["ticks"],
                              floor["overruns"], floor["ticks"], alpha, "ticks; the floor's"))
    if report.get("planner") and paced.get("planner"):
        run_p, ref_p = report["planner"], paced["planner"]
        if run_p["planner_solve_ms_p99_windowed"] is not None and ref_p["planner_solve_ms_p99_windowed"] is not None:
            rows.append(_ratio_check("planner solve p99 [ms]", run_p["planner_solve_ms_p99_windowed"],
                                     ref_p["planner_solve_ms_p99_windowed"], float(share["planner"]["solve_p99_ratio"])))
        rows.append(_events_check("planner fallback windows", run_p["planner_fallback_windows"],
                                  run_p["planner_windows"], ref_p["planner_fallback_windows"],
                                  ref_p["planner_windows"], alpha, "windows; paced alone"))
    cpu = report["bridge_cpu"]
    if cpu.get("count"):
        per_tick = float(share["bridge"]["cpu_p99_per_lockstep_tick"])
        base = report["baseline"]["p50_ms"]
        rows.append(Check(STACK, "bridge CPU p99 [ms]", cpu["p99_ms"], per_tick * base, cpu["p99_ms"] <= per_tick * base,
                          f"{cpu['p99_ms'] / base:.1f}x the lockstep tick p50 (budget {per_tick:g}x)"))
    return rows


def platform_checks(report: dict, budget: dict) -> list[Check]:
    """The platform's absolute figures against the 2 ms period (tools/budgets/absolute.toml), each failure
    told whether the platform alone (the paced-alone flight, the floor) already fails it."""
    paced, floor, base = report["paced_alone"], report["platform_floor"], report["baseline"]
    rows = []

    def row(what, measured, limit, floor_figure=None, floor_name=""):
        ok = float(measured) <= float(limit)
        note = ""
        if not ok and floor_figure is not None:
            note = (f"the platform floor explains it: {floor_name} {floor_figure:.4g} is over budget too"
                    if floor_figure > float(limit) else f"not explained by the floor ({floor_name} {floor_figure:.4g})")
        rows.append(Check(PLATFORM, what, float(measured), float(limit), ok, note))

    ratios = budget.get("ratios", {})
    tick = report["stages"]["tick"]
    limit = ratios.get(f"tick_p99_{report['allocator']}")
    if limit is not None:
        row("tick p99 / lockstep p99", tick["p99_ms"] / base["p99_ms"], limit,
            paced["p99_ms"] / base["p99_ms"], "paced alone")
    limit = ratios.get(f"tick_p50_{report['allocator']}")
    if limit is not None:
        row("tick p50 / lockstep p50", tick["p50_ms"] / base["p50_ms"], limit,
            paced["p50_ms"] / base["p50_ms"], "paced alone")
    for stage, limit in budget.get("stages", {}).items():
        if report["stages"].get(stage, {}).get("count"):
            row(f"{stage} p99 [ms]", report["stages"][stage]["p99_ms"], limit,
                paced["stages"][stage].get("p99_ms"), "paced alone")
    t = budget["tick"]
    row("tick p99 [ms]", tick["p99_ms"], t["p99_ms"], paced["p99_ms"], "paced alone")
    row("tick max [ms]", tick["max_ms"], t["max_ms"], floor["start_jitter_max_ms"], "the floor's start jitter max")
    row("tick overrun rate", report["overrun_rate"], t["max_overrun_rate"], floor["overrun_rate"], "the floor's")
    row("tick start jitter p99 [ms]", report["start_jitter"]["p99_ms"], t["start_jitter_p99_ms"],
        floor["start_jitter_p99_ms"], "the floor's")
    if report.get("planner"):
        p, b = report["planner"], budget["planner"]
        ref = paced.get("planner", {})
        row("planner solve p99 [ms]", p["planner_solve_ms_p99"] or 0.0, b["solve_p99_ms"],
            ref.get("planner_solve_ms_p99"), "paced alone")
        row("planner solve max [ms]", p["planner_solve_ms_max"] or 0.0, b["cadence_ms"],
            ref.get("planner_solve_ms_max"), "paced alone")
        row("planner fallback rate", p["fallback_rate"], b["max_fallback_rate"], ref.get("fallback_rate"), "paced alone")
    row("bridge work p99 [ms]", report["bridge"]["p99_ms"], budget["bridge"]["work_p99_ms"],
        report["bridge_cpu"].get("p99_ms"), "its own CPU time")
    return rows


def run(allocator: str, duration: float, budget_path: Path = DEFAULT_BUDGET, client: bool = False,
        load: bool = False, plot: Path | None = None, baseline_seconds: float = 10.0, bridge: str = "thread",
        floor_seconds: float = 30.0, absolute_budget_path: Path = ABSOLUTE_BUDGET,
        stall: tuple[str, float] | None = None, paced_seconds: float = 30.0) -> tuple[dict, list[Check]]:
    """Measure the references (lockstep tick, paced-alone flight, platform floor), then the served run
    (with ``stall`` = (stage, seconds) injected, if given); return the report and both verdicts' checks."""
    budget = tomllib.loads(Path(budget_path).read_text())
    absolute = tomllib.loads(Path(absolute_budget_path).read_text())
    vehicle = load_vehicle()
    for name, period in (("budget", budget["stack"]["period_ms"]), ("absolute budget", absolute["tick"]["period_ms"])):
        if abs(period - vehicle.dt * 1e3) > 1e-9:
            raise SystemExit(f"error: {name} tick period {period} ms, the vehicle's is {vehicle.dt * 1e3} ms")
    if baseline_seconds <= 0 or floor_seconds <= 0 or paced_seconds < 2 * MIN_PACED_S:
        raise SystemExit("error: the stack's share needs its references: --baseline-seconds and --floor-seconds > 0, "
                         f"--paced-seconds >= {2 * MIN_PACED_S:g}")
    baseline = mbno_tick_baseline(vehicle, baseline_seconds)
    # The paced-alone flight, like the floor, in two halves around the served run (see merged_paced).
    paced_before = paced_alone(vehicle, allocator, paced_seconds / 2, offboard=client)
    # The floor in two halves, before and after the served run, so that a platform whose noise drifts
    # (a neighbour VM, a CI runner's other jobs) is sampled on both sides of it.
    floor_before = platform_floor(vehicle.dt, floor_seconds / 2)
    gcs, gcs_local, api, api_local = free_udp_ports(4)
    cfg = ServeConfig(allocator=allocator, gcs_port=gcs, gcs_local_port=gcs_local, api_port=api,
                      api_local_port=api_local, tlog=str(Path(tempfile.mkdtemp()) / "rt_budget.tlog"), bridge=bridge)
    burner = None
    if load:
        burner = multiprocessing.Process(target=_burn, args=(time.time() + duration + 30,), daemon=True)
        burner.start()
    server = SitlServer(vehicle, cfg)
    server.start()
    server.boot.wait_background(BOOT_BACKGROUND_TIMEOUT_S)
    try:
        if stall is not None:
            # after the boot: the planner (the handoff stage's part) is built there (sitl/boot.py)
            inject_stall(server.stack, *stall)
        with GcMonitor() as gc_monitor:
            fly(server, duration, OffboardClient(server) if client else None)
    finally:
        server.stop()
        if burner is not None:
            burner.terminate()
    floor = merged_floor(floor_before, platform_floor(vehicle.dt, floor_seconds / 2))
    paced = merged_paced(paced_before, paced_alone(vehicle, allocator, paced_seconds / 2, offboard=client))
    report = {"allocator": allocator, "duration_s": duration, "client": client, "load": load, "bridge_kind": bridge,
              "stall": None if stall is None else {"stage": stall[0], "ms": 1e3 * stall[1]},
              "baseline": baseline, "paced_alone": paced, "platform_floor": floor,
              "loop_scheduling": server.scheduling.policy if server.scheduling else None,
              "ticks": server.tick, "overruns": server.clock.overruns,
              "overrun_rate": server.clock.overruns / max(1, server.tick),
              "stages": _stage_summaries(server.stack.perf, duration),
              "start_jitter": server.clock.perf.summary("start_jitter"),
              "bridge": server.bridge.perf.summary("bridge_work"),
              "bridge_cpu": server.bridge.perf.summary("bridge_cpu"),
              "bridge_counters": dict(server.bridge.counters),
              "garbage_collections": gc_monitor.summary(),
              "final_mode": server.commander.mode.name}
    planner = server.stack.reference_source
    if isinstance(planner, CiLQRPlanner):
        report["planner"] = _planner_summary(planner, duration)
    checks = stack_share_checks(report, budget) + platform_checks(report, absolute)
    if plot is not None:
        _plot(server, planner, plot, absolute)
    return report, checks


def verdict(checks: list[Check], which: str) -> list[Check]:
    """The failed checks of one verdict (STACK or PLATFORM)."""
    return [c for c in checks if c.verdict == which and not c.ok]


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


def print_report(report: dict, checks: list[Check], enforced: str = STACK) -> None:
    print(f"real-time budget: allocator {report['allocator']}, {report['duration_s']:g} s, "
          f"client {'attached' if report['client'] else 'none'}, load {'one core busy' if report['load'] else 'none'}"
          + (f", stall {report['stall']['ms']:g} ms injected in {report['stall']['stage']}" if report.get("stall") else ""))
    base, paced, floor = report["baseline"], report["paced_alone"], report["platform_floor"]
    print(f"lockstep MBNO baseline ({base['seconds']:g} s, this machine, this run): tick p50 {base['p50_ms']:.4f} "
          f"p99 {base['p99_ms']:.4f} max {base['max_ms']:.3f} ms")
    print(f"the same vehicle and flight paced in real time, alone ({paced['seconds']:g} s in halves before and after "
          f"the flight, this run; the worse half): tick p50 {paced['p50_ms']:.4f} "
          f"p99 {paced['p99_ms']:.4f} max {paced['max_ms']:.3f} ms, {paced['overruns']} overruns; pacing alone: "
          f"p50 / p99 x lockstep {paced['p50_ms'] / base['p50_ms']:.2f} / {paced['p99_ms'] / base['p99_ms']:.2f}")
    halves = paced.get("halves", {})
    if halves:
        print("  halves, tick p99 before / after [ms]: "
              f"{halves['before']['p99_ms']:.4f} / {halves['after']['p99_ms']:.4f}; windowed p99 drift after / before: "
              + ", ".join(f"{k} {v:.2f}" for k, v in paced.get("drift_after_before", {}).items()))
    print(f"platform floor (ticks of reference work only on the loop's clock, {floor['seconds']:g} s in halves before and after the flight, "
          f"{floor['scheduling']}, this run): overruns {floor['overruns']} {tuple(floor['overruns_before_after'])} "
          f"({60 * floor['overruns'] / floor['seconds']:.1f} per minute), start jitter "
          f"p99 {floor['start_jitter_p99_ms']:.3f} max {floor['start_jitter_max_ms']:.1f} ms; the platform unit "
          f"(reference work per paced tick) p50 {floor['unit_p50_ms']:.4f} p99 {floor['unit_p99_ms']:.4f} ms")
    before, after = floor["overruns_before_after"]
    half = floor["ticks"] // 2
    print(f"the overrun test on the floor's own halves, after against before (nothing differs but the time: a "
          f"false-failure sample): p = {excess_events_p_value(after, half, before, half):.2g}")
    print(f"loop thread scheduling: {report.get('loop_scheduling')}; idle CPUs "
          f"{'kept polling (--low-latency-idle)' if report.get('low_latency_idle') else 'may halt'}")
    print(f"windowed p99: the median over {WINDOW_S:g} s windows of each window's p99 (what the stack's share judges)")
    print(f"{'stage':<12} {'p50 [ms]':>9} {'p99 [ms]':>9} {'max [ms]':>9} {'wp99 [ms]':>9}   wp99 paced alone [ms]")
    for name, s in report["stages"].items():
        if s.get("count"):
            ref = paced["stages"][name]
            print(f"{name:<12} {s['p50_ms']:9.4f} {s['p99_ms']:9.4f} {s['max_ms']:9.3f} {s['p99_windowed_ms']:9.4f}   "
                  + (f"{ref['p99_windowed_ms']:9.4f}" if ref.get("count") else "        -"))
    per_minute = 60 * report["overruns"] / report["duration_s"]
    print(f"ticks {report['ticks']}, overruns {report['overruns']} ({per_minute:.1f} per minute); start jitter p99 {report['start_jitter']['p99_ms']:.3f} ms; "
          f"flight mode at the end: {report.get('final_mode')}")
    if "planner" in report:
        p = report["planner"]
        print(f"planner: solves {p['planner_solves']}, solve p50/p99/max {p['planner_solve_ms_p50']:.1f}/"
              f"{p['planner_solve_ms_p99']:.1f}/{p['planner_solve_ms_max']:.1f} ms, late {p['planner_late_plans']}, "
              f"fallback windows {p['planner_fallback_windows']} of {p['planner_windows']}")
    cpu = report["bridge_cpu"]
    print(f"bridge ({report['bridge_kind']}): work p99 {report['bridge']['p99_ms']:.3f} ms"
          + (f" (CPU p99 {cpu['p99_ms']:.3f} ms)" if cpu.get("count") else "")
          + f", {report['bridge_counters'].get('tx_packets', 0)} packets out")
    print("garbage collections: " + ", ".join(f"{g} {v['count']} (max {v['max_ms']:.2f} ms)"
                                              for g, v in report["garbage_collections"].items()))
    for which in (STACK, PLATFORM):
        print(f"\n{which} verdict{' (enforced)' if which == enforced else ' (printed, not enforced)'}")
        print(f"{'check':<32} {'measured':>10} {'budget':>10} {'headroom':>10}  verdict  note")
        for c in checks:
            if c.verdict == which:
                budget = "" if math.isnan(c.limit) else f"{c.limit:10.4f}"
                headroom = "" if math.isnan(c.limit) else f"{c.headroom:10.4f}"
                print(f"{c.what:<32} {c.measured:10.4f} {budget:>10} {headroom:>10}  {'PASS' if c.ok else 'FAIL':<7}  {c.note}")
    for which in (STACK, PLATFORM):
        failed = verdict(checks, which)
        print(f"{which}: " + ("PASS" if not failed else f"FAIL ({', '.join(c.what for c in failed)})")
              + (" <- enforced" if which == enforced else ""))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--allocator", choices=("mbno", "cilqr"), default="cilqr")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--budget", default=str(DEFAULT_BUDGET), help="the stack's-share budget file")
    ap.add_argument("--absolute-budget", default=str(ABSOLUTE_BUDGET), help="the platform's absolute budget file")
    ap.add_argument("--absolute", action="store_true",
                    help="enforce the platform's absolute figures against the 2 ms period (a real-time machine: "
                         "PREEMPT_RT, isolated cores) instead of the stack's share")
    ap.add_argument("--inject-stall", default=None, metavar="STAGE:MS",
                    help=f"busy-wait MS ms in every call of one loop stage ({', '.join(STAGE_CALLS)}), "
                         "to see which check catches a slow stage")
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
                    help="seconds of the lockstep MBNO flight measured first (this machine's speed)")
    ap.add_argument("--paced-seconds", type=float, default=30.0,
                    help="seconds of the paced-alone flight (the same vehicle and program, no bridge, no client), "
                         "half before and half after the served run")
    ap.add_argument("--floor-seconds", type=float, default=30.0,
                    help="seconds of reference-work ticks on the loop's clock, half before and half after the flight, as this machine's own "
                         "real-time floor (its overruns are the platform's)")
    args = ap.parse_args(argv)
    if not args.duration >= 10:
        print("error: --duration must be >= 10 s (take-off takes about 5 s)", file=sys.stderr)
        return 2
    for path in (args.budget, args.absolute_budget):
        if not Path(path).exists():
            print(f"error: no budget file {path}", file=sys.stderr)
            return 2
    if not (args.baseline_seconds > 0 and args.floor_seconds > 0 and args.paced_seconds >= 2 * MIN_PACED_S):
        print(f"error: --baseline-seconds and --floor-seconds must be > 0 and --paced-seconds >= {2 * MIN_PACED_S:g} "
              "(the stack's share is judged against them)", file=sys.stderr)
        return 2
    stall = None
    if args.inject_stall is not None:
        try:
            stall = parse_stall(args.inject_stall)
        except ValueError as exc:
            print(f"error: --inject-stall: {exc}", file=sys.stderr)
            return 2
        if stall[0] == "handoff" and args.allocator != "cilqr":
            print("error: --inject-stall handoff needs --allocator cilqr (with mbno the handoff stage runs nothing)",
                  file=sys.stderr)
            return 2
    plot = Path(args.plot) if args.plot else None
    if plot is not None:
        plot.parent.mkdir(parents=True, exist_ok=True)
    with contextlib.ExitStack() as scopes:
        idle = scopes.enter_context(low_latency_idle()) if args.low_latency_idle else None
        report, checks = run(args.allocator, args.duration, Path(args.budget), args.client, args.load, plot,
                             args.baseline_seconds, args.bridge, args.floor_seconds, Path(args.absolute_budget), stall,
                             args.paced_seconds)
    report["low_latency_idle"] = bool(idle is not None and idle.granted)
    enforced = PLATFORM if args.absolute else STACK
    print_report(report, checks, enforced)
    if args.json:
        Path(args.json).write_text(json.dumps({"report": report, "enforced": enforced, "checks": [
            dataclasses.asdict(c) | {"headroom": c.headroom} for c in checks]}, indent=2))
    if plot is not None:
        print(f"histograms: {plot}")
    failed = verdict(checks, enforced)
    if failed:
        print(f"exit 1: the {enforced} verdict failed: {', '.join(c.what for c in failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
