"""Local refinement: quadtree film grids, the exact lattice deflection on them,
the film and coupled problem on refined meshes, the indicator and the error
estimate of ``solve(…, accuracy=…)`` (docs/refinement.md)."""
import json
import subprocess
import sys

import meshio
import numpy as np
import pytest
from scipy import integrate

from fem_slip import State, solve
from fem_slip.analytic import hertz_deflection, hertz_load
from fem_slip.model.coupled import CoupledProblem
from fem_slip.model.elastic import LatticeElastic, cell_vertex_integrals
from fem_slip.model.film import FilmProblem
from fem_slip.model.grid import FilmGrid
from fem_slip.model.quadtree import QuadGrid, refinement_indicator
from fem_slip.solvers.adaptive import estimate


def centres(g):
    s = g.cell_size
    return -g.L + (g.ii + 0.5) * s, g.y0 + (g.jj + 0.5) * s


def ring_grid(L=3.0, n0=4, levels=3, symmetric=True):
    """Refined towards the circle ρ = 1 (the Hertz edge)."""
    g = QuadGrid.uniform(L, n0, symmetric)
    for _ in range(levels):
        cx, cy = centres(g)
        g = g.refine(np.abs(np.hypot(cx, cy) - 1.0) < g.cell_size)
    return g


# -- the quadtree ------------------------------------------------------------------
def test_unrefined_quadtree_is_the_uniform_grid():
    g, f = QuadGrid.uniform(3.0, 8), FilmGrid(3.0, 8)
    X, Y = f.XY
    assert np.array_equal(g.xy[:, 0], X.ravel()) and np.array_equal(g.xy[:, 1], Y.ravel())
    assert np.array_equal(g.boundary, f.boundary)


def test_balance_and_constraints():
    g = ring_grid(levels=4)
    # 2:1 balance: leaves touching (edges or corners) differ by at most one level
    cx, cy = centres(g)
    s = g.cell_size
    d = np.maximum(np.abs(cx[:, None] - cx[None]) - (s[:, None] + s[None]) / 2,
                   np.abs(cy[:, None] - cy[None]) - (s[:, None] + s[None]) / 2)
    touch = d <= 1e-12
    assert np.abs(g.depths[:, None] - g.depths[None])[touch].max() <= 1
    T = g.T
    assert np.allclose(np.asarray(T.sum(axis=1)).ravel(), 1.0), "vertex values are not convex combinations"
    # Q1 on the quadtree reproduces bilinear functions exactly, at vertices and on the lattice
    X, Y = g.XY
    f = 1.0 + 2.0 * X - 0.5 * Y + 0.3 * X * Y
    v = g.vertex_xy
    assert np.abs(T @ f - (1.0 + 2.0 * v[:, 0] - 0.5 * v[:, 1] + 0.3 * v[:, 0] * v[:, 1])).max() < 1e-13
    Xl, Yl = g.lattice.XY
    assert np.abs(g.to_lattice @ f - (1.0 + 2.0 * Xl - 0.5 * Yl + 0.3 * Xl * Yl).ravel()).max() < 1e-12


# -- the deflection ----------------------------------------------------------------
def test_cell_integrals_match_adaptive_quadrature():
    """The closed-form building block against scipy's adaptive quadrature
    (field point outside, on an edge extension and at a corner)."""
    x0, x1, y0, y1 = 0.5, 0.75, 0.2, 0.45
    s = x1 - x0
    shapes = [lambda X, Y: (x1 - X) * (y1 - Y), lambda X, Y: (X - x0) * (y1 - Y),
              lambda X, Y: (x1 - X) * (Y - y0), lambda X, Y: (X - x0) * (Y - y0)]
    for xt, yt in [(0.3, -0.7), (0.5, 0.0), (0.75, 0.45), (0.6, 0.3)]:
        got = cell_vertex_integrals(np.array([xt]), np.array([yt]), *(np.array([c]) for c in (x0, x1, y0, y1)))[0]
        ref = [integrate.dblquad(lambda Y, X: N(X, Y) / s**2 / np.hypot(X - xt, Y - yt), x0, x1, y0, y1,
                                 epsabs=1e-13, epsrel=1e-11)[0] for N in shapes]
        assert np.allclose(got, ref, rtol=1e-8, atol=0), f"cell integrals at ({xt}, {yt}): {got} vs {ref}"


