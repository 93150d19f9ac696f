"""PX4-style perf counters: per-stage timing in preallocated rings, readable while running.

Recording a sample is one array write (no allocation, no lock: one writer per counter set), so
instrumentation costs well under a microsecond per tick. Readers take a snapshot copy.
"""

from __future__ import annotations

import numpy as np


class PerfCounters:
    """Rings of the last ``capacity`` samples [s] of named quantities, plus totals.

    Args: names of the counters; capacity (a power of two) samples kept per counter.
    """

    def __init__(self, names: tuple[str, ...], capacity: int = 1 << 16) -> None:
        if capacity & (capacity - 1):
            raise ValueError("capacity must be a power of two")
        self.names = tuple(names)
        self.index = {name: i for i, name in enumerate(self.names)}
        self._mask = capacity - 1
        self._data = np.zeros((len(self.names), capacity))
        self._count = np.zeros(len(self.names), dtype=np.int64)
        self._max = np.zeros(len(self.names))

    def record(self, i: int, seconds: float) -> None:
        """Record a sample of counter number i (``self.index[name]``)."""
        n = self._count[i]
        self._data[i, n & self._mask] = seconds
        self._count[i] = n + 1
        if seconds > self._max[i]:
            self._max[i] = seconds

    def samples(self, name: str) -> np.ndarray:
        """The kept samples of a counter, oldest first (a copy)."""
        i = self.index[name]
        n = int(self._count[i])
        cap = self._mask + 1
        if n <= cap:
            return self._data[i, :n].copy()
        start = n & self._mask
        return np.concatenate([self._data[i, start:], self._data[i, :start]])

    def count(self, name: str) -> int:
        return int(self._count[self.index[name]])

    def maximum(self, name: str) -> float:
        """Largest sample ever recorded (not only the kept ones)."""
        return float(self._max[self.index[name]])

    def summary(self, name: str) -> dict:
        x = self.samples(name) * 1e3
        if x.size == 0:
            return {"count": 0}
        return {"count": self.count(name), "p50_ms": float(np.percentile(x, 50)),
                "p99_ms": float(np.percentile(x, 99)), "max_ms": self.maximum(name) * 1e3}
