"""``python -m sitl sweep CONFIG.toml --out DIR [--workers N] [--engine local|ray] [--address ADDR]``."""

from __future__ import annotations

import argparse
import os
import sys

from sitl.sweep.campaign import run_sweep
from sitl.sweep.config import SweepConfigError, load_sweep
from sitl.sweep.engines import Engine, EngineError

EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130
#: (option dest, predicate over a given value, what the value must be)
OPTION_CHECKS = (("workers", lambda v: v >= 1, ">= 1"), ("limit", lambda v: v >= 1, ">= 1"))


def _fail(message: str) -> int:
    print(f"error: {message}", file=sys.stderr)
    return EXIT_BAD_INPUT


def _cmd_sweep(args: argparse.Namespace) -> int:
    engine = Engine[args.engine.upper()]
    for dest, ok, requirement in OPTION_CHECKS:
        value = getattr(args, dest)
        if value is not None and not ok(value):
            return _fail(f"--{dest} must be {requirement}, got {value!r}")
    if args.address is not None and engine != Engine.RAY:
        return _fail("--address needs --engine ray")
    try:
        config = load_sweep(args.config)
    except SweepConfigError as exc:
        return _fail(f"{args.config}: {exc}")
    workers = args.workers or len(os.sched_getaffinity(0))
    print(f"sweep {config.name}: {len(config.runs)} runs ({len(config.scenarios)} scenarios x "
          f"{len(config.conditions)} conditions x {len(config.variants)} variants x {len(config.seeds)} seeds x "
          f"{len(config.allocators)} allocators), "
          f"engine {engine.name.lower()}, {workers} workers, out {args.out}", flush=True)
    try:
        outcome = run_sweep(config, args.out, engine, workers, args.address, args.limit, progress=not args.quiet)
    except EngineError as exc:
        return _fail(str(exc))
    except OSError as exc:
        return _fail(f"output directory {args.out}: {exc.strerror}")
    except KeyboardInterrupt:
        print("interrupted: the finished runs are kept; run the same command again to resume", file=sys.stderr)
        return EXIT_INTERRUPTED
    rate = 60.0 * outcome.executed / outcome.wall_time_s if outcome.wall_time_s > 0 else float("nan")
    print(f"ran {outcome.executed} runs in {outcome.wall_time_s:.1f} s ({rate:.1f} runs/min), skipped "
          f"{outcome.skipped} finished; " + ", ".join(f"{k} {v}" for k, v in outcome.counts.items())
          + f"; wrote {args.out}/runs.csv, summary.md, summary.csv, paired.csv, plots/")
    return 0


def add_sweep_parser(sub: argparse._SubParsersAction) -> None:
    sweep = sub.add_parser("sweep", help="run a campaign (scenarios x conditions x variants x seeds x allocators)")
    sweep.add_argument("config", help="campaign TOML file (see sweeps/ and docs/campaigns.md)")
    sweep.add_argument("--out", required=True, help="output directory (a second call resumes in it)")
    sweep.add_argument("--workers", type=int, default=None, help="parallel runs (default: the usable cores)")
    sweep.add_argument("--engine", default="local", choices=[e.name.lower() for e in Engine],
                       help="local: a process pool; ray: Ray tasks (pip install '.[cluster]')")
    sweep.add_argument("--address", default=None, help="an existing Ray cluster (default: start a local one)")
    sweep.add_argument("--limit", type=int, default=None, help="run at most this many pending runs, then stop")
    sweep.add_argument("--quiet", action="store_true", help="no progress bar")
    sweep.set_defaults(func=_cmd_sweep)