@pytest.mark.parametrize("symmetric", [True, False])
def test_lattice_deflection_is_the_exact_integral(symmetric):
    """The FFT on the lattice (with the outside-strip correction) equals the
    exact integral of the Q1 load over Ω₂ summed cell by cell in closed form."""
    g = ring_grid(n0=4, levels=3, symmetric=symmetric)
    cx, cy = centres(g)
    g = g.refine((cx < -2.2) & (cy > 2.2))          # refined at a boundary corner too
    E = LatticeElastic(g)
    q = np.random.default_rng(1).standard_normal(g.size)
    ref = E.dense() @ q
    err = np.abs(E.apply(q) - ref).max() / np.abs(ref).max()
    assert err < 1e-10, f"lattice deflection differs from the closed-form sum by {err:.1e}"
    Kn = E.near(1).tocoo()
    K = E.dense()
    assert np.abs(Kn.data - K[Kn.row, Kn.col]).max() < 1e-12 * np.abs(K).max(), "near entries are not exact"


def test_hertz_on_a_graded_mesh_converges(order):
    """Hertz (docs/formulation.md §3, Johnson 1985 §4.2) on graded meshes: the
    contact disc (ρ < 1.3) refined k times, the rest at the root spacing
    0.5. The error converges at the uniform grid's orders in the disc's
    spacing (measured: RMS inside the contact 1.98, max 1.40 — the
    square-root edge), so the coarse far field costs no accuracy."""
    rows = []
    for k in (1, 2, 3, 4):
        g = QuadGrid.uniform(2.0, 4)
        for _ in range(k):
            cx, cy = centres(g)
            g = g.refine(np.hypot(cx, cy) < 1.3)
        X, Y = g.XY
        rho = np.hypot(X, Y)
        e = np.abs(LatticeElastic(g).apply(hertz_load(rho)) - hertz_deflection(rho))[rho <= 1]
        rows.append((g.h, np.sqrt(np.mean(e**2)), e.max()))
    rows = np.array(rows)
    p_rms, p_max = order(rows[:, 0], rows[:, 1]), order(rows[:, 0], rows[:, 2])
    assert p_rms > 1.8, f"RMS order {p_rms:.2f} on graded meshes (expected ≈ 2)"
    assert p_max > 1.25, f"max-norm order {p_max:.2f} (expected ≈ 1.4)"
    assert rows[-1, 2] < 2e-3, f"max Hertz error {rows[-1, 2]:.1e} at h = {rows[-1, 0]:.3g}"


# -- the film ----------------------------------------------------------------------
def _film_mms(g):
    """Manufactured solution of (R): H = 1 + (X² + Y²)/4, P = cos(X) cos(Y/2)
    (even in Y), V = ∇·(H³∇P) + ∂H/∂X; returns the max nodal error."""
    X, Y = g.XY
    H = 1.0 + (X**2 + Y**2) / 4
    P = np.cos(X) * np.cos(Y / 2)
    Hx, Hy = X / 2, Y / 2
    Px, Py = -np.sin(X) * np.cos(Y / 2), -0.5 * np.cos(X) * np.sin(Y / 2)
    Pxx, Pyy = -np.cos(X) * np.cos(Y / 2), -0.25 * np.cos(X) * np.cos(Y / 2)
    V = 3 * H**2 * (Hx * Px + Hy * Py) + H**3 * (Pxx + Pyy) + Hx
    fp = FilmProblem(g)
    P0 = np.where(g.boundary, P, 0.0)
    fp.set_fields(P0, H, V)
    r0 = fp.residual()
    A = fp.jacobian_P()
    f = g.free
    Ph = P0.copy()
    from scipy.sparse.linalg import spsolve
    Ph[f] = P0[f] + spsolve(A[f][:, f].tocsc(), -r0[f])
    return np.abs(Ph - P).max()


