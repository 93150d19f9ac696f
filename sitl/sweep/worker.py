"""One run of a sweep, in whatever process an engine gives it: never raises, returns a record.

A record is plain JSON data: the run's configuration, its status (:class:`RunStatus` name), the error if
any, the wall time, every scalar metric, and the realized perturbation.
"""

from __future__ import annotations

import math
import time
import traceback
from dataclasses import asdict
from enum import IntEnum
from functools import lru_cache

from flightstack.planning.planner import PlannerSettings
from flightstack.vehicle.params import VehicleParams, load_vehicle

from sitl.mismatch import parse_mismatch, realize
from sitl.runner import run_scenario
from sitl.sweep.config import RunSpec, resolve_scenario
from sitl.sweep.variants import apply_variant


class RunStatus(IntEnum):
    OK = 0
    FAILED = 1      # the run raised: recorded with its error, not retried on resume (runs are deterministic)
    LOST = 2        # its worker process died: not a result, run again on resume


@lru_cache(maxsize=4)
def _vehicle(path: str) -> VehicleParams:
    return load_vehicle(path)


def _scalar(value: object) -> float | int | None:
    if isinstance(value, bool):
        return int(value)
    if isinstance(value, int):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    return None


def base_record(run: RunSpec, status: RunStatus, error: str = "") -> dict:
    record = asdict(run)
    record.update(key=run.key, status=status.name.lower(), error=error, wall_time_s=None, metrics={},
                  mismatch=None)
    return record


def execute(run: RunSpec) -> dict:
    """Fly one run; any exception becomes a FAILED record with its message."""
    t0 = time.perf_counter()
    try:
        vehicle = _vehicle(run.vehicle)
        spec = parse_mismatch(run.mismatch, where=f"conditions.{run.condition}")
        mismatch = None if spec.empty else realize(spec, vehicle, run.seed)
        planner = PlannerSettings(seed=run.seed, threads=run.planner_threads)
        options = apply_variant(run.options, dict(vehicle=vehicle, duration=run.duration, substeps=run.substeps,
                                                  seed=run.seed, planner=planner, mismatch=mismatch))
        result = run_scenario(resolve_scenario(run.scenario)(), run.allocator, **options)
    except Exception as exc:                                    # a failing run is a row, never the end
        record = base_record(run, RunStatus.FAILED, f"{type(exc).__name__}: {exc}")
        record["traceback"] = traceback.format_exc(limit=8)
        record["wall_time_s"] = time.perf_counter() - t0
        return record
    record = base_record(run, RunStatus.OK)
    record["wall_time_s"] = time.perf_counter() - t0
    record["metrics"] = {k: _scalar(v) for k, v in result.metrics.items() if isinstance(v, (int, float))}
    record["mismatch"] = result.metrics.get("mismatch")
    return record
