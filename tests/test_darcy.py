"""Pore flow (P): consistent base flux against the point-source solution,
FEM vs BEM maps, and the coupled permeable state."""
import numpy as np
import pytest
import scipy.sparse.linalg as spla
import ufl
from dolfinx import fem

from fem_slip import _dolfinx as dfx
from fem_slip.analytic import point_source_flux, point_source_pressure
from fem_slip.darcy import DarcyBEM, DarcyFEM
from fem_slip.grid import FilmGrid
from fem_slip.meshes import BASE, CapMeshSpec, read_cap_mesh


def _point_source_flux_error(h, degree, a=2.0):
    """Consistent flux of p = 1/|x + a e_z| with exact Dirichlet data on base and
    far boundary: RMS error of −∂p/∂z over ρ < 1 (base mass solve for point values)."""
    spec = CapMeshSpec(radius=3.0, h_fine=h, r_fine=1.5, h_far=2 * h, grading=1.5)
    d = DarcyFEM(FilmGrid(3.0, 4), spec, degree=degree, far_bc="dirichlet", reduce=False)
    xyz = d.space.tabulate_dof_coordinates()
    pf = point_source_pressure(xyz[d.fixed, 0], xyz[d.fixed, 1], xyz[d.fixed, 2], a)
    R = d.consistent_flux(pf[:, None])[:, 0]
    _, _, facets = read_cap_mesh(spec)
    u, v = ufl.TrialFunction(d.space), ufl.TestFunction(d.space)
    ds = ufl.Measure("ds", domain=d.mesh, subdomain_data=facets)
    Mb = dfx.assemble_csr(fem.form(u * v * ds(BASE)))[d.base][:, d.base]
    flux = spla.spsolve(Mb.tocsc(), R)        # ∂p/∂n = −∂p/∂z on the base
    xb = xyz[d.base]
    m = xb[:, 0] ** 2 + xb[:, 1] ** 2 < 1.0
    err = flux[m] - point_source_flux(xb[m, 0], xb[m, 1], a)
    # weak (load-vector) error: ∫ ∂p/∂n w ds for w = exp(−ρ²), the quantity the film uses
    w = np.exp(-(xb[:, 0] ** 2 + xb[:, 1] ** 2))
    weak_exact = _weak_reference(a)
    return np.sqrt(np.mean(err**2)), abs(R @ w - weak_exact)


def _weak_reference(a):
    """∫_{y>0 half plane} a/(ρ²+a²)^{3/2} exp(−ρ²) dA = π ∫ ρ a/(ρ²+a²)^{3/2} e^{−ρ²} dρ."""
    from scipy.integrate import quad
    return np.pi * quad(lambda r: r * a / (r * r + a * a) ** 1.5 * np.exp(-r * r), 0, np.inf)[0]


def test_consistent_flux_converges_P1(order):
    """P1 on graded unstructured tets: the load-vector (weak) flux error, which is
    what the film sees, converges at ≈ h^1.6–1.9; point values (mass solve) only
    at ≈ h^0.45 (measured: 0.033, 0.025, 0.018 at h = 0.4, 0.2, 0.1)."""
    hs = [0.4, 0.2, 0.1]
    rows = np.array([_point_source_flux_error(h, 1) for h in hs])
    p_l2, p_weak = order(hs, rows[:, 0]), order(hs, rows[:, 1])
    assert p_weak > 1.5, f"P1 weak flux order {p_weak:.2f}, errors {rows[:, 1]}"
    assert p_l2 > 0.35 and rows[-1, 0] < 0.02, f"P1 L2 flux order {p_l2:.2f}, errors {rows[:, 0]}"


def test_consistent_flux_converges_P2(order):
    """P2: point-value flux error ≈ h^1.4 (0.0090, 0.0041, 0.0012 at h = 0.5,
    0.25, 0.125); weak flux error below 1e-5 once h ≤ 0.25."""
    hs = [0.5, 0.25, 0.125]
    rows = np.array([_point_source_flux_error(h, 2) for h in hs])
    p_l2 = order(hs, rows[:, 0])
    assert p_l2 > 1.2 and rows[-1, 0] < 2e-3, f"P2 L2 flux order {p_l2:.2f}, errors {rows[:, 0]}"
    assert rows[1:, 1].max() < 2e-5, f"P2 weak flux errors {rows[:, 1]}"
    assert rows[-1, 0] < 0.2 * _point_source_flux_error(0.125, 1)[0], "P2 must beat P1"
