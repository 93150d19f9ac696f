"""Built-in scenarios: a reference trajectory, an initial state and a duration."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flightstack.trajectory import PoseTrajectory, paper_trajectory


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    trajectory: PoseTrajectory
    duration: float                 # s
    initial_position: np.ndarray    # (3,) m, at rest
    initial_attitude: np.ndarray    # (3, 3)
    wind: str | None = None         # wind preset or file when none is given (sitl/wind.py)


def _hover() -> Scenario:
    p = np.array([0.0, 0.0, 3.0])
    traj = PoseTrajectory.through([(p, np.zeros(3)), (p, np.zeros(3))], durations=[10.0])
    return Scenario("hover", "hold (0, 0, 3) m level for 10 s", traj, 10.0, p, np.eye(3))


def _paper() -> Scenario:
    return Scenario("paper", "paper Sec. V: (0,0,3) -> (1,1,2) m in 60 s with one full turn about y",
                    paper_trajectory(), 60.0, np.array([0.0, 0.0, 3.0]), np.eye(3))


def _gust() -> Scenario:
    hover = _hover()
    return Scenario("gust", "hold (0, 0, 3) m level for 10 s through a 4 m/s 1-cosine gust at 3 s",
                    hover.trajectory, 10.0, hover.initial_position, hover.initial_attitude, wind="gust")


SCENARIOS = {"paper": _paper, "hover": _hover, "gust": _gust}


def get_scenario(name: str) -> Scenario:
    try:
        return SCENARIOS[name]()
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; choose from {', '.join(sorted(SCENARIOS))}") from None
