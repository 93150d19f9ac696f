"""Sensors + EKF + wind in the closed loop: hover holds, bad samples are rejected and counted while
the loop keeps ticking, the command line's options and one-line errors."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from flightstack.messages import AidKind, ImuSample
from flightstack.runtime import LockstepClock
from flightstack.vehicle.params import load_vehicle
from sitl.cli import main
from sitl.loop import SimulationLoop
from sitl.runner import build, run_scenario
from sitl.scenarios import get_scenario
from sitl.sensors import load_sensor_spec


def test_closed_loop_hover_with_ekf_and_mocap_holds_position():
    # Bound: the position loop (K_p = 50 N/m, K_d = 40 N s/m, 3.2 kg) turns the EKF's force-equivalent
    # errors into position error. At the start the accelerometer bias is unknown (0.065 m/s^2 per
    # axis, 1 sigma: 0.2 N) and the velocity estimate converges (~5 mm/s: 0.2 N through K_d), so
    # about 0.4 N / 50 N/m = 8 mm; the bound is 2.5 times that. Mocap noise (0.5 mm) is far below.
    result = run_scenario("hover", "mbno", duration=5.0, estimator="ekf", sensors=load_sensor_spec("mocap"), seed=3)
    m = result.metrics
    assert m["pos_err_max_m"] < 0.02, m["pos_err_max_m"]
    assert m["ori_err_geodesic_rms_rad"] < 0.01
    assert m["est_pos_err_max_m"] < 0.005           # 10 times the mocap noise
    assert sum(m["estimator_rejected_samples"].values()) == 0
    assert m["estimator_fused_samples"]["POSITION"] == 500 and m["estimator_fused_samples"]["ATTITUDE"] == 500
    # The log's pose is the plant's truth, the estimate is apart from it (and not equal to it):
    log = result.log
    assert 0 < np.abs(log["position"] - log["est_position"]).max() < 0.005


def test_bad_sensor_samples_are_rejected_counted_and_the_loop_keeps_ticking():
    vehicle = load_vehicle()
    stack, plant = build(vehicle, get_scenario("hover"), estimator="ekf", sensors=load_sensor_spec("mocap"), seed=2)
    sensors = plant.sensors
    injected = {"imu": 0, "nan": 0, "jump": 0}

    def corrupted(tick):
        data = sensors(tick)
        aids = list(data.aids)
        if tick in (200, 201):
            data.imu = ImuSample(tick, data.imu.gyro, np.full(3, np.nan))
            injected["imu"] += 1
        for i, aid in enumerate(aids):
            if aid.kind == AidKind.POSITION and aid.measured_tick in (400, 600):
                aids[i] = dataclasses.replace(aid, value=aid.value + [10.0, 0.0, 0.0])    # a 10 m jump
                injected["jump"] += 1
            if aid.kind == AidKind.ATTITUDE and aid.measured_tick == 700:
                aids[i] = dataclasses.replace(aid, value=np.full((3, 3), np.nan))
                injected["nan"] += 1
        data.aids = tuple(aids)
        return data

    plant.sensors = corrupted
    commands = []
    loop = SimulationLoop(stack, plant, LockstepClock(vehicle.dt), lambda k, out, c: commands.append(out.command.thrust))
    loop.run(1000)
    assert loop.tick == 1000 and injected == {"imu": 2, "nan": 1, "jump": 2}
    u = np.array(commands)
    assert np.all(np.isfinite(u)) and np.all(u >= vehicle.thrust_min - 1e-9) and np.all(u <= vehicle.thrust_max + 1e-9)
    ekf = stack.estimator.ekf
    report = stack.estimator.report()
    assert report.rejected_samples == 5 and report.solution_ok
    assert {r.name: n for r, n in ekf.rejected.items() if n} == {"NON_FINITE": 3, "GATE": 2}
    assert np.linalg.norm(plant.state.position - [0, 0, 3]) < 0.02     # no jump was flown


def test_cli_run_with_ekf_writes_estimation_errors(tmp_path):
    out = tmp_path / "run"
    assert main(["run", "--scenario", "gust", "--duration", "1", "--quiet", "--estimator", "ekf",
                 "--sensors", "gnss", "--wind", "light", "--out", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    for key in ("est_pos_err_rms_m", "est_att_err_rms_rad", "est_gyro_bias_err_final", "est_accel_bias_err_final"):
        assert np.isfinite(metrics[key]), key
    assert metrics["sensors"] == "gnss" and metrics["wind"] == "wind_light"


@pytest.mark.parametrize("args, message", [
    (["--estimator", "kalman"], "unknown estimator 'kalman'"),
    (["--estimator", "ekf", "--sensors", "lidar"], "unknown sensors 'lidar'"),
    (["--wind", "storm"], "unknown wind 'storm'"),
    (["--sensors", "gnss"], "--sensors needs --estimator ekf"),
])
def test_cli_realism_errors_are_one_line_and_exit_2(args, message, capsys):
    assert main(["run", "--quiet", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and message in err and "\n" not in err


def test_cli_sensor_file_without_provenance_exits_2(tmp_path, capsys):
    bad = tmp_path / "sensors.toml"
    bad.write_text("[imu]\nrate_hz = 500.0\n")
    assert main(["run", "--quiet", "--estimator", "ekf", "--sensors", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert "rate_hz" in err and "value, unit, source" in err and "\n" not in err


def test_served_vehicle_with_ekf_publishes_the_estimator_report(tmp_path):
    from mavlink_helpers import free_udp_ports

    from flightstack.messages import EstimatorReport
    from sitl.serve import ServeConfig, SitlServer

    gcs, gcs_local, api, api_local = free_udp_ports(4)
    cfg = ServeConfig(gcs_port=gcs, gcs_local_port=gcs_local, api_port=api, api_local_port=api_local,
                      tlog=str(tmp_path / "sitl.tlog"), estimator="ekf", sensors=load_sensor_spec("gnss"))
    server = SitlServer(load_vehicle(), cfg)
    try:
        assert server.telemetry() is None
        loop = SimulationLoop(server.stack, server.plant, LockstepClock(server.vehicle.dt), server._on_tick)
        outputs = []
        loop.on_tick = lambda k, out, c: (outputs.append(out), server._on_tick(k, out, c))
        loop.run(500)                                 # 1 s disarmed on the ground: GNSS and magnetometer fused
        snap = server.telemetry()
        assert isinstance(snap.estimator, EstimatorReport)
        assert snap.estimator.solution_ok and snap.estimator.rejected_samples == 0
        assert 0 < snap.estimator.position_variance[0] < 0.1 ** 2      # below the GNSS noise: fused
        assert 0 < snap.estimator.test_ratio_position_horizontal < 1.0
        est = outputs[snap.tick].estimate
        np.testing.assert_array_equal(snap.position, est.position)       # the estimate, not the truth
        assert not np.array_equal(snap.position, server.plant.state.position)
    finally:
        server.bridge.stop()
