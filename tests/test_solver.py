"""The coupled solvers (issue: fast and robust solver): Jacobian blocks, the
reduced preconditioner, Newton vs the Picard baseline, grid sequencing,
determinism and the status of a state that must stick."""
import numpy as np
import pytest

import fem_slip
from fem_slip import FilmGrid, PoreFlowOptions, SolverOptions, State
from fem_slip.driver import CACHE, coarser_grid
from fem_slip.model.coupled import CoupledProblem
from fem_slip.solvers.continuation import fold_fit
from fem_slip.solvers.precond import ReducedLU, TwoLevel, near_jacobian
from fem_slip.solvers.precond.protocol import Preconditioner
from fem_slip.solvers.report import residual_norm

BEM = PoreFlowOptions(engine="bem")

GRID = FilmGrid(3.0, 8)


def _problem(state):
    pb = CoupledProblem(GRID)
    pb.set_state(state)
    if state.permeable:
        pb.set_darcy(CACHE.pore_map(GRID, BEM))
    return pb


STATES = [State(lam=0.3), State(lam=0.3, Cr=2.0), State(lam=0.3, kappa=2e-3),
          State(lam=0.05, kappa=2e-3, Cr=3.0)]


@pytest.mark.parametrize("state", STATES, ids=lambda s: f"Cr={s.Cr},kappa={s.kappa}")
def test_jacobian_blocks_match_finite_differences(state):
    """Each block column of the dense and matrix-free Jacobians (film/pore
    w.r.t. P, film w.r.t. H, gap w.r.t. P and H) against central differences."""
    pb = _problem(state)
    z = pb.initial_guess()
    J = pb.jacobian(z)
    matvec, n = pb.jacobian_operator(z)
    nP = pb.n_free
    rng = np.random.default_rng(7)
    blocks = [slice(0, nP)] + ([slice(nP, n)] if state.repulsive else [])
    for cols in blocks:
        v = np.zeros(n)
        v[cols] = rng.standard_normal(cols.stop - cols.start)
        eps = 1e-6 * np.abs(z[cols]).max()
        fd = (pb.residual(z + eps * v) - pb.residual(z - eps * v)) / (2 * eps)
        for rows in blocks:
            scale = np.abs(fd[rows]).max()
            err = np.abs((J @ v)[rows] - fd[rows]).max()
            assert err < 1e-6 * scale, f"block rows {rows} cols {cols}: {err:.2e} vs scale {scale:.2e}"
        assert np.abs(matvec(v) - J @ v).max() < 1e-10 * np.abs(fd).max(), "matrix-free vs dense"


@pytest.mark.parametrize("state", STATES, ids=lambda s: f"Cr={s.Cr},kappa={s.kappa}")
def test_reduced_preconditioner_inverts_the_jacobian(state):
    """In double precision the reduced m×m solve is J⁻¹ exactly (the algebra of
    eliminating the gap block through the load perturbation u)."""
    pb = _problem(state)
    z = pb.initial_guess()
    pc = ReducedLU(dtype=np.float64)
    pc.refresh(pb, z)
    r = np.random.default_rng(1).standard_normal(pb.n_unknowns())
    x = pc.apply(r)
    J = pb.jacobian(z)
    assert np.abs(J @ x - r).max() < 1e-8 * np.abs(r).max() * np.linalg.cond(J) ** 0.5, "J x ≠ r"


def test_newton_and_picard_reach_the_same_state():
    """Same grid, same full-system tolerance: the same discrete solution."""
    s = State(lam=0.1, Cr=2.0)
    newton = fem_slip.solve(s, "coarse")
    picard = fem_slip.solve(s, "coarse", SolverOptions(solver="picard", picard_omega=0.2))
    assert newton.converged and picard.converged
    assert picard.report.residual <= 1e-8 and picard.report.iterations > 10 * newton.report.iterations
    assert abs(newton.H_min - picard.H_min) < 1e-6 * newton.H_min
    assert abs(newton.F_D - picard.F_D) < 1e-6 * abs(newton.F_D)


