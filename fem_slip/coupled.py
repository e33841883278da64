"""Coupled steady state of film (R), gap (G), deflection (E) and repulsion (D).

Unknowns (nodal values on the film grid):
  * C_r = 0: z = P on the free nodes. The gap is then an affine function of P,
    H = H_rigid + λ K P, so it is eliminated exactly (no repulsion work at all).
  * C_r > 0: z = (P_free, H) with the gap equation as a second block.

Residual (both blocks O(1) for all λ):
  r_P = F(P, H; φ_i) / h²                          film, a point-wise strong residual
  r_H = H − H_rigid − K (λ P + P_r(H))              gap, in units of h0

Newton's method with the exact Jacobian
  [ (A + c D)/h²  B/h²           ]   A = ∂F/∂P (H³ stiffness), B = ∂F/∂H (sparse),
  [ −λ K_{:,f}    I − K diag(P_r') ]  K the dense elastic matrix (half grid),
                                      c D the pore-flow map (κ̄ > 0 only)
(for C_r = 0 the Schur form (A + c D + λ B K_{:,f}) / h²). Each Newton step is
solved by GMRES on the exact Jacobian applied matrix-free (FFT for K),
right-preconditioned by a dense LU of the Jacobian at an earlier iterate; the
LU is refreshed only when GMRES or the step fails. A backtracking line search
keeps H > 0 and decreases ‖r‖. States below λ = 1 are reached by natural-parameter continuation
in log λ from λ = 1 with adaptive steps.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla
import scipy.sparse.linalg as spla

from . import repulsion
from .analytic import hertz_load
from .elastic import ElasticOperator, SymmetricElasticOperator
from .film import FilmProblem, boundary_pressure, rigid_gap
from .grid import FilmGrid
from .params import State


@dataclass
class SolverReport:
    """How a solve ended: the numbers a user needs to trust (or not) a result."""
    converged: bool
    residual: float
    iterations: int           # Newton iterations summed over all continuation steps
    status: str               # "converged" | "max_iterations" | "line_search_failed" | "gap_closing"
    continuation_steps: int = 0
    factorizations: int = 0
    lam_reached: float | None = None   # last λ with a converged state on the path
    history: list = field(default_factory=list)


class CoupledProblem:
    """Residual and Jacobian of the coupled system for one grid; the film forms,
    the elastic operator and its dense matrix are built once per grid and
    reused for every state."""

    def __init__(self, grid: FilmGrid):
        from .observables import ObservableForms
        self.grid = grid
        self.film = FilmProblem(grid)
        self.observables = ObservableForms(self.film)
        # on the half grid the mirror image is folded into the operator
        Op = SymmetricElasticOperator if grid.symmetric else ElasticOperator
        self.elastic = Op(grid.nx, grid.ny, grid.h)
        X, Y = grid.XY
        self.H_rigid = rigid_gap(X, Y).ravel()
        b = grid.boundary
        self.P_boundary = np.zeros(grid.size)
        self.P_boundary[b] = boundary_pressure(X.ravel()[b], Y.ravel()[b])
        self._K = None
        self.state: State | None = None
        self.darcy = None                # a DarcyFEM/DarcyBEM map (dense D, d0) for κ̄ > 0
        self._D_ff = None

    def set_darcy(self, darcy):
        self.darcy = darcy
        self._D_ff = None if darcy is None else darcy.D[np.ix_(self.grid.free, self.grid.free)]

    @property
    def pore_factor(self) -> float:
        """c = 12 κ̄ (R/h0)^{1/2}; the pore-flow load is b = c (D P + d0)."""
        s = self.state
        return 12.0 * s.kappa * np.sqrt(s.R_over_h0)

    def pore_load(self, P):
        """b_j = ∫ V φ_j for film pressure P (zeros for κ̄ = 0: no 3D work)."""
        if not self.state.permeable:
            return np.zeros(self.grid.size)
        if self.darcy is None:
            raise RuntimeError("κ̄ > 0 needs a pore-flow map: CoupledProblem.set_darcy(...)")
        return self.pore_factor * (self.darcy.D @ P + self.darcy.d0)

    @property
    def K(self) -> np.ndarray:
        if self._K is None:
            self._K = self.elastic.dense()
        return self._K

    def set_state(self, state: State):
        self.state = state

    # -- unknowns ↔ fields -------------------------------------------------------
    @property
    def n_free(self) -> int:
        return self.grid.free.size

    def n_unknowns(self) -> int:
        return self.n_free + (self.grid.size if self.state.repulsive else 0)

    def pressure(self, z):
        P = self.P_boundary.copy()
        P[self.grid.free] = z[: self.n_free]
        return P

    def deflection(self, P, H=None):
        s = self.state
        q = s.lam * P + (repulsion.pressure(H, s.Cr, s.Lr) if s.repulsive else 0.0)
        return self.elastic_apply(q)

    def fields(self, z):
        """(P, H) nodal arrays for the unknown vector z."""
        P = self.pressure(z)
        if self.state.repulsive:
            H = z[self.n_free:].copy()
        else:
            H = self.H_rigid + self.deflection(P)
        return P, H

    def pack(self, P, H):
        z = P[self.grid.free]
        return np.concatenate([z, H]) if self.state.repulsive else z.copy()

    # -- residual and Jacobian ----------------------------------------------------
    def residual(self, z):
        P, H = self.fields(z)
        self.film.set_fields(P, H)
        r = self.film.residual()
        if self.state.permeable:
            r += self.pore_load(P)
        r_P = r[self.grid.free] / self.grid.h**2
        if not self.state.repulsive:
            return r_P
        r_H = H - self.H_rigid - self.deflection(P, H)
        return np.concatenate([r_P, r_H])

    def _film_blocks(self, z):
        """(H, A/h², B/h²): the film's Jacobian blocks at z, free rows (A also
        free columns), assembled with the fields of z."""
        f, h2 = self.grid.free, self.grid.h**2
        P, H = self.fields(z)
        self.film.set_fields(P, H)
        return H, self.film.jacobian_P()[f][:, f] / h2, self.film.jacobian_H()[f] / h2

    def jacobian(self, z):
        """Dense exact Jacobian at z."""
        s, f, h2 = self.state, self.grid.free, self.grid.h**2
        H, A, B = self._film_blocks(z)
        K = self.K
        App = A.toarray()
        if s.permeable:
            App += (self.pore_factor / h2) * self._D_ff
        if not s.repulsive:
            J = B @ (s.lam * K[:, f])
            J += App
            return J
        n, m = f.size, self.grid.size
        J = np.empty((n + m, n + m))
        J[:n, :n] = App
        J[:n, n:] = B.toarray()
        J[n:, :n] = -s.lam * K[:, f]
        J[n:, n:] = -K * repulsion.derivative(H, s.Cr, s.Lr)[None, :]
        J[n:, n:][np.diag_indices(m)] += 1.0
        return J

    def jacobian_operator(self, z):
        """Exact Jacobian-vector product at z, matrix-free: sparse film blocks
        and the elastic operator by FFT (nothing dense)."""
        s, f, h2 = self.state, self.grid.free, self.grid.h**2
        H, A, B = self._film_blocks(z)
        n, m = f.size, self.grid.size
        if s.permeable:
            A = _SumOperator(A, (self.pore_factor / h2) * self._D_ff)

        def embed(v):
            e = np.zeros(m)
            e[f] = v
            return e

        if not s.repulsive:
            def matvec(v):
                return A @ v + B @ (s.lam * self.elastic_apply(embed(v)))
            return matvec, n
        dPr = repulsion.derivative(H, s.Cr, s.Lr)

        def matvec(v):
            v1, v2 = v[:n], v[n:]
            return np.concatenate([A @ v1 + B @ v2,
                                   v2 - self.elastic_apply(s.lam * embed(v1) + dPr * v2)])
        return matvec, n + m

    def elastic_apply(self, q):
        return self.elastic.apply(np.reshape(q, self.grid.shape)).ravel()

    # -- initial guess -------------------------------------------------------------
    def initial_guess(self, eps: float = 1.0):
        """Hertz-like start: the Hertz load (contact radius 1, indentation 1)
        scaled by (1 + eps) lifts the gap to ≥ eps/2 > 0 everywhere."""
        X, Y = self.grid.XY
        q = (1.0 + eps) * hertz_load(np.hypot(X, Y)).ravel()
        P = self.P_boundary.copy()
        P[self.grid.free] = q[self.grid.free] / self.state.lam
        return self.pack(P, self.H_rigid + self.elastic_apply(q))


def residual_norm(r) -> float:
    """Max-norm of the scaled residual (both blocks are O(1) quantities)."""
    return float(np.max(np.abs(r))) if r.size else 0.0


class _SumOperator:
    """sparse + dense, applied to vectors (the permeable film block)."""

    def __init__(self, sparse, dense):
        self.sparse, self.dense = sparse, dense

    def __matmul__(self, v):
        return self.sparse @ v + self.dense @ v


class LaggedPreconditioner:
    """Dense LU of the Jacobian at some earlier iterate, used as GMRES
    preconditioner; refreshed only when GMRES stops converging quickly."""

    def __init__(self):
        self.lu = None
        self.factorizations = 0

    def refresh(self, problem, z):
        self.lu = sla.lu_factor(problem.jacobian(z), check_finite=False)
        self.factorizations += 1

    def solve(self, r):
        return sla.lu_solve(self.lu, r, check_finite=False)


def newton(problem: CoupledProblem, z0, tol=1e-8, max_iterations=40, report=None,
           min_gap=0.0, precond: LaggedPreconditioner | None = None,
           gmres_max=30):
    """Inexact Newton: GMRES on the exact (matrix-free) Jacobian, preconditioned
    by a lagged dense LU, with a backtracking line search.

    The step is cut back until H > min_gap everywhere and ‖r‖_∞ decreases
    (Armijo). The LU is refreshed when GMRES needs more than `gmres_max`
    iterations or the step fails. Returns (z, report)."""
    report = report or SolverReport(False, np.inf, 0, "max_iterations")
    precond = precond or LaggedPreconditioner()
    nfact0 = precond.factorizations
    z = z0.copy()
    r = problem.residual(z)
    rn = residual_norm(r)
    for _ in range(max_iterations):
        report.history.append(rn)
        if rn <= tol:
            report.converged, report.status, report.residual = True, "converged", rn
            break
        fresh = precond.lu is None
        if fresh:
            precond.refresh(problem, z)
        dz = _gmres(problem, z, r, precond, gmres_max, rtol=min(1e-2, 0.1 * rn))
        if dz is None and not fresh:
            precond.refresh(problem, z)
            fresh = True
            dz = _gmres(problem, z, r, precond, gmres_max, rtol=min(1e-2, 0.1 * rn))
        if dz is None:
            dz = -precond.solve(r)      # fresh exact LU: this is the Newton step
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
            precond.lu = None
            continue
        z, r, rn = zt, rt, rtn
    else:
        report.history.append(rn)
        report.status = "max_iterations"
    report.residual = rn
    report.converged = rn <= tol
    if report.converged:
        report.status = "converged"
    report.factorizations += precond.factorizations - nfact0
    return z, report


def _gmres(problem, z, r, precond, maxiter, rtol):
    """Right-preconditioned GMRES for J dz = −r; None if not converged within
    `maxiter` iterations (one restart cycle)."""
    matvec, n = problem.jacobian_operator(z)
    op = spla.LinearOperator((n, n), matvec=lambda v: matvec(precond.solve(v)))
    y, info = spla.gmres(op, -r, tol=rtol, atol=0.0, restart=maxiter, maxiter=1)
    return None if info != 0 else precond.solve(y)


def solve_state(problem: CoupledProblem, state: State, tol=1e-8, max_iterations=40,
                lam_start=1.0, z0=None, z0_state=None):
    """Steady state at `state` from an automatic start, by continuation in log λ.

    If λ ≥ lam_start the Hertz-like guess is used directly; otherwise the
    continuation walks down from lam_start (or from a given converged z0 at
    z0_state), halving the step in log λ after a failure and growing it after a
    quick success. Returns (z, report); the problem ends at `state`."""
    report = SolverReport(False, np.inf, 0, "max_iterations")
    pc = LaggedPreconditioner()       # one lagged LU serves the whole path
    if z0 is None:
        lam0 = max(state.lam, lam_start)
        # the neutral-wall state first (P only, robust from the Hertz-like guess);
        # at λ ≥ 1 the repulsion is a small perturbation of it
        problem.set_state(state.with_(lam=lam0, Cr=0.0, kappa=0.0))
        z, rep = newton(problem, problem.initial_guess(), tol, max_iterations, precond=pc)
        _merge(report, rep)
        if rep.converged and (state.repulsive or state.permeable):
            P, H = problem.fields(z)
            problem.set_state(state.with_(lam=lam0))
            pc.lu = None
            z, rep = newton(problem, problem.pack(P, H), tol, max_iterations, precond=pc)
            _merge(report, rep)
        if not rep.converged:
            report.status, report.residual = rep.status, rep.residual
            return z, report
    else:
        lam0, z = z0_state.lam, z0.copy()
        problem.set_state(z0_state)
    lam = lam0
    report.lam_reached = lam0
    path = [(lam0, problem.fields(z)[1].min())]     # (λ, H_min) of converged states
    step = np.log(4.0)               # in log λ
    while lam > state.lam * (1 + 1e-12):
        lam_next = max(state.lam, lam * np.exp(-step))
        # predictor: keep the elastic load λP (the Hertz-like scaling at low λ)
        P, H = problem.fields(z)
        P_pred = P.copy()
        P_pred[problem.grid.free] *= lam / lam_next
        problem.set_state(state.with_(lam=lam_next))
        zp = problem.pack(P_pred, H)
        zt, rep = newton(problem, zp, tol, max_iterations, precond=pc)
        _merge(report, rep)
        report.continuation_steps += 1
        if rep.converged:
            z, lam = zt, lam_next
            report.lam_reached = lam
            path.append((lam, problem.fields(z)[1].min()))
            if rep.iterations <= 5:
                step = min(step * 1.5, np.log(10.0))
        else:
            step *= 0.5
            pc.lu = None
            problem.set_state(state.with_(lam=lam))
            if step < 1e-3:
                report.status, report.residual = _path_status(path, rep.status), rep.residual
                return z, report
    problem.set_state(state)
    if z0 is not None and lam0 == state.lam:
        z, rep = newton(problem, z, tol, max_iterations, precond=pc)
        _merge(report, rep)
    report.residual = residual_norm(problem.residual(z))
    report.converged = report.residual <= tol
    report.status = "converged" if report.converged else report.status
    return z, report


def _path_status(path, status):
    """Why the continuation stopped: 'gap_closing' when H_min was falling much
    faster than any slipping branch (d ln H_min / d ln λ > 1.5 over the last
    steps: a closing gap, physical sticking or an unresolved outlet
    constriction), otherwise the Newton status of the failed step."""
    if len(path) >= 2:
        (l1, h1), (l2, h2) = path[-2], path[-1]
        if h2 < h1 and np.log(h1 / h2) / np.log(l1 / l2) > 1.5:
            return "gap_closing"
    return status


def _merge(total: SolverReport, part: SolverReport):
    total.iterations += part.iterations
    total.factorizations += part.factorizations
    total.history.extend(part.history)


# -- public entry point ----------------------------------------------------------
_PROBLEMS: dict[FilmGrid, CoupledProblem] = {}


def problem_for(grid: FilmGrid) -> CoupledProblem:
    """The cached CoupledProblem of a grid (forms, elastic matrix reused)."""
    if grid not in _PROBLEMS:
        _PROBLEMS[grid] = CoupledProblem(grid)
    return _PROBLEMS[grid]


_DARCY: dict = {}


def darcy_for(grid: FilmGrid, engine: str = "fem", geometry: str = "halfspace",
              degree: int = 1, far_bc: str = "robin", preset: str | None = None,
              spec=None):
    """The cached pore-flow map of a film grid (built once per mesh and reused
    for every state: it does not depend on λ, κ̄ or C_r). A film grid that is
    not a named preset uses the default cap mesh."""
    from .darcy import DarcyBEM, DarcyFEM
    from .meshes import CapMeshSpec
    if engine not in ("fem", "bem"):
        raise ValueError(f"darcy={engine!r} is unknown; valid: fem, bem")
    if engine == "fem" and spec is None:
        spec = CapMeshSpec.preset(preset if preset in ("coarse", "default", "fine") else "default",
                                  geometry=geometry)
    key = (grid, engine, spec, degree, far_bc)
    if key not in _DARCY:
        _DARCY[key] = (DarcyBEM(grid, film=problem_for(grid).film) if engine == "bem"
                       else DarcyFEM(grid, spec, degree, far_bc))
    return _DARCY[key]


def solve(state: State, preset: str = "default", *, grid: FilmGrid | None = None,
          tol: float = 1e-8, max_iterations: int = 40, darcy: str = "fem",
          geometry: str = "halfspace", degree: int = 1, far_bc: str = "robin", cap_spec=None):
    """Steady state of `state` on a film-grid preset (or an explicit grid).

    κ̄ > 0 uses the pore-flow map of engine `darcy` ("fem" on the cap mesh of the
    same preset, `geometry` halfspace|sphere, Lagrange `degree` 1|2, far-boundary
    condition `far_bc` robin|dirichlet; or "bem"); at κ̄ = 0 no 3D work is done.
    Returns a `Result` (fields, observables, solver report). A non-converged
    result has ``result.converged == False``; callers must not treat it as a
    solution (the CLI writes nothing then)."""
    from .result import Result

    if not isinstance(state, State):
        raise TypeError("state must be a fem_slip.State")
    grid = grid or FilmGrid.preset(preset)
    problem = problem_for(grid)          # start-up: meshes, forms, elastic matrix
    problem.K
    dmap = darcy_for(grid, darcy, geometry, degree, far_bc, grid.name, cap_spec) if state.permeable else None
    problem.set_darcy(dmap)
    t0 = time.perf_counter()
    z, report = solve_state(problem, state, tol=tol, max_iterations=max_iterations)
    wall = time.perf_counter() - t0
    P, H = problem.fields(z)
    P_r = repulsion.pressure(H, state.Cr, state.Lr)
    U_Z = problem.deflection(P, H)
    V = problem.film.mass_solve(problem.pore_load(P)) if state.permeable else np.zeros_like(P)
    obs = problem.observables.evaluate(P, H, V, state.R_over_h0)
    shape = grid.shape
    return Result(state=state, grid=grid, report=report, observables=obs,
                  P=P.reshape(shape), H=H.reshape(shape), U_Z=U_Z.reshape(shape),
                  P_r=P_r.reshape(shape), V=V.reshape(shape),
                  wall_time_s=wall, n_unknowns=problem.n_unknowns(),
                  darcy=None if dmap is None else dmap.info)
