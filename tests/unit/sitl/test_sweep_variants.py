"""Campaign variants (sitl.sweep.variants): parsing names the bad field, the options reach run_scenario's
arguments, and a campaign without variants keeps its run keys (older stores resume)."""

import hashlib
import json
from dataclasses import asdict

import pytest

from flightstack.estimation.thrust_gain import ThrustGainMode
from flightstack.planning.planner import PlannerSettings
from flightstack.health.failures import DetectionMode
from flightstack.vehicle.params import load_vehicle
from sitl.failures import FailureEvent
from sitl.sensors import load_sensor_spec
from sitl.sweep import SweepConfigError, parse_sweep
from sitl.sweep.variants import DEFAULT_VARIANT, apply_variant, parse_variants

BASE = {"sweep": {"scenarios": ["hover"], "allocators": ["mbno", "cilqr"], "seeds": [0, 1]}}


def _with_variants(variants: dict) -> dict:
    return {**BASE, "variants": variants}


def test_no_variants_is_one_default_variant_with_the_keys_of_before():
    config = parse_sweep(BASE)
    assert list(config.variants) == [DEFAULT_VARIANT]
    for run in config.runs:
        legacy = asdict(run)
        for name in ("index", "variant", "options"):
            del legacy[name]
        assert run.key == hashlib.sha256(json.dumps(legacy, sort_keys=True).encode()).hexdigest()[:16]


def test_variants_multiply_the_grid_and_pair_the_seeds():
    config = parse_sweep(_with_variants({"on": {"thrust_gain": "allocate"}, "off": {"thrust_gain": "off"}}))
    assert [(r.variant, r.seed, r.allocator) for r in config.runs] == [
        (v, s, a) for v in ("on", "off") for s in (0, 1) for a in ("mbno", "cilqr")]
    assert len({r.key for r in config.runs}) == len(config.runs)
    assert config.runs[0].options == {"thrust_gain": "allocate"}


@pytest.mark.parametrize("variants, field", [
    ({"on": {"thrust_gain": "maybe"}}, "variants.on.thrust_gain"),
    ({"on": {"thrust_gian": "off"}}, "variants.on.thrust_gian"),
    ({"w": {"leak_weight": -1}}, "variants.w.leak_weight"),
    ({"w": {"leak_weight": float("nan")}}, "variants.w.leak_weight"),
    ({"e": {"estimator": "kalman"}}, "variants.e.estimator"),
    ({"e": {"estimator": "ekf", "sensors": "no_such_preset"}}, "variants.e.sensors"),
    ({"e": {"sensors": "mocap"}}, "variants.e.sensors"),
    ({"e": 3}, "variants.e"),
    ({"f": {"fail_motor": "3@5"}}, "variants.f.fail_motor"),
    ({"f": {"fail_motor": ["3@5", "0@5"]}}, "variants.f.fail_motor[1]"),
    ({"f": {"failure_detection": "guess"}}, "variants.f.failure_detection"),
    ({"f": {"recovery": True}}, "variants.f.recovery"),
    ({}, "variants"),
])
def test_a_bad_variant_is_named(variants, field):
    with pytest.raises(SweepConfigError) as err:
        parse_sweep(_with_variants(variants))
    assert str(err.value).startswith(field + ":"), str(err.value)


def test_options_reach_run_scenarios_arguments():
    planner = PlannerSettings(seed=3)
    options = parse_variants({"v": {"thrust_gain": "log-only", "leak_weight": 1e-3, "estimator": "ekf",
                                    "sensors": "mocap"}})["v"]
    kwargs = apply_variant(options, {"planner": planner, "seed": 3})
    assert kwargs["thrust_gain"].mode == ThrustGainMode.LOG_ONLY
    assert kwargs["planner"].model.leak_weight == 1e-3 and kwargs["planner"].seed == 3
    assert kwargs["estimator"] == "ekf" and repr(kwargs["sensors"]) == repr(load_sensor_spec("mocap"))
    assert planner.model.leak_weight == 0.0, "the caller's settings are not modified"
    assert apply_variant({}, {"planner": planner}) == {"planner": planner}


def test_failure_options_reach_run_scenarios_arguments():
    vehicle = load_vehicle()
    options = parse_variants({"v": {"fail_motor": ["3@5", "7@5.5"], "failure_detection": "residual",
                                    "recovery": "off", "failure_gains": "on", "maneuvers": "off"}})["v"]
    kwargs = apply_variant(options, {"vehicle": vehicle})
    assert kwargs["fail_motor"] == [FailureEvent(2, 5.0), FailureEvent(6, 5.5)]
    assert kwargs["failure"].mode == DetectionMode.RESIDUAL and kwargs["recovery"].enabled is False
    # each against its default (FD_REC_GAINS 0, FD_REC_MAN 1): all three land in one RecoverySettings
    assert kwargs["recovery"].failure_gains is True and kwargs["recovery"].maneuvers is False
    gains_only = apply_variant(parse_variants({"v": {"failure_gains": "on"}})["v"], {"vehicle": vehicle})
    assert gains_only["recovery"].enabled is True and gains_only["recovery"].failure_gains is True
    assert gains_only["recovery"].maneuvers is True
    with pytest.raises(ValueError, match="motor must be in 1..8"):
        apply_variant(parse_variants({"v": {"fail_motor": ["9@5"]}})["v"], {"vehicle": vehicle})


def test_a_campaign_may_name_the_failure_metrics():
    config = parse_sweep({**BASE, "sweep": {**BASE["sweep"], "metrics": [
        "pos_err_after_failure_max_m", "min_altitude_after_failure_m", "touchdown_speed_mps", "emergency_t_s",
        "thrust_gain_error_final"]}})
    assert "touchdown_speed_mps" in config.metrics
