import logging

import pytest

logging.getLogger().setLevel(logging.WARNING)


def fit_order(h, err):
    """Slope of log(err) against log(h) by least squares."""
    import numpy as np
    return float(np.polyfit(np.log(h), np.log(err), 1)[0])


@pytest.fixture(scope="session")
def order():
    return fit_order
