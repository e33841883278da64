"""The half-space pore-flow map by the 1/r potential (``model.porous.halfspace_map``):
against an exact harmonic extension, against the BEM of the same half-space,
on quadtrees, and in an adaptive solve."""
import numpy as np

from fem_slip import State, solve
from fem_slip.model.coupled import CoupledProblem
from fem_slip.model.grid import FilmGrid
from fem_slip.model.porous.bem_map import DarcyBEM
from fem_slip.model.porous.halfspace_map import DarcyHalfSpace
from fem_slip.model.quadtree import QuadGrid
from fem_slip.solvers.newton import newton


def dipole(X, Y):
    """p = (z + 1) / (ρ² + (z + 1)²)^{3/2} is harmonic in z > 0 (the field of a
    dipole at z = −1): P = (1 + ρ²)^{−3/2} on the plane and
    −∂p/∂z = (2 − ρ²) / (1 + ρ²)^{5/2} = (−Δ)^{1/2} P."""
    r2 = X**2 + Y**2
    return (1 + r2) ** -1.5, (2 - r2) / (1 + r2) ** 2.5


def _dtn_error(grid, inside=None, outside=0.0):
    X, Y = (np.ravel(a) for a in grid.XY)
    P, exact = dipole(X, Y)
    m = DarcyHalfSpace(grid, extend=4.0, exterior=lambda x, y: dipole(x, y)[0])
    from fem_slip.model.film import FilmProblem
    V = FilmProblem(grid).flux_field(m.D @ P + m.d0)
    rho = np.hypot(X, Y)
    inner = (np.abs(X) < 2) & (Y < 2) if inside is None else (rho < inside) & (rho >= outside)
    return np.abs(V - exact)[inner].max()


def test_dtn_of_an_exact_harmonic_extension_converges(order):
    """(−Δ)^{1/2} of P = (1 + ρ²)^{−3/2} on grids h = 0.19 … 0.047: second
    order (measured 1.87, 1.96) inside |X|, Y < 2; max error 9.7e-3 of the
    peak 2 at h = 0.047."""
    rows = [(3.0 / n, _dtn_error(FilmGrid(3.0, n))) for n in (16, 32, 64)]
    rows = np.array(rows)
    p = order(rows[:, 0], rows[:, 1])
    assert p > 1.7, f"DtN order {p:.2f}, errors {rows[:, 1]}"
    assert rows[-1, 1] < 1.2e-2, f"DtN error {rows[-1, 1]:.1e} at h = 0.047"


def test_quadtree_map_is_the_uniform_one_and_converges_on_refinement():
    """An unrefined quadtree gives the uniform grid's map (same Q1 space); a
    quadtree refined twice over the disc ρ < 1.5 is ≈ 16× more accurate inside
    ρ < 1 than its root (measured 0.138 → 0.0098), and accurate across its
    level transitions (measured 3.4e-3 at 1 < ρ < 2: the potentials at the
    hanging vertices are the exact ones; interpolated from the edges' ends
    they gave 0.056 there)."""
    X, Y = FilmGrid(3.0, 16).XY
    u = DarcyHalfSpace(FilmGrid(3.0, 16))
    q = DarcyHalfSpace(QuadGrid.uniform(3.0, 16))
    P = dipole(X, Y)[0].ravel()
    assert np.abs(u.D @ P - q.D @ P).max() < 1e-10 * np.abs(u.D @ P).max()
    g = QuadGrid.uniform(3.0, 16)
    for _ in range(2):
        s = g.cell_size
        g = g.refine(np.hypot(-g.L + (g.ii + 0.5) * s, (g.jj + 0.5) * s) < 1.5)
    e_root, e_ref = _dtn_error(QuadGrid.uniform(3.0, 16), 1.0), _dtn_error(g, 1.0)
    assert e_ref < e_root / 8, f"refined twice: error {e_root:.1e} → {e_ref:.1e} (expected ≈ 16×)"
    e_ring = _dtn_error(g, 2.2, 1.0)
    assert e_ring < 6e-3, f"error {e_ring:.1e} at 1 ≤ ρ < 2.2 (the level transitions)"


