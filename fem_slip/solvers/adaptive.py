"""Adaptive refinement: a state solved on a sequence of quadtree film grids
until the estimated relative error of its observables is below a request.

The loop (docs/refinement.md, The loop and the error estimate):

1. *Reach the state* on the root grid, directly, or — below λ0 = `lam_start` —
   by continuation in log λ from λ0, re-refining the mesh after every
   converged step (the outlet constriction narrows as λ falls).
2. *Refine at the state*: level k refines every leaf outside the band
   OUTER_BAND along ∂Ω₂ whose indicator (``model.quadtree.refinement_indicator``)
   exceeds τ_k = τ_{k−1}/2, halved further until the level has ≥ GROWTH × the
   nodes of the last (two nearly equal meshes make the estimate meaningless),
   transfers the solution (exact Q1 interpolation) and solves by Newton from
   it. The observables O_k = (H_min, F_D, F_L, Q) of successive levels give
   the error estimate e_k (``estimate``); the loop stops when every
   e_k ≤ accuracy · |O_k| after at least MIN_LEVELS levels
   (benchmarks/bench_accuracy.py checks the estimate at 4× tighter accuracy).

Each grid gets a fresh ``CoupledProblem``, its Newton the preconditioner ``precond.policy``
chooses for a quadtree (the two-level cycle on the root grid, O(N) memory); ``levels.Levels``.
"""
from __future__ import annotations

import logging
import time
import weakref
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from ..model.coupled import CoupledProblem
from ..model.porous.fem_map import DarcyFEM
from ..model.porous.halfspace_map import DarcyHalfSpace
from ..model.porous.meshes import FilmCapSpec
from ..model.grid import FilmGrid
from ..model.observables import OBSERVABLES
from ..model.quadtree import QuadGrid, refinement_indicator
from .. import limits, progress
from ..options import PoreFlowOptions
from ..params import State
from .continuation import MIN_STEP
from .levels import Level, Levels
from .newton import GMRES_MAX, newton
from .precond import ReducedLU, TwoLevel, policy
from .precond.multilevel import quadtree_transfer
from .precond.quadtree_cycle import CycleLevel, QuadtreeCycle, chain
from .report import SolverReport, residual_norm

LOG = logging.getLogger(__name__)

TAU0 = 0.125           # first level's indicator threshold (relative interpolation error per leaf)
TAU_PATH = 0.125       # threshold kept along a continuation path
R_MIN, R_MAX, R_ASSUMED = 0.5, 0.8, 0.5
MAX_LEVELS = 9
MIN_LEVELS = 3         # an estimate needs an observed ratio: three levels at least
GROWTH = 1.3           # every level has at least 1.3× the nodes of the previous one
TAU_MIN = 1e-4
MAX_NODES = 400_000
# the band along ∂Ω₂ kept at the root spacing: the film there follows its outer solution (B),
# the pressure is < 1e-3 of its peak, and refining it makes the deflection fall back from nested
# boxes to the whole-lattice FFT (18 GB at λ = 1e-3, accuracy 0.0025; docs/refinement.md)
OUTER_BAND = 0.75
PATH_STEP = np.log(4.0)  # first continuation step in log λ (×1.5 after easy steps; ×2 instead: λ = 1e-3 3.5 s slower)
PATH_ADAPT = 1         # re-refinements after each continuation step
# smallest path step in log λ of a permeable particle: a path that stalls there has met its sticking
# transition within 1 % (the stick workflow then locates it; each smaller step's Newton near the
# fold only fails more slowly)
PATH_MIN_STEP_PERMEABLE = 0.01
# Newton tolerance of the path steps and the levels, relative to the requested accuracy (the
# last level is polished to the solver's tolerance): a residual this small moves the observables
# by far less than the request (docs/refinement.md), and the iteration it saves per solve is the
# costliest one (its GMRES runs to the forcing floor)
LEVEL_TOL = 1e-4
# Krylov space of one GMRES call for a permeable particle's refined solve (and any FEM pore flow):
# its preconditioner holds the pore map's near field only, and near sticking (the Jacobian nearly
# singular on the approach to contact) GMRES needs more iterations than 60; a failed call throws
# its basis away and refactorises, and with the FEM pore flow each product is a 3D solve. The stick
# workflow's traces keep 60 with the half-space map: their bordered solves refresh instead
GMRES_MAX_PERMEABLE = 200
ORDER = {"H_min": 0.5}   # assumed convergence order in N of the node-count estimate (default 1)


