"""Campaign statistics and plots: per (scenario, condition, allocator) mean with a 95 % t-interval, paired
differences against the baseline allocator (paired t-interval over seeds) and box plots per metric."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import scipy.stats

from sitl.sweep.config import SweepConfig
from sitl.sweep.worker import RunStatus

CONFIDENCE = 0.95
_OK = RunStatus.OK.name.lower()


@dataclass(frozen=True)
class GroupStat:
    scenario: str
    condition: str
    allocator: str
    metric: str
    n: int
    mean: float
    std: float
    ci95_low: float
    ci95_high: float


@dataclass(frozen=True)
class PairedStat:
    scenario: str
    condition: str
    allocator: str
    baseline: str
    metric: str
    n: int                 # seeds where both runs are OK and finite
    mean_diff: float       # allocator - baseline
    ci95_low: float
    ci95_high: float
    p_value: float         # two-sided paired t-test


def t_interval(x: np.ndarray) -> tuple[float, float]:
    """95 % t confidence interval of the mean (NaN for fewer than two values or no spread)."""
    if x.size < 2:
        return math.nan, math.nan
    sem = scipy.stats.sem(x)
    if sem == 0:
        return float(x.mean()), float(x.mean())
    low, high = scipy.stats.t.interval(CONFIDENCE, x.size - 1, loc=x.mean(), scale=sem)
    return float(low), float(high)


def _values(rows: list[dict], metric: str) -> dict[int, float]:
    """seed -> finite value of the OK rows."""
    out = {}
    for r in rows:
        value = r.get(metric)
        if r["status"] == _OK and value is not None and math.isfinite(float(value)):
            out[r["seed"]] = float(value)
    return out


def _groups(config: SweepConfig, rows: list[dict]) -> dict[tuple[str, str, str], list[dict]]:
    groups: dict[tuple[str, str, str], list[dict]] = {}
    for r in rows:
        groups.setdefault((r["scenario"], r["condition"], r["allocator"]), []).append(r)
    return groups


def group_stats(config: SweepConfig, rows: list[dict]) -> list[GroupStat]:
    groups = _groups(config, rows)
    stats = []
    for scenario in config.scenarios:
        for condition in config.conditions:
            for allocator in config.allocators:
                members = groups.get((scenario, condition, allocator), [])
                for metric in config.metrics:
                    x = np.array(list(_values(members, metric).values()))
                    low, high = t_interval(x)
                    stats.append(GroupStat(scenario, condition, allocator, metric, int(x.size),
                                           float(x.mean()) if x.size else math.nan,
                                           float(x.std(ddof=1)) if x.size > 1 else math.nan, low, high))
    return stats


def paired_stats(config: SweepConfig, rows: list[dict]) -> list[PairedStat]:
    if config.baseline is None:
        return []
    groups = _groups(config, rows)
    stats = []
    for scenario in config.scenarios:
        for condition in config.conditions:
            base_rows = groups.get((scenario, condition, config.baseline), [])
            for allocator in config.allocators:
                if allocator == config.baseline:
                    continue
                members = groups.get((scenario, condition, allocator), [])
                for metric in config.metrics:
                    base, other = _values(base_rows, metric), _values(members, metric)
                    seeds = sorted(set(base) & set(other))
                    d = np.array([other[s] - base[s] for s in seeds])
                    low, high = t_interval(d)
                    p = math.nan
                    if d.size >= 2 and np.any(d != d[0]):
                        p = float(scipy.stats.ttest_rel([other[s] for s in seeds], [base[s] for s in seeds]).pvalue)
                    stats.append(PairedStat(scenario, condition, allocator, config.baseline, metric, int(d.size),
                                            float(d.mean()) if d.size else math.nan, low, high, p))
    return stats


def _fmt(x: float) -> str:
    return "nan" if not math.isfinite(x) else f"{x:.4g}"


def markdown(config: SweepConfig, stats: list[GroupStat], paired: list[PairedStat], counts: dict[str, int]) -> str:
    """A human summary: one table per (scenario, condition), mean [95 % CI] per allocator and metric."""
    lines = [f"# Sweep {config.name}", "",
             "runs: " + ", ".join(f"{k} {v}" for k, v in counts.items()), "",
             "Mean [95 % t-interval] over seeds; paired: allocator minus "
             f"{config.baseline or '(no baseline)'} over the same seeds (paired t-interval).", ""]
    by_group = {(s.scenario, s.condition, s.allocator, s.metric): s for s in stats}
    by_pair = {(p.scenario, p.condition, p.allocator, p.metric): p for p in paired}
    for scenario in config.scenarios:
        for condition in config.conditions:
            lines += [f"## {scenario} / {condition}", "",
                      "| allocator | n | " + " | ".join(config.metrics) + " |",
                      "|---|---|" + "---|" * len(config.metrics)]
            for allocator in config.allocators:
                cells = []
                n = 0
                for metric in config.metrics:
                    s = by_group[(scenario, condition, allocator, metric)]
                    n = max(n, s.n)
                    cell = f"{_fmt(s.mean)} [{_fmt(s.ci95_low)}, {_fmt(s.ci95_high)}]"
                    p = by_pair.get((scenario, condition, allocator, metric))
                    if p is not None:
                        cell += f"<br>d {_fmt(p.mean_diff)} [{_fmt(p.ci95_low)}, {_fmt(p.ci95_high)}]"
                    cells.append(cell)
                lines.append(f"| {allocator} | {n} | " + " | ".join(cells) + " |")
            lines.append("")
    return "\n".join(lines)


def box_plots(config: SweepConfig, rows: list[dict], out_dir: Path) -> list[Path]:
    """One PNG per metric: a box per (condition, allocator), one panel per scenario."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    groups = _groups(config, rows)
    written = []
    for metric in config.metrics:
        fig, axes = plt.subplots(1, len(config.scenarios), squeeze=False,
                                 figsize=(max(4.0, 0.6 * len(config.allocators) * len(config.conditions)) *
                                          len(config.scenarios), 4.0))
        for ax, scenario in zip(axes[0], config.scenarios):
            data, labels = [], []
            for condition in config.conditions:
                for allocator in config.allocators:
                    data.append(list(_values(groups.get((scenario, condition, allocator), []), metric).values()))
                    labels.append(f"{allocator}\n{condition}")
            ax.boxplot([d if d else [math.nan] for d in data])
            ax.set_xticks(range(1, len(labels) + 1), labels)
            ax.set_title(scenario)
            ax.set_ylabel(metric)
            ax.tick_params(axis="x", labelsize=7)
        fig.tight_layout()
        path = out_dir / f"box_{metric}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)
    return written


def as_rows(stats: list) -> list[dict]:
    return [asdict(s) for s in stats]
