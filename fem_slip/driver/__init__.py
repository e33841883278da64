"""The driver: ``solve(state, grid, solver, pore)``, one steady state from options to a
``Result`` (the numerics are in ``model``, ``solvers``). Here: the checks of a request, ``solve``
and the Result; in ``cache`` the problems and pore-flow maps (a map built once per grid and
options, for κ̄ > 0 only), in ``sequence`` grid sequencing, in ``transition`` a stopped λ path's end."""
from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from .. import limits
from ..io.result import Result
from ..model import repulsion
from ..model.grid import FilmGrid, load_presets
from ..options import PoreFlowOptions, SolverOptions
from ..params import ParameterError, State, check_accuracy
from ..solvers.adaptive import LEVEL_TOL, solve_adaptive
from ..solvers.levels import Level, Levels
from ..solvers.picard import picard
from ..solvers.report import residual_norm
from .cache import CACHE, Cache, cap_spec, clear_cache
from .sequence import _sequence, branch_setup, coarser_grid, hierarchy, set_up
from .transition import _locate_transition

__all__ = ["solve", "Cache", "CACHE", "clear_cache", "cap_spec", "resolve_grid", "check_permeable_grid",
           "check_map_fits", "check_accuracy", "check_accurate_request", "check_refined_pore", "coarser_grid",
           "hierarchy", "branch_setup", "result_at"]

# Film nodes above which a permeable state is refused: its pore-flow map is a dense (nodes × nodes)
# matrix — `fine` 4753 nodes 0.18 GB, `weak` 8385 0.56 GB, `xfine` 18 721 2.8 GB, each of its
# columns a 3D solve (FEM) — the README's "xfine and weak rule out permeable particles".
PERMEABLE_MAX_NODES = 5000


def resolve_grid(grid, state: State) -> FilmGrid:
    """A FilmGrid from a preset name, "auto" (``FilmGrid.auto``) or a FilmGrid; checks that λ
    is in the grid's range."""
    if isinstance(grid, str):
        if grid != "auto" and grid not in load_presets():
            raise ParameterError(f"preset={grid!r} is unknown; valid presets: "
                                 f"{', '.join([*load_presets(), 'auto'])}")
        grid = FilmGrid.auto(state) if grid == "auto" else FilmGrid.preset(grid)
    elif not isinstance(grid, FilmGrid):
        raise TypeError("grid must be a preset name, 'auto' or a FilmGrid")
    if state.lam > grid.lam_max:
        raise ParameterError(f"lam={state.lam:g} is out of range for the film grid {grid.name!r}; "
                             f"valid range: lam <= {grid.lam_max:g} (use a larger domain, e.g. preset default)")
    if state.permeable:
        check_permeable_grid(grid)
    return grid


def check_permeable_grid(grid: FilmGrid):
    """ParameterError for a grid too large for a permeable particle's dense pore-flow map."""
    if grid.size > PERMEABLE_MAX_NODES:
        raise ParameterError(f"preset={grid.name!r} ({grid.size} nodes) is for impermeable particles only: its "
                             f"dense pore-flow map would need {8e-9 * grid.size**2:.1f} GB; valid for kappa > 0: "
                             f"grids of <= {PERMEABLE_MAX_NODES} nodes (coarse, default, fine)")


def check_map_fits(grid: FilmGrid, engine: str):
    """Refuse (ParameterError, before any work) a dense pore-flow map projected
    (``limits.dense_map_gb``) to exceed the memory limit."""
    limit, need = limits.limit_gb(), limits.dense_map_gb(grid.size, engine)
    if limit is not None and need > limit:
        raise ParameterError(f"preset={grid.name!r} ({grid.size} nodes) with kappa > 0 and engine={engine}: its "
                             f"dense pore-flow map would need {need:.2f} GB (projected), over the memory limit "
                             f"max_memory={limit:.2f} GB; valid: a coarser preset, engine=fem, or accuracy=")