@dataclass
class AdaptiveRun:
    problem: CoupledProblem | None = None
    z: np.ndarray | None = None
    report: SolverReport = field(default_factory=SolverReport)
    levels: Levels = field(default_factory=Levels)
    error_estimate: dict = field(default_factory=dict)
    accuracy_reached: bool = False
    path_steps: int = 0
    # why converged levels are not the answer (memory_limit, time_limit, accuracy_not_reached):
    # problem/z hold the last converged level
    stopped: str | None = None


def estimate(values: list[float], nodes: list[int] | None = None, order: float = 1.0) -> float:
    """Absolute error estimate of the last of a sequence of level values
    (docs/refinement.md, The loop and the error estimate): the larger of

    * the geometric remainder max(|O_k − O_{k−1}|, r |O_{k−1} − O_{k−2}|) r/(1 − r),
      from the last difference and from the one before projected one level on
      (a nodal minimum on non-nested meshes does not converge monotonically);
      r the observed ratio of the differences clipped to [R_MIN, R_MAX]
      (R_ASSUMED from two values; a floor of 1/4 makes F_D's estimate at
      λ = 0.1 14 % too small);
    * with the levels' node counts N_k, the Richardson estimate of an error
      ∝ N^−order, |O_k − O_{k−1}| / ((N_k/N_{k−1})^order − 1): order = 1 for the
      integrals (second order in the local spacing; the geometric term alone
      trusts a level of only 1.35× the nodes), 1/2 for H_min (``ORDER``: the
      nodal minimum converges at first order in h)."""
    if len(values) < 2:
        return np.inf
    d1 = abs(values[-1] - values[-2])
    e_n = 0.0
    if nodes is not None:
        grow = (nodes[-1] / nodes[-2]) ** order - 1.0
        e_n = d1 / grow if grow > 0 else np.inf
    if len(values) < 3:
        return max(d1 * R_ASSUMED / (1.0 - R_ASSUMED), e_n)
    d0 = abs(values[-2] - values[-3])
    r = R_MAX if d0 == 0 else float(np.clip(d1 / d0, R_MIN, R_MAX))
    return max(max(d1, r * d0) * r / (1.0 - r), e_n)


