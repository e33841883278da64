"""Pseudo-arclength continuation through turning points, and the direct
location of a fold (a saddle-node) by the Moore–Spence extended system.

A *branch problem* is a family F(z, p) = 0 with one parameter p (the coupled
system with p = ln λ, ``CoupledBranch``, or anything with these three methods):

    residual(z, p) -> r                 (same length as z)
    jacobian(z, p) -> matvec            v ↦ J(z, p) v, J = ∂F/∂z
    preconditioner(z, p) -> apply       r ↦ ≈ J(z, p)⁻¹ r (may be poor near a fold)

Arclength is measured in the weighted norm ‖(dz, dp)‖² = ‖dz‖²/n + dp² (z is
an O(1)-scaled unknown of length n). One step from a point x0 = (z0, p0) with
unit tangent t0: predictor x0 + ds t0, corrector Newton on

    F(z, p) = 0,    ⟨t0, x − x0⟩ − ds = 0,

whose bordered Jacobian [[J, F_p], [t0_zᵀ/n, t0_p]] stays regular at a simple
fold (where J is singular); GMRES right-preconditioned with diag(M, 1),
M ≈ J⁻¹ (M J a low-rank perturbation of I even where J is singular); F_p by
central differences. A fold is where the tangent's p-component changes sign
(Keller 1977; Seydel, *Practical Bifurcation and Stability Analysis*, 2010, §4.5).

At a bracketed fold, ``locate_fold`` solves the extended system
(Moore & Spence, SIAM J. Numer. Anal. 17, 567, 1980)

    F(z, p) = 0,    J(z, p) φ = 0,    ℓᵀφ − 1 = 0

for (z, p_f, φ) by Newton (second derivatives of F by central differences of
the Jacobian action): p_f is the discrete fold to solver tolerance, not a fit.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse.linalg as spla

from .. import limits, progress
from ..fem import backend as fx

FD_EPS = 1e-6           # relative step of the central differences (F_p, second derivatives)
# the tangent-root fold: |dp/ds| at which it counts as located. Near a quadratic fold
# p(s) ≈ p_f + c (s − s*)², |dp/ds| = ε leaves ε²/(4c) in p_f: 1e-12/c, far below the discretisation's
TANGENT_ROOT_TOL = 1e-6
# the bordered tangent solve's residual: tight where the tangent's p-component is what is measured
# (the start, |dp/ds| < STEP_TP_MIN before or after the step, a sign change: the fold's bracket,
# and its root, where |dp/ds| ≤ TANGENT_ROOT_TOL must be resolved), looser on a step away from a
# fold, where the tangent only points the predictor and the arclength row.
# Measured on refined levels (stick-point, half-space map): at 1e-6 from the previous tangent its
# dp/ds differs from the 1e-9 solve's by ≤ 2e-8, at 35 % fewer GMRES iterations (52 against 81)
TANGENT_RTOL = 1e-9
TANGENT_RTOL_STEP = 1e-6
STEP_TP_MIN = 1e-3      # |dp/ds| of both tangents of a step above which its new one is the looser one
# away from a fold no tangent is solved (they were 64 % of a FEM stick-point's time): the new
# point's direction is the derivative of the quadratic through it and the last two points (the
# secant after the first step; ``_direction``), the predictor the quadratic through the last three
# (``_extrapolate``), while that direction's |dp/ds| is at least this and keeps the sign of the
# step's own. Nearer a fold, and where the sign turns, the tangents are exact (a fold's bracket and
# root need them), the previous point's too if it had none
SECANT_TP_MIN = 0.05
FOLD_METHODS = ("moore-spence", "tangent-root")


@dataclass
class BranchPoint:
    z: np.ndarray
    p: float
    tangent: np.ndarray            # unit tangent (z-part, p-part), oriented along the path
    iterations: int = 0            # corrector iterations
    exact: bool = True             # tangent solved for; False: ``_direction``'s, from the points before


@dataclass
class Fold:
    """A located turning point: F(z, p) = 0 with J(z, p) φ = 0."""
    p: float
    z: np.ndarray
    phi: np.ndarray                # the null vector, ℓᵀφ = 1
    residual: float                # ‖G‖∞ of the extended system at the end
    converged: bool
    iterations: int
    history: list = field(default_factory=list)
    method: str = "moore-spence"   # moore-spence | tangent-root (see locate_fold)


@dataclass
class Branch:
    points: list
    folds: list
    status: str                    # report.TRACE_STATUSES: reached (p passed p_stop) | past-fold
    #                                (steps_after_fold taken beyond the last fold) | fold-limit (the same
    #                                after max_folds) | stopped (the callback said so) | corrector_failed | max_steps
    message: str = ""

    @property
    def p(self) -> np.ndarray:
        return np.array([q.p for q in self.points])


def _norm_w(z, p, n):
    return float(np.sqrt(z @ z / n + p * p))


def _dF_dp(prob, z, p):
    eps = FD_EPS * max(1.0, abs(p))
    return (prob.residual(z, p + eps) - prob.residual(z, p - eps)) / (2 * eps)


def _gmres(matvec, precond, rhs, rtol, maxiter=80, accept=None):
    """Right-preconditioned GMRES: (solution or None, iterations). `accept`: also return a
    non-converged iterate whose relative residual is below it (an inexact Newton step still contracts)."""
    n = rhs.size
    count = [0]

    def op(v):
        count[0] += 1
        return matvec(precond(v))

    A = spla.LinearOperator((n, n), matvec=op, dtype=float)
    y, info = fx.gmres(A, rhs, rtol, restart=maxiter)
    if info != 0 and accept is not None:
        achieved = np.linalg.norm(rhs - op(y)) / max(np.linalg.norm(rhs), 1e-300)
        info = 0 if achieved < accept else info
    return (precond(y) if info == 0 else None), count[0]


def _bordered_solve(J, M, Fp, c_z, c_p, rhs_z, rhs_p, n, rtol, maxiter=150):
    """Solve [[J, Fp], [c_zᵀ/n, c_p]] (x, y) = (rhs_z, rhs_p) by GMRES with
    the right preconditioner diag(M, 1). Returns (x, y) or None."""
    def matvec(v):
        x, y = v[:-1], v[-1]
        return np.concatenate([J(x) + Fp * y, [c_z @ x / n + c_p * y]])

    def precond(v):
        return np.concatenate([M(v[:-1]), v[-1:]])

    sol, _ = _gmres(matvec, precond, np.concatenate([rhs_z, [rhs_p]]), rtol, maxiter)
    return None if sol is None else (sol[:-1], float(sol[-1]))


def tangent(prob, z, p, previous=None, direction=-1.0, rtol=TANGENT_RTOL, maxiter=150, warm=True):
    """Unit tangent at a solution (z, p), oriented along `previous` (a unit tangent), or with
    sign(dp) = `direction` when there is none. The bordered system [[J, F_p], [t0ᵀ/n, t0_p]] t =
    (0, 1) is solved to the residual `rtol` (its right-hand side has norm 1); with `warm`, GMRES
    solves for the correction from `previous`, which satisfies the border row exactly (‖t0‖_w = 1)
    and leaves the residual −(J t0_z + F_p t0_p), the change of the branch over one step."""
    n = z.size
    J, M, Fp = prob.jacobian(z, p), prob.preconditioner(z, p), _dF_dp(prob, z, p)
    c_z, c_p = (np.zeros(n), float(direction)) if previous is None else (previous[:-1], float(previous[-1]))
    base, rhs, rn = None, np.zeros(n), 1.0
    if previous is not None and warm:
        r0 = -(J(previous[:-1]) + Fp * previous[-1])
        if np.linalg.norm(r0) < 1.0:          # else the start from zero is the nearer one
            base, rhs, rn = previous, r0, float(np.linalg.norm(r0))
    if base is not None and rn <= rtol:
        sol = (np.zeros(n), 0.0)
    else:
        sol = _bordered_solve(J, M, Fp, c_z, c_p, rhs, 0.0 if base is not None else 1.0, n, rtol / rn, maxiter)
    if sol is None:
        raise RuntimeError("tangent: the bordered system did not converge")
    t = np.concatenate([sol[0], [sol[1]]])
    if base is not None:
        t += base
    t /= _norm_w(t[:-1], t[-1], n)
    ref = previous if previous is not None else np.concatenate([np.zeros(n), [direction]])
    if (t[:-1] @ ref[:-1] / n + t[-1] * ref[-1]) < 0:
        t = -t
    return t


def correct(prob, z0, p0, t0, ds, tol=1e-9, max_iterations=8, admissible=None, guess=None):
    """Pseudo-arclength corrector from the predictor x0 + ds t0 (or `guess`, a point (z, p) near
    the branch one step on): (z, p, iterations), or None when Newton does not converge (or leaves
    the admissible set: admissible(z, p) False)."""
    n = z0.size
    z, p = (z0 + ds * t0[:-1], p0 + ds * t0[-1]) if guess is None else (guess[0].copy(), float(guess[1]))
    for k in range(max_iterations + 1):
        if admissible is not None and not admissible(z, p):
            return None
        r = prob.residual(z, p)
        g = (t0[:-1] @ (z - z0)) / n + t0[-1] * (p - p0) - ds
        if np.max(np.abs(r)) <= tol and abs(g) <= tol:
            return z, p, k
        if k == max_iterations or not np.all(np.isfinite(r)):
            return None
        J, Fp = prob.jacobian(z, p), _dF_dp(prob, z, p)
        rtol = min(1e-3, max(1e-10, 0.1 * np.max(np.abs(r))))
        sol = _bordered_solve(J, prob.preconditioner(z, p), Fp, t0[:-1], t0[-1], -r, -g, n, rtol)
        if sol is None and hasattr(prob, "invalidate"):
            prob.invalidate()                  # a lagged preconditioner: once more with a fresh one
            sol = _bordered_solve(J, prob.preconditioner(z, p), Fp, t0[:-1], t0[-1], -r, -g, n, rtol, 300)
        if sol is None and _escalate(prob):     # and with its exact fallback
            sol = _bordered_solve(J, prob.preconditioner(z, p), Fp, t0[:-1], t0[-1], -r, -g, n, rtol, 300)
        if sol is None:
            return None
        z, p = z + sol[0], p + sol[1]
    return None


def trace(prob, z0, p0, ds=0.05, direction=-1.0, p_stop=None, max_steps=200, max_folds=2,
          steps_after_fold=5, ds_min=1e-6, ds_max=0.5, tol=1e-9, admissible=None, stop=None):
    """Trace the branch through (z0, p0) (a solution) with adaptive arclength.

    direction: initial sign of dp; p_stop: end when the branch crosses it (status reached; the
    start does not count); after each fold `steps_after_fold` more steps show the branch beyond,
    unless another fold appears in them (up to `max_folds`: bistability shows as two);
    stop(point) True ends it (stopped: e.g. contact); admissible(z, p) False rejects a corrector
    iterate (e.g. H ≤ 0), which shortens the step. Every bracketed fold is located by ``locate_fold``."""
    t = _robust_tangent(prob, z0, p0, None, direction)
    if t is None:
        return Branch([], [], "corrector_failed", f"tangent: the bordered system did not converge at the start "
                                                  f"p={p0:.8g}")
    pts, folds = [BranchPoint(z0.copy(), float(p0), t)], []
    arc = [0.0]                  # the points' arclength: the sum of their chords (weighted norm)
    after = None
    for n_step in range(max_steps):
        limits.check_time()
        progress.report(f"branch step {n_step + 1}, p = {pts[-1].p:.5g}", p=pts[-1].p)
        last = pts[-1]
        guess = _extrapolate(pts, arc, ds) if not last.exact and len(pts) >= 3 else None
        out = correct(prob, last.z, last.p, last.tangent, ds, tol, admissible=admissible, guess=guess)
        if out is None:
            ds *= 0.5
            if ds < ds_min:
                return Branch(pts, folds, "corrector_failed", f"step below {ds_min:g} at p={last.p:.8g}")
            continue
        z, p, its = out
        chord = _norm_w(z - last.z, p - last.p, z.size)
        sec = _direction(pts, arc, z, p, chord)
        if abs(sec[-1]) >= SECANT_TP_MIN and sec[-1] * last.tangent[-1] > 0:
            pts.append(BranchPoint(z, float(p), sec, its, exact=False))
            arc.append(arc[-1] + chord)
        else:
            # near a fold: exact tangents here and at the last point (one past the fold, if its
            # direction hid it: its exact tangent turns against that direction)
            n_folds = len(folds)
            failed = _settle(prob, pts, folds, tol, admissible)
            if failed:
                return Branch(pts, folds, "corrector_failed", failed)
            if len(folds) > n_folds:
                after = steps_after_fold
            loose = abs(last.tangent[-1]) >= STEP_TP_MIN
            t = _robust_tangent(prob, z, p, last.tangent, rtol=TANGENT_RTOL_STEP if loose else TANGENT_RTOL)
            if loose and t is not None and (t[-1] * last.tangent[-1] < 0 or abs(t[-1]) < STEP_TP_MIN):
                t = _robust_tangent(prob, z, p, last.tangent)     # a fold's bracket or its approach: tight
            if t is None:
                return Branch(pts, folds, "corrector_failed", f"tangent: the bordered system did not converge "
                                                              f"at p={p:.8g}")
            pts.append(BranchPoint(z, float(p), t, its))
            arc.append(arc[-1] + chord)
        t = pts[-1].tangent
        if pts[-1].exact and last.exact and t[-1] * last.tangent[-1] < 0:
            folds.append(locate_fold(prob, last, pts[-1], tol=tol, admissible=admissible))
            after = steps_after_fold              # show the branch beyond each fold
        elif after is not None:
            after -= 1
            if after <= 0 and len(folds) >= 1:
                return _ended(prob, pts, folds, tol, admissible,
                              lambda: "fold-limit" if len(folds) >= max_folds else "past-fold")
        if stop is not None and stop(pts[-1]):
            return _ended(prob, pts, folds, tol, admissible, lambda: "stopped")
        if p_stop is not None and ((last.p - p_stop) * (p - p_stop) < 0 or p == p_stop):
            return _ended(prob, pts, folds, tol, admissible, lambda: "reached")
        ds = min(ds_max, ds * (1.5 if its <= 3 else (0.7 if its >= 6 else 1.0)))
    return _ended(prob, pts, folds, tol, admissible, lambda: "max_steps")


def _direction(pts, arc, z, p, chord):
    """The unit direction at a new point (z, p), `chord` from the last one, without a tangent
    solve: the derivative of the quadratic through it and the last two points (in arclength;
    error O(ds²)), or with only one point before, the secant (error O(ds))."""
    last = pts[-1]
    n = z.size
    if len(pts) < 2:
        d = np.concatenate([z - last.z, [p - last.p]])
    else:
        s0, s1, s2 = arc[-2], arc[-1], arc[-1] + chord
        a, b = pts[-2], last
        # derivative at s2 of the Lagrange quadratic through (s0, a), (s1, b), (s2, new)
        w0 = (s2 - s1) / ((s0 - s1) * (s0 - s2))
        w1 = (s2 - s0) / ((s1 - s0) * (s1 - s2))
        w2 = (2 * s2 - s0 - s1) / ((s2 - s0) * (s2 - s1))
        d = np.concatenate([w0 * a.z + w1 * b.z + w2 * z, [w0 * a.p + w1 * b.p + w2 * p]])
    return d / _norm_w(d[:-1], d[-1], n)


def _extrapolate(pts, arc, ds):
    """The predictor one step ds on from the last point: the quadratic through the last three
    points in arclength, evaluated at s + ds (error O(ds³), against the tangent line's O(ds²):
    near contact, where the steps are short and the tolerance tight, it saves the corrector
    iteration a secant's direction costs)."""
    (a, b, c), (s0, s1, s2) = pts[-3:], arc[-3:]
    s = s2 + ds
    l0 = (s - s1) * (s - s2) / ((s0 - s1) * (s0 - s2))
    l1 = (s - s0) * (s - s2) / ((s1 - s0) * (s1 - s2))
    l2 = (s - s0) * (s - s1) / ((s2 - s0) * (s2 - s1))
    return l0 * a.z + l1 * b.z + l2 * c.z, l0 * a.p + l1 * b.p + l2 * c.p


def _settle(prob, pts, folds, tol, admissible) -> str | None:
    """The last point's exact tangent (if it had none); where it turns against its direction
    the branch folded within the last step: the point before gets its exact tangent too and the
    fold between them is located (appended to `folds`). None, or why a tangent solve failed."""
    turned = _make_exact(prob, pts[-1])
    if turned and len(pts) >= 2:
        turned = _make_exact(prob, pts[-2])
        if turned is not None and pts[-2].tangent[-1] * pts[-1].tangent[-1] < 0:
            folds.append(locate_fold(prob, pts[-2], pts[-1], tol=tol, admissible=admissible))
    if turned is None:
        return f"tangent: the bordered system did not converge at p={pts[-1].p:.8g}"
    return None


def _ended(prob, pts, folds, tol, admissible, status) -> Branch:
    """The Branch a trace returns: its last point settled first (a fold its direction hid is found
    there); `status()` read after that (it may count the folds)."""
    failed = _settle(prob, pts, folds, tol, admissible)
    return Branch(pts, folds, "corrector_failed", failed) if failed else Branch(pts, folds, status())


def _make_exact(prob, q: BranchPoint):
    """Give q its exact tangent (tight, from its direction) if it had none: None if the solve
    failed, else whether the exact tangent's dp/ds has the other sign than the direction's (the
    branch turned between the point before q and q)."""
    if q.exact:
        return False
    t = _robust_tangent(prob, q.z, q.p, q.tangent)
    if t is None:
        return None
    turned = t[-1] * q.tangent[-1] < 0
    q.tangent, q.exact = t, True
    return turned


def _robust_tangent(prob, z, p, previous, direction=-1.0, rtol=TANGENT_RTOL):
    """The tangent to the residual `rtol`, retried where GMRES did not converge: a larger Krylov
    budget at a looser tolerance (at least 1e-7) with the same lagged preconditioner (near a fold
    one built at a nearby regular point is the better one), only then a fresh preconditioner.
    None if all fail."""
    retry = max(rtol, 1e-7)
    for rtol, maxiter, fresh in ((rtol, 150, False), (retry, 400, False), (retry, 400, True), (retry, 400, "exact")):
        if fresh == "exact" and not _escalate(prob):
            return None
        if fresh is True:
            if not hasattr(prob, "invalidate"):
                return None
            prob.invalidate()
        try:
            return tangent(prob, z, p, previous, direction, rtol=rtol, maxiter=maxiter)
        except RuntimeError:
            continue
    return None


def _escalate(prob) -> bool:
    """Switch `prob` to its preconditioner's exact fallback for the rest of the branch (an
    incomplete near-field LU's exact one, ``CoupledBranch.escalate``); False if there is none."""
    return bool(getattr(prob, "escalate", lambda: False)())


def locate_fold(prob, a: BranchPoint, b: BranchPoint, tol=1e-9, admissible=None):
    """The fold between consecutive branch points a, b whose tangents' p-components differ in
    sign: Newton on the Moore–Spence system; if that does not converge (its monolithic GMRES
    needs a good preconditioner of both J blocks, which a near-singular J lacks), the root s*
    of the tangent's p-component along the arc from a, by the Illinois secant rule on corrector
    solves: there the tangent (ż, 0) satisfies F = 0, J ż = 0, ‖ż‖ = 1 — the same extended
    system — with only well-conditioned bordered solves. ``Fold.method`` says which; a branch
    problem may name its methods, in order, as ``fold_methods`` (default: both, Moore–Spence first)."""
    history, f = [], None
    for method in getattr(prob, "fold_methods", FOLD_METHODS):
        f = (_moore_spence(prob, a, b, tol) if method == "moore-spence"
             else _tangent_root(prob, a, b, tol, admissible))
        history += f.history
        if f.converged:
            break
    f.history = history
    return f


def _tangent_root(prob, a, b, tol, admissible, max_iterations=30):
    n = a.z.size
    xa = np.concatenate([a.z, [a.p]])
    xb = np.concatenate([b.z, [b.p]])
    d = xb - xa
    s_hi = float(a.tangent[:-1] @ d[:-1] / n + a.tangent[-1] * d[-1])     # b's arclength from a
    lo, f_lo, hi, f_hi = 0.0, a.tangent[-1], s_hi, b.tangent[-1]
    side = 0
    best = None
    history = []
    for k in range(max_iterations):
        s = (lo * f_hi - hi * f_lo) / (f_hi - f_lo)                     # regula falsi (Illinois)
        out = correct(prob, a.z, a.p, a.tangent, s, tol, max_iterations=12, admissible=admissible)
        t = None if out is None else _robust_tangent(prob, out[0], out[1], a.tangent)
        if t is None:                      # the corrector or the tangent failed there: bisect instead
            s = 0.5 * (lo + hi)
            out = correct(prob, a.z, a.p, a.tangent, s, tol, max_iterations=12, admissible=admissible)
            t = None if out is None else _robust_tangent(prob, out[0], out[1], a.tangent)
            if t is None:
                break
        z, p, _ = out
        ft = t[-1]
        history.append(abs(ft))
        best = (z, p, t)
        if abs(ft) <= TANGENT_ROOT_TOL or abs(hi - lo) <= 1e-12 * max(1.0, abs(s_hi)):
            break
        if ft * f_lo > 0:
            lo, f_lo = s, ft
            if side == -1:
                f_hi *= 0.5
            side = -1
        else:
            hi, f_hi = s, ft
            if side == 1:
                f_lo *= 0.5
            side = 1
    if best is None:
        return Fold(float("nan"), a.z, a.tangent[:-1], np.inf, False, 0, history, "tangent-root")
    z, p, t = best
    phi = t[:-1] / np.max(np.abs(t[:-1]))                            # the null vector, max norm 1
    res = max(np.max(np.abs(prob.residual(z, p))), np.max(np.abs(prob.jacobian(z, p)(phi))))
    return Fold(float(p), z, phi, float(res), bool(history[-1] <= TANGENT_ROOT_TOL), len(history), history,
                "tangent-root")


def _moore_spence(prob, a: BranchPoint, b: BranchPoint, tol=1e-9, max_iterations=12):
    """Newton on the Moore–Spence system from the bracket (a, b)."""
    n = a.z.size
    # start: linear interpolation to where the tangent's p-component vanishes
    w = a.tangent[-1] / (a.tangent[-1] - b.tangent[-1])
    z = (1 - w) * a.z + w * b.z
    p = (1 - w) * a.p + w * b.p
    phi = (1 - w) * a.tangent[:-1] + w * b.tangent[:-1]        # J ż = −F_p ṗ ≈ 0 there: ż is the null vector
    ell = phi / (phi @ phi)
    phi = phi / (ell @ phi)
    history = []
    # the preconditioner of the bracket point a, kept: at the fold J is
    # singular and a preconditioner built there amplifies round-off by 1/σ_min
    M = prob.preconditioner(a.z, a.p)
    for k in range(max_iterations + 1):
        J = prob.jacobian(z, p)
        r1, r2, r3 = prob.residual(z, p), J(phi), ell @ phi - 1.0
        res = max(np.max(np.abs(r1)), np.max(np.abs(r2)), abs(r3))
        history.append(res)
        if res <= tol:
            return Fold(float(p), z, phi, float(res), True, k, history, "moore-spence")
        if k == max_iterations or not np.isfinite(res):
            break
        Fp = _dF_dp(prob, z, p)

        def Jphi_at(zz, pp):
            return prob.jacobian(zz, pp)(phi)

        eps_p = FD_EPS * max(1.0, abs(p))
        Hp = (Jphi_at(z, p + eps_p) - Jphi_at(z, p - eps_p)) / (2 * eps_p)

        def matvec(v):
            dz, dp, dphi = v[:n], v[n], v[n + 1:]
            nz = np.linalg.norm(dz)
            if nz > 0:
                e = FD_EPS * max(1.0, np.linalg.norm(z)) / nz
                Hz = (Jphi_at(z + e * dz, p) - Jphi_at(z - e * dz, p)) / (2 * e)
            else:
                Hz = np.zeros(n)
            return np.concatenate([J(dz) + Fp * dp, Hz + Hp * dp + J(dphi), [ell @ dphi]])

        def precond(v):
            return np.concatenate([M(v[:n]), [v[n]], M(v[n + 1:])])

        rhs = -np.concatenate([r1, r2, [r3]])
        # the second derivatives are central differences (relative error ~1e-7 where
        # J φ ≈ 0 cancels large terms): the inner tolerance is floored above that noise
        sol, _ = _gmres(matvec, precond, rhs, rtol=min(1e-4, max(1e-8, 0.01 * res)), maxiter=200, accept=1e-2)
        if sol is None:
            break
        z, p, phi = z + sol[:n], p + sol[n], phi + sol[n + 1:]
    return Fold(float(p), z, phi, float(history[-1]), False, len(history) - 1, history, "moore-spence")


class CoupledBranch:
    """The coupled system of a ``CoupledProblem`` as a branch problem in one parameter, the
    others of `state` fixed: `param` "lam" (p = ln λ), "Cr" (p = C_r) or "kappa" (p = κ̄; the
    problem needs its pore-flow map); ``admissible_p(p)``: p valid (C_r, κ̄ ≥ 0).

    `precond` (``precond.protocol``; default the dense reduced LU in double precision: single
    precision would cap the bordered solves at ~1e-7) is refreshed when p has moved by more than
    `refresh_dp`, after `refresh_uses` uses (lagging only slows GMRES; near a fold one from a
    nearby regular point beats one at the fold), or when z has moved by more than `refresh_dz`
    (relative, max norm: near a fold z changes while p hardly does)."""

    PARAMS = ("lam", "Cr", "kappa")
    # the tangent root alone locates the folds here: Moore–Spence does not converge on the
    # coupled system with these preconditioners (its monolithic GMRES fails at the first step;
    # on `default` the two doomed attempts cost 8.4 s of a 26 s trace)
    fold_methods = ("tangent-root",)

    def __init__(self, problem, state, precond=None, refresh_dp=0.01, refresh_uses=12, refresh_dz=0.05,
                 param="lam"):
        from .precond import ReducedLU
        if param not in self.PARAMS:
            raise ValueError(f"param={param!r} is unknown; valid: {', '.join(self.PARAMS)}")
        self.problem, self.state, self.param = problem, state, param
        self.pc = precond or ReducedLU(dtype=np.float64)
        self.refresh_dp, self.refresh_uses, self.refresh_dz = refresh_dp, refresh_uses, refresh_dz
        self._p_ref, self._z_ref, self._uses = None, None, 0
        self.refreshes = 0

    def invalidate(self):
        """The next preconditioner call refreshes."""
        self._p_ref = None

    def escalate(self) -> bool:
        """Replace the preconditioner by its fallback (the exact near-field LU behind the incomplete
        one, ``precond.TwoLevel``) for the rest of the branch, refreshed at the next call; False if
        it has none (a bordered solve that failed with it fresh has nothing better to try)."""
        fb = getattr(self.pc, "fallback", lambda: None)()
        # one that changed itself: past TwoLevel's whole pore block to its exact one; a split cycle
        # switched to the whole near-field LU is tried as it is
        if fb is self.pc and not getattr(fb, "split_switched", False):
            fb = fb.fallback()
        if fb is None:
            return False
        self.pc = fb
        self.invalidate()
        return True

    def p_of(self, state) -> float:
        """The branch parameter of a state."""
        return float(np.log(state.lam)) if self.param == "lam" else float(getattr(state, self.param))

    def admissible_p(self, p) -> bool:
        return self.param == "lam" or p >= 0.0

    def state_at(self, p):
        value = float(np.exp(p)) if self.param == "lam" else max(float(p), 0.0)
        return self.state.with_(**{self.param: value})

    def _at(self, p):
        self.problem.set_state(self.state_at(p))

    def residual(self, z, p):
        self._at(p)
        return self.problem.residual(z)

    def jacobian(self, z, p):
        self._at(p)
        matvec, _ = self.problem.jacobian_operator(z)
        return matvec

    def preconditioner(self, z, p):
        self._uses += 1
        if (self._p_ref is None or abs(p - self._p_ref) > self.refresh_dp or self._uses > self.refresh_uses
                or np.max(np.abs(z - self._z_ref)) > self.refresh_dz * max(1.0, np.max(np.abs(self._z_ref)))):
            self._at(p)
            self.pc.refresh(self.problem, z)
            self._p_ref, self._z_ref, self._uses = p, z.copy(), 0
            self.refreshes += 1
        return self.pc.apply

    def gap(self, z, p) -> np.ndarray:
        self._at(p)
        return self.problem.fields(z)[1]


def classify(branch, gap_min, h_contact):
    """How a traced branch of the coupled system ends: (status, λ_s, H_s,
    beyond) with gap_min[i] the H_min of branch point i and p = ln λ; the
    statuses are the branch ends of ``solvers.report``.

    fold          the first located fold (λ_s = λ_f; H_s left to the caller);
                  beyond: λ of a second fold, and the contact λ on the branch
                  beyond it (None where there is none);
    contact       H_min fell below h_contact without a turn: λ_s is H_min(λ)
                  extrapolated linearly to zero from the last two points, H_s = 0;
    slips         the branch crossed p_stop with an open gap;
    solver_failed the trace could not go on (or a fold was not located)."""
    lam = np.exp(branch.p)
    if branch.folds:
        f = branch.folds[0]
        beyond = {"lambda_fold2": float(np.exp(branch.folds[1].p)) if len(branch.folds) > 1 else None,
                  "contact_beyond": float(lam[-1]) if gap_min[-1] < h_contact else None}
        return ("fold" if f.converged else "solver_failed"), float(np.exp(f.p)), None, beyond
    if branch.status == "stopped" and gap_min[-1] < h_contact:
        l1, l2, h1, h2 = lam[-2], lam[-1], gap_min[-2], gap_min[-1]
        lam_c = l2 - h2 * (l2 - l1) / (h2 - h1) if h2 != h1 else l2
        return "contact", float(lam_c), 0.0, {}
    if branch.status == "reached":
        return "slips", None, None, {}
    return "solver_failed", None, None, {}


# -- the one branch tracer of the coupled system ------------------------------------
H_CONTACT = 1e-4        # H_min [h0] below which a traced branch has reached contact


@dataclass(frozen=True)
class EndRules:
    """How ``trace_to_end`` follows a branch of the coupled system down in p = ln λ and where it
    stops. Fixed gap rules: an iterate with H_min ≤ 0 is not admissible (the step shortens),
    H_min < h_contact ends the trace at contact."""
    ds: float                       # first arclength step
    ds_max: float = 0.5             # largest arclength step
    p_stop: float | None = None     # ln λ where the branch has slipped far enough (None: no floor)
    max_steps: int = 200
    steps_after_fold: int = 5       # steps beyond each fold, to show the branch there
    h_contact: float = H_CONTACT    # [h0]
    stop_at_turn: bool = False      # also end at the first point moving up in λ
    deadline: float | None = None   # time.monotonic() after which the trace ends


@dataclass
class BranchEnd:
    """A traced branch and how it ends (``classify``): status a branch end of ``solvers.report``
    (fold | contact | slips | solver_failed), lambda_s the fold or contact λ, H_s the gap there
    [h0] (0 at contact), gaps[i] the H_min of branch.points[i]; lambda_fold2, contact_beyond:
    what lies beyond a fold (None where nothing)."""
    status: str
    lambda_s: float | None
    H_s: float | None
    branch: Branch
    gaps: np.ndarray
    lambda_fold2: float | None = None
    contact_beyond: float | None = None


def trace_to_end(prob, z0, p0, rules: EndRules) -> BranchEnd:
    """Trace the branch of `prob` (a ``CoupledBranch``) down from the solution (z0, p0 = ln λ0)
    by ``trace`` under `rules`, and classify its end."""
    def gap_min(z, p):
        return float(prob.gap(z, p).min())

    def stop(q):
        return (gap_min(q.z, q.p) < rules.h_contact or (rules.stop_at_turn and q.tangent[-1] > 0)
                or (rules.deadline is not None and time.monotonic() > rules.deadline))
    branch = trace(prob, z0, p0, ds=rules.ds, direction=-1.0, p_stop=rules.p_stop, max_steps=rules.max_steps,
                   steps_after_fold=rules.steps_after_fold, ds_max=rules.ds_max,
                   admissible=lambda z, p: gap_min(z, p) > 0.0, stop=stop)
    gaps = np.array([gap_min(q.z, q.p) for q in branch.points])
    if not branch.points:
        return BranchEnd("solver_failed", None, None, branch, gaps)
    status, lam_s, h_s, beyond = classify(branch, gaps, rules.h_contact)
    if status == "fold":
        h_s = gap_min(branch.folds[0].z, branch.folds[0].p)
    return BranchEnd(status, lam_s, h_s, branch, gaps, **beyond)