def test_picard_published_rule_reports_its_true_residual():
    """The published stopping rule (pressure change / steady forces) says
    nothing about the equations; the report must carry the full-system
    residual of the state it stopped at — recomputed here from its fields."""
    s = State(lam=0.3, Cr=1.0)
    r = fem_slip.solve(s, "coarse", SolverOptions(solver="picard", picard_omega=0.2,
                                                  picard_rule="published"))
    assert r.converged and r.report.status == "converged"
    pb = CACHE.problem(r.grid)
    pb.set_state(s)
    true = residual_norm(pb.residual(pb.pack(r.P.ravel(), r.H.ravel())))
    assert r.report.residual == pytest.approx(true, rel=1e-10), (r.report.residual, true)
    # the rule stops well before the residual rule would: its residual is not ~0
    assert true > 1e-8, f"published rule residual {true:.1e} should exceed Newton's tol"


def test_picard_too_large_relaxation_diverges_cleanly():
    r = fem_slip.solve(State(lam=0.01), "coarse", SolverOptions(solver="picard", picard_omega=0.5))
    assert not r.converged and r.report.status == "diverged"


@pytest.mark.parametrize("symmetric", [True, False])
def test_prolongation_orders(symmetric):
    """Coarse → nested fine grid: bilinear midpoints are second order, the cubic
    rule (quadratic at the ends, the mirror ghost on the symmetry line) third;
    log-error against log-h fitted over three grids."""
    from fem_slip.model.transfer import prolong_field

    def f(X, Y):
        return np.cos(X) * np.cos(0.7 * Y) + X**3 / 10 + 0.2 * np.cos(1.3 * Y) * X

    hs, errs = [], {False: [], True: []}
    for n in (8, 16, 32):
        gc, gf = FilmGrid(3.0, n, symmetric), FilmGrid(3.0, 2 * n, symmetric)
        for cubic in errs:
            errs[cubic].append(np.abs(prolong_field(f(*gc.XY), symmetric, cubic) - f(*gf.XY)).max())
        hs.append(gf.h)
    for cubic, order in ((False, 2.0), (True, 3.0)):
        slope = np.polyfit(np.log(hs), np.log(errs[cubic]), 1)[0]
        assert slope > order - 0.15, f"cubic={cubic}: order {slope:.2f}, expected ≥ {order}"


def test_grid_sequencing_gives_the_same_solution_with_fewer_fine_iterations():
    s = State(lam=0.02, Cr=1.0)
    grid = FilmGrid(3.0, 24)
    a = fem_slip.solve(s, grid, SolverOptions(sequence=True))
    b = fem_slip.solve(s, grid, SolverOptions(sequence=False))
    assert a.converged and b.converged
    assert abs(a.H_min - b.H_min) < 1e-8 and np.abs(a.P - b.P).max() < 1e-6 * np.abs(b.P).max()
    assert a.report.coarse_iterations > 0 and a.report.iterations < b.report.iterations


def test_determinism():
    """Same inputs → the same outputs to round-off (fresh problem caches too)."""
    s = State(lam=0.05, Cr=0.5)
    a = fem_slip.solve(s, "coarse")
    fem_slip.clear_cache()
    b = fem_slip.solve(s, "coarse")
    assert a.report.iterations == b.report.iterations
    assert np.abs(a.P - b.P).max() <= 1e-12 * np.abs(a.P).max()
    assert a.H_min == pytest.approx(b.H_min, rel=1e-13)


def test_sticking_state_reports_stick_and_locates_it():
    """A very permeable particle at a neutral wall sticks at λ_s ≈ 0.21 (coarse
    grid, BEM map): the run ends `stick`, with converged states up to within
    1 % of the sticking point and never a false 'converged'."""
    r = fem_slip.solve(State(lam=0.05, kappa=2.07e-3), "coarse", pore=BEM)
    rep = r.report
    assert not r.converged and rep.status == "stick", rep.status
    assert rep.lam_critical is not None and 0.1 < rep.lam_critical < 0.4, rep.lam_critical
    assert abs(rep.lam_reached - rep.lam_critical) < 0.01 * rep.lam_critical, (rep.lam_reached, rep.lam_critical)
    last = r.last_converged
    assert last is not None and last.converged and last.report.residual <= 1e-8
    assert last.state.lam == rep.lam_reached and last.H_min < 0.05


