"""docs/parameters.md is generated from the served parameter table: it must say what a ground
station reads (names, types, defaults, ranges, units, descriptions)."""

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))


def test_parameter_reference_matches_the_served_table():
    import gen_params
    assert (ROOT / "docs" / "parameters.md").read_text() == gen_params.render(), \
        "docs/parameters.md is out of date: run python tools/gen_params.py"


def test_every_served_parameter_is_documented_with_range_and_description():
    import gen_params
    text = gen_params.render()
    from flightstack.vehicle import load_vehicle
    from sitl.serve import ServeConfig, SitlServer
    server = SitlServer(load_vehicle(), ServeConfig(gcs_port=0, gcs_local_port=0, api_port=0, api_local_port=0))
    try:
        for name in server.params.names():
            p = server.params.get(name)
            assert f"| `{name}` |" in text
            assert p.minimum <= p.value <= p.maximum, name        # defaults inside their own ranges
            assert p.description, name
    finally:
        server.bridge.stop()