class LevelSolver:
    """Newton on a quadtree grid, preconditioned on the root grid (also used by
    ``workflows.sticking_adaptive``, which traces branches on its grids).

    `pore` (κ̄ > 0): the pore-flow engine of every level, ``halfspace`` (the 1/r map, default)
    or ``fem`` (``PoreFlowOptions``: geometry, degree, far condition) on a cap that refines with
    the film (``meshes.FilmCapSpec``; the sphere's radius is √(R/h0) r0). The coarse correction
    of the preconditioner always uses the half-space map on the root grid."""

    def __init__(self, root: FilmGrid, tol, max_iterations, deadline, permeable=False, full_smoother=False,
                 repulsive=None, pore: PoreFlowOptions | None = None, R_over_h0: float = 10.0,
                 precond: str = "auto", gmres_max: int | None = None):
        """precond: Newton's preconditioner on the refined grids, ``SolverOptions.precond``
        (``policy.uses_quadtree_cycle``); gmres_max: the Krylov space of one GMRES call (default
        GMRES_MAX_PERMEABLE with the FEM pore flow, else newton.GMRES_MAX)."""
        self.root, self.full_smoother, self.precond = root, full_smoother, precond
        self.repulsive = full_smoother if repulsive is None else repulsive   # for the memory projection
        self.coarse = CoupledProblem(root)
        self.permeable = permeable
        self.pore = PoreFlowOptions(engine="halfspace") if pore is None else pore
        self.R_over_h0 = R_over_h0
        if permeable:       # built when a coarse correction or the cycle's root needs it
            coarse = self.coarse        # (the factory holds the problem, not this solver)
            coarse.set_darcy(lambda: DarcyHalfSpace(root, film=coarse.film), lazy=True)
        self.tol, self.max_iterations, self.deadline = tol, max_iterations, deadline
        self.gmres_max = gmres_max or (GMRES_MAX_PERMEABLE if permeable and self.pore.engine == "fem" else GMRES_MAX)
        # the quadtree cycle's levels of each live problem (a refined grid's cycle extends its
        # parent's); the root's level, with its dense K, on first need
        self._levels = weakref.WeakKeyDictionary()
        self._root_level = None
        # with repulsion, once the split cycle (film block + gap diagonal) failed on a level and
        # switched to the whole near-field Jacobian (``TwoLevel.fallback``), the finer levels,
        # whose constriction is thinner still, start with the whole one
        self._whole_smoother = False
        # likewise once the ILU's pore block on the whole pattern failed (``TwoLevel.whole_pore``):
        # the finer levels start with K_near's (near sticking each level would fail it again)
        self._pattern_pore = False

    def pore_map(self, pb):
        """The pore-flow map of problem `pb`'s quadtree (``pore``)."""
        hs = DarcyHalfSpace(pb.grid, film=pb.film, elastic=pb.elastic)
        if self.pore.engine == "halfspace":
            return hs
        o = self.pore
        Rs = float(np.sqrt(self.R_over_h0))
        res = FilmCapSpec.resolution(o.degree, pb.grid.h / self.root.h, o.geometry, Rs)
        spec = FilmCapSpec.from_quadtree(pb.grid, o.geometry, sphere_radius=Rs, **res)
        return DarcyFEM(pb.grid, spec, o.degree, o.far_bc, near=hs)

    def problem(self, grid, parent=None):
        """(CoupledProblem on `grid`, with its pore-flow map for κ̄ > 0, and its preconditioner);
        `parent`: the problem whose grid `grid` refines (its coarser levels are the cycle's); a
        level projected to exceed the memory limit is not built (limits.MemoryLimit)."""
        limits.check_level(grid.size, coupled=self.permeable or self.repulsive,
                           fem=self.permeable and self.pore.engine == "fem")
        pb = CoupledProblem(grid)
        if self.permeable:
            pb.set_darcy(self.pore_map(pb))
        if not policy.uses_two_level(grid, self.repulsive):
            return pb, ReducedLU()
        transfer = quadtree_transfer(self.root, grid)
        exact = TwoLevel(self.coarse, transfer=transfer, cycle="near", full_smoother=True)
        # the incomplete near-field LU, the exact one for a step where GMRES fails even with it
        # fresh (with repulsion the split two-level cycle acts instead); pseudo-arclength's
        # bordered solves with repulsion (full_smoother) keep the exact one
        near = exact if self.full_smoother else TwoLevel(self.coarse, transfer=transfer, cycle="near",
                                                         full_smoother=self._whole_smoother, incomplete=True,
                                                         fallback=exact)
        if self._pattern_pore and near is not exact:
            near.whole_pore = False
        # the unrefined quadtree (no parent) has no coarser level: the near-field (incomplete) LU
        if parent is not None and policy.uses_quadtree_cycle(
                grid, self.repulsive, self.permeable and self.pore.engine == "fem", self.precond):
            if self._root_level is None:
                self._root_level = CycleLevel.of(self.coarse, dense=True)
            below = self._levels.get(parent)
            levels = [self._root_level] if below is None else chain(below, parent)
            self._levels[pb] = levels
            # where GMRES fails even with a fresh cycle, Newton takes that step with the exact
            # near-field LU
            return pb, QuadtreeCycle(levels, dtype=np.float64, fallback=exact)
        return pb, near

    def newton(self, pb, pc, z0, report, tol=None):
        """Newton to `tol` (default: the solver's)."""
        z, rep = newton(pb, z0, self.tol if tol is None else tol, self.max_iterations, precond=pc,
                        deadline=self.deadline, gmres_max=self.gmres_max)
        self._whole_smoother |= bool(getattr(pc, "full_smoother", False))
        self._pattern_pore |= getattr(pc, "incomplete", False) and not getattr(pc, "whole_pore", True)
        report.merge(rep)
        return z, rep

    def solve_refined(self, refined, state, report, tol=None):
        """(problem, preconditioner, z, Newton report) at `state` on the grid
        of `refined` (``refined_grid``), Newton from its transferred P, H (to `tol`)."""
        pn, pcn = self.problem(refined.grid, refined.parent())
        P, H = refined.P, refined.H
        pn.set_state(state)
        return (pn, pcn, *self.newton(pn, pcn, pn.pack(P, H), report, tol))


def _used(pc) -> str | None:
    """The name of preconditioner `pc` if Newton built it, None if no step needed one (a level
    whose start was already converged)."""
    return pc.name if pc.factorizations else None


def same_load(pb, z, state_from, state_to):
    """Solution z of `pb` at state_from as a start at state_to (pb is left there):
    the pressure rescaled by λ_from/λ_to keeps the elastic load λP, so the gap."""
    pb.set_state(state_from)
    P, H = pb.fields(z)                  # copies
    P[pb.grid.free] *= state_from.lam / state_to.lam
    pb.set_state(state_to)
    return pb.pack(P, H)