def test_fold_fit_recovers_square_root_laws():
    lam = np.array([0.30, 0.25, 0.22])
    lam_s = 0.2
    a, h_f = fold_fit(lam, 0.7 * np.sqrt(lam - lam_s))
    assert a == pytest.approx(lam_s, rel=1e-9) and abs(h_f) < 1e-9, (a, h_f)
    h = 0.1 + 0.7 * np.sqrt(lam - lam_s)                 # a fold at finite gap
    a, h_f = fold_fit(lam, h)
    assert a == pytest.approx(lam_s, rel=1e-9) and h_f == pytest.approx(0.1, rel=1e-9), (a, h_f)
    assert fold_fit(lam, 1.0 + 0.0 * lam) is None, "no turning point in flat data"


@pytest.mark.parametrize("state", [State(lam=0.05), State(lam=0.05, Cr=1.0)], ids=["Cr=0", "Cr=1"])
def test_two_level_and_dense_preconditioners_give_the_same_state(state, monkeypatch):
    """The preconditioner changes the path, never the answer: forcing the
    two-level cycle (or the dense reduced LU) reproduces the other's solution."""
    from fem_slip.solvers.precond import policy
    grid = FilmGrid(3.0, 24)
    monkeypatch.setattr(policy, "uses_two_level", lambda *a, **k: True)
    a = fem_slip.solve(state, grid)
    monkeypatch.setattr(policy, "uses_two_level", lambda *a, **k: False)
    b = fem_slip.solve(state, grid)
    assert a.converged and b.converged
    assert abs(a.H_min - b.H_min) < 1e-8 and np.abs(a.P - b.P).max() < 1e-6 * np.abs(b.P).max()


def test_one_policy_chooses_the_preconditioner_on_uniform_and_quadtree_grids():
    from fem_slip.model.quadtree import QuadGrid
    from fem_slip.solvers.precond import policy
    coarse, default = FilmGrid.preset("coarse"), FilmGrid.preset("default")
    assert not policy.uses_two_level(coarse) and policy.uses_two_level(coarse, repulsive=True)
    assert policy.uses_two_level(default) and not policy.uses_two_level(default, bordered=True)
    assert policy.uses_two_level(FilmGrid.preset("xfine"), bordered=True)
    assert policy.uses_two_level(QuadGrid.uniform(3.0, 32, True), bordered=True)


@pytest.mark.parametrize("state", [State(lam=0.1, Cr=1.0), State(lam=0.1), State(lam=0.01)],
                         ids=["Cr=1", "Cr=0", "Cr=0-lam=0.01"])
def test_two_level_cycle_is_a_good_preconditioner(state):
    """On a grid of 49 × 25 nodes the cycle alone reduces the residual of
    J x = r by an h-independent factor (checked against the exact solve). At
    C_r = 0 this needs the near-field smoother: with the film block alone the
    cycle amplified the residual."""
    grid = FilmGrid(3.0, 24)
    pb = CACHE.problem(grid)
    pb.set_state(state)
    z = pb.initial_guess()
    tl = TwoLevel(CACHE.problem(coarser_grid(grid)))
    tl.refresh(pb, z)
    matvec, n = pb.jacobian_operator(z)
    r = np.random.default_rng(5).standard_normal(n)
    x = tl.apply(r)
    reduction = np.linalg.norm(r - matvec(x)) / np.linalg.norm(r)
    assert reduction < 0.5, f"one two-grid cycle leaves {reduction:.2f} of the residual"


class _RandomPoreMap:
    """A stand-in pore-flow map (dense symmetric D, d0) for algebra checks."""

    def __init__(self, n, seed=3):
        a = np.random.default_rng(seed).standard_normal((n, n))
        self.D, self.d0 = a + a.T, np.zeros(n)


