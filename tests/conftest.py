import numpy as np
import pytest

from flightstack.vehicle.params import load_vehicle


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
