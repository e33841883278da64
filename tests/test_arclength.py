"""Pseudo-arclength continuation and the Moore–Spence fold solve on test
equations with known turning points."""
import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from fem_slip.solvers.arclength import trace


class Quadratic:
    """F(x, p) = x² + p: the normal form of a fold at (0, 0); branches x = ±√(−p)."""

    def residual(self, z, p):
        return z**2 + p

    def jacobian(self, z, p):
        return lambda v: 2 * z * v

    def preconditioner(self, z, p):
        return lambda v: v / max(2 * abs(z[0]), 0.1)


class Bratu:
    """−u'' = p exp(u) on (0, 1), u = 0 at both ends, second-order finite
    differences on m interior nodes. The continuous problem turns at
    p* = 3.513830719 (Bratu; e.g. Mohsen, Appl. Math. Comput. 2014); the
    discrete fold converges to it as O(h²)."""

    def __init__(self, m):
        self.m, self.h = m, 1.0 / (m + 1)
        self.L = sp.diags([-1, 2, -1], [-1, 0, 1], shape=(m, m), format="csc") / self.h**2

    def residual(self, u, p):
        return self.L @ u - p * np.exp(u)

    def _J(self, u, p):
        return (self.L - sp.diags(p * np.exp(u))).tocsc()

    def jacobian(self, u, p):
        J = self._J(u, p)
        return lambda v: J @ v

    def preconditioner(self, u, p):
        lu = spla.splu(self._J(u, p) + 1e-12 * sp.identity(self.m, format="csc"))
        return lu.solve


def test_quadratic_fold_is_rounded_and_located_exactly():
    b = trace(Quadratic(), np.array([1.0]), -1.0, ds=0.1, direction=1.0, p_stop=-1.0, max_steps=200)
    assert len(b.folds) == 1, b.status
    f = b.folds[0]
    assert f.converged and abs(f.p) < 1e-9 and abs(f.z[0]) < 1e-5, (f.p, f.z)
    # the other branch: the trace came back to p = −1 on x = −1
    end = b.points[-1]
    assert end.z[0] < 0 and abs(end.z[0] + np.sqrt(-end.p)) < 1e-8, (end.z, end.p)


def test_bratu_fold_location_converges_quadratically_with_a_null_vector():
    prob = Bratu(60)
    b = trace(prob, np.zeros(60), 0.0, ds=0.2, direction=1.0, max_steps=300, steps_after_fold=3)
    assert b.status == "past-fold" and len(b.folds) == 1, b.status
    f = b.folds[0]
    assert f.converged and f.residual <= 1e-9, f.history
    # quadratic convergence in the basin (r < 0.1), above the noise floor of the central-difference
    # second derivatives (~1e-10; measured from the bracket of the extrapolated steps 1.8e-1 →
    # 5.8e-4 → 2.8e-9 → 2.9e-12, from the all-tangent one 1.6e-3 → 7.5e-9 → 1.9e-12)
    h = f.history
    rates = [np.log(h[i + 1]) / np.log(h[i]) for i in range(len(h) - 1) if h[i] < 0.1 and h[i + 1] > 1e-10]
    assert rates and min(rates) > 1.8, f"orders {rates} from residuals {f.history}"
    # J φ ≈ 0 with ‖φ‖ = O(1)
    Jphi = prob.jacobian(f.z, f.p)(f.phi)
    assert np.abs(Jphi).max() < 1e-8 * np.abs(f.phi).max() * np.abs(prob.L).max()
    # the discrete fold is within O(h²) of the continuous one
    assert abs(f.p - 3.513830719) < 2e-3, f.p
    # beyond the fold the branch goes back (p falls, u grows)
    assert b.points[-1].p < f.p and b.points[-1].z.max() > f.z.max()


class ScaledBratu(Bratu):
    """Bratu scaled by h² (J = O(1), as the coupled system's scaled unknowns), with an incomplete
    LU as preconditioner: GMRES takes tens of iterations, as on the coupled system."""

    def residual(self, u, p):
        return self.h**2 * super().residual(u, p)

    def _J(self, u, p):
        return (self.h**2 * super()._J(u, p)).tocsc()

    def preconditioner(self, u, p):
        return spla.spilu(self._J(u, p), drop_tol=0.1, fill_factor=1).solve