def _observables(pb, z, state):
    """(H_min, F_D, F_L, Q as a dict, the nodal pore inflow V)."""
    P, H = pb.fields(z)
    V = pb.pore_inflow(P)
    o = pb.observables.evaluate(P, H, V, state.R_over_h0)
    return {"H_min": o.H_min, "F_D": o.F_D, "F_L": o.F_L, "Q": o.Q}, V


def _l2_change(pb, V, prev: Level) -> float:
    """‖V − Π V_prev‖ / ‖V‖ in L2 on this level's grid (Π: exact Q1
    interpolation of the previous level's field)."""
    d = V - pb.grid.transfer_from(prev.grid) @ prev.V
    M = pb.film.mass_matrix()
    return float(np.sqrt(max(d @ (M @ d), 0.0) / max(V @ (M @ V), 1e-300)))


class Refined(NamedTuple):
    """A grid refined from `parent`'s, with the parent's solution transferred to it. The parent is
    held weakly: a caller that moves on to the new level frees the old problem (with the FEM
    pore flow, its factorisation) as before."""
    grid: QuadGrid
    P: np.ndarray
    H: np.ndarray
    parent: weakref.ref


def refined_grid(pb, z, tau, state):
    """``Refined`` (new grid, P, H transferred, pb weakly) where the indicator exceeds tau,
    or None if nothing is marked."""
    g = pb.grid
    P, H = pb.fields(z)
    mark = refinement_indicator(g, H, state.lam * P + pb.repulsive_load(H)) > tau
    mark &= g.leaf_boundary_distance >= OUTER_BAND
    if not mark.any():
        return None
    gn = g.refine(mark)
    M = gn.transfer_from(g)
    return Refined(gn, M @ P, M @ H, weakref.ref(pb))


