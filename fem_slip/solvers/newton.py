"""Newton–Krylov solver for the coupled system of ``model.coupled.CoupledProblem``
(the problem supplies the residual and the Jacobian, this module owns the
iteration and its options).

Unknowns z and residual r(z) are the problem's (film block r_P on the free
nodes, gap block r_H on all nodes when C_r > 0). Each step solves J dz = −r by
GMRES on the exact matrix-free Jacobian (its convolutions in single precision
where the state and the preconditioner allow it, until a GMRES call fails with
them; then in double for the rest of the solve; ``_Precision``), right-preconditioned by a
``precond.protocol`` preconditioner (default the dense ``ReducedLU``; the
driver's ``policy`` picks), kept while GMRES converges within `gmres_max`
iterations at less Krylov work than one factorisation, refreshed otherwise or
when a step fails. A backtracking line search keeps H > min_gap and enforces
an Armijo decrease of ‖r‖_∞ (the stopping rule's full-system residual).
"""
from __future__ import annotations

import time

import numpy as np
import scipy.sparse.linalg as spla

from .. import limits
from ..fem import backend as fx
from .precond import Preconditioner, ReducedLU
from .report import SolverReport, residual_norm

ETA_FLOOR = 1e-5


# failures of the linear algebra inside a step (e.g. SuperLU's "Factor is
# exactly singular"): the solve ends with status linear_solver_failed
LINALG_ERRORS = (np.linalg.LinAlgError, RuntimeError, FloatingPointError)
STOPPED = ("line_search_failed", "linear_solver_failed", "time_limit")


GMRES_MAX = 60          # Krylov space of one GMRES call (one cycle, no restart)
FALLBACK_CHAIN = 3      # fallbacks a failed step may try in turn


def newton(problem, z0, tol=1e-8, max_iterations=40, report=None, min_gap=0.0,
           precond: Preconditioner | None = None, gmres_max=GMRES_MAX, deadline=None):
    """Inexact Newton from z0 on `problem` (its current state). Returns (z, report);
    report.status is converged | max_iterations | line_search_failed |
    linear_solver_failed (report.message says what failed) | time_limit
    (``time.monotonic()`` passed `deadline` before an iteration)."""
    report = report or SolverReport()
    precond = precond or ReducedLU()
    nfact0 = precond.factorizations
    precision = _Precision()
    z = z0.copy()
    r = problem.residual(z)
    rn = residual_norm(r)
    for _ in range(max_iterations):
        report.history.append(rn)
        if rn <= tol:
            break
        limits.check_time()                 # a workflow's --max-time (not caught as a solver failure)
        if deadline is not None and time.monotonic() > deadline:
            report.status = "time_limit"
            break
        try:
            dz, fresh = _direction(problem, z, r, rn, precond, gmres_max, report, tol, precision)
        except LINALG_ERRORS as e:
            report.status, report.message = "linear_solver_failed", f"{type(e).__name__}: {e}"
            break
        t, accepted = 1.0, False
        while t > 1e-4:
            zt = z + t * dz
            _, Ht = problem.fields(zt)
            if np.all(np.isfinite(Ht)) and Ht.min() > min_gap:
                rt = problem.residual(zt)
                rtn = residual_norm(rt)
                if np.isfinite(rtn) and rtn <= (1.0 - 1e-4 * t) * rn:
                    accepted = True
                    break
            t *= 0.5
        report.iterations += 1
        if not accepted:
            if fresh:
                report.status = "line_search_failed"
                break
            precond.invalidate()
            continue
        z, r, rn = zt, rt, rtn
    else:
        report.history.append(rn)
    report.residual = rn
    report.converged = rn <= tol
    if report.converged:
        report.status = "converged"
    elif report.status not in STOPPED:
        report.status = "max_iterations"
    report.factorizations += precond.factorizations - nfact0
    return z, report


