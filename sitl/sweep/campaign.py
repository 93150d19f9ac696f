"""Run a campaign: skip the runs already in the store, execute the rest on an engine, write the tables,
the summary and the plots."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

from sitl.progress import PLAIN_EVERY_S, ProgressLine
from sitl.sweep.config import SweepConfig
from sitl.sweep.engines import ENGINES, Engine
from sitl.sweep.results import CONFIG_COLUMNS, RunStore, run_rows, write_table
from sitl.sweep.summary import as_rows, box_plots, group_stats, markdown, paired_stats
from sitl.sweep.worker import RunStatus


class SweepProgress:
    """``sweep [#####     ] 12/50 runs  1 failed  elapsed 30 s  ETA 95 s`` on stderr."""

    def __init__(self, total: int, done: int, enabled: bool = True, stream=None,
                 every: float = PLAIN_EVERY_S) -> None:
        self.total, self.done, self.started_done = total, done, done
        self.failed = 0
        self.line = ProgressLine(stream, enabled=enabled, every=every)
        self._t0 = time.perf_counter()

    def update(self, status: str) -> None:
        self.done += 1
        self.failed += status != RunStatus.OK.name.lower()
        self.draw()

    def draw(self, final: bool = False) -> None:
        elapsed = time.perf_counter() - self._t0
        ran = self.done - self.started_done
        remaining = elapsed / ran * (self.total - self.done) if ran else None
        eta = "?" if remaining is None else f"{remaining:.0f} s" if remaining >= 10 else f"{remaining:.1f} s"
        frac = self.done / max(1, self.total)
        text = (f"sweep [{'#' * int(30 * frac):<30}] {self.done}/{self.total} runs  {self.failed} failed  "
                f"elapsed {elapsed:.0f} s  ETA {eta}")
        if final:
            self.line.finish(text)
        else:
            self.line.update(text, force=self.done == self.total)


@dataclass
class SweepOutcome:
    executed: int                   # runs flown by this call
    skipped: int                    # runs already in the store
    counts: dict[str, int]          # status -> rows, over the whole table
    wall_time_s: float
    files: list[Path] = field(default_factory=list)


def run_sweep(config: SweepConfig, out_dir: str | Path, engine: Engine = Engine.LOCAL, workers: int = 1,
              address: str | None = None, limit: int | None = None, progress: bool = True) -> SweepOutcome:
    """Execute the pending runs of ``config`` into ``out_dir`` and (re)write its outputs.

    limit: run at most this many pending runs, then stop (a later call resumes)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    store = RunStore(out)
    pending = [run for run in config.runs if not store.finished(run.key)]
    skipped = len(config.runs) - len(pending)
    if limit is not None:
        pending = pending[:limit]
    bar = SweepProgress(len(config.runs), skipped, progress)
    bar.draw()
    executed = 0

    def on_record(record: dict) -> None:
        nonlocal executed
        store.append(record)
        executed += 1
        bar.update(record["status"])

    t0 = time.perf_counter()
    try:
        if pending:
            ENGINES[engine](pending, workers, on_record, address)
    finally:
        bar.draw(final=True)
        files = write_outputs(config, store, out)
    return SweepOutcome(executed, skipped, status_counts(config, store), time.perf_counter() - t0, files)


def status_counts(config: SweepConfig, store: RunStore) -> dict[str, int]:
    """Runs of this config per status name, and those not run yet ("pending")."""
    counts = {s.name.lower(): 0 for s in RunStatus} | {"pending": 0}
    for run in config.runs:
        record = store.records.get(run.key)
        counts["pending" if record is None else record["status"]] += 1
    return counts


def write_outputs(config: SweepConfig, store: RunStore, out: Path) -> list[Path]:
    """runs.csv (+ .parquet), summary.csv, paired.csv, summary.md, plots/box_<metric>.png."""
    rows = run_rows(config, store)
    files = write_table(rows, list(CONFIG_COLUMNS) + list(config.metrics), out / "runs.csv")
    stats, paired = group_stats(config, rows), paired_stats(config, rows)
    stat_rows, paired_rows = as_rows(stats), as_rows(paired)
    if stat_rows:
        files += write_table(stat_rows, list(stat_rows[0]), out / "summary.csv")
    if paired_rows:
        files += write_table(paired_rows, list(paired_rows[0]), out / "paired.csv")
    (out / "summary.md").write_text(markdown(config, stats, paired, status_counts(config, store)))
    (out / "sweep.json").write_text(json.dumps({
        "name": config.name, "source": config.source, "scenarios": config.scenarios,
        "allocators": config.allocators, "conditions": config.conditions, "variants": config.variants,
        "baseline_variant": config.baseline_variant,
        "seeds": config.seeds,
        "metrics": config.metrics, "baseline": config.baseline, "duration": config.duration,
        "vehicle": config.vehicle, "runs": len(config.runs)}, indent=2))
    files += [out / "summary.md", out / "sweep.json"]
    if rows:
        files += box_plots(config, rows, out / "plots")
    return files