def solve_adaptive(state: State, accuracy: float, root: FilmGrid, *, tol=1e-8, max_iterations=40,
                   lam_start=0.01, deadline=None, max_nodes=MAX_NODES, pore=None, precond="auto",
                   start=None) -> AdaptiveRun:
    """Solve `state` to relative `accuracy` on quadtrees over `root` (κ̄ > 0: pore flow by
    `pore`'s engine, ``LevelSolver``; default the half-space DtN map, ``model.porous.halfspace_map``;
    `precond`: Newton's preconditioner, ``SolverOptions.precond``; `start`: (QuadGrid over `root`,
    P, H, its State), a converged state of the same particle to continue from in λ instead of
    the root grid — a sticking-point trace's branch point near a state its path cannot reach).
    Returns an AdaptiveRun (its report says whether the last level converged;
    accuracy_reached whether the estimate met the request)."""
    run = AdaptiveRun()
    rep = run.report
    t0 = time.monotonic()     # level 0's time and iterations include the root's solve and path
    sv = LevelSolver(root, max(tol, LEVEL_TOL * accuracy), max_iterations, deadline, permeable=state.permeable,
                     repulsive=state.repulsive, pore=pore, R_over_h0=state.R_over_h0, precond=precond,
                     gmres_max=GMRES_MAX_PERMEABLE if state.permeable else GMRES_MAX)
    g = QuadGrid.uniform(root.L, root.n, root.symmetric, name="adaptive") if start is None else start[0]
    pb, pc = sv.problem(g)
    pb.set_state(state)
    if start is not None:
        z, pb, pc, ok = _path(sv, pb, pc, state, rep, lam_start, run, start=start[1:])
        if not ok:
            run.problem, run.z = pb, z
            return run
        r = SolverReport(converged=True, status="converged", residual=residual_norm(pb.residual(z)))
    elif state.lam >= lam_start:
        z, r = sv.newton(pb, pc, pb.initial_guess(), rep)
        LOG.debug("root at the state: %s in %d iterations", r.status, r.iterations)
    else:
        # below λ0 the path starts at λ0 anyway; a direct attempt on the root
        # fails at a neutral wall below λ ≈ 1.4e-3 after ~20 iterations
        z, r = None, SolverReport(converged=False)
    if not r.converged and start is None:
        z, pb, pc, ok = _path(sv, pb, pc, state, rep, lam_start, run)
        if not ok:
            run.problem, run.z = pb, z
            return run
        r = SolverReport(converged=True, status="converged", residual=residual_norm(pb.residual(z)))
    # -- refinement levels at the state ------------------------------------------
    counts = (0, 0, 0)        # the report's Newton, GMRES and fallback steps when the level began
    t_own = time.monotonic()  # when the level's own solve began (level 0: after the root and path)
    solve_s = None            # [s] the last level's own solve (the next one's time estimate)
    tau = TAU0
    stopped = None            # memory_limit: the last converged level is the (non-converged) answer
    for k in range(MAX_LEVELS):
        if k > 0:
            # a level must be a real refinement (≥ GROWTH × the nodes; two nearly equal meshes give a
            # meaningless difference): where the indicator does not bind at τ (a repulsion-held film
            # varies little per leaf) the threshold falls until it does
            while True:
                tau /= 2
                nxt = refined_grid(pb, z, tau, state)
                if (nxt is not None and nxt[0].size >= GROWTH * pb.grid.size) or tau < TAU_MIN:
                    break
            if nxt is None:
                rep.message = "refinement stopped: the indicator marks no leaf"
                break
            gn = nxt[0]
            if gn.size > max_nodes:
                rep.message = f"refinement stopped: the next grid has {gn.size} nodes > {max_nodes}"
                break
            t0, counts = time.monotonic(), (rep.iterations, rep.linear_iterations, rep.fallback_steps)
            t_own, last = t0, run.levels[-1]
            progress.report(f"accuracy level {k}: {gn.size} nodes", done=k, eta_s=solve_s * gn.size
                            / max(last.grid.size, 1), nodes=gn.size, error_estimate=dict(run.error_estimate))
            try:
                pn, pcn, zn, rn = sv.solve_refined(nxt, state, rep)
            except MemoryError as e:    # projected over the limit, or an allocation failed: the last level stays
                stopped = "memory_limit"
                rep.message = (f"level {k} ({gn.size} nodes) "
                               f"{'not built' if isinstance(e, limits.MemoryLimit) else 'stopped'}: "
                               f"{limits.memory_error_text(e)}")
                break
            if not rn.converged:        # keep the last converged level as the result
                rep.message = f"level {k} ({gn.size} nodes) did not converge: {rn.status}"
                if rn.status == "time_limit":
                    stopped = "time_limit"
                break
            pb, pc, z, r = pn, pcn, zn, rn
        obs, V = _observables(pb, z, state)
        lev = Level(pb.grid, tau=tau, observables=obs, time_s=time.monotonic() - t0, unknowns=pb.n_unknowns(),
                    newton=rep.iterations - counts[0], gmres=rep.linear_iterations - counts[1],
                    preconditioner=_used(pc),
                    fallback_steps=rep.fallback_steps - counts[2])
        solve_s = time.monotonic() - t_own
        if state.permeable:
            lev.V = V
            if run.levels:
                lev.V_change = _l2_change(pb, lev.V, run.levels[-1])
        run.levels.append(lev)
        LOG.debug("level %d (τ = %g): %d nodes, h_min %.3g, H_min %.6e", k, tau, pb.grid.size, pb.grid.h,
                  obs["H_min"])
        hist = {key: [L.observables[key] for L in run.levels] for key in OBSERVABLES}
        nodes = [L.nodes for L in run.levels]
        run.error_estimate = {key: estimate(hist[key], nodes, ORDER.get(key, 1.0)) / max(abs(hist[key][-1]), 1e-300)
                              if hist[key][-1] != 0 else 0.0 for key in OBSERVABLES}
        lev.estimate = max(run.error_estimate.values())
        if k >= MIN_LEVELS - 1 and all(e <= accuracy for e in run.error_estimate.values()):
            run.accuracy_reached = True
            break
        if deadline is not None and time.monotonic() > deadline:
            rep.message = "time limit reached before the requested accuracy"
            stopped = "time_limit"
            break
    if r.converged and r.residual > tol:
        # polish the answer to the solver's tolerance; its observables (and iterations) join the level's
        # (a polish that fails, e.g. at the deadline, leaves the level as it converged)
        counts, t1 = (rep.iterations, rep.linear_iterations, rep.fallback_steps), time.monotonic()
        z_level, r_level = z, r
        z, r = sv.newton(pb, pc, z, rep, tol=tol)
        if not r.converged:
            z, r = z_level, r_level
            stopped = stopped or ("time_limit" if deadline is not None and time.monotonic() > deadline else None)
        lev = run.levels[-1]
        lev.newton += rep.iterations - counts[0]
        lev.gmres += rep.linear_iterations - counts[1]
        lev.time_s += time.monotonic() - t1
        lev.fallback_steps += rep.fallback_steps - counts[2]
        lev.preconditioner = lev.preconditioner or _used(pc)
        if r.converged:
            lev.observables, V = _observables(pb, z, state)
            if state.permeable:
                lev.V = V
    run.problem, run.z = pb, z
    rep.converged, rep.residual = r.converged, r.residual
    rep.status = "converged" if r.converged else r.status
    if r.converged and (not run.accuracy_reached or stopped is not None):
        # converged levels, not to the request: the last one is kept (``AdaptiveRun.stopped``)
        run.stopped = stopped or "accuracy_not_reached"
        rep.converged, rep.status = False, run.stopped
        rep.message = "; ".join(m for m in (_shortfall(run, accuracy), rep.message) if m)
    return run


