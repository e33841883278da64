"""Elastic convolution (E): exact coefficients, FFT = direct sum, Hertz order."""
import numpy as np
import pytest
from scipy import integrate

from fem_slip.analytic import hertz_deflection, hertz_load
from fem_slip.model.elastic import ElasticOperator, SymmetricElasticOperator, influence_kernel


@pytest.mark.parametrize("m, n", [(0, 0), (1, 0), (2, 3), (4, -1)])
def test_influence_coefficient_equals_quadrature(m, n):
    h = 0.1
    k = influence_kernel(5, 5, h)[m + 4, n + 4]

    def f(t, s):
        return (1 - abs(s) / h) * (1 - abs(t) / h) / np.hypot(m * h - s, n * h - t)
    ref = sum(integrate.dblquad(f, a, b, c, d, epsabs=1e-13)[0]
              for a, b in ((-h, 0), (0, h)) for c, d in ((-h, 0), (0, h)))
    assert abs(k - ref) < 1e-10 * abs(ref), (k, ref)


def test_fft_matches_direct_summation():
    rng = np.random.default_rng(1)
    op = ElasticOperator(9, 7, 0.3)
    q = rng.standard_normal((9, 7))
    ref = op.direct(q)
    err = np.abs(op.apply(q) - ref).max() / np.abs(ref).max()
    assert err < 1e-13, f"FFT vs direct summation: relative error {err:.2e}"
    assert np.abs(op.dense() @ q.ravel() - ref.ravel()).max() < 1e-13 * np.abs(ref).max()


def test_half_grid_operator_matches_full_grid():
    rng = np.random.default_rng(2)
    half = SymmetricElasticOperator(9, 5, 0.25)
    qh = rng.standard_normal((9, 5))
    full = half.full.direct(half.mirror(qh))[:, 4:]
    assert np.abs(half.apply(qh) - full).max() < 1e-13 * np.abs(full).max()
    assert np.abs(half.dense() @ qh.ravel() - full.ravel()).max() < 1e-13 * np.abs(full).max()


def _hertz_error(n):
    L = 2.0
    h = L / n
    op = SymmetricElasticOperator(2 * n + 1, n + 1, h)
    x = -L + h * np.arange(2 * n + 1)
    y = h * np.arange(n + 1)
    X, Y = np.meshgrid(x, y, indexing="ij")
    rho = np.hypot(X, Y)
    u = op.apply(hertz_load(rho))
    e = np.abs(u - hertz_deflection(rho))
    return h, e.max(), np.sqrt(np.mean(e[rho <= 1] ** 2))


def test_hertz_deflection_converges(order):
    """λP = (2/π²) sqrt(1 − ρ²) gives U_Z = 1 − ρ²/2 inside (docs/formulation.md §3,
    Johnson 1985 §4.2). The load has a square-root edge: measured orders are
    ≈ 1.4 in the max norm (the edge) and ≈ 1.9 in the RMS inside the contact."""
    rows = np.array([_hertz_error(n) for n in (16, 32, 64, 128)])
    p_max, p_rms = order(rows[:, 0], rows[:, 1]), order(rows[:, 0], rows[:, 2])
    assert rows[-1, 1] < 8e-4, f"max Hertz error {rows[-1, 1]:.2e} at h={rows[-1, 0]}"
    assert p_max > 1.25, f"max-norm order {p_max:.2f} (expected ≈ 1.4)"
    assert p_rms > 1.7, f"RMS order inside the contact {p_rms:.2f} (expected ≈ 1.9)"


@pytest.mark.parametrize("Op", [ElasticOperator, SymmetricElasticOperator])
def test_near_field_is_the_window_of_the_dense_matrix(Op):
    """K_near(w) holds exactly the dense entries between nodes ≤ w steps apart."""
    op = Op(9, 6, 0.3)
    K, w = op.dense(), 2
    i, j = np.divmod(np.arange(9 * 6), 6)
    window = (np.abs(i[:, None] - i[None, :]) <= w) & (np.abs(j[:, None] - j[None, :]) <= w)
    near = op.near(w).toarray()
    assert np.array_equal(near[window], K[window]), "near-field entries differ from the dense matrix"
    assert not near[~window].any(), "entries outside the window"