def test_agrees_with_the_half_space_bem():
    """The same half-space by the BEM (first-kind equation on an extended
    grid): H_min within 0.5 % and Q within 0.5 % once the BEM's extension is
    large (measured on `coarse`, λ = 0.1, κ̄ = 2.07e-4: H_min 0.117748 vs
    0.117383, Q 0.014274 vs 0.014292; at the BEM's default extension 1.5 its
    Q is 3.6 % lower, this map's does not move with the extension)."""
    g = FilmGrid.preset("coarse")
    pb = CoupledProblem(g)
    st = State(lam=0.1, kappa=2.07e-4)
    out = {}
    for name, m in (("bem", DarcyBEM(g, film=pb.film, extend=4.0)), ("hs", DarcyHalfSpace(g, film=pb.film)),
                    ("hs4", DarcyHalfSpace(g, film=pb.film, extend=4.0))):
        pb.set_darcy(m)
        pb.set_state(st)
        z, r = newton(pb, pb.initial_guess(), 1e-9, 40)
        assert r.converged
        P, H = pb.fields(z)
        o = pb.observables.evaluate(P, H, pb.film.flux_field(pb.pore_load(P)), st.R_over_h0)
        out[name] = (o.H_min, o.Q)
    for k, what in enumerate(("H_min", "Q")):
        rel = abs(out["hs"][k] / out["bem"][k] - 1)
        assert rel < 5e-3, f"{what}: half-space map {out['hs'][k]:.6g} vs BEM {out['bem'][k]:.6g}"
    assert abs(out["hs4"][1] / out["hs"][1] - 1) < 1e-4, "the map's Q moved with the extension"


def test_permeable_state_with_accuracy():
    """κ̄ > 0 with accuracy=: the adaptive loop with the half-space map reaches
    the request, estimates Q and reports the map."""
    res = solve(State(lam=0.1, kappa=2.07e-4), accuracy=0.02)
    assert res.converged and res.accuracy["reached"], res.accuracy
    assert res.Q > 0 and 0 < res.error_estimate["Q"] <= 0.02
    assert res.darcy.engine == "halfspace"


def test_shared_convolution_gives_the_same_residual_and_jacobian():
    """With the map on the problem's own elastic operator, residual and Jacobian products take
    the deflection and D P from one pass; they equal those with a map of its own operator."""
    g = QuadGrid.uniform(3.0, 16)
    g = g.refine(np.hypot(-3.0 + (g.ii + 0.5) * g.cell_size, (g.jj + 0.5) * g.cell_size) < 1.2)
    st = State(lam=0.1, kappa=2.07e-3)
    out = []
    for shared in (True, False):
        pb = CoupledProblem(g)
        pb.set_darcy(DarcyHalfSpace(g, film=pb.film, elastic=pb.elastic if shared else None))
        pb.set_state(st)
        assert pb._shares_convolution() is shared
        z = pb.initial_guess()
        v = np.random.default_rng(0).standard_normal(z.size)
        out.append((pb.residual(z), pb.jacobian_operator(z)[0](v)))
    for a, b in zip(*out):
        assert np.abs(a - b).max() < 1e-10 * np.abs(b).max()


def test_single_precision_jacobian_products():
    """Newton's single-precision Jacobian products (``jacobian_operator(z, single=True)``): on an
    impermeable quadtree within 1e-5 of max |J v| (the forcing floor) for a smooth v (measured
    3e-7 here, 1.1e-6 at λ = 1e-3 on 24 k nodes), and not bit-equal (float32 did run); at a
    permeable state, with the map sharing the elastic pass or not, J v is the double one (a
    shared D P differentiates the float32 potential twice: 2e-4 off for a smooth v on 27 k nodes)."""
    g = QuadGrid.uniform(3.0, 16)
    for r in (1.2, 0.8):
        g = g.refine(np.hypot(-3.0 + (g.ii + 0.5) * g.cell_size, (g.jj + 0.5) * g.cell_size) < r)
    X, Y = g.XY
    for kappa, shared in ((0.0, False), (2.07e-3, True), (2.07e-3, False)):
        pb = CoupledProblem(g)
        if kappa:
            pb.set_darcy(DarcyHalfSpace(g, film=pb.film, elastic=pb.elastic if shared else None))
        pb.set_state(State(lam=0.1, kappa=kappa))
        assert type(pb.elastic).__name__ == "NestedElastic" and pb._shares_convolution() is shared
        z = pb.initial_guess()
        v = np.exp(-(X**2 + Y**2)).ravel()[g.free]          # smooth: the film terms do not hide K v
        d, f = (pb.jacobian_operator(z, single=s)[0](v) for s in (False, True))
        err = np.abs(f - d).max() / np.abs(d).max()
        if kappa:
            assert err == 0.0, f"a permeable state's product ran in single precision ({err:.1e} off, shared {shared})"
        else:
            assert 1e-12 < err < 1e-5, f"single-precision J v off the double one by {err:.1e} of max |J v|"