@pytest.mark.parametrize("rtol", [1e-9, 1e-6])
def test_tangent_from_the_previous_one_solves_the_same_bordered_system(rtol):
    """The tangent solved for its correction from the previous tangent (``warm``) meets the
    bordered system to the same residual as the solve from zero, and lies within that tolerance
    of the exact tangent."""
    from fem_slip.solvers.arclength import _dF_dp, _norm_w, tangent
    prob = ScaledBratu(100)
    b = trace(prob, np.zeros(100), 0.0, ds=0.05, direction=1.0, max_steps=6)
    q0, q1 = b.points[-2], b.points[-1]             # consecutive points below the fold
    n = q1.z.size
    J, Fp = prob.jacobian(q1.z, q1.p), _dF_dp(prob, q1.z, q1.p)
    r0 = np.linalg.norm(J(q0.tangent[:-1]) + Fp * q0.tangent[-1])
    assert r0 < 1e-3, f"the previous tangent leaves {r0:.1e}: the warm start would not be taken"
    exact = tangent(prob, q1.z, q1.p, q0.tangent, rtol=1e-12, warm=False)
    import fem_slip.solvers.arclength as al
    calls = []
    solve = al._bordered_solve

    def spy(J, M, Fp, c_z, c_p, rhs_z, rhs_p, n, tol, maxiter=150):
        calls.append((rhs_p, tol))
        return solve(J, M, Fp, c_z, c_p, rhs_z, rhs_p, n, tol, maxiter)
    al._bordered_solve = spy
    try:
        tangent(prob, q1.z, q1.p, q0.tangent, rtol=rtol, warm=True)
    finally:
        al._bordered_solve = solve
    # the warm solve is for the correction: no border right-hand side, the tolerance relative to r0
    assert calls == [(0.0, pytest.approx(rtol / r0, rel=1e-6))], calls
    for warm in (False, True):
        t = tangent(prob, q1.z, q1.p, q0.tangent, rtol=rtol, warm=warm)
        assert abs(_norm_w(t[:-1], t[-1], n) - 1) < 1e-12 and t[-1] > 0
        s = t / (q0.tangent[:-1] @ t[:-1] / n + q0.tangent[-1] * t[-1])     # the unnormalised solution
        res = np.linalg.norm(J(s[:-1]) + Fp * s[-1])
        assert res <= 1.01 * rtol, f"warm={warm}: bordered residual {res:.2e} above rtol {rtol:g}"
        err = _norm_w(t[:-1] - exact[:-1], t[-1] - exact[-1], n)
        assert err < 10 * rtol, f"warm={warm}: {err:.1e} from the exact tangent at rtol {rtol:g}"


def test_the_looser_step_tangents_leave_the_fold_where_tight_ones_put_it(monkeypatch):
    """Steps away from the fold solve their tangents to TANGENT_RTOL_STEP; the fold (its bracket and
    root at TANGENT_RTOL) is where a trace with every tangent at TANGENT_RTOL locates it."""
    import fem_slip.solvers.arclength as al
    prob = ScaledBratu(100)
    folds = []
    for step_rtol in (al.TANGENT_RTOL_STEP, al.TANGENT_RTOL):
        monkeypatch.setattr(al, "TANGENT_RTOL_STEP", step_rtol)
        b = trace(prob, np.zeros(100), 0.0, ds=0.2, direction=1.0, max_steps=300, steps_after_fold=2)
        assert b.folds and b.folds[0].converged, b.status
        folds.append(b.folds[0].p)
    assert abs(folds[0] - folds[1]) < 1e-10, folds