def solve(state: State, grid=None, solver: SolverOptions | None = None,
          pore: PoreFlowOptions | None = None, *, start=None, cache: Cache | None = None,
          accuracy: float | None = None) -> Result:
    """Steady state of `state` (docs/formulation.md) on a film grid.

    Parameters
    ----------
    state : State
        λ, C_r, L_r, κ̄ and R/h0 of the particle and its flow.
    grid : str or FilmGrid, optional
        A preset (coarse, default, fine, xfine, weak), "auto" or a FilmGrid
        (``resolve_grid``); None: `default`.
    solver : SolverOptions, optional
        Newton with grid sequencing and continuation (default), or Picard.
    pore : PoreFlowOptions, optional
        The pore-flow map (κ̄ > 0 only: an impermeable state does no 3D work).
    start : Result, optional
        A converged state on the same grid to continue from (.state, .P, .H); with `accuracy`, a
        converged refined state of the same particle, whose quadtree the levels start from.
    cache : Cache, optional
        Where problems and maps are kept (default: ``CACHE``).
    accuracy : float, optional
        Instead of a grid: refine quadtrees over `default` (``solvers.adaptive``)
        until the estimated relative errors of H_min, F_D, F_L, Q are ≤ it
        (0 < accuracy < 1); κ̄ > 0: `pore` engine ``halfspace`` (the 1/r map,
        the default here) or ``fem`` on caps refined with the film.

    Returns
    -------
    Result
        Fields, observables, solver report; with `accuracy` also
        ``error_estimate``, ``accuracy``, ``mesh``. Not converged: no solution
        (the CLI writes nothing); ``last_converged`` is then the last
        converged state of the path or the levels, else None.
    """
    if not isinstance(state, State):
        raise TypeError("state must be a fem_slip.State")
    solver = SolverOptions() if solver is None else solver
    pore = PoreFlowOptions(engine="halfspace" if accuracy is not None else "fem") if pore is None else pore
    if not isinstance(solver, SolverOptions) or not isinstance(pore, PoreFlowOptions):
        raise TypeError("solver must be SolverOptions and pore PoreFlowOptions")
    cache = CACHE if cache is None else cache
    if accuracy is not None:
        return _solve_accurate(state, grid, solver, accuracy, start, pore)
    if solver.precond != "auto":
        raise ParameterError(f"precond={solver.precond!r} acts on refined films only; valid: with accuracy=, "
                             "or precond='auto'")
    grid = resolve_grid("default" if grid is None else grid, state)
    needs_map = state.permeable or (start is not None and start.state.permeable)
    if needs_map:
        check_map_fits(grid, pore.engine)
    # the finest level set up first: its forms, map and dense K before the timer
    level = set_up(grid, state, pore, needs_map, cache)
    t0 = time.perf_counter()
    deadline = None if solver.max_time is None else time.monotonic() + solver.max_time
    if solver.solver == "picard":
        problem = level.problem
        problem.set_state(state)
        z0 = problem.initial_guess() if start is None else problem.pack(start.P.ravel(), start.H.ravel())
        z, report = picard(problem, z0, solver.tol, omega=solver.picard_omega, rule=solver.picard_rule,
                           max_iterations=solver.picard_max_iterations, deadline=deadline)
        report.solver = "picard"
    else:
        levels = hierarchy(grid) if solver.sequence and start is None else Levels([Level(grid)])
        level, z, report = _sequence(state, levels, solver, pore, needs_map, cache,
                                     solver.continuation, start, deadline)
        problem = level.problem
        if report.status in ("stick", "fold"):
            _locate_transition(level, z, state, report, deadline)
    wall = time.perf_counter() - t0
    last = None
    if not report.converged and problem.state != state and report.lam_reached is not None:
        # the path stopped early: problem sits at its last converged state
        rn = residual_norm(problem.residual(z))
        if rn <= solver.tol:
            rep = replace(report, converged=True, status="converged", residual=rn, history=[])
            last = _result(problem, problem.state, z, rep, wall, level.darcy)
    return _result(problem, state, z, report, wall, level.darcy, last_converged=last)


def check_refined_pore(pore: PoreFlowOptions) -> PoreFlowOptions:
    """The pore-flow options of refined films (``accuracy=``): engine ``halfspace`` or ``fem``, the cap
    refined with the film (no ``cap``); a ParameterError otherwise."""
    if pore.engine == "bem":
        raise ParameterError("engine='bem' works on uniform film grids (presets) only; valid with accuracy=: "
                             "engine='fem' (caps refined with the film) or 'halfspace' (the 1/r map)")
    if pore.cap is not None:
        raise ParameterError(f"cap={pore.cap!r} has no effect with accuracy=: the caps are refined with the "
                             "film; valid: cap=None")
    return pore