def test_film_manufactured_solution_on_refined_meshes(order):
    """Q1 on quadtrees with hanging nodes: second order in the largest cell
    (each mesh: uniform refinement plus one more level in a disc)."""
    rows = []
    for k in range(4):
        g = QuadGrid.uniform(2.0, 4)
        for _ in range(k):
            g = g.refine(np.ones(g.n_cells, bool))
        cx, cy = centres(g)
        g = g.refine(np.hypot(cx + 0.5, cy) < 0.8)
        rows.append((g.h_max, _film_mms(g)))
    rows = np.array(rows)
    p = order(rows[:, 0], rows[:, 1])
    assert p > 1.8, f"film MMS order {p:.2f} on refined meshes (expected 2); errors {rows[:, 1]}"


# -- the coupled problem -------------------------------------------------------------
@pytest.mark.parametrize("Cr,kappa", [(0.0, 0.0), (2.0, 0.0), (0.0, 2.07e-3), (2.0, 2.07e-3)])
def test_jacobian_matches_finite_differences_on_a_refined_mesh(Cr, kappa):
    """All blocks (film, gap, repulsion, pore flow by the half-space map),
    matrix-free and dense, against central differences."""
    from fem_slip.model.porous.halfspace_map import DarcyHalfSpace
    g = ring_grid(L=3.0, n0=6 if not kappa else 12, levels=2)   # refinement ≥ 3 root cells from ∂Ω₂
    pb = CoupledProblem(g)
    if kappa:
        pb.set_darcy(DarcyHalfSpace(g, film=pb.film, elastic=pb.elastic))
    pb.set_state(State(lam=0.1, Cr=Cr, kappa=kappa))
    z = pb.initial_guess()
    rng = np.random.default_rng(2)
    v = rng.standard_normal(z.size)
    v /= np.abs(v).max()
    eps = 1e-6 * max(1.0, np.abs(z).max())
    fd = (pb.residual(z + eps * v) - pb.residual(z - eps * v)) / (2 * eps)
    mv, _ = pb.jacobian_operator(z)
    scale = np.abs(fd).max()
    assert np.abs(mv(v) - fd).max() < 1e-6 * scale, "matrix-free Jacobian differs from finite differences"
    assert np.abs(pb.jacobian(z) @ v - fd).max() < 1e-6 * scale, "dense Jacobian differs from finite differences"


def test_near_field_entries_by_scaled_offsets_match_the_closed_form():
    """The K entries of the near field (one closed-form evaluation per
    distinct node–cell offset / cell size, scaled by the cell size) against
    the closed form at the absolute coordinates, mirror image included."""
    from fem_slip.model.elastic_nested import quadtree_elastic
    g = ring_grid(L=3.0, n0=6, levels=3)
    E = quadtree_elastic(g)
    C = g.cell_node_incidence
    need = ((C.T @ C) @ C.T).tocoo()
    rows, cells = need.row, need.col
    X, Y = g.XY
    s = g.cell_size[cells]
    x0, y0 = -g.L + g.ii[cells] * s, g.jj[cells] * s
    ref = (cell_vertex_integrals(X[rows], Y[rows], x0, x0 + s, y0, y0 + s)
           + cell_vertex_integrals(X[rows], -Y[rows], x0, x0 + s, y0, y0 + s))
    err = np.abs(E._integrals(rows, cells) - ref).max() / np.abs(ref).max()
    assert err < 1e-12, f"scaled-offset integrals differ by {err:.1e} (tolerance 1e-12)"


@pytest.mark.parametrize("Cr", [0.0, 2.0])
def test_quadtree_cycle_with_an_exact_smoother_is_the_near_field_lu(Cr):
    """With cycle="near" the residual after an exact near-field smoothing is
    zero, so the cycle is J_near⁻¹ and must not build its coarse level
    (C_r = 0); with repulsion the split smoother is not exact and the coarse
    level is used."""
    from fem_slip.model.film import sparse_lu
    from fem_slip.solvers.precond import TwoLevel, near_jacobian
    from fem_slip.solvers.precond.multilevel import quadtree_transfer
    g = ring_grid(L=3.0, n0=6, levels=2)
    root = g.root
    pb, coarse = CoupledProblem(g), CoupledProblem(root)
    pb.set_state(State(lam=0.1, Cr=Cr))
    z = pb.initial_guess()
    pc = TwoLevel(coarse, transfer=quadtree_transfer(root, g), cycle="near")
    pc.refresh(pb, z)
    r = np.random.default_rng(0).standard_normal(z.size)
    if Cr == 0:
        e = sparse_lu(near_jacobian(pb, z, 1)).solve(r)
        assert np.abs(pc.apply(r) - e).max() < 1e-10 * np.abs(e).max(), "cycle is not the near-field LU"
        assert pc._lu_c.factorizations == 0, "the coarse level was factorised though it cannot act"
    else:
        assert pc._lu_c.factorizations == 1, "the split smoother needs the coarse level"
        # the coarse correction does act: the cycle differs from the smoother alone
        assert np.abs(pc.apply(r) - pc._smooth(r)).max() > 1e-6 * np.abs(pc._smooth(r)).max()


