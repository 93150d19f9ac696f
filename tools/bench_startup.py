#!/usr/bin/env python3
"""Start-up time and peak memory of ``python -m sitl serve``.

    python tools/bench_startup.py [--allocator cilqr] [--seconds 30]

Starts the served vehicle as a subprocess twice, with a fresh numba cache directory (cold: every
kernel compiles) and again with it filled (warm), and reports the wall time from launch to the
first HEARTBEAT on the ground-station port (the loop's first ticks come just before it) and the
peak resident memory (VmHWM) after ``--seconds`` of flight-ready serving.
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def measure(allocator: str, seconds: float, cache_dir: str) -> dict:
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    port = gcs.getsockname()[1]
    gcs.settimeout(0.2)
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
    t0 = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", "sitl", "serve", "--allocator", allocator, "--quiet",
                             "--gcs-port", str(port), "--gcs-local-port", "0", "--api-local-port", "0",
                             "--tlog", str(Path(cache_dir) / "startup.tlog")],
                            cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    first = None
    while time.monotonic() - t0 < 300 and first is None:
        try:
            data, _ = gcs.recvfrom(65535)
            if data:
                first = time.monotonic() - t0
        except socket.timeout:
            if proc.poll() is not None:
                break
    time.sleep(seconds)
    status = Path(f"/proc/{proc.pid}/status").read_text() if proc.poll() is None else ""
    hwm = next((int(line.split()[1]) for line in status.splitlines() if line.startswith("VmHWM")), None)
    proc.terminate()
    proc.wait(timeout=20)
    return {"first_heartbeat_s": first, "peak_rss_mb": hwm / 1024 if hwm else None, "exit_code": proc.returncode}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--allocator", default="cilqr")
    ap.add_argument("--seconds", type=float, default=30.0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as cache:
        cold = measure(args.allocator, args.seconds, cache)
        warm = measure(args.allocator, args.seconds, cache)
    print(f"serve --allocator {args.allocator}: cold cache {cold}; warm cache {warm}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
