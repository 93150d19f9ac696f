"""Do PX4 users' log viewers read our ULog files? A screenshot-free check of two of them.

* Flight Review: what it computes from an uploaded log (app/plot_app/db_entry.py,
  ``DBDataGenerated.from_log_file``) with the library it uses, pyulog: loaded as its helper loads it
  (``disable_str_exceptions=False``), vehicle type and estimator (pyulog.px4.PX4ULog), duration,
  hardware, software version, vehicle uuid, logged errors and warnings, flight modes from
  vehicle_status.nav_state.
* PlotJuggler: its own C++ parser (plotjuggler_plugins/DataLoadULog/ulog_parser.cpp), built here
  standalone with g++ from a PlotJuggler checkout (``--plotjuggler-src``) and run through
  tools/plotjuggler_ulog_check.cpp; every topic's sample count and every field's first and last
  value must equal pyulog's.

    python tools/check_ulog_readers.py FILE.ulg [...] [--plotjuggler-src PLOTJUGGLER_DIR]

Exit status 0 when every check passed, 1 otherwise.
"""

from __future__ import annotations

import argparse
import math
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from pyulog import ULog
from pyulog.px4 import PX4ULog

PARSER_DIR = Path("plotjuggler_plugins") / "DataLoadULog"
HARNESS = Path(__file__).with_name("plotjuggler_ulog_check.cpp")
#: Stands in for Qt's <QDebug>: the parser only needs the standard headers it brings along.
QDEBUG_STUB = "#pragma once\n#include <functional>\n#include <stdexcept>\n#include <cstring>\n"


def flight_review_summary(path: Path) -> dict:
    ulog = ULog(str(path), None, disable_str_exceptions=False)
    px4 = PX4ULog(ulog)
    status = ulog.get_dataset("vehicle_status")
    modes = {int(value) for _, value in status.list_value_changes("nav_state")}
    return {
        "duration_s": int((ulog.last_timestamp - ulog.start_timestamp) // 1_000_000),
        "mav_type": px4.get_mav_type(), "estimator": px4.get_estimator(),
        "sys_hw": ulog.msg_info_dict.get("ver_hw", ""), "ver_sw": ulog.msg_info_dict.get("ver_sw", ""),
        "vehicle_uuid": ulog.msg_info_dict.get("sys_uuid", ""),
        "errors": sum(m.log_level <= ord("3") for m in ulog.logged_messages),
        "warnings": sum(m.log_level == ord("4") for m in ulog.logged_messages),
        "flight_modes": sorted(modes), "topics": len(ulog.data_list),
    }


def build_plotjuggler_parser(src: Path, work: Path) -> Path:
    parser_dir = src / PARSER_DIR
    if not (parser_dir / "ulog_parser.cpp").exists():
        raise SystemExit(f"error: no {PARSER_DIR / 'ulog_parser.cpp'} under {src}")
    compiler = shutil.which("g++")
    if compiler is None:
        raise SystemExit("error: g++ is not on the path")
    (work / "QDebug").write_text(QDEBUG_STUB)
    binary = work / "pjcheck"
    subprocess.run([compiler, "-std=c++17", "-O1", f"-I{parser_dir}", f"-I{work}", str(parser_dir / "ulog_parser.cpp"),
                    str(HARNESS), "-o", str(binary)], check=True)
    return binary


def _pj_name(field: str) -> str:
    """pyulog's ``q[0]`` -> PlotJuggler's ``/q.00``."""
    return "/" + re.sub(r"\[(\d+)\]", lambda m: f".{int(m.group(1)):02d}", field)


def _same(a: float, b: float) -> bool:
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    return math.isclose(a, b, rel_tol=1e-7, abs_tol=1e-30)


def compare_with_plotjuggler(binary: Path, path: Path) -> list[str]:
    """Mismatches between PlotJuggler's parse and pyulog's (empty: they agree)."""
    run = subprocess.run([str(binary), str(path)], capture_output=True, text=True)
    if run.returncode != 0:
        return [f"PlotJuggler's parser failed: {run.stderr.strip()}"]
    counts, fields = {}, {}
    for line in run.stdout.splitlines():
        kind, *rest = line.split(" ")
        if kind == "TS":
            counts[rest[0]] = int(rest[1])
        elif kind == "F":
            fields[rest[0]] = (int(rest[1]), float(rest[2]), float(rest[3]))
    problems = []
    ulog = ULog(str(path))
    for data in ulog.data_list:
        n = len(data.data["timestamp"])
        if counts.get(data.name) != n:
            problems.append(f"{data.name}: PlotJuggler {counts.get(data.name)} samples, pyulog {n}")
        for field, values in data.data.items():
            if field == "timestamp":
                continue
            got = fields.get(data.name + _pj_name(field))
            if got is None or got[0] != n or not (_same(got[1], float(values[0])) and _same(got[2], float(values[-1]))):
                problems.append(f"{data.name}.{field}: PlotJuggler {got}, pyulog ({n}, {values[0]}, {values[-1]})")
    return problems


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("files", nargs="+", type=Path)
    parser.add_argument("--plotjuggler-src", type=Path, default=None, help="a PlotJuggler source checkout")
    args = parser.parse_args()
    ok = True
    with tempfile.TemporaryDirectory() as tmp:
        binary = build_plotjuggler_parser(args.plotjuggler_src, Path(tmp)) if args.plotjuggler_src else None
        for path in args.files:
            print(f"{path}:")
            try:
                print(f"  Flight Review (pyulog): {flight_review_summary(path)}")
            except Exception as exc:  # noqa: BLE001: any failure is the answer
                ok = False
                print(f"  Flight Review (pyulog) FAILED: {type(exc).__name__}: {exc}")
            if binary is not None:
                problems = compare_with_plotjuggler(binary, path)
                ok &= not problems
                print("  PlotJuggler's ulog_parser: " + ("same topics, sample counts and values as pyulog"
                                                         if not problems else "MISMATCH"))
                for problem in problems[:20]:
                    print(f"    {problem}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
