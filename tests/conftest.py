import numpy as np
import pytest

from flightstack.vehicle import load_vehicle


@pytest.fixture(scope="session")
def vehicle():
    return load_vehicle()


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
