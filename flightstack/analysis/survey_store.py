"""Capability surveys on disk: a survey costs 1-3.5 s of LPs (a loaded 2-core machine), which a served
vehicle must not spend on its loop thread at the first failure of a set. ``sitl serve``'s boot child
computes every single and pair failure into this store at a low priority (sitl/boot.py); the
recovery then loads a set's survey in milliseconds (flightstack/health/recovery.py).

A survey is keyed by what decides it: the actuator set (allocation matrix, bounds, failed motors,
weight), the attitude grid's step, whether margins were surveyed, and the source of the analysis
itself (a changed LP gives new keys, as numba's cache does for a changed kernel). Files are written
to a temporary name and renamed, so a reader never sees half a file; an unreadable file is a miss.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np

from flightstack.analysis import capability
from flightstack.analysis.capability import ActuatorSet, AttitudeGrid, AttitudeSurvey

#: the store's directory unless given: $OMNIOCTA_CACHE_DIR/capability, else ~/.cache/omniocta/capability
CACHE_ENV = "OMNIOCTA_CACHE_DIR"
_SOURCE = hashlib.sha1(Path(capability.__file__).read_bytes()).hexdigest()[:12]
#: the arrays of an AttitudeSurvey, and its scalars (None stored as NaN / -1)
_ARRAYS = ("thrust_ratio", "feasible", "force_margin", "torque_margin")


def default_store_dir() -> Path:
    root = os.environ.get(CACHE_ENV)
    return (Path(root) if root else Path.home() / ".cache" / "omniocta") / "capability"


def survey_key(actuators: ActuatorSet, step_deg: float, margins: bool) -> str:
    """The hash of everything a survey depends on."""
    h = hashlib.sha1(_SOURCE.encode())
    for array in (actuators.allocation_matrix, actuators.lower, actuators.upper):
        h.update(np.ascontiguousarray(array, dtype=float).tobytes())
    h.update(repr((actuators.failed, float(actuators.weight), float(step_deg), bool(margins))).encode())
    return h.hexdigest()[:20]


class SurveyStore:
    """``load(actuators, grid, margins)`` -> the stored survey or None; ``save`` writes one."""

    def __init__(self, directory: str | Path | None = None) -> None:
        self.directory = Path(directory) if directory is not None else default_store_dir()
        self.hits = 0
        self.misses = 0

    def _path(self, actuators: ActuatorSet, grid: AttitudeGrid, margins: bool) -> Path:
        return self.directory / f"survey-{survey_key(actuators, grid.step_deg, margins)}.npz"

    def load(self, actuators: ActuatorSet, grid: AttitudeGrid, margins: bool) -> AttitudeSurvey | None:
        path = self._path(actuators, grid, margins)
        try:
            with np.load(path) as data:
                arrays = {name: (data[name] if data[name].size else None) for name in _ARRAYS}
                scalars = data["scalars"]
        except (OSError, KeyError, ValueError):
            self.misses += 1
            return None
        if arrays["thrust_ratio"] is None or len(arrays["thrust_ratio"]) != len(grid):
            self.misses += 1
            return None
        fraction, node_fraction, min_tilt_deg, min_tilt_index, best_index = scalars
        self.hits += 1
        return AttitudeSurvey(grid, arrays["thrust_ratio"], arrays["feasible"].astype(bool), float(fraction),
                              float(node_fraction), None if np.isnan(min_tilt_deg) else float(min_tilt_deg),
                              None if min_tilt_index < 0 else int(min_tilt_index), int(best_index),
                              arrays["force_margin"], arrays["torque_margin"])

    def save(self, actuators: ActuatorSet, survey: AttitudeSurvey, margins: bool) -> Path:
        path = self._path(actuators, survey.grid, margins)
        path.parent.mkdir(parents=True, exist_ok=True)
        empty = np.zeros(0)
        scalars = np.array([survey.fraction, survey.node_fraction,
                            np.nan if survey.min_tilt_deg is None else survey.min_tilt_deg,
                            -1 if survey.min_tilt_index is None else survey.min_tilt_index, survey.best_index], float)
        tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npz")
        np.savez(tmp, scalars=scalars, **{name: (empty if getattr(survey, name) is None else getattr(survey, name))
                                          for name in _ARRAYS})
        os.replace(tmp, path)
        return path
