#!/usr/bin/env python3
"""Start-up of ``python -m sitl serve``: time to the first HEARTBEAT, to armable, to CiLQR ready.

    python tools/bench_startup.py [--allocator mbno] [--root DIR] [--json FILE]

Starts the served vehicle as a subprocess twice: with an empty numba cache directory
(``NUMBA_CACHE_DIR``, cold: every kernel compiles) and again with it filled (warm). A pymavlink
ground station on UDP measures, from the launch:

* ``first_heartbeat_s``: the first HEARTBEAT (and its system_status: BOOT while the kernels load);
* ``armable_s``: the first MAV_CMD_COMPONENT_ARM_DISARM accepted (one sent every second; the
  vehicle is disarmed again at once); ``arm_denied``: the reasons given before, as STATUSTEXT said;
* ``cilqr_ready_s``: the first PARAM_SET CA_ALLOCATOR = cilqr accepted (one every 2 s; with
  ``--allocator cilqr``, armable is CiLQR ready);
* ``peak_rss_mb``: the server's VmHWM at the end;
* ``tick_overruns``: late ticks until the server was stopped, as it reports them (out of ``ticks``);
* ``cpu_s``: the CPU time [s] the server and its children had used at each of those moments (on a
  loaded machine the wall times stretch, the CPU times much less).

``--root`` runs another checkout's code (e.g. the commit before a change, for a before/after on
the same machine): the server runs there with this interpreter.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from mavlink_bridge.client import free_udp_ports  # noqa: E402 (sets MAVLINK20 before pymavlink)
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as ML  # noqa: E402

from sitl.progress import ProgressLine  # noqa: E402

ALLOCATOR_INDEX = {"mbno": 0, "cilqr": 1}       # CA_ALLOCATOR's values (flightstack/allocation/registry.py)
ARM_EVERY_S = 1.0
SWITCH_EVERY_S = 2.0


def cpu_seconds(pid: int) -> float | None:
    """CPU time [s] of a process, its reaped children and its live descendants (Linux /proc)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        children = [int(c) for task in Path(f"/proc/{pid}/task").iterdir()
                    for c in (task / "children").read_text().split()]
    except (OSError, ValueError):
        return None
    own = sum(int(x) for x in fields[11:15]) / os.sysconf("SC_CLK_TCK")     # utime stime cutime cstime
    return own + sum(cpu_seconds(c) or 0.0 for c in children)


def int_param(value: int) -> float:
    """An INT32 parameter's value as PARAM_SET carries it (bytewise in the float)."""
    return struct.unpack("<f", struct.pack("<i", value))[0]


