import logging
import os

# under pytest-xdist (`make test`: two workers) each worker gets one BLAS/OpenMP thread, set
# before numpy loads its BLAS, so the workers share the cores without oversubscribing them
if "PYTEST_XDIST_WORKER" in os.environ:
    for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, "1")

import pytest  # noqa: E402


logging.getLogger().setLevel(logging.WARNING)


def fit_order(h, err):
    """Slope of log(err) against log(h) by least squares."""
    import numpy as np
    return float(np.polyfit(np.log(h), np.log(err), 1)[0])


@pytest.fixture(scope="session")
def order():
    return fit_order