class _Precision:
    """The precision of one Newton solve's Jacobian products: single (``jacobian_operator``'s
    float32 convolutions, relative error ~4e-7) until a GMRES call fails with them (``gmres``),
    double after: near contact the Jacobian's cancellations may amplify that error until GMRES
    cannot reach its forcing term (a float32 pore pass made Newton stall at ‖r‖ = 3e-5 at a
    stick point's anchor, κ̄ = 2.07e-4, 9 k nodes)."""

    def __init__(self):
        self.single = True

    def gmres(self, problem, z, r, precond, maxiter, rtol, fresh, report):
        """``_gmres`` in the current precision, its iterations added to `report`: (dz or None,
        the iterations of the last attempt). Single only where the preconditioner allows it
        (``single_products``). A single-precision failure is retried in double if the
        preconditioner was fresh or GMRES stopped before `maxiter` (its Arnoldi residual met the
        tolerance, the computed one did not: the products' error); a kept one's failure that
        used every iteration goes to its refresh first."""
        single = self.single and precond.single_products
        dz, nit = _gmres(problem, z, r, precond, maxiter, rtol, single)
        report.linear_iterations += nit
        if dz is None and single and (fresh or nit < maxiter):
            self.single = False
            dz, nit = _gmres(problem, z, r, precond, maxiter, rtol, False)
            report.linear_iterations += nit
        return dz, nit


def _direction(problem, z, r, rn, precond, gmres_max, report, tol, precision: _Precision):
    """The Newton direction at z: (dz, whether the preconditioner was fresh)."""
    gmres = precision.gmres
    fresh = precond.needs_refresh(z.size)
    if fresh:
        precond.refresh(problem, z)
    # forcing term: superlinear convergence, floored above the noise of the single-precision
    # preconditioner (GMRES cannot go below ~1e-7 with it), and no tighter than the step needs:
    # near the end the linear residual only has to fall below a tenth of tol (λ = 1e-3,
    # accuracy 0.01: the last step at ‖r‖ = 2.5e-7 takes 13 GMRES iterations at η = 4e-3, 22 at the floor)
    eta = min(1e-2, max(0.1 * rn, ETA_FLOOR, 0.1 * tol / rn))
    dz, nit = gmres(problem, z, r, precond, gmres_max, eta, fresh, report)
    # cost model: refactorise at the next iteration once this step's Krylov work exceeds about
    # one factorisation — (2/3) m³ flops at BLAS-3 speed against 2 m² per iteration at BLAS-2
    # speed, ≈ m/60 iterations on this hardware. Counted, not timed, so runs are reproducible.
    if dz is not None and nit > max(8, precond.cost / 60):
        precond.invalidate()
    if dz is None and not fresh:
        precond.refresh(problem, z)
        fresh = True
        dz, nit = gmres(problem, z, r, precond, gmres_max, eta, True, report)
    # an approximate preconditioner failed even fresh (near a fold or sticking point): its fallbacks
    # in turn for this step (asked only on a failure: a fallback may be the preconditioner itself,
    # changed for good; the chain ends at an exact one, e.g. the near-field or dense reduced LU)
    fb = None
    for _ in range(FALLBACK_CHAIN):
        if dz is not None:
            break
        nxt = (fb or precond).fallback()
        if nxt is None:
            break
        fb = nxt
        fb.refresh(problem, z)
        if fb is not precond:           # (a preconditioner that falls back on itself counts its own refresh)
            precond.factorizations += 1
        report.fallback_steps += 1
        dz, nit = gmres(problem, z, r, fb, gmres_max, eta, True, report)
    if dz is None:
        dz = -(fb or precond).apply(r)  # a fresh (fallback) preconditioner's step, as an approximate Newton step
    return dz, fresh


def _gmres(problem, z, r, precond, maxiter, rtol, single=False):
    """Right-preconditioned GMRES for J dz = −r: (dz, or None if not converged within
    `maxiter`; iterations used); single: the Jacobian's convolutions in float32 (2–3× faster
    FFTs on the large boxes)."""
    matvec, n = problem.jacobian_operator(z, single=single)
    count = [0]

    def op(v):
        count[0] += 1
        return matvec(precond.apply(v))

    A = spla.LinearOperator((n, n), matvec=op, dtype=float)   # dtype: no probe product
    y, info = fx.gmres(A, -r, rtol, restart=maxiter)
    return (None if info != 0 else precond.apply(y)), count[0]
