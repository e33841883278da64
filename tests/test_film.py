"""Reynolds film (R): manufactured solution and its convergence order."""
import numpy as np
import scipy.sparse.linalg as spla

from fem_slip.model.film import FilmProblem
from fem_slip.model.grid import FilmGrid


def _manufactured(X, Y):
    """H, exact P (even in Y) and the source V = ∇·(H³∇P) + ∂H/∂X."""
    H = 1.5 + 0.3 * np.sin(X) + 0.2 * Y**2
    Hx, Hy = 0.3 * np.cos(X), 0.4 * Y
    P = np.sin(1.3 * X) * np.cos(0.9 * Y) + 0.2 * X
    Px = 1.3 * np.cos(1.3 * X) * np.cos(0.9 * Y) + 0.2
    Py = -0.9 * np.sin(1.3 * X) * np.sin(0.9 * Y)
    lap = -(1.3**2 + 0.9**2) * np.sin(1.3 * X) * np.cos(0.9 * Y)
    V = 3 * H**2 * (Hx * Px + Hy * Py) + H**3 * lap + Hx
    return H, P, V


def _solve_mms(n, symmetric=True):
    g = FilmGrid(2.0, n, symmetric=symmetric)
    H, Pe, V = _manufactured(*g.XY)
    film = FilmProblem(g)
    P = np.where(g.boundary.reshape(g.shape), Pe, 0.0).ravel()
    film.set_fields(P, H, V)
    f = g.free
    # F is affine in P: one Newton step from the boundary-data guess is exact
    P[f] -= spla.spsolve(film.jacobian_P()[f][:, f].tocsc(), film.residual()[f])
    return g, P.reshape(g.shape), Pe


def test_film_mms_second_order(order):
    hs, errs = [], []
    for n in (8, 16, 32, 64):
        g, P, Pe = _solve_mms(n)
        hs.append(g.h)
        errs.append(np.abs(P - Pe).max())
    p = order(hs, errs)
    assert 1.9 < p < 2.1, f"Q1 film max-norm order {p:.3f}, errors {errs}"
    assert errs[-1] < 2e-4, f"error {errs[-1]:.2e} at h={hs[-1]}"


def test_half_grid_equals_full_grid():
    gh, Ph, _ = _solve_mms(16, symmetric=True)
    gf, Pf, _ = _solve_mms(16, symmetric=False)
    assert np.abs(Pf[:, 16:] - Ph).max() < 1e-11
    assert np.abs(Pf - Pf[:, ::-1]).max() < 1e-11


def test_jacobian_H_matches_finite_difference():
    g = FilmGrid(2.0, 8)
    H, P, V = _manufactured(*g.XY)
    film = FilmProblem(g)
    film.set_fields(P, H, V)
    B = film.jacobian_H()
    dH = np.random.default_rng(0).standard_normal(g.size)
    eps = 1e-6
    film.set_fields(P, H.ravel() + eps * dH, V)
    rp = film.residual()
    film.set_fields(P, H.ravel() - eps * dH, V)
    rm = film.residual()
    fd = (rp - rm) / (2 * eps)
    assert np.abs(B @ dH - fd).max() < 1e-7 * np.abs(fd).max()


def test_incomplete_lu_is_exact_without_fill_and_converges_with_levels():
    """``sparse_ilu`` (PETSc's ILU(k), the matrix's order): exact where elimination makes no fill
    (a tridiagonal matrix, ILU(0)); on the 5-point Laplacian of a 40 × 40 grid its error
    ‖I − M⁻¹A‖ falls with the level of fill, and the full level (the bandwidth) is the LU."""
    import scipy.sparse as sp
    from fem_slip.model.film import sparse_ilu
    rng = np.random.default_rng(0)
    n = 200
    T = sp.diags([rng.uniform(-1, 0, n - 1), rng.uniform(3, 4, n), rng.uniform(-1, 0, n - 1)], [-1, 0, 1], format="csr")
    b = rng.standard_normal(n)
    x = sparse_ilu(T, 0).solve(b)
    assert np.abs(T @ x - b).max() < 1e-12 * np.abs(b).max(), "ILU(0) of a tridiagonal matrix is its LU"
    m = 40
    L1 = sp.diags([-1, 2, -1], [-1, 0, 1], shape=(m, m))
    A = (sp.kron(L1, sp.identity(m)) + sp.kron(sp.identity(m), L1)).tocsr()
    b = rng.standard_normal(m * m)
    err = [np.linalg.norm(A @ sparse_ilu(A, k).solve(b) - b) / np.linalg.norm(b) for k in (0, 1, 3, m)]
    assert err[0] > err[1] > err[2] > 1e-3, f"residuals of one ILU(k) solve, k = 0, 1, 3: {err[:3]}"
    assert err[3] < 1e-12, f"ILU({m}) of a bandwidth-{m} matrix is its LU: residual {err[3]:.1e}"


def test_incomplete_lu_adds_duplicates_and_refuses_a_missing_diagonal():
    """A CSR matrix with a duplicate entry means their sum (PETSc would keep one); a row without a
    stored diagonal is a structural zero pivot: a RuntimeError (``TwoLevel`` then factorises
    exactly), not a silent wrong factor."""
    import pytest
    import scipy.sparse as sp
    from fem_slip.model.film import sparse_ilu
    dup = sp.csr_matrix((np.array([1.0, 1.0, 1.0]), np.array([0, 0, 1]), np.array([0, 2, 3])), shape=(2, 2))
    x = sparse_ilu(dup, 0).solve(np.array([1.0, 1.0]))
    assert np.allclose(x, [0.5, 1.0], rtol=0, atol=1e-14), f"diag(1 + 1, 1) x = 1 gives {x}"
    hole = sp.csr_matrix(np.array([[0.0, 1.0], [1.0, 1.0]]))       # (0, 0) not stored
    with pytest.raises(RuntimeError):
        sparse_ilu(hole, 0)
