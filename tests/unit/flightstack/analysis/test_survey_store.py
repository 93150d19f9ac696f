"""The capability surveys on disk: what the store gives back is the survey computed, its key changes
with what decides the survey, a damaged file is a miss, and a recovery with a filled store computes
nothing at a failure."""

import numpy as np
import pytest

from flightstack.analysis import capability
from flightstack.analysis.capability import ActuatorSet, AttitudeGrid, survey_attitudes
from flightstack.analysis.survey_store import SurveyStore, survey_key
from flightstack.health import recovery as recovery_module
from flightstack.health.recovery import RecoveryAttitudes, failure_sets
from sitl.boot import precompute_recovery_surveys

STEP = 30.0        # a coarse grid: the LPs take a fraction of a second


@pytest.fixture(scope="module")
def grid():
    return AttitudeGrid.make(STEP)


def test_a_stored_survey_is_the_computed_one(vehicle, grid, tmp_path):
    actuators = ActuatorSet.from_vehicle(vehicle, (2,))
    computed = survey_attitudes(actuators, grid, margins=True)
    store = SurveyStore(tmp_path)
    assert store.load(actuators, grid, margins=True) is None and store.misses == 1
    store.save(actuators, computed, margins=True)
    loaded = store.load(actuators, grid, margins=True)
    assert store.hits == 1
    for name in ("thrust_ratio", "feasible", "force_margin", "torque_margin"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(computed, name))
    assert (loaded.fraction, loaded.node_fraction, loaded.min_tilt_deg, loaded.min_tilt_index, loaded.best_index) == \
        (computed.fraction, computed.node_fraction, computed.min_tilt_deg, computed.min_tilt_index, computed.best_index)
    assert list(tmp_path.iterdir()) == [store._path(actuators, grid, True)]      # no temporary file left


def test_the_key_follows_what_decides_the_survey(vehicle):
    one = ActuatorSet.from_vehicle(vehicle, (2,))
    keys = {survey_key(one, 10.0, True), survey_key(ActuatorSet.from_vehicle(vehicle, (3,)), 10.0, True),
            survey_key(one, 15.0, True), survey_key(one, 10.0, False),
            survey_key(ActuatorSet(one.allocation_matrix, one.lower, one.upper * 0.9, one.failed, one.weight), 10.0, True),
            survey_key(ActuatorSet(one.allocation_matrix, one.lower, one.upper, one.failed, one.weight * 1.1), 10.0, True)}
    assert len(keys) == 6
    assert survey_key(one, 10.0, True) == survey_key(ActuatorSet.from_vehicle(vehicle, (2,)), 10.0, True)


def test_a_damaged_file_is_a_miss_and_is_rewritten(vehicle, grid, tmp_path):
    actuators = ActuatorSet.from_vehicle(vehicle, (5,))
    store = SurveyStore(tmp_path)
    path = store._path(actuators, grid, True)
    path.write_bytes(b"not an npz")
    assert store.load(actuators, grid, margins=True) is None
    attitudes = RecoveryAttitudes(vehicle, step_deg=STEP, store=store)
    attitudes.survey((5,))                              # computed, and the file replaced
    assert SurveyStore(tmp_path).load(actuators, grid, margins=True) is not None


def test_with_a_filled_store_the_recovery_computes_nothing(vehicle, tmp_path, monkeypatch):
    computed = precompute_recovery_surveys(vehicle, str(tmp_path), pairs=False)
    assert computed == vehicle.rotor_count
    assert precompute_recovery_surveys(vehicle, str(tmp_path), pairs=False) == 0      # all there now

    def no_lp(*args, **kwargs):
        raise AssertionError("the survey was computed, not loaded")

    monkeypatch.setattr(recovery_module, "survey_attitudes", no_lp)
    monkeypatch.setattr(capability, "survey_attitudes", no_lp)
    attitudes = RecoveryAttitudes(vehicle, store=SurveyStore(tmp_path))
    assert attitudes.preload(failure_sets(vehicle.rotor_count, pairs=False)) == vehicle.rotor_count
    assert attitudes.preload(failure_sets(vehicle.rotor_count, pairs=False)) == 0            # in memory now
    assert attitudes.preload([(0, 1)]) == 0                                                  # not stored: not computed
    for motor in range(vehicle.rotor_count):
        choice = attitudes.choose((motor,), np.eye(3))
        assert choice.failed == (motor,)
