"""The resume store (``runs.jsonl``: one record per finished run, appended as it finishes) and the run
table (``runs.csv``, and ``runs.parquet`` when pyarrow is installed)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

from sitl.sweep.config import SweepConfig
from sitl.sweep.worker import RunStatus

STORE = "runs.jsonl"
CONFIG_COLUMNS = ("index", "key", "scenario", "condition", "variant", "allocator", "seed", "duration", "vehicle",
                  "status", "error", "wall_time_s")


class RunStore:
    """Append-only JSON lines keyed by run key. A line cut short by a kill is ignored (that run reruns)."""

    def __init__(self, out_dir: Path) -> None:
        self.path = Path(out_dir) / STORE
        self.records: dict[str, dict] = {}
        if self.path.exists():
            for line in self.path.read_text().splitlines():
                try:
                    record = json.loads(line)
                except json.JSONDecodeError:
                    continue
                if isinstance(record, dict) and "key" in record:
                    self.records[record["key"]] = record

    def finished(self, key: str) -> bool:
        """OK and FAILED runs are results (runs are deterministic); a LOST run is run again."""
        record = self.records.get(key)
        return record is not None and record["status"] != RunStatus.LOST.name.lower()

    def append(self, record: dict) -> None:
        self.records[record["key"]] = record
        with open(self.path, "a") as fh:                   # one write per line: a kill cuts at most the last
            fh.write(json.dumps(record, sort_keys=True) + "\n")
            fh.flush()


def run_rows(config: SweepConfig, store: RunStore) -> list[dict]:
    """One row per run of this config that has a record, in config order: config, status, metrics."""
    rows = []
    for run in config.runs:
        record = store.records.get(run.key)
        if record is None:
            continue
        row = {c: record.get(c) for c in CONFIG_COLUMNS}
        row["index"] = run.index
        row["variant"] = run.variant              # records from before variants have none
        row["vehicle"] = Path(run.vehicle).name
        for name in config.metrics:
            value = record["metrics"].get(name)
            row[name] = float("nan") if value is None else value
        rows.append(row)
    return rows


def write_table(rows: list[dict], columns: list[str], path: Path) -> list[Path]:
    """CSV always; Parquet beside it if pyarrow is installed. Returns the files written."""
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    written = [path]
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return written
    table = pa.table({c: [r.get(c) for r in rows] for c in columns})
    pq.write_table(table, path.with_suffix(".parquet"))
    return written + [path.with_suffix(".parquet")]