def _shortfall(run: AdaptiveRun, accuracy: float) -> str:
    """Why the levels of `run` do not answer to `accuracy`, in one clause."""
    est = {k: v for k, v in run.error_estimate.items() if np.isfinite(v)}
    if len(run.levels) < MIN_LEVELS or not est:
        return (f"no error estimate: {len(run.levels)} converged level{'s' * (len(run.levels) != 1)}, "
                f"an estimate needs {MIN_LEVELS}")
    worst = max(est, key=est.get)
    return f"estimated relative error {est[worst]:.2g} ({worst}) > requested {accuracy:g}"


def _path(sv, pb, pc, state, rep, lam_start, run, start=None):
    """Continuation in log λ from λ0 down (or up) to λ, re-refining the mesh (threshold
    TAU_PATH) after every converged step: λ0 = lam_start below it; 4λ (at most 1) when the root
    failed at λ itself (a permeable particle near sticking, whose outlet gap the root cannot
    resolve); 1 above 1; `start` = (P, H, State) on pb's grid: from there. Returns (z, problem,
    its preconditioner, reached); the problem is at `state` exactly when reached."""
    if start is not None:
        lam0 = start[2].lam
    elif state.lam < lam_start:
        lam0 = lam_start
    else:
        lam0 = min(1.0, 4.0 * state.lam) if state.lam < 1.0 else 1.0
    s0 = state.with_(lam=lam0)
    pb.set_state(s0)
    z, r = sv.newton(pb, pc, pb.initial_guess() if start is None else pb.pack(*start[:2]), rep)
    if not r.converged:
        rep.status, rep.residual = r.status, r.residual
        return z, pb, pc, False
    cur, step = lam0, PATH_STEP
    target = np.log(state.lam)
    while True:
        # adapt at the current λ (PATH_ADAPT times at most, or until nothing is marked)
        for _ in range(PATH_ADAPT):
            nxt = refined_grid(pb, z, TAU_PATH, pb.state)
            if nxt is None:
                break
            try:
                pn, pcn, zn, r = sv.solve_refined(nxt, pb.state, rep)
            except MemoryError as e:     # a grid (or its cap) over the limit: the path goes on unrefined
                LOG.info("path refinement at λ = %.4g not built: %s", cur, e)
                break
            if not r.converged:
                break
            pb, pc, z = pn, pcn, zn
        if pb.state == state:
            return z, pb, pc, True
        sgn = np.sign(target - np.log(cur))
        last = step >= abs(target - np.log(cur))
        # the last step lands on the target state itself, not on exp(log λ)
        nxt_lam = state.lam if last else float(np.exp(np.log(cur) + sgn * step))
        zt, r = sv.newton(pb, pc, same_load(pb, z, pb.state, state.with_(lam=nxt_lam)), rep)
        rep.continuation_steps += 1
        progress.report(f"accuracy path λ = {nxt_lam:.4g} on {pb.grid.size} nodes ({state.lam:.4g} wanted)")
        LOG.debug("path λ %.4g → %.4g on %d nodes: %s in %d iterations", cur, nxt_lam, pb.grid.size,
                  r.status, r.iterations)
        run.path_steps += 1
        if r.converged:
            z, cur = zt, nxt_lam
            rep.lam_reached = cur
            if r.iterations <= 5:
                step = min(1.5 * step, np.log(4.0))
        else:
            pb.set_state(state.with_(lam=cur))
            pc.invalidate()
            step *= 0.5
            if step < (PATH_MIN_STEP_PERMEABLE if state.permeable else MIN_STEP):
                rep.status, rep.residual = r.status, r.residual
                rep.message = f"adaptive continuation stopped at λ = {cur:.4g}"
                return z, pb, pc, False
