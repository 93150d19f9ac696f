"""Campaign statistics and plots: per (scenario, condition, variant, allocator) mean with a 95 % t-interval,
paired differences against the baseline allocator and the baseline variant (paired t-interval over seeds)
and box plots per metric."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import scipy.stats

from sitl.sweep.config import SweepConfig
from sitl.sweep.variants import DEFAULT_VARIANT
from sitl.sweep.worker import RunStatus

CONFIDENCE = 0.95
_OK = RunStatus.OK.name.lower()


@dataclass(frozen=True)
class GroupStat:
    scenario: str
    condition: str
    variant: str
    allocator: str
    metric: str
    n: int
    mean: float
    std: float
    ci95_low: float
    ci95_high: float


@dataclass(frozen=True)
class PairedStat:
    """(variant, allocator) minus (baseline_variant, baseline) over the same seeds: allocators against the
    baseline allocator within a variant, and each variant against the first one for the same allocator."""

    scenario: str
    condition: str
    variant: str
    allocator: str
    baseline_variant: str
    baseline: str
    metric: str
    n: int                 # seeds where both runs are OK and finite
    mean_diff: float       # (variant, allocator) - (baseline_variant, baseline)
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


Group = tuple[str, str, str, str]          # scenario, condition, variant, allocator


def _groups(rows: list[dict]) -> dict[Group, list[dict]]:
    groups: dict[Group, list[dict]] = {}
    for r in rows:
        key = (r["scenario"], r["condition"], r.get("variant") or DEFAULT_VARIANT, r["allocator"])
        groups.setdefault(key, []).append(r)
    return groups


def _cells(config: SweepConfig):
    """(scenario, condition, variant, allocator) in table order."""
    for scenario in config.scenarios:
        for condition in config.conditions:
            for variant in config.variants:
                for allocator in config.allocators:
                    yield scenario, condition, variant, allocator


def group_stats(config: SweepConfig, rows: list[dict]) -> list[GroupStat]:
    groups = _groups(rows)
    stats = []
    for cell in _cells(config):
        members = groups.get(cell, [])
        for metric in config.metrics:
            x = np.array(list(_values(members, metric).values()))
            low, high = t_interval(x)
            stats.append(GroupStat(*cell, metric, int(x.size), float(x.mean()) if x.size else math.nan,
                                   float(x.std(ddof=1)) if x.size > 1 else math.nan, low, high))
    return stats


def _pairs(config: SweepConfig):
    """(cell, reference cell): every allocator against the baseline in its variant, then every other
    variant against the baseline variant, allocator by allocator."""
    reference = config.baseline_variant
    for scenario, condition, variant, allocator in _cells(config):
        if config.baseline is not None and allocator != config.baseline:
            yield (scenario, condition, variant, allocator), (scenario, condition, variant, config.baseline)
        if reference is not None and variant != reference:
            yield (scenario, condition, variant, allocator), (scenario, condition, reference, allocator)


def paired_stats(config: SweepConfig, rows: list[dict]) -> list[PairedStat]:
    groups = _groups(rows)
    stats = []
    for cell, reference in _pairs(config):
        for metric in config.metrics:
            base, other = _values(groups.get(reference, []), metric), _values(groups.get(cell, []), metric)
            seeds = sorted(set(base) & set(other))
            d = np.array([other[s] - base[s] for s in seeds])
            low, high = t_interval(d)
            p = math.nan
            if d.size >= 2 and np.any(d != d[0]):
                p = float(scipy.stats.ttest_rel([other[s] for s in seeds], [base[s] for s in seeds]).pvalue)
            stats.append(PairedStat(*cell, reference[2], reference[3], metric, int(d.size),
                                    float(d.mean()) if d.size else math.nan, low, high, p))
    return stats


def _fmt(x: float) -> str:
    return "nan" if not math.isfinite(x) else f"{x:.4g}"


def _interval(mean: float, low: float, high: float) -> str:
    return f"{_fmt(mean)} [{_fmt(low)}, {_fmt(high)}]"


def markdown(config: SweepConfig, stats: list[GroupStat], paired: list[PairedStat], counts: dict[str, int]) -> str:
    """A human summary: one table per (scenario, condition, variant), mean [95 % CI] per allocator and
    metric, with the paired difference against the baseline allocator (d) and against the baseline
    variant (dv)."""
    first = config.baseline_variant
    lines = [f"# Sweep {config.name}", "",
             "runs: " + ", ".join(f"{k} {v}" for k, v in counts.items()), "",
             "Mean [95 % t-interval] over seeds; d: allocator minus "
             f"{config.baseline or '(no baseline)'} over the same seeds (paired t-interval)"
             + (f"; dv: this variant minus {first}, same allocator." if first is not None else "."), ""]
    by_group = {(s.scenario, s.condition, s.variant, s.allocator, s.metric): s for s in stats}
    by_pair = {(p.scenario, p.condition, p.variant, p.allocator, p.baseline_variant, p.baseline, p.metric): p
               for p in paired}
    for scenario in config.scenarios:
        for condition in config.conditions:
            for variant in config.variants:
                title = f"## {scenario} / {condition}" + (f" / {variant}" if len(config.variants) > 1 else "")
                lines += [title, "", "| allocator | n | " + " | ".join(config.metrics) + " |",
                          "|---|---|" + "---|" * len(config.metrics)]
                for allocator in config.allocators:
                    cells, n = [], 0
                    for metric in config.metrics:
                        s = by_group[(scenario, condition, variant, allocator, metric)]
                        n = max(n, s.n)
                        cell = _interval(s.mean, s.ci95_low, s.ci95_high)
                        for tag, ref in (("d", (variant, config.baseline)), ("dv", (first, allocator))):
                            p = by_pair.get((scenario, condition, variant, allocator, *ref, metric))
                            if p is not None:
                                cell += f"<br>{tag} {_interval(p.mean_diff, p.ci95_low, p.ci95_high)}"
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
    groups = _groups(rows)
    written = []
    for metric in config.metrics:
        fig, axes = plt.subplots(1, len(config.scenarios), squeeze=False,
                                 figsize=(max(4.0, 0.6 * len(config.allocators) * len(config.conditions)
                                               * len(config.variants)) * len(config.scenarios), 4.0))
        for ax, scenario in zip(axes[0], config.scenarios):
            data, labels = [], []
            for _, condition, variant, allocator in (c for c in _cells(config) if c[0] == scenario):
                data.append(list(_values(groups.get((scenario, condition, variant, allocator), []), metric).values()))
                label = f"{allocator}\n{condition}" + (f"\n{variant}" if len(config.variants) > 1 else "")
                labels.append(label)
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
