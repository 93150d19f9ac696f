"""Built-in scenarios: a reference trajectory, an initial state and a duration."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flightstack.setpoint.trajectory import PoseTrajectory, paper_trajectory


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


# --- scenario files: a built-in scenario with its conditions (issue 14) ---------------------------
class ScenarioFileError(ValueError):
    """A scenario file that cannot be used (one line, naming the file and the key)."""


#: Keys of a scenario file's [scenario] table; the command line's options override them.
SCENARIO_FILE_KEYS = ("base", "description", "duration", "estimator", "sensors", "wind", "fail_motor",
                      "failure_detection", "detection_delay")


@dataclass(frozen=True)
class ScenarioFile:
    """A scenario file: the built-in scenario it starts from and the options it sets (None: unset)."""

    scenario: Scenario
    estimator: str | None = None
    sensors: str | None = None          # preset or file (relative to the scenario file)
    wind: str | None = None
    fail_motor: tuple[str, ...] = ()    # "I@T" specs (sitl.failures.parse_failure_spec)
    failure_detection: str | None = None
    detection_delay: int | None = None


def is_scenario_file(name: str) -> bool:
    return name.endswith(".toml")


def load_scenario_file(path: str) -> ScenarioFile:
    """Read a scenario TOML file::

        [scenario]
        base = "hover"                 # a built-in scenario (trajectory, start)
        duration = 8.0                 # s (default: the base's)
        estimator = "truth"            # truth | ekf
        sensors = "mocap"              # mocap | gnss | a sensor TOML file
        wind = "none"                  # none | light | moderate | gust | a wind TOML file
        fail_motor = ["1@3"]           # motor I (1-based) off at T s, as --fail-motor
        failure_detection = "known"    # known | residual (FD_MOTOR_EN)
        detection_delay = 0            # ticks (FD_KNOWN_DELAY)
    """
    import tomllib
    from pathlib import Path

    file = Path(path)
    try:
        with open(file, "rb") as fh:
            table = tomllib.load(fh)
    except OSError as exc:
        raise ScenarioFileError(f"scenario file {path}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioFileError(f"scenario file {path}: not TOML ({exc})") from None
    body = table.get("scenario")
    if not isinstance(body, dict) or set(table) != {"scenario"}:
        raise ScenarioFileError(f"scenario file {path}: needs one [scenario] table and nothing else")
    unknown = sorted(set(body) - set(SCENARIO_FILE_KEYS))
    if unknown:
        raise ScenarioFileError(f"scenario file {path}: unknown key {unknown[0]!r}; keys: {', '.join(SCENARIO_FILE_KEYS)}")
    base = body.get("base", "hover")
    if base not in SCENARIOS:
        raise ScenarioFileError(f"scenario file {path}: base {base!r} is not one of {', '.join(sorted(SCENARIOS))}")
    scenario = get_scenario(base)
    duration = body.get("duration", scenario.duration)
    if isinstance(duration, bool) or not isinstance(duration, (int, float)) or not (0 < duration < float("inf")):
        raise ScenarioFileError(f"scenario file {path}: duration must be a number > 0 s, got {duration!r}")
    strings = {}
    for key in ("description", "estimator", "sensors", "wind", "failure_detection"):
        value = body.get(key)
        if value is not None and not isinstance(value, str):
            raise ScenarioFileError(f"scenario file {path}: {key} must be a string, got {value!r}")
        strings[key] = value
    for key in ("sensors", "wind"):               # a file named in it is relative to the scenario file
        value = strings[key]
        if value is not None and value.endswith(".toml") and not Path(value).is_absolute():
            strings[key] = str(file.parent / value)
    fail_motor = body.get("fail_motor", [])
    if isinstance(fail_motor, str):
        fail_motor = [fail_motor]
    if not isinstance(fail_motor, list) or not all(isinstance(x, str) for x in fail_motor):
        raise ScenarioFileError(f"scenario file {path}: fail_motor must be a list of \"I@T\" strings, got {fail_motor!r}")
    delay = body.get("detection_delay")
    if delay is not None and (isinstance(delay, bool) or not isinstance(delay, int) or delay < 0):
        raise ScenarioFileError(f"scenario file {path}: detection_delay must be an integer >= 0 ticks, got {delay!r}")
    name = file.stem
    described = Scenario(name, strings["description"] or f"{scenario.description} ({file.name})", scenario.trajectory,
                         float(duration), scenario.initial_position, scenario.initial_attitude, scenario.wind)
    return ScenarioFile(described, strings["estimator"], strings["sensors"], strings["wind"], tuple(fail_motor),
                        strings["failure_detection"], delay)
