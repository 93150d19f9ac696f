"""The scenario runner's command line: outputs and one-line errors."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from sitl.cli import main

REQUIRED_KEYS = [
    "pos_err_mean_m", "pos_err_rms_m", "ori_err_geodesic_mean_rad", "ori_err_geodesic_rms_rad",
    "ori_err_euler_mean_rad", "ori_err_euler_rms_rad", "ori_err_euler_prewrap_mean_rad",
    "ori_err_euler_prewrap_rms_rad", "u_act_tv_per_motor", "u_act_tv_total", "u_act_tv_30_37s_total",
    "ticks_with_motor_at_zero", "ticks", "wall_time_s", "real_time_factor",
]


def test_run_writes_log_and_metrics(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "--scenario", "paper", "--allocator", "mbno", "--duration", "2", "--quiet",
                 "--out", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    for key in REQUIRED_KEYS:
        assert key in metrics, key
    assert metrics["ticks"] == 1000 and len(metrics["u_act_tv_per_motor"]) == 8
    with np.load(out / "log.npz") as log:
        assert log["u_cmd"].shape == (1000, 8) and log["attitude"].shape == (1000, 3, 3)
        assert np.allclose(np.diff(log["t"]), 0.002)
    assert "position error mean" in capsys.readouterr().out


# Every bad input README's `sitl run` reference lists ends with one line on stderr and exit code 2.
@pytest.mark.parametrize("args, message", [
    (["--scenario", "nope"], "unknown scenario"),
    (["--allocator", "nope"], "unknown allocator"),
    (["--duration", "-1"], "--duration"),
    (["--vehicle", "/nonexistent.toml"], "no such vehicle file"),
    (["--allocator", "cilqr", "--realtime", "--latency", "zero"], "lockstep"),
    (["--substeps", "0"], "--substeps"),
    (["--allocator", "cilqr", "--smoothing", "-1"], "--smoothing"),
    (["--allocator", "cilqr", "--thrust-margin", "-0.5"], "--thrust-margin"),
])
def test_bad_arguments_give_one_line_error_and_exit_code_2(args, message, capsys):
    try:
        code = main(["run", "--quiet"] + args)
    except SystemExit as exc:          # argparse's own errors
        code = exc.code
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1, err


@pytest.mark.skipif(os.geteuid() == 0, reason="root can write anywhere")
def test_unwritable_out_dir(tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    assert main(["run", "--quiet", "--out", str(locked / "sub")]) == 2


def test_out_dir_that_is_a_file_fails_cleanly(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    proc = subprocess.run([sys.executable, "-m", "sitl", "run", "--quiet", "--out", str(blocker / "sub")],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "cannot create output directory" in lines[0]


# The controllers' rate (docs/rate_filter.md): what each combination of --gyro-observer and
# --gyro-cutoff flies, read back from the run's own metrics.
@pytest.mark.parametrize("args, observer_hz, cutoff_hz", [
    (["--estimator", "ekf"], 5.0, 0.0),                               # the EKF's default: the observer
    (["--estimator", "ekf", "--gyro-observer", "0"], 0.0, 40.0),      # observer off: PX4's low-pass, not the raw gyro
    (["--estimator", "ekf", "--gyro-cutoff", "40"], 0.0, 40.0),       # the low-pass alone
    (["--estimator", "ekf", "--gyro-observer", "10"], 10.0, 0.0),
    ([], 0.0, 0.0),                                                   # truth: the rate as measured
    (["--gyro-observer", "5"], 5.0, 0.0),
])
def test_the_rate_options_fly_what_they_say(tmp_path, args, observer_hz, cutoff_hz):
    out = tmp_path / "run"
    assert main(["run", "--scenario", "hover", "--duration", "0.1", "--quiet", "--out", str(out), *args]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert (metrics["gyro_observer_hz"], metrics["gyro_filter_cutoff_hz"]) == (observer_hz, cutoff_hz)


@pytest.mark.parametrize("args", [["--gyro-observer", "-1"], ["--gyro-observer", "5", "--gyro-cutoff", "40"]])
def test_a_bad_rate_option_is_one_line(capsys, args):
    assert main(["run", "--scenario", "hover", "--duration", "0.1", "--quiet", *args]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--gyro-observer" in err
