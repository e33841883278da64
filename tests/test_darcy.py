"""Pore flow (P): consistent base flux against the point-source solution,
FEM vs BEM maps, and the coupled permeable state."""
import numpy as np
import scipy.sparse.linalg as spla
import ufl

from fem_slip.analytic import point_source_flux, point_source_pressure
from fem_slip.fem import backend as fx
from fem_slip.model.grid import FilmGrid
from fem_slip.model.porous.bem_map import DarcyBEM
from fem_slip.model.porous.fem_map import DarcyFEM
from fem_slip.model.porous.meshes import BASE, CapMeshSpec, read_cap_mesh


def _point_source_flux_error(h, degree, a=2.0):
    """Consistent flux of p = 1/|x + a e_z| with exact Dirichlet data on base and
    far boundary: RMS error of −∂p/∂z over ρ < 1 (base mass solve for point values)."""
    spec = CapMeshSpec(radius=3.0, h_fine=h, r_fine=1.5, h_far=2 * h, grading=1.5)
    d = DarcyFEM(FilmGrid(3.0, 4), spec, degree=degree, far_bc="dirichlet", reduce=False)
    xyz = fx.dof_coordinates(d.space)
    pf = point_source_pressure(xyz[d.fixed, 0], xyz[d.fixed, 1], xyz[d.fixed, 2], a)
    R = d.consistent_flux(pf[:, None])[:, 0]
    _, _, facets = read_cap_mesh(spec)
    u, v = ufl.TrialFunction(d.space), ufl.TestFunction(d.space)
    ds = ufl.Measure("ds", domain=d.mesh, subdomain_data=facets)
    Mb = fx.assemble_csr(fx.compile_form(u * v * ds(BASE)))[d.base][:, d.base]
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
    what the film sees, converges at ≈ h^1.6 (measured 5.3e-3, 2.2e-3, 5.9e-4;
    asserted > 1.5); point values (mass solve) only at ≈ h^0.45 (measured:
    0.033, 0.025, 0.018 at h = 0.4, 0.2, 0.1; asserted > 0.35)."""
    hs = [0.4, 0.2, 0.1]
    rows = np.array([_point_source_flux_error(h, 1) for h in hs])
    p_l2, p_weak = order(hs, rows[:, 0]), order(hs, rows[:, 1])
    assert p_weak > 1.5, f"P1 weak flux order {p_weak:.2f}, errors {rows[:, 1]}"
    assert p_l2 > 0.35 and rows[-1, 0] < 0.02, f"P1 L2 flux order {p_l2:.2f}, errors {rows[:, 0]}"


def test_consistent_flux_converges_P2(order):
    """P2: point-value flux error ≈ h^1.4 (0.0090, 0.0041, 0.0012 at h = 0.5,
    0.25, 0.125); weak flux error 2.7e-4, 5.1e-6, 8.7e-6 (at the level of the
    quadrature of the reference: no further decrease), asserted below 1.5e-5
    once h ≤ 0.25."""
    hs = [0.5, 0.25, 0.125]
    rows = np.array([_point_source_flux_error(h, 2) for h in hs])
    p_l2 = order(hs, rows[:, 0])
    assert p_l2 > 1.2 and rows[-1, 0] < 2e-3, f"P2 L2 flux order {p_l2:.2f}, errors {rows[:, 0]}"
    assert rows[1:, 1].max() < 1.5e-5, f"P2 weak flux errors {rows[:, 1]}"
    assert rows[-1, 0] < 0.2 * _point_source_flux_error(0.125, 1)[0], "P2 must beat P1"


def _fem_bem_difference(n, h_cap):
    """Relative max difference of the FEM and BEM loads D P for P = exp(−ρ²) over ρ < 1.5."""
    g = FilmGrid(3.0, n)
    spec = CapMeshSpec(radius=12.0, h_fine=h_cap, r_fine=4.3, h_far=3.0, grading=8.0)
    X, Y = g.XY
    P = np.exp(-(X**2 + Y**2)).ravel()
    fem_map, bem_map = DarcyFEM(g, spec, degree=1, store=None), DarcyBEM(g)
    a, b = fem_map.D @ P, bem_map.D @ P
    m = (X**2 + Y**2).ravel() < 1.5**2
    return np.abs(a - b)[m].max() / np.abs(b[m]).max(), fem_map


def test_fem_and_bem_maps_agree_under_refinement():
    d1, _ = _fem_bem_difference(10, 0.6)
    d2, fem_map = _fem_bem_difference(20, 0.3)
    # measured: 0.49 (film h 0.3, cap h 0.6) → 0.29 (0.15, 0.3) → 0.15 (0.15, 0.15):
    # first order in the P1 cap mesh size
    assert d2 < 0.35, f"FEM vs BEM load difference {d2:.3f} at h = 0.15"
    assert d2 < 0.7 * d1, f"difference does not shrink: {d1:.3f} → {d2:.3f}"
    # the map was built with one factorisation and the fewest back-solves: one per
    # base dof (Schur complement) or one per film node touching the base
    touching = np.count_nonzero(np.diff(fem_map.T.tocsc().indptr))
    assert fem_map.factorizations == 1
    assert fem_map.solves == min(fem_map.base.size, touching + 1), (fem_map.solves, fem_map.base.size, touching)


def test_coupled_permeable_state_and_factorisation_reuse(tmp_path, monkeypatch):
    """A permeable state builds its map with exactly one 3D factorisation (empty
    disk cache); a second state on the same mesh reuses it (no new
    factorisation or solve); a new process (a fresh in-memory cache) reads the
    same map from the disk cache without any 3D work."""
    import fem_slip
    from fem_slip import PoreFlowOptions, State
    from fem_slip.driver import Cache
    monkeypatch.setenv("FEM_SLIP_CACHE", str(tmp_path))       # an empty disk cache
    cache = Cache()
    s = State(lam=0.3, kappa=2.07e-4)
    perm = fem_slip.solve(s, "coarse", cache=cache)
    imp = fem_slip.solve(s.with_(kappa=0.0), "coarse", cache=cache)
    assert perm.converged and perm.report.residual <= 1e-8
    assert perm.Q > 0, "net inflow into the particle"
    assert perm.H_min < imp.H_min
    assert perm.darcy.engine == "fem" and perm.darcy.base_dofs > 0
    dmap = cache.pore_map(perm.grid, PoreFlowOptions())
    solves, factorizations = dmap.solves, dmap.factorizations
    assert factorizations == 1 and solves > 0, (factorizations, solves)
    again = fem_slip.solve(s.with_(Cr=1.0), "coarse", cache=cache)          # another state, same mesh
    assert again.converged
    assert dmap.factorizations == factorizations and dmap.solves == solves, "the 3D map must be reused, not rebuilt"
    fresh = Cache().pore_map(perm.grid, PoreFlowOptions())
    assert fresh.factorizations == 0 and fresh.solves == 0, "the map must come from the disk cache"
    assert np.array_equal(fresh.D, dmap.D) and np.array_equal(fresh.d0, dmap.d0)
    bem = fem_slip.solve(s, "coarse", pore=PoreFlowOptions(engine="bem"), cache=cache)
    assert abs(bem.H_min - perm.H_min) < 0.02 * perm.H_min
    assert abs(bem.Q - perm.Q) < 0.1 * perm.Q


def test_corrupt_map_cache_entry_is_rebuilt(tmp_path, monkeypatch):
    """A truncated cache file is a miss (logged), never a crash, and is rewritten."""
    from fem_slip.storage import DiskStore
    store = DiskStore(tmp_path, prefix="dtn")
    g = FilmGrid(3.0, 4)
    spec = CapMeshSpec(radius=3.0, h_fine=0.8, r_fine=1.5, h_far=1.6, grading=1.5)
    monkeypatch.setenv("FEM_SLIP_CACHE", str(tmp_path))
    a = DarcyFEM(g, spec, store=store)
    path = store.path(a.map_key())
    path.write_bytes(path.read_bytes()[:100])                # truncated by a killed writer
    b = DarcyFEM(g, spec, store=store)
    assert b.factorizations == 1 and np.array_equal(a.D, b.D), "corrupt entry must be rebuilt"
    c = DarcyFEM(g, spec, store=store)
    assert c.factorizations == 0 and np.array_equal(a.D, c.D), "and the rebuilt entry stored again"
