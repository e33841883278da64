"""Grid sequencing: Newton on a grid starts from the solution on the grid of
half its resolution, solved the same way (to SEQUENCE_TOL only, a guess, and by
direct Newton only) down to SEQUENCE_MIN_N. A failed level leaves the next the
Hertz-like guess; a failed direct solve of the finest hands over to continuation
(``solvers.continuation``), its first state guessed from the coarser levels."""
from __future__ import annotations

import time

import numpy as np

from ..model.grid import FilmGrid
from ..model.transfer import prolong_field
from ..options import PoreFlowOptions, SolverOptions
from ..params import State
from ..solvers.continuation import Start, solve_state
from ..solvers.levels import Level, Levels
from ..solvers.precond import ReducedLU, TwoLevel, policy
from .cache import CACHE, Cache

SEQUENCE_MIN_N = 10     # coarsest level of grid sequencing (h = L/10 = 0.3 on L = 3)
SEQUENCE_TOL = 1e-6     # residual of a sequencing level: only a starting guess, whose
                        # interpolation error (residual ~5 on the next grid) dwarfs it


def coarser_grid(grid: FilmGrid) -> FilmGrid | None:
    """The next level of grid sequencing: same domain, half the resolution (every other node of
    `grid`), or None below SEQUENCE_MIN_N."""
    if grid.n % 2 or grid.n // 2 < SEQUENCE_MIN_N:
        return None
    return FilmGrid(grid.L, grid.n // 2, grid.symmetric, name=f"{grid.name}/2", lam_max=grid.lam_max)


def hierarchy(grid: FilmGrid) -> Levels:
    """The levels of grid sequencing down from `grid` (coarsest first)."""
    grids = [grid]
    while (c := coarser_grid(grids[-1])) is not None:
        grids.append(c)
    return Levels(Level(g) for g in reversed(grids))


def coarse_pore(pore: PoreFlowOptions) -> PoreFlowOptions:
    """Pore-flow options of a coarse level: the coarse cap (it serves a guess or a correction only)."""
    return pore.with_(cap="coarse") if pore.engine == "fem" else pore


def set_up(grid, state, pore, needs_map, cache) -> Level:
    """The level of `grid` set up for `state`: its problem (with the pore-flow map when needed)
    and the factory of the preconditioner ``policy`` chooses."""
    problem, precond = cache.problem(grid), None
    dmap = cache.pore_map(grid, pore, state.R_over_h0) if needs_map else None
    if dmap is not None:          # impermeable states never read the map: keep it
        problem.set_darcy(dmap)
    if coarser_grid(grid) is not None and policy.uses_two_level(grid, state.repulsive):
        cpore = coarse_pore(pore)
        precond = lambda: _multilevel(grid, cpore, needs_map, cache, state.R_over_h0)
    else:
        problem.K                 # the dense elastic matrix, before the timer starts
    return Level(grid, problem=problem, precond=precond, darcy=dmap)


def branch_setup(grid: FilmGrid, state: State, pore: PoreFlowOptions | None = None, cache: Cache | None = None):
    """(problem, preconditioner) for tracing the branch through `state` on `grid`: the cached
    CoupledProblem with its pore-flow map set, and a fresh ``_branch_precond``."""
    pore = PoreFlowOptions() if pore is None else pore
    level = set_up(grid, state, pore, state.permeable, CACHE if cache is None else cache)
    level.problem.set_state(state)
    return level.problem, _branch_precond(level)


def _branch_precond(level) -> ReducedLU | TwoLevel:
    """The preconditioner of pseudo-arclength's bordered solves: the level's multilevel cycle
    where ``policy`` says so, else the dense LU (double)."""
    if level.precond is None or not policy.uses_two_level(level.grid, bordered=True):
        return ReducedLU(dtype=np.float64)
    return level.precond()


def _multilevel(grid, pore, needs_map, cache, R_over_h0) -> TwoLevel:
    """TwoLevel on the coarser grid, nested (a V-cycle) while that grid is too large for a dense
    LU; the dense LU as fallback on grids small enough."""
    cg = coarser_grid(grid)
    cpb = cache.problem(cg)
    if needs_map:
        cpb.set_darcy(cache.pore_map(cg, pore, R_over_h0))
    inner = _multilevel(cg, pore, needs_map, cache, R_over_h0) if cg.size > policy.DENSE_MAX and coarser_grid(cg) is not None else None
    return TwoLevel(cpb, inner, fallback=ReducedLU() if grid.size <= policy.DENSE_MAX else None)


def _prolonged(problem, res_problem, z_coarse):
    """The converged coarse state z_coarse of res_problem prolonged onto the nested finer grid
    of `problem` (at its current state) as an unknown vector.

    Cubic midpoint interpolation: the guess's fine-grid residual is 5× smaller than bilinear's
    (0.96 against 4.8 on `default`, C_r = 2), a fine Newton iteration saved with repulsion. A
    cubic gap that undershoots (below half the coarse minimum near contact) falls back to
    bilinear. The Dirichlet data (B) are exact."""
    grid, sym = problem.grid, problem.grid.symmetric
    Pc, Hc = (a.reshape(res_problem.grid.shape) for a in res_problem.fields(z_coarse))
    P = prolong_field(Pc, sym, cubic=True)
    H = prolong_field(Hc, sym, cubic=True)
    if H.min() <= 0.5 * Hc.min():
        H = prolong_field(Hc, sym, cubic=False)
    P, H = P.ravel(), H.ravel()
    P[grid.boundary] = problem.P_boundary[grid.boundary]
    return problem.pack(P, H)


def _sequence(state, levels, solver: SolverOptions, pore, needs_map, cache, continuation, start=None,
              deadline=None):
    """Solve `state` on levels (coarsest first, each set up in its place), each started from
    the previous one's converged solution; only the last may continue (`continuation`), and
    only it uses `start` and the full tolerance. Returns (level, z, report) of the last level
    solved (the finest unless the `deadline` passed)."""
    prev = None                                   # (problem, z) of the last converged level
    coarse_iterations = 0
    tol_guess = max(solver.tol, SEQUENCE_TOL)     # the tolerance of every level but the last
    for k, grid in enumerate(L.grid for L in levels):
        top, t0 = k == len(levels) - 1, time.perf_counter()
        level = levels[k] = set_up(grid, state, pore if top else coarse_pore(pore), needs_map, cache)
        problem = level.problem
        tol = solver.tol if top else tol_guess
        begin = Start(lam_start=min(1.0, grid.lam_max))
        if prev is not None:
            problem.set_state(state)
            begin.guess = _prolonged(problem, *prev)
        elif top and k > 0:
            # the coarse levels failed: the first state of a continuation path (impermeable,
            # neutral wall) is guessed from them instead
            begin.path_guess = _path_guess(problem, levels[:-1], solver.with_(tol=tol_guess), cache,
                                            deadline)
        if top and start is not None:
            if np.shape(start.P) != grid.shape or not getattr(start, "converged", False):
                raise ValueError("start must be a converged state (state, P, H) on the same grid")
            begin.state = start.state
            problem.set_state(start.state)
            begin.z0 = problem.pack(np.ravel(start.P), np.ravel(start.H))
        z, report = solve_state(problem, state, begin, tol=tol, max_iterations=solver.max_iterations,
                                continuation=continuation and top, precond=level.precond,
                                deadline=deadline)
        level.time_s, level.unknowns = time.perf_counter() - t0, problem.n_unknowns()
        level.newton, level.gmres = report.iterations, report.linear_iterations
        if report.status == "time_limit":
            break
        if not top:
            coarse_iterations += report.iterations
            prev = (problem, z) if report.converged else None
    report.coarse_iterations = coarse_iterations
    return level, z, report


def _path_guess(problem, levels, solver, cache, deadline):
    """Guess for the first state of a continuation path (impermeable, neutral
    wall: no pore-flow map) from its solution on the coarser levels."""
    def guess(start):
        level, z, report = _sequence(start, levels, solver, PoreFlowOptions(), False, cache, False,
                                     deadline=deadline)
        if not report.converged:
            return None
        problem.set_state(start)
        return _prolonged(problem, level.problem, z)
    return guess
