import numpy as np
import pytest

from echomark import FrontEnd
from echomark.sensor import Call


@pytest.fixture(scope="session")
def call():
    return Call.default(450e3)


@pytest.fixture(scope="session")
def call_rms(call):
    return float(np.sqrt(np.mean(call.samples**2)))


@pytest.fixture(scope="session")
def fe2d():
    return FrontEnd(grid="2d:181")


@pytest.fixture(scope="session")
def fe3d():
    return FrontEnd(grid="3d:2000")
