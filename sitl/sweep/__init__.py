"""Campaigns: ``python -m sitl sweep CONFIG.toml --out DIR`` (see docs/campaigns.md)."""

from sitl.sweep.campaign import SweepOutcome, run_sweep
from sitl.sweep.config import RunSpec, SweepConfig, SweepConfigError, is_wall_clock_metric, load_sweep, parse_sweep
from sitl.sweep.engines import Engine, EngineError
from sitl.sweep.worker import RunStatus, execute

__all__ = ["Engine", "EngineError", "RunSpec", "RunStatus", "SweepConfig", "SweepConfigError", "SweepOutcome",
           "execute", "is_wall_clock_metric", "load_sweep", "parse_sweep", "run_sweep"]