# -- indicator and estimate ------------------------------------------------------------
def test_refinement_concentrates_in_a_constriction():
    """A gap with a narrow groove at ρ = 1 on the lagging side (X < 0): the
    marked leaves lie in the groove."""
    g = QuadGrid.uniform(3.0, 16)
    for _ in range(3):
        X, Y = g.XY
        H = 0.01 + 0.5 * (np.hypot(X, Y) - 1.0) ** 2 + 0.2 * np.clip(X, 0, None)
        g = g.refine(refinement_indicator(g, H, np.zeros(g.size)) > 0.2)
    cx, cy = centres(g)
    fine = g.depths == g.depths.max()
    r = np.hypot(cx[fine], cy[fine])
    assert g.depth == 3 and np.abs(r - 1.0).max() < 0.35, "finest leaves outside the groove"
    assert (cx[fine] < 0.3).all(), "finest leaves on the leading side, where the groove is shallow"


def test_error_estimate_bounds_the_true_error():
    """On geometric sequences (ratios 1/4 and 0.6) and on the film MMS error
    sequence (→ 0 with ratio ≈ 1/4 per halving): the estimate of the last
    value's error is ≥ the true error, and at most 6× it (the ratio floor
    1/2 and the projected previous difference over-estimate a second-order
    sequence by exactly 6: the price of honesty on non-monotone ones)."""
    for ratio in (0.25, 0.6):
        vals = [1.0 + 0.3 * ratio**k for k in range(4)]
        e, true = estimate(vals), abs(vals[-1] - 1.0)
        assert true * (1 - 1e-9) <= e <= 6.0001 * true, f"ratio {ratio}: estimate {e:.3g}, true {true:.3g}"
    errs = []
    for k in range(4):
        g = QuadGrid.uniform(2.0, 4)
        for _ in range(k):
            g = g.refine(np.ones(g.n_cells, bool))
        errs.append(_film_mms(g))
    e = estimate(errs)
    assert errs[-1] <= e <= 7.0 * errs[-1], f"estimate {e:.3g} vs true {errs[-1]:.3g}"
    # an error ∝ 1/N on levels of uneven growth (1.3×, 2×, 1.35×): the node
    # count's Richardson term bounds it where the geometric one does not
    N = [1000, 1300, 2600, 3510]
    vals = [1.0 + 50.0 / n for n in N]
    e, true = estimate(vals, N), 50.0 / N[-1]
    assert estimate(vals) < true, "the geometric estimate alone was expected to miss this sequence"
    assert true * (1 - 1e-9) <= e <= 1.0001 * true, f"1/N sequence: estimate {e:.3g}, true {true:.3g}"
    # first order in h (N^−1/2, the nodal H_min in a constriction): order 1/2 bounds it, order 1 does not
    vals = [1.0 + 5.0 / np.sqrt(n) for n in N]
    true = 5.0 / np.sqrt(N[-1])
    assert estimate(vals, N) < true
    e = estimate(vals, N, order=0.5)
    assert true * (1 - 1e-9) <= e <= 1.0001 * true, f"N^-1/2 sequence: estimate {e:.3g}, true {true:.3g}"


