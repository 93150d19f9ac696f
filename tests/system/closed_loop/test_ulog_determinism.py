"""A lockstep flight log is the same every time, and it holds every declared parameter.

Two identical lockstep CiLQR runs of the paper scenario, read back with pyulog (the independent
reader): every topic has the same records, field by field, apart from the fields that hold wall-clock
time; their metrics agree apart from the timing keys. `sitl run`'s log carries every parameter of
flightstack.params with the value the run used."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from repo import REPO

pyulog = pytest.importorskip("pyulog")

ROOT = REPO

#: Fields that hold wall-clock time (solve times, slack): they differ between identical runs.
WALL_CLOCK_FIELDS = {("rhno_planner_status", "last_solve_ms"), ("rhno_planner_status", "last_slack_ms")}
#: Metrics measured on the wall clock.
TIMING_METRIC = ("wall_time_s", "real_time_factor", "tick_compute", "planner_solve_ms", "planner_gil_hold",
                 "planner_profile", "planner_slack", "estimator_perf", "clock_slip_s")


def _run(out: Path, *extra: str) -> Path:
    subprocess.run([sys.executable, "-m", "sitl", "run", "--scenario", "paper", "--allocator", "cilqr",
                    "--duration", "20", "--quiet", "--out", str(out), *extra], check=True, cwd=ROOT, timeout=600)
    return out


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("determinism")
    return _run(base / "a"), _run(base / "b")


#: Below this a logged value is the rounding residual of a zero (control_allocator_status's unallocated
#: wrench of a made request is ~1e-15 N): two identical runs were seen to differ there, in float64's last
#: bit (numpy's and piqp's vector kernels round with the arrays' alignment; docs/logging.md). Everything
#: else must be equal to the bit.
ROUNDING_RESIDUAL = 1e-12


def _at_the_bit(values: np.ndarray) -> np.ndarray:
    if values.dtype.kind != "f":
        return values
    return np.where(np.abs(values) < ROUNDING_RESIDUAL, 0.0, values)


def _topics(path: Path) -> dict:
    log = pyulog.ULog(str(path))
    return {(d.name, d.multi_id): d.data for d in log.data_list}, log


@pytest.mark.slow
def test_two_lockstep_runs_write_the_same_records(two_runs):
    a, b = two_runs
    topics_a, log_a = _topics(a / "log.ulg")
    topics_b, log_b = _topics(b / "log.ulg")
    assert topics_a.keys() == topics_b.keys()
    assert ("rhno_planner_status", 0) in topics_a
    compared = 0
    for key, data in topics_a.items():
        other = topics_b[key]
        assert data.keys() == other.keys(), key
        for field, values in data.items():
            assert len(values) == len(other[field]), (key, field)
            if (key[0], field) in WALL_CLOCK_FIELDS:
                continue
            np.testing.assert_array_equal(_at_the_bit(values), _at_the_bit(other[field]), err_msg=f"{key[0]}.{field}")
            compared += 1
    assert compared > 100
    assert [(m.timestamp, m.log_level, m.message) for m in log_a.logged_messages] == \
        [(m.timestamp, m.log_level, m.message) for m in log_b.logged_messages]
    # one planner status per handoff (a window is 20 ticks = 40 ms)
    statuses = topics_a[("rhno_planner_status", 0)]
    assert np.all(np.diff(statuses["timestamp"]) == 40_000)
    assert np.array_equal(statuses["windows"], np.arange(1, len(statuses["windows"]) + 1))


@pytest.mark.slow
def test_two_lockstep_runs_have_the_same_metrics(two_runs):
    a, b = (json.loads((run / "metrics.json").read_text()) for run in two_runs)
    keep = lambda m: {k: v for k, v in m.items() if not k.startswith(TIMING_METRIC)}  # noqa: E731
    assert keep(a) == keep(b)
    assert a["ulog_records"] == b["ulog_records"]


def test_the_log_holds_every_declared_parameter_with_the_value_the_run_used(tmp_path):
    from flightstack.params import DECLARATIONS, ParamType
    from flightstack.vehicle.params import load_vehicle

    subprocess.run([sys.executable, "-m", "sitl", "run", "--scenario", "hover", "--allocator", "cilqr",
                    "--duration", "1", "--quiet", "--thrust-margin", "0.7", "--max-iterations", "2",
                    "--failure-detection", "residual", "--out", str(tmp_path)], check=True, cwd=ROOT, timeout=600)
    params = pyulog.ULog(str(tmp_path / "log.ulg")).initial_parameters
    assert {d.name for d in DECLARATIONS} <= params.keys()
    gains = load_vehicle().gains
    expected = {"RHNO_THR_MARGIN": 0.7, "RHNO_MAX_ITER": 2, "FD_MOTOR_EN": 1, "CA_ALLOCATOR": 1,
                "CTL_POS_P": gains.position_p[0], "CTL_ATT_D_Z": gains.attitude_d[2], "SDLOG_MODE": 2,
                "IMU_GYRO_CUTOFF": 0.0}                  # the truth estimator's rate loop: unfiltered
    for name, value in expected.items():
        assert params[name] == pytest.approx(value, rel=1e-6), name
    for decl in DECLARATIONS:
        if decl.name not in expected and decl.default is not None:
            assert params[decl.name] == pytest.approx(decl.default, rel=1e-6), decl.name
        assert isinstance(params[decl.name], int) == (decl.type == ParamType.INT32), decl.name