@pytest.mark.parametrize("state", [State(lam=0.1), State(lam=0.1, Cr=1.0), State(lam=0.1, kappa=1e-3),
                                   State(lam=0.1, kappa=1e-3, Cr=1.0)],
                         ids=["Cr=0", "Cr=1", "permeable", "permeable-Cr=1"])
def test_near_jacobian_is_the_jacobian_with_windowed_couplings(state):
    """The smoother's sparse near-field Jacobian is the exact Jacobian with K
    and D cut to the window |Δi|, |Δj| ≤ w: built here by hand from the public
    blocks and the dense K, D masked to the window, it agrees to round-off —
    for a window covering the grid (then it is the dense Jacobian) and for
    w = 1 (then it must drop the far entries the dense one has)."""
    grid = FilmGrid(2.0, 6)
    pb = CoupledProblem(grid)
    dmap = _RandomPoreMap(grid.size) if state.permeable else None
    pb.set_darcy(dmap)
    pb.set_state(state)
    z = pb.initial_guess()
    J = pb.jacobian(z)
    f = grid.free
    i, j = np.divmod(np.arange(grid.size), grid.ny)
    for w in (grid.nx, 1):
        mask = (np.abs(i[:, None] - i[None, :]) <= w) & (np.abs(j[:, None] - j[None, :]) <= w)
        K_w = pb.K * mask
        H, A, B = pb.film_blocks(z)
        App = A.toarray()
        if state.permeable:
            App += pb.pore_scale * (dmap.D * mask)[np.ix_(f, f)]
        if not state.repulsive:
            J_w = App + state.lam * (B @ K_w[:, f])
        else:
            from fem_slip.model import repulsion
            d = repulsion.derivative(H, state.Cr, state.Lr)
            J_w = np.block([[App, B.toarray()], [-state.lam * K_w[:, f], np.eye(grid.size) - K_w * d[None, :]]])
        near = near_jacobian(pb, z, w).toarray()
        assert np.abs(near - J_w).max() < 1e-12 * np.abs(J).max(), f"w={w}: near ≠ windowed Jacobian"
        if w == grid.nx:
            assert np.abs(near - J).max() < 1e-12 * np.abs(J).max(), "wide window ≠ dense Jacobian"
        else:
            dropped = np.abs(J - near) > 1e-12 * np.abs(J).max()
            assert dropped.sum() > J.size / 4, f"w=1 must cut the dense blocks ({dropped.sum()} of {J.size} dropped)"


# -- Newton's fallback, on a problem small enough to see every step ---------------------
class _Cubic:
    """F(z) = A z + z³ − b with A symmetric positive definite of condition 1e5: Newton's problem
    protocol (residual, fields, Jacobian product) with the exact Jacobian A + 3 diag(z²)."""

    def __init__(self, n=30):
        rng = np.random.default_rng(0)
        Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
        self.A = Q @ np.diag(np.logspace(0, 5, n)) @ Q.T
        self.b = rng.standard_normal(n)

    def residual(self, z):
        return self.A @ z + z**3 - self.b

    def fields(self, z):
        return z, np.ones_like(z)          # no gap: the line search's H > 0 holds

    def jacobian(self, z):
        return self.A + np.diag(3 * z**2)

    def jacobian_operator(self, z, single=False):
        return self.jacobian(z).__matmul__, z.size

    def n_unknowns(self):
        return self.b.size


class _Exact(Preconditioner):
    """The exact inverse of ``_Cubic``'s Jacobian; counts the fallbacks it is asked for (it has none)."""
    name = "exact"

    def __init__(self):
        super().__init__()
        self.asked = 0

    def _build(self, problem, z):
        self._inv = np.linalg.inv(problem.jacobian(z))
        return problem.n_unknowns()

    def apply(self, r):
        return self._inv @ r

    def fallback(self):
        self.asked += 1
        return None


