"""Model mismatch: the plant flies a perturbed truth vehicle, the flight stack keeps the nominal one.

Independent answers: Newton's law with numpy, the moment-transfer theorem, scipy's rotations."""

import json
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from flightstack.vehicle.params import load_vehicle
from sitl.mismatch import FIELDS, MismatchError, load_mismatch, parse_mismatch, realize
from sitl.runner import build, run_scenario
from sitl.scenarios import get_scenario


def _specific_force(plant, command) -> np.ndarray:
    """(v+ - v) / dt + g e3: the non-gravity acceleration of one step, world frame."""
    v0 = plant.state.velocity.copy()
    plant.step(command)
    return (plant.state.velocity - v0) / plant.vehicle.dt + np.array([0.0, 0.0, plant.vehicle.gravity])


def test_heavier_truth_accelerates_less_by_the_mass_ratio_and_the_stack_keeps_the_nominal(vehicle):
    nominal_copy = load_vehicle()
    truth = realize(load_mismatch("mass = 0.1"), vehicle, seed=0).truth
    scenario = get_scenario("hover")
    stack, plant = build(vehicle, scenario, truth=truth)
    _, nominal_plant = build(vehicle, scenario)
    assert stack.vehicle is vehicle and plant.vehicle is truth
    assert vehicle.mass == nominal_copy.mass == 3.2
    np.testing.assert_array_equal(vehicle.allocation_matrix, nominal_copy.allocation_matrix)
    assert truth.mass == pytest.approx(3.52, rel=1e-15)

    # The same motor thrusts (held: the command equals the motor state, so the motor step keeps them).
    thrust = 1.3 * plant.state.motor_thrust
    plant.state.motor_thrust = thrust.copy()
    nominal_plant.state.motor_thrust = thrust.copy()
    a_truth = _specific_force(plant, thrust)
    a_nominal = _specific_force(nominal_plant, thrust)
    newton = plant.state.attitude @ (vehicle.allocation_matrix[:3] @ thrust) / vehicle.mass
    np.testing.assert_allclose(a_nominal, newton, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(a_truth, newton / 1.1, rtol=1e-9, atol=1e-12)
    assert a_nominal[2] / a_truth[2] == pytest.approx(1.1, rel=1e-12)
    assert a_truth[2] < a_nominal[2]


def test_com_offset_shifts_the_moments_by_the_transfer_theorem(vehicle, rng):
    c = np.array([0.01, -0.02, 0.005])
    truth = realize(parse_mismatch({"com_offset": c.tolist()}), vehicle, seed=3).truth
    u = rng.uniform(0.0, 20.0, vehicle.rotor_count)
    force = vehicle.allocation_matrix[:3] @ u
    moment_nominal = vehicle.allocation_matrix[3:] @ u
    np.testing.assert_allclose(truth.allocation_matrix[:3] @ u, force, atol=1e-12)
    # Moment about the new centre c of the same forces: tau_c = tau_0 - c x F.
    np.testing.assert_allclose(truth.allocation_matrix[3:] @ u, moment_nominal - np.cross(c, force), atol=1e-10)


def test_zero_geometry_errors_rebuild_the_nominal_matrix(vehicle):
    truth = realize(parse_mismatch({"rotor_direction": 0.0, "rotor_position": 0.0}), vehicle, seed=0).truth
    np.testing.assert_allclose(truth.allocation_matrix, vehicle.allocation_matrix, atol=1e-12)


def test_rotor_direction_error_is_the_drawn_rotation_of_each_axis(vehicle):
    mismatch = realize(parse_mismatch({"rotor_direction": {"normal": 0.05}}), vehicle, seed=7)
    tilts = np.array(mismatch.realized["rotor_direction"])
    expected = Rotation.from_rotvec(tilts).apply(vehicle.allocation_matrix[:3].T)
    np.testing.assert_allclose(mismatch.truth.allocation_matrix[:3].T, expected, atol=1e-12)
    assert np.all(np.abs(tilts) > 0)


def test_thrust_gain_scales_each_motor_column(vehicle):
    gains = np.linspace(-0.05, 0.05, vehicle.rotor_count)
    truth = realize(parse_mismatch({"thrust_gain": gains.tolist()}), vehicle, seed=0).truth
    np.testing.assert_allclose(truth.allocation_matrix, vehicle.allocation_matrix * (1.0 + gains), rtol=1e-15)


def test_inertia_and_motor_time_constants(vehicle):
    mismatch = realize(parse_mismatch({"inertia": [0.1, -0.1, 0.05], "tau_rise": 0.2, "tau_fall": -0.2}),
                       vehicle, seed=0)
    t = mismatch.truth
    np.testing.assert_allclose(np.diag(t.inertia), np.diag(vehicle.inertia) * [1.1, 0.9, 1.05], rtol=1e-14)
    np.testing.assert_allclose(t.inertia_inv @ t.inertia, np.eye(3), atol=1e-12)
    assert t.tau_rise == pytest.approx(0.18) and t.tau_fall == pytest.approx(0.0168)
    assert t.motor_alphas()[1] == pytest.approx(vehicle.dt / 0.0168)


def test_draws_are_seeded_and_each_field_has_its_own_stream(vehicle):
    spec = parse_mismatch({"mass": {"uniform": [-0.1, 0.1]}, "thrust_gain": {"uniform": [-0.05, 0.05]}})
    a, b, c = (realize(spec, vehicle, s) for s in (5, 5, 6))
    assert a.realized == b.realized and a.realized != c.realized
    assert -0.1 <= a.realized["mass"] <= 0.1 and np.all(np.abs(a.realized["thrust_gain"]) <= 0.05)
    # Adding a field does not change another field's draw (the paired design relies on it).
    more = realize(parse_mismatch({"mass": {"uniform": [-0.1, 0.1]}, "inertia": {"normal": 0.1}}), vehicle, 5)
    assert more.realized["mass"] == a.realized["mass"]


@pytest.mark.parametrize("data, field", [
    ({"mas": 0.1}, "mismatch.mas"),
    ({"mass": -1.0}, "mismatch.mass"),
    ({"mass": {"uniform": [0.2, 0.1]}}, "mismatch.mass.uniform"),
    ({"inertia": {"normal": -0.1}}, "mismatch.inertia.normal"),
    ({"tau_fall": {"triangle": 0.1}}, "mismatch.tau_fall"),
    ({"com_offset": [0.1, 0.2]}, "mismatch.com_offset"),
    ({"thrust_gain": "big"}, "mismatch.thrust_gain"),
    ({"rotor_position": float("nan")}, "mismatch.rotor_position"),
])
def test_bad_spec_names_the_field(data, field):
    with pytest.raises(MismatchError) as err:
        parse_mismatch(data)
    assert str(err.value).startswith(field + ":")


@pytest.mark.parametrize("data, field", [
    ({"tau_fall": -0.95}, "mismatch.tau_fall"),            # 1.05 ms < dt: the Euler step would be unstable
    ({"thrust_gain": [0.0] * 7 + [-0.99]}, None),          # valid: gain 0.01
    ({"mass": {"normal": [-5.0, 0.0]}}, "mismatch.mass"),  # a normal draw that leaves the mass <= 0
])
def test_a_realization_that_is_not_a_vehicle_is_rejected(vehicle, data, field):
    spec = parse_mismatch(data)
    if field is None:
        realize(spec, vehicle, 0)
        return
    with pytest.raises(MismatchError) as err:
        realize(spec, vehicle, 0)
    assert str(err.value).startswith(field + ":")


def test_run_records_spec_seed_and_realization_in_metrics_json(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "sitl", "run", "--scenario", "hover", "--duration", "0.2", "--quiet",
         "--mismatch", "mass = {uniform = [-0.1, 0.1]}, com_offset = [0.01, 0, 0]", "--seed", "4",
         "--out", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    record = json.loads((tmp_path / "metrics.json").read_text())["mismatch"]
    assert record["seed"] == 4
    assert record["spec"] == {"mass": {"uniform": [-0.1, 0.1]}, "com_offset": [0.01, 0.0, 0.0]}
    d = record["realized"]["mass"]
    assert -0.1 <= d <= 0.1 and record["truth"]["mass_kg"] == pytest.approx(3.2 * (1 + d))


def test_cli_bad_mismatch_exits_2_naming_the_field():
    proc = subprocess.run([sys.executable, "-m", "sitl", "run", "--mismatch", "tau_rize = 0.1"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [proc.stderr.strip()]
    assert "mismatch.tau_rize" in proc.stderr and all(f in proc.stderr for f in FIELDS)


def test_run_scenario_plant_flies_the_truth(vehicle):
    mismatch = realize(load_mismatch("mass = 0.1"), vehicle, 0)
    result = run_scenario("hover", vehicle=vehicle, duration=0.2, mismatch=mismatch)
    assert result.plant.vehicle.mass == pytest.approx(3.52) and result.flight_stack.vehicle.mass == 3.2
    # Heavier than the stack thinks: it sinks below the hover reference at first.
    assert result.log["position"][-1, 2] < 3.0
