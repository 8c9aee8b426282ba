import math
import os

import numpy as np
import pytest

os.environ.setdefault("NUMBA_NUM_THREADS", "2")
# every Ray instance a test starts stays on 127.0.0.1 and reports nothing (SPEC.md section 10)
os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
os.environ["RAY_USAGE_STATS_ENABLED"] = "0"


@pytest.fixture(scope="session")
def gait1():
    """Stable period-one gait of controller 1 on -2 deg."""
    from metastable.dynamics.gait import find_gait

    return find_gait(1, math.radians(-2.0))


@pytest.fixture(scope="session")
def gait2():
    """Stable period-one gait of controller 2 on +2 deg."""
    from metastable.dynamics.gait import find_gait

    return find_gait(2, math.radians(2.0))


def pytest_configure(config):
    np.set_printoptions(precision=5, suppress=True)
