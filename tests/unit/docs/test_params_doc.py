"""Parameters are declared once (flightstack/params/): the served table, docs/parameters.md and the
list in docs/clients.md are made from the declarations and must say what a ground station reads."""

import sys
from repo import REPO

ROOT = REPO
sys.path.insert(0, str(ROOT / "tools"))


def _server():
    from flightstack.vehicle.params import load_vehicle
    from sitl.serve import ServeConfig, SitlServer
    server = SitlServer(load_vehicle(), ServeConfig(gcs_port=0, gcs_local_port=0, api_port=0, api_local_port=0))
    server.bridge.stop()
    return server


def test_parameter_reference_matches_the_served_table():
    import gen_params
    assert (ROOT / "docs" / "parameters.md").read_text() == gen_params.render(), \
        "docs/parameters.md is out of date: run python tools/gen_params.py"


def test_readme_list_matches_the_declarations():
    import gen_params
    text = (ROOT / "docs" / "clients.md").read_text()
    assert text == gen_params.readme_with_list(text), \
        "docs/clients.md's parameter list is out of date: run python tools/gen_params.py"


def test_every_served_parameter_is_documented_with_range_and_description():
    import gen_params
    text = gen_params.render()
    server = _server()
    for name in server.params.names():
        p = server.params.get(name)
        assert f"| `{name}` |" in text
        assert p.minimum <= p.value <= p.maximum, name        # defaults inside their own ranges
        assert p.description, name


def test_the_served_table_is_the_declarations():
    """Same names in the same order, with the declared type, range, unit and description; a declared
    default is the served value. A parameter added with ParamTable.add but not declared fails here:
    declare it in flightstack/params/."""
    from flightstack.params import DECLARATIONS
    server = _server()
    assert server.params.names() == [d.name for d in DECLARATIONS]
    for d in DECLARATIONS:
        p = server.params.get(d.name)
        assert (p.type, p.unit, p.description) == (int(d.type), d.unit, d.description), d.name
        if p.apply is not None:
            assert (p.minimum, p.maximum) == (d.minimum, d.maximum), d.name
        if d.default is not None:
            assert p.value == d.default, d.name


def test_the_runtime_defaults_are_the_declared_ones():
    """The dataclasses that hold the values start at the declared defaults (PX4's names and values
    kept: a few spot checks against the numbers the project had before the declarations)."""
    from flightstack.navigation import CommanderParams
    from flightstack.params import default
    from flightstack.planning.planner import PlannerSettings
    from flightstack.planning.rhno import ModelOptions
    from flightstack.setpoint.shaper import ShaperLimits
    cp, sh = CommanderParams(), ShaperLimits()
    assert (cp.takeoff_altitude, cp.offboard_loss_timeout, cp.max_distance) == (2.5, 1.0, 100.0)
    assert (cp.datalink_loss_timeout, cp.datalink_loss_action) == (default("COM_DL_LOSS_T"), 0)
    assert (sh.jerk_max, sh.rate_jerk_max) == (4.0, 8.0) and PlannerSettings().max_iterations == 3
    assert ModelOptions().thrust_margin == default("RHNO_THR_MARGIN") == 0.5


def test_a_bad_declaration_is_refused():
    import pytest
    from flightstack.params import ParamDecl, ParamType
    with pytest.raises(ValueError, match="longer than 16"):
        ParamDecl("A_VERY_LONG_PARAM_NAME", ParamType.REAL32, 1.0, 0.0, 2.0, "", "x")
    with pytest.raises(ValueError, match="outside"):
        ParamDecl("X_Y", ParamType.REAL32, 3.0, 0.0, 2.0, "", "x")
    with pytest.raises(ValueError, match="where it comes from"):
        ParamDecl("X_Y", ParamType.REAL32, None, 0.0, 2.0, "", "x")


def test_land_detector_thresholds_are_parameters_that_reach_the_detector():
    import pytest
    from mavlink_bridge.params import ParamError
    server = _server()
    server.params.set("LNDMC_GND_HGT", 0.05)
    detector = server.commander.land_detector
    assert detector.params.max_ground_height == 0.05
    assert detector.on_ground(0.045, 0.0) and not detector.on_ground(0.055, 0.0)
    with pytest.raises(ParamError, match="must stay above"):
        server.params.set("LNDMC_TKO_HGT", 0.04)                 # no hysteresis left: refused
    assert server.params.get("LNDMC_TKO_HGT").value == 0.1 and detector.params.takeoff_height == 0.1


def test_ca_allocator_values_follow_the_allocator_registry():
    """CA_ALLOCATOR's declared range and description name the registry's allocators in its order."""
    from flightstack.allocation import ALLOCATOR_NAMES
    from flightstack.params import DECLARATIONS
    decl = next(d for d in DECLARATIONS if d.name == "CA_ALLOCATOR")
    assert (decl.minimum, decl.maximum) == (0, len(ALLOCATOR_NAMES) - 1)
    assert ", ".join(f"{i} {name}" for i, name in enumerate(ALLOCATOR_NAMES)) in decl.description