def check_accurate_request(state, grid, solver, accuracy, start=None, pore=None) -> float:
    """What ``solve(…, accuracy=…)`` refuses, checked before any work (the CLI
    calls it too); returns the accuracy."""
    accuracy = check_accuracy(accuracy)
    if pore is not None:
        check_refined_pore(pore)
    if grid is not None:
        raise ParameterError("accuracy= refines its own grids from the `default` preset; "
                             "give either a grid (preset) or accuracy, not both")
    if solver.solver != "newton":
        raise ParameterError("accuracy= needs solver='newton' (it sequences its own grids)")
    root = FilmGrid.preset("default")
    if start is not None and (not start.refined or not start.converged
                              or (start.grid.L, start.grid.n0, start.grid.symmetric) != (root.L, root.n, root.symmetric)
                              or (start.state.kappa, start.state.Cr, start.state.Lr, start.state.R_over_h0)
                              != (state.kappa, state.Cr, state.Lr, state.R_over_h0)):
        raise ParameterError("start= with accuracy= must be a converged refined state (a quadtree over the "
                             "default preset) of the same particle (kappa, Cr, Lr, R_over_h0)")
    if solver.precond == "cycle" and state.repulsive:
        raise ParameterError(f"precond='cycle' needs Cr = 0 (the gap eliminated), got Cr={state.Cr:g}; "
                             "valid with Cr > 0: precond='auto'")
    return accuracy


def _solve_accurate(state, grid, solver, accuracy, start, pore) -> Result:
    """``solve(…, accuracy=…)``: adaptive quadtree refinement (solvers.adaptive)."""
    accuracy = check_accurate_request(state, grid, solver, accuracy, start, pore)
    root = FilmGrid.preset("default")
    deadline = None if solver.max_time is None else time.monotonic() + solver.max_time
    t0 = time.perf_counter()
    begin = None if start is None else (start.grid, np.ravel(start.P), np.ravel(start.H), start.state)
    run = solve_adaptive(state, accuracy, root, tol=solver.tol, max_iterations=solver.max_iterations,
                         deadline=deadline, pore=pore, precond=solver.precond, start=begin)
    wall = time.perf_counter() - t0

    def result(report, **extra):       # with its own error_estimate and accuracy dicts
        acc = {"requested": accuracy, "reached": run.accuracy_reached,
               "levels": [{"tau": L.tau, "nodes": L.nodes, "h_min": L.grid.h, **L.observables, "time_s": L.time_s,
                           "newton": L.newton, "gmres": L.gmres,
                           "gmres_per_newton": L.gmres / L.newton if L.newton else None,
                           "precond": L.preconditioner, "fallback_steps": L.fallback_steps,
                           **({} if L.V_change is None else {"V_change": L.V_change})} for L in run.levels],
               "path_steps": run.path_steps}
        return _result(run.problem, state, run.z, report, wall, run.problem.darcy, accuracy=acc,
                       error_estimate={k: float(v) for k, v in run.error_estimate.items()}, **extra)
    if run.stopped is None:
        last = None if run.report.converged else _path_end(run, solver.tol, accuracy)
        res = result(run.report, **({} if last is None else {"last_converged": last}))
    else:
        # converged levels short of the request (the next level would not fit, the time ran out,
        # the estimate exceeds it): the last converged level, with its estimate and that status,
        # is the last_converged state of a result that is not the answer
        res = result(run.report, last_converged=result(replace(run.report, converged=True)))
    if hasattr(run.problem.darcy, "release"):
        run.problem.darcy.release()    # the Result keeps the map (pore.vtu), not its factorisation
    return res


def _path_end(run, tol, accuracy) -> Result | None:
    """A refined solve that did not reach its state: the Result of the continuation's last
    converged state (its own λ), or None when none converged."""
    pb, z = run.problem, run.z
    if z is None or run.report.lam_reached is None:
        return None
    rn = residual_norm(pb.residual(z))
    if not rn <= max(tol, LEVEL_TOL * accuracy):      # the path's steps are solved to the level tolerance
        return None
    rep = replace(run.report, converged=True, status="converged", residual=rn, history=[])
    return _result(pb, pb.state, z, rep, 0.0, pb.darcy)


def result_at(problem, z, report, wall=0.0) -> Result:
    """The Result of z, a solution of `problem` at its current state (a workflow's branch point)."""
    return _result(problem, problem.state, z, report, wall, problem.darcy)


def _result(problem, state, z, report, wall, dmap, **extra) -> Result:
    """The Result of z at problem's state, labelled `state`, with the fields `extra`."""
    P, H = problem.fields(z)
    s = problem.state
    P_r = repulsion.pressure(H, s.Cr, s.Lr)
    U_Z = problem.deflection(P, H)
    V = problem.pore_inflow(P)
    obs = problem.observables.evaluate(P, H, V, s.R_over_h0)
    shape = problem.grid.shape
    return Result(state=state, grid=problem.grid, report=report, observables=obs,
                  P=P.reshape(shape), H=H.reshape(shape), U_Z=U_Z.reshape(shape),
                  P_r=P_r.reshape(shape), V=V.reshape(shape),
                  wall_time_s=wall, n_unknowns=problem.n_unknowns(),
                  darcy=None if dmap is None else dmap.info,
                  pore_map=dmap if hasattr(dmap, "pore_pressure") else None, **extra)