def measure(root: Path, allocator: str, cache_dir: str, timeout: float, label: str, line: ProgressLine,
            numba_cache: bool = True) -> dict:
    """One start; cache_dir holds the numba cache (``numba_cache``; else the checkout's own
    ``__pycache__`` caches are used) and the server's tlog and output."""
    gcs, gcs_local, api, api_local = free_udp_ports(4)
    env = dict(os.environ, PYTHONPATH=str(root))
    env.pop("NUMBA_CACHE_DIR", None)
    if numba_cache:
        env["NUMBA_CACHE_DIR"] = cache_dir
    tlog = Path(cache_dir) / "startup.tlog"
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs}", source_system=255, dialect="common")
    out = open(Path(cache_dir) / "serve.out", "w")
    t0 = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", "sitl", "serve", "--allocator", allocator, "--quiet",
                             "--gcs-port", str(gcs), "--gcs-local-port", str(gcs_local), "--api-port", str(api),
                             "--api-local-port", str(api_local), "--tlog", str(tlog), "--log-dir", ""],
                            cwd=root, env=env, stdout=out,
                            stderr=subprocess.DEVNULL)
    result: dict = {"first_heartbeat_s": None, "first_system_status": None, "armable_s": None,
                    "cilqr_ready_s": None, "arm_denied": [], "switch_refused": [], "statustext": [], "cpu_s": {}}
    want_switch = allocator != "cilqr"
    next_arm = next_switch = 0.0
    last_text = ""
    reason_for: str | None = None       # the refusal whose reason the next STATUSTEXT is (it follows the answer)
    try:
        while time.monotonic() - t0 < timeout and proc.poll() is None:
            now = time.monotonic() - t0
            done = result["armable_s"] is not None and (not want_switch or result["cilqr_ready_s"] is not None)
            if done:
                break
            line.update(f"{label}: {now:5.0f} s  heartbeat {result['first_heartbeat_s']}  armable "
                        f"{result['armable_s']}  cilqr {result['cilqr_ready_s']}  {last_text}")
            if result["first_heartbeat_s"] is not None:
                if result["armable_s"] is None and now >= next_arm:
                    next_arm = now + ARM_EVERY_S
                    conn.mav.command_long_send(1, 1, ML.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
                if want_switch and result["cilqr_ready_s"] is None and now >= next_switch:
                    next_switch = now + SWITCH_EVERY_S
                    conn.mav.param_set_send(1, 1, b"CA_ALLOCATOR", int_param(ALLOCATOR_INDEX["cilqr"]),
                                            ML.MAV_PARAM_TYPE_INT32)
            msg = conn.recv_match(blocking=True, timeout=0.1)
            if msg is None or msg.get_srcSystem() != 1:
                continue
            kind = msg.get_type()
            stamp = round(time.monotonic() - t0, 2)
            if kind == "HEARTBEAT" and result["first_heartbeat_s"] is None:
                result["first_heartbeat_s"] = stamp
                result["cpu_s"]["first_heartbeat"] = cpu_seconds(proc.pid)
                result["first_system_status"] = mavutil.mavlink.enums["MAV_STATE"][msg.system_status].name
            elif kind == "STATUSTEXT":
                last_text = msg.text
                result["statustext"].append((stamp, msg.text))
                if reason_for is not None:
                    result[reason_for].append((stamp, msg.text))
                    reason_for = None
            elif kind == "COMMAND_ACK" and msg.command == ML.MAV_CMD_COMPONENT_ARM_DISARM:
                if msg.result == ML.MAV_RESULT_ACCEPTED and result["armable_s"] is None:
                    result["armable_s"] = stamp
                    result["cpu_s"]["armable"] = cpu_seconds(proc.pid)
                    conn.mav.command_long_send(1, 1, ML.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0)
                    if not want_switch:
                        result["cilqr_ready_s"] = stamp
                        result["cpu_s"]["cilqr_ready"] = result["cpu_s"]["armable"]
                elif msg.result != ML.MAV_RESULT_ACCEPTED and result["armable_s"] is None:
                    reason_for = "arm_denied"
            elif kind == "PARAM_VALUE" and msg.param_id == "CA_ALLOCATOR" and result["cilqr_ready_s"] is None:
                value = struct.unpack("<i", struct.pack("<f", msg.param_value))[0]
                if value == ALLOCATOR_INDEX["cilqr"]:
                    result["cilqr_ready_s"] = stamp
                    result["cpu_s"]["cilqr_ready"] = cpu_seconds(proc.pid)
                else:
                    reason_for = "switch_refused"
    finally:
        status = Path(f"/proc/{proc.pid}/status").read_text() if proc.poll() is None else ""
        hwm = next((int(row.split()[1]) for row in status.splitlines() if row.startswith("VmHWM")), None)
        result["peak_rss_mb"] = round(hwm / 1024, 1) if hwm else None
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
        result["exit_code"] = proc.returncode
        conn.close()
        out.close()
    # The server's last line: "stopped after N ticks (...), tick overruns M, ..." (ticks late while it booted).
    found = re.search(r"stopped after (\d+) ticks .*tick overruns (\d+)", (Path(cache_dir) / "serve.out").read_text())
    result["ticks"], result["tick_overruns"] = (int(found[1]), int(found[2])) if found else (None, None)
    # The reasons once each, with the first time they were given (the log keeps every one).
    for key in ("arm_denied", "switch_refused"):
        seen: dict[str, float] = {}
        for stamp, text in result[key]:
            seen.setdefault(text, stamp)
        result[key] = [(stamp, text) for text, stamp in seen.items()]
    line.finish(f"{label}: heartbeat {result['first_heartbeat_s']} s ({result['first_system_status']}), "
                f"armable {result['armable_s']} s, cilqr ready {result['cilqr_ready_s']} s")
    return result


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--allocator", default="mbno", choices=tuple(ALLOCATOR_INDEX))
    ap.add_argument("--root", type=Path, default=ROOT, help="the checkout whose sitl serve runs (default: this one)")
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds per start before giving up")
    ap.add_argument("--json", default=None, help="also write the results here")
    ap.add_argument("--warm-only", action="store_true",
                    help="one start with the checkout's own caches (its __pycache__ directories, already filled)")
    args = ap.parse_args()
    line = ProgressLine()
    runs = {}
    with tempfile.TemporaryDirectory(prefix="bench-startup-") as cache:
        if args.warm_only:
            runs["warm"] = measure(args.root, args.allocator, cache, args.timeout, "warm", line, numba_cache=False)
        else:
            runs["cold"] = measure(args.root, args.allocator, cache, args.timeout, "cold", line)
            runs["warm"] = measure(args.root, args.allocator, cache, args.timeout, "warm", line)
    report = {"root": str(args.root.resolve()), "allocator": args.allocator, **runs, "load_average": os.getloadavg()}
    print(f"sitl serve --allocator {args.allocator} ({report['root']}), load average {report['load_average']}")
    print(f"  {'':<6} {'heartbeat [s]':>14} {'status':>16} {'armable [s]':>12} {'cilqr ready [s]':>16} {'RSS [MB]':>9}"
          f" {'overruns/ticks':>15}")
    for name, r in runs.items():
        print(f"  {name:<6} {r['first_heartbeat_s']!s:>14} {r['first_system_status']!s:>16} {r['armable_s']!s:>12} "
              f"{r['cilqr_ready_s']!s:>16} {r['peak_rss_mb']!s:>9} {r['tick_overruns']!s:>7}/{r['ticks']!s}")
        cpu = {key: None if value is None else round(value, 1) for key, value in r["cpu_s"].items()}
        print(f"         CPU time used by then [s]: {cpu}")
        for stamp, text in r["arm_denied"][:3]:
            print(f"         arming denied at {stamp} s: {text!r}")
        for stamp, text in r["switch_refused"][:2]:
            print(f"         CA_ALLOCATOR refused at {stamp} s: {text!r}")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
