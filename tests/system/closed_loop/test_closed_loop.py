"""The closed loop: hover, the paper scenario with MBNO, determinism, the attitude law."""

import math

import numpy as np
import pytest

from flightstack.model.equations import attitude_torque, so3_exp
from flightstack.setpoint.trajectory import PoseTrajectory
from sitl.metrics import geodesic_angle
from sitl.runner import run_scenario
from sitl.scenarios import Scenario, get_scenario


def _hold(position, attitude, seconds=10.0):
    traj = PoseTrajectory.through([(position, np.zeros(3)), (position, np.zeros(3))], [seconds],
                                  attitude_start=attitude)
    return Scenario("hold", "hold a pose", traj, seconds, np.asarray(position, float), attitude)


def test_hover_holds_position_within_a_millimetre(vehicle):
    result = run_scenario("hover", vehicle=vehicle)
    err = np.linalg.norm(result.log["position"] - result.log["ref_position"], axis=1)
    assert err.max() < 1e-3
    assert result.metrics["ticks"] == 5000


@pytest.mark.parametrize("phi", [[0.0, math.pi / 2, 0.0], [math.pi, 0.0, 0.0], [0.4, -1.1, 2.0]])
def test_omnidirectional_hover_at_any_attitude(vehicle, phi):
    R = so3_exp(np.array(phi))
    result = run_scenario(_hold([0.5, -0.5, 2.0], R, 5.0), vehicle=vehicle)
    err = np.linalg.norm(result.log["position"] - result.log["ref_position"], axis=1)
    assert err.max() < 1e-3
    assert np.max(geodesic_angle(result.log["ref_attitude"], result.log["attitude"])) < 1e-3


def test_recovers_from_an_attitude_and_position_offset(vehicle):
    target = np.array([0.0, 0.0, 3.0])
    # The integrator (K_i = 5, K_p = 50) makes a slow mode of about 4.5 s: give it 20 s.
    scen = _hold(target, np.eye(3), 20.0)
    scen = Scenario(scen.name, scen.description, scen.trajectory, scen.duration,
                    target + np.array([0.2, -0.1, 0.1]), so3_exp(np.array([0.3, 0.0, -0.2])))
    result = run_scenario(scen, vehicle=vehicle)
    log = result.log
    err = np.linalg.norm(log["position"] - target, axis=1)
    assert err[-1] < 5e-3 and err[1500:].max() < 0.03
    assert geodesic_angle(log["ref_attitude"][-1:], log["attitude"][-1:])[0] < 1e-3
    assert np.all(log["u_cmd"] >= vehicle.thrust_min) and np.all(log["u_cmd"] <= vehicle.thrust_max)


def test_attitude_law_restores(vehicle):
    # Rotated +0.1 rad about x relative to the reference, at rest: the torque must push back (-x).
    tau = attitude_torque(so3_exp(np.array([0.1, 0.0, 0.0])), np.zeros(3), np.eye(3), np.zeros(3),
                          np.zeros(3), vehicle.inertia, vehicle.gains.attitude_p, vehicle.gains.attitude_d)
    assert tau[0] < 0 and abs(tau[1]) < 1e-12 and abs(tau[2]) < 1e-12
    # On the reference, the law is pure feedforward: J dw_ref + w x J w.
    w = np.array([0.3, -0.2, 0.5])
    dw = np.array([1.0, 2.0, -1.0])
    R = so3_exp(np.array([0.2, 0.1, -0.3]))
    tau = attitude_torque(R, w, R, w, dw, vehicle.inertia, vehicle.gains.attitude_p, vehicle.gains.attitude_d)
    assert np.allclose(tau, vehicle.inertia @ dw + np.cross(w, vehicle.inertia @ w), atol=1e-12)


@pytest.fixture(scope="module")
def paper_runs(vehicle):
    return run_scenario("paper", "mbno", vehicle=vehicle), run_scenario("paper", "mbno", vehicle=vehicle)


def test_paper_scenario_with_mbno_tracks(paper_runs, vehicle):
    result = paper_runs[0]
    m = result.metrics
    assert m["ticks"] == 30000
    assert m["pos_err_mean_m"] < 0.02
    u = result.log["u_cmd"]
    assert np.all(u >= vehicle.thrust_min) and np.all(u <= vehicle.thrust_max)
    # The wrench requested is the wrench commanded: MBNO only moves along the nullspace.
    made = u @ vehicle.allocation_matrix.T
    ok = result.log["alloc_status"] == 0
    assert ok.all()
    assert np.max(np.abs(made - result.log["wrench_request"])) < 1e-9
    # The vehicle really turns once about y and ends at (1, 1, 2).
    assert np.allclose(result.log["position"][-1], [1.0, 1.0, 2.0], atol=0.02)
    upside_down = result.log["attitude"][15000]
    assert upside_down[2, 2] < -0.99


def test_two_lockstep_runs_give_identical_logs(paper_runs):
    a, b = paper_runs[0].log, paper_runs[1].log
    for key in a:
        if key == "tick_compute_s":
            continue
        assert np.array_equal(a[key], b[key]), key


def test_paper_reference_is_the_paper_maneuver():
    scen = get_scenario("paper")
    ref_mid = scen.trajectory.sample(30.0)
    assert np.allclose(ref_mid.attitude, so3_exp(np.array([0.0, math.pi, 0.0])), atol=1e-12)
    assert np.allclose(scen.trajectory.sample(60.0).position, [1, 1, 2])
    assert np.allclose(scen.trajectory.sample(60.0).attitude, np.eye(3), atol=1e-12)


@pytest.mark.parametrize("phi", [[0.0, 0.0, 0.0], [0.0, math.pi / 2, 0.0], [math.pi, 0.0, 0.0]])
def test_second_vehicle_hovers_at_any_attitude(phi):
    """Nothing is wired to the OmniOcta: the synthetic CubeOcta (geometry form of the vehicle file)."""
    from flightstack.vehicle.params import load_vehicle
    cube = load_vehicle("cube_octo")
    assert cube.name == "CubeOcta" and cube.rotor_count == 8
    result = run_scenario(_hold([0.0, 0.0, 2.0], so3_exp(np.array(phi)), 4.0), vehicle=cube)
    err = np.linalg.norm(result.log["position"] - result.log["ref_position"], axis=1)
    assert err.max() < 1e-3
    assert np.all(result.log["alloc_status"] == 0)
    made = result.log["u_cmd"] @ cube.allocation_matrix.T
    assert np.max(np.abs(made - result.log["wrench_request"])) < 1e-9


def test_second_vehicle_flies_the_paper_maneuver_with_cilqr():
    from flightstack.planning.planner import PlannerSettings
    from flightstack.vehicle.params import load_vehicle
    cube = load_vehicle("cube_octo")
    result = run_scenario("paper", "cilqr", vehicle=cube, duration=4.0, planner=PlannerSettings(max_iterations=2))
    m = result.metrics
    assert m["pos_err_mean_m"] < 0.01 and m["planner_plan_windows"] >= 90      # of 100 windows
    u = result.log["u_cmd"]
    assert np.all(u >= cube.thrust_min) and np.all(u <= cube.thrust_max)
