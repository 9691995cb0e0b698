import os

import numpy as np
import pytest

# Keep BLAS single-threaded: the suite runs two pytest workers on two cores.
os.environ.setdefault("OMP_NUM_THREADS", "1")


@pytest.fixture
def rng():
    return np.random.default_rng(20261213)
