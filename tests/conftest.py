from pathlib import Path

import numpy as np
import pytest

from flightstack.vehicle.params import load_vehicle


@pytest.fixture(scope="session", autouse=True)
def survey_store(tmp_path_factory):
    """The recovery's capability surveys (flightstack.analysis.survey_store) go to a directory of the
    session, not the user's cache: served vehicles' boot children fill it as they run."""
    import os
    path = tmp_path_factory.mktemp("omniocta-cache")
    previous = os.environ.get("OMNIOCTA_CACHE_DIR")
    os.environ["OMNIOCTA_CACHE_DIR"] = str(path)
    yield path
    if previous is None:
        os.environ.pop("OMNIOCTA_CACHE_DIR", None)
    else:
        os.environ["OMNIOCTA_CACHE_DIR"] = previous


@pytest.fixture(scope="session")
def vehicle():
    return load_vehicle()


@pytest.fixture
def sitl(tmp_path):
    """A served vehicle (in-process SITL, free ports) and a pymavlink ground station targeting it."""
    from mavlink_helpers import start_sitl, wait
    server, gcs = start_sitl(tmp_path)
    wait(gcs, "HEARTBEAT")
    gcs.target_system, gcs.target_component = 1, 1
    yield server, gcs
    server.stop()
    gcs.close()


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


SYSTEM_TESTS = Path(__file__).resolve().parent / "system"


def pytest_collection_modifyitems(config, items):
    """Everything under tests/system/ is a system test (marked by where it lives, not by hand)."""
    for item in items:
        if SYSTEM_TESTS in Path(str(item.fspath)).resolve().parents:
            item.add_marker(pytest.mark.system)