def test_newton_counts_the_steps_its_fallback_takes():
    """A preconditioner with which GMRES cannot converge in its Krylov space (the identity, on
    a spectrum of five decades, two iterations) hands every step to its fallback (the exact
    inverse): Newton converges, and the report counts those steps — none when the exact
    inverse is the preconditioner itself."""
    from fem_slip.solvers.newton import newton
    Exact = _Exact

    class Identity(Preconditioner):
        name = "identity"

        def __init__(self, fallback):
            super().__init__()
            self._fb = fallback

        def _build(self, problem, z):
            return 0

        def apply(self, r):
            return np.array(r, float)

        def fallback(self):
            return self._fb

    pb = _Cubic()
    z, rep = newton(pb, np.zeros(30), 1e-10, 30, precond=Identity(Exact()), gmres_max=2)
    assert rep.converged, rep
    assert rep.iterations >= 2 and rep.fallback_steps == rep.iterations, rep
    z2, rep2 = newton(pb, np.zeros(30), 1e-10, 30, precond=Exact(), gmres_max=2)
    assert rep2.converged and rep2.fallback_steps == 0, rep2
    assert np.abs(z - z2).max() < 1e-9


def test_newton_follows_a_fallback_that_changes_itself_to_the_exact_one():
    """A preconditioner whose first fallback is itself, changed for good (``TwoLevel``'s ILU
    dropping the whole pore block), and whose next is the exact inverse: where both it and its
    changed self fail, Newton goes on to the exact one within the same step (two fallback steps
    on the first iteration, one on each later); a preconditioner that succeeds is never asked
    for a fallback (asking may change it)."""
    from fem_slip.solvers.newton import newton
    Exact = _Exact

    class Switching(Preconditioner):
        name = "switching"

        def __init__(self, exact):
            super().__init__()
            self.exact, self.switched = exact, False

        def _build(self, problem, z):
            return 0

        def apply(self, r):
            return np.array(r, float)          # the identity: fails on this spectrum, switched or not

        def fallback(self):
            if not self.switched:
                self.switched = True
                self.invalidate()
                return self
            return self.exact

    pb, exact = _Cubic(), Exact()
    pc = Switching(exact)
    z, rep = newton(pb, np.zeros(30), 1e-10, 30, precond=pc, gmres_max=2)
    assert rep.converged and pc.switched, rep
    assert rep.fallback_steps == rep.iterations + 1, rep
    assert exact.asked == 0, "the exact inverse succeeded every time: never asked"
    solo = Exact()
    assert newton(pb, np.zeros(30), 1e-10, 30, precond=solo, gmres_max=2)[1].converged and solo.asked == 0


def test_newton_goes_to_double_precision_where_single_fails():
    """Newton's GMRES uses the Jacobian's single-precision products until one GMRES call fails,
    then double ones for the rest of that solve: a problem whose single-precision product is
    wrong by 1 % (GMRES cannot reach its forcing term with it) still converges, the same as with
    double products throughout, and asked for one single-precision operator only."""
    from fem_slip.solvers.newton import newton

    class Noisy(_Cubic):
        def __init__(self):
            super().__init__()
            self.calls = []

        def jacobian_operator(self, z, single=False):
            self.calls.append(single)
            J = self.jacobian(z)
            if single:
                J = J + 0.01 * np.abs(J).max() * np.random.default_rng(len(self.calls)).standard_normal(J.shape)
            return J.__matmul__, z.size

    pb = Noisy()
    z, rep = newton(pb, np.zeros(30), 1e-10, 30, precond=_Exact(), gmres_max=10)
    assert rep.converged, rep
    assert pb.calls[0] and pb.calls.count(True) == 1 and not any(pb.calls[1:]), pb.calls
    z2, rep2 = newton(_Cubic(), np.zeros(30), 1e-10, 30, precond=_Exact(), gmres_max=10)
    assert np.abs(z - z2).max() < 1e-9 and rep.iterations == rep2.iterations
    # a preconditioner that does not allow single-precision products (the quadtree cycle) never
    # sees one
    from fem_slip.solvers.precond.quadtree_cycle import QuadtreeCycle

    class DoubleOnly(_Exact):
        single_products = False

    assert not QuadtreeCycle.single_products
    pb = Noisy()
    assert newton(pb, np.zeros(30), 1e-10, 30, precond=DoubleOnly(), gmres_max=10)[1].converged
    assert pb.calls and not any(pb.calls), pb.calls