@pytest.mark.parametrize("tp_min,ds,hidden", [(0.3, 0.2, False), (1e-12, 0.3, True)])
def test_secant_steps_find_the_fold_the_tangent_steps_find(monkeypatch, tp_min, ds, hidden):
    """Away from a fold the step's secant replaces the tangent solve; the fold found is the one a
    trace with a tangent at every point finds (SECANT_TP_MIN = ∞), with fewer tangent solves.
    `hidden`: secants kept up to the step whose secant turns, and that step's last point lies past
    the fold (its exact tangent turns against its secant): the fold between the two points before
    is bracketed by exact tangents and located all the same."""
    import fem_slip.solvers.arclength as al
    prob = ScaledBratu(100)
    calls, turned = [0], []
    real_tangent, real_exact = al.tangent, al._make_exact

    def counted(*a, **k):
        calls[0] += 1
        return real_tangent(*a, **k)

    def spy(prob, q):
        turned.append(real_exact(prob, q))
        return turned[-1]

    monkeypatch.setattr(al, "tangent", counted)
    monkeypatch.setattr(al, "_make_exact", spy)
    out = {}
    for m in (np.inf, tp_min):
        monkeypatch.setattr(al, "SECANT_TP_MIN", m)
        calls[0] = 0
        turned.clear()
        b = trace(prob, np.zeros(100), 0.0, ds=ds, direction=1.0, max_steps=300, steps_after_fold=2)
        assert len(b.folds) == 1 and b.folds[0].converged, (m, b.status, len(b.folds))
        assert all(q.exact for q in b.points) == (m == np.inf)
        out[m] = (b.folds[0].p, calls[0], sum(not q.exact for q in b.points), True in turned)
    (p_all, n_all, _, _), (p_sec, n_sec, secants, was_hidden) = out[np.inf], out[tp_min]
    assert was_hidden == hidden, "the hidden-fold path was not the one taken" if hidden else "a fold was hidden"
    # both located to the solver's tolerance (1e-9) from different brackets: measured ≤ 1.7e-9 apart
    assert abs(p_sec - p_all) < 1e-8, f"fold at p = {p_sec} with secants, {p_all} with tangents"
    assert secants > 0 and n_sec < n_all, f"tangent solves {n_sec} with secants, {n_all} without"


def test_a_fold_hidden_in_the_last_step_is_found_when_the_trace_stops(monkeypatch):
    """A trace that ends (here: stop) at a point past a fold whose secant still rises settles that
    point first: its exact tangent turns, and the fold within the last step is located."""
    import fem_slip.solvers.arclength as al
    monkeypatch.setattr(al, "SECANT_TP_MIN", 1e-12)
    prob = ScaledBratu(100)
    ref = trace(prob, np.zeros(100), 0.0, ds=0.3, direction=1.0, max_steps=300, steps_after_fold=2).folds[0].p
    b = trace(prob, np.zeros(100), 0.0, ds=0.3, direction=1.0, max_steps=300, stop=lambda q: q.p > ref - 0.01)
    assert b.status == "stopped" and len(b.folds) == 1, (b.status, len(b.folds))
    last = b.points[-1]
    assert last.exact and last.tangent[-1] < 0 and last.p < ref, "the last point is not past the fold"
    assert abs(b.folds[0].p - ref) < 1e-8


def test_fold_agrees_with_where_natural_continuation_fails():
    """Natural continuation in p (Newton from the last solution) fails just
    past the fold; the located fold lies inside its last step."""
    prob = Bratu(40)
    u, p, dp = np.zeros(40), 0.0, 0.1
    while dp > 1e-6:
        q, v, ok = p + dp, u.copy(), False
        for _ in range(30):
            r = prob.residual(v, q)
            if np.abs(r).max() < 1e-10:
                ok = True
                break
            v = v - spla.spsolve(prob._J(v, q), r)
            if not np.all(np.isfinite(v)):
                break
        if ok:
            u, p = v, q
        else:
            dp /= 2
    b = trace(prob, np.zeros(40), 0.0, ds=0.2, direction=1.0, max_steps=300, steps_after_fold=2)
    f = b.folds[0]
    assert p <= f.p <= p + 4e-6, (p, f.p)


@pytest.mark.parametrize("param,target", [("Cr", 0.5), ("lam", np.log(0.2))])
def test_coupled_branch_in_another_parameter_agrees_with_direct_solves(param, target):
    """The coupled branch in C_r (and in ln λ) from a converged state reaches
    the target parameter at the state a direct solve finds there."""
    import fem_slip
    from fem_slip import State
    from fem_slip.driver import CACHE
    from fem_slip.solvers.arclength import CoupledBranch

    s0 = State(lam=0.3, Cr=1.0)
    r0 = fem_slip.solve(s0, "coarse")
    pb = CACHE.problem(r0.grid)
    pb.set_state(s0)
    prob = CoupledBranch(pb, s0, param=param)
    p0 = prob.p_of(s0)
    b = trace(prob, pb.pack(r0.P.ravel(), r0.H.ravel()), p0, ds=0.05, direction=np.sign(target - p0),
              p_stop=target, admissible=lambda z, p: prob.admissible_p(p) and prob.gap(z, p).min() > 0)
    assert b.status == "reached", b.status
    # the last branch point lies just past the target: a direct solve at its parameter finds the same state
    q = b.points[-1]
    end = prob.state_at(q.p)
    ref = fem_slip.solve(end, "coarse")
    assert abs(prob.gap(q.z, q.p).min() - ref.H_min) < 1e-7 * ref.H_min, (end, ref.H_min)