# -- the interface ---------------------------------------------------------------------
def test_accuracy_solve_writes_the_refined_result(tmp_path):
    res = solve(State(lam=0.1), accuracy=0.02)
    assert res.converged and res.refined
    assert res.accuracy["reached"], res.accuracy
    assert all(e <= 0.02 for e in res.error_estimate.values()), res.error_estimate
    assert res.mesh["levels"] >= 2 and res.mesh["h_min"] < res.mesh["h_max"]
    hs = [L["H_min"] for L in res.accuracy["levels"]]
    assert len(hs) >= 2 and abs(hs[-1] - res.H_min) < 1e-14
    # each level's Newton and GMRES iterations: together the whole solve's
    levels = res.accuracy["levels"]
    assert all(L["newton"] >= 1 and L["gmres"] >= L["newton"] for L in levels[1:]), levels
    assert sum(L["newton"] for L in levels) == res.report.iterations, (levels, res.report)
    assert sum(L["gmres"] for L in levels) == res.report.linear_iterations, (levels, res.report)
    res.save(tmp_path)
    d = json.loads((tmp_path / "result.json").read_text())
    assert set(d["error_estimate"]) == {"H_min", "F_D", "F_L", "Q"} and d["mesh"]["nodes"] == res.grid.size
    with np.load(tmp_path / "fields.npz") as f:
        assert f["P"].shape == (f["X"].size, f["Y"].size) and f["nodes_P"].size == res.grid.size
        # the resampling is the Q1 field: the minimum of H is not below H_min
        assert f["H"].min() >= res.H_min - 1e-12
        # ... evaluated on Y ≥ 0 and mirrored: both halves are the Q1 field at their |Y|
        X, Y, H = f["X"], f["Y"], f["H"]
        i, j = np.meshgrid(np.arange(0, X.size, 37), np.arange(0, Y.size, 29), indexing="ij")
        ref = res.grid.interpolation(X[i].ravel(), np.abs(Y[j]).ravel()) @ res.H
        assert np.abs(H[i, j].ravel() - ref).max() < 1e-13, np.abs(H[i, j].ravel() - ref).max()
    m = meshio.read(res.write_vtk(tmp_path))
    assert m.cells_dict["quad"].shape[0] == 2 * res.grid.n_cells
    assert np.isclose(m.point_data["H"].min(), res.H_min)


def test_accuracy_refuses_bad_input():
    from fem_slip.params import ParameterError
    for bad in (0.0, 1.0, float("nan"), -0.1):
        with pytest.raises(ParameterError, match="accuracy"):
            solve(State(lam=0.1), accuracy=bad)
    with pytest.raises(ParameterError, match="not both"):
        solve(State(lam=0.1), grid="fine", accuracy=0.01)
    for args in (["--accuracy", "0"], ["--accuracy", "1"], ["--accuracy", "nan"],
                 ["--accuracy", "0.01", "--preset", "fine"]):
        p = subprocess.run([sys.executable, "-m", "fem_slip", "solve", "--lam", "0.1", *args],
                           capture_output=True, text=True)
        assert p.returncode == 2, (args, p.stderr)
        assert "accuracy" in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr


def test_outer_band_is_never_refined():
    """The adaptive loop refines nothing within OUTER_BAND of ∂Ω₂, even where
    the indicator is large there (a gap with kinks everywhere)."""
    from types import SimpleNamespace

    from fem_slip.solvers import adaptive
    g = QuadGrid.uniform(3.0, 16)
    X, Y = g.XY
    H = 1.0 + np.abs(np.sin(7 * X) * np.sin(7 * Y))          # curved at every scale
    class Problem(SimpleNamespace):     # refined_grid holds its problem weakly (a weakref-able class)
        pass
    pb = Problem(grid=g, fields=lambda z: (np.zeros(g.size), H), repulsive_load=lambda H: 0 * H)
    gn = adaptive.refined_grid(pb, None, 1e-6, State(lam=0.1)).grid
    d = gn.leaf_boundary_distance
    assert (gn.depths[d < adaptive.OUTER_BAND - g.h0] == 0).all(), "leaves refined in the outer band"
    assert (gn.depths[d >= adaptive.OUTER_BAND] > 0).all(), "the interior was not refined"
    # the distance itself: the leaf [x0, x0 + s] × [y0, y0 + s] against |X| = L, Y = L
    s = g.cell_size
    x0, y0 = -g.L + g.ii * s, g.jj * s
    ref = np.minimum.reduce([x0 + g.L, g.L - x0 - s, g.L - y0 - s])
    assert np.allclose(g.leaf_boundary_distance, ref)
