import numpy as np
import pytest


@pytest.fixture(scope="session")
def anny():
    """The Anny model (builds its cache on first use, ~1-2 min cold)."""
    from meshreg import body

    return body.anny_model()


@pytest.fixture
def rng():
    return np.random.default_rng(0)
