"""The driver: ``solve(state, grid, solver, pore)`` — one steady state, from
options to a ``Result``. It owns the policy (which preconditioner, which
start), the grid hierarchy of grid sequencing and the in-memory cache of
problems and pore-flow maps; the numerics are below it (``model``,
``solvers``).

Policy, measured (docs/solver.md, docs/performance.md):

* Newton starts from the solution on the grid of half the resolution,
  solved the same way, recursively down to SEQUENCE_MIN_N — a loop over the
  grid hierarchy, coarsest first; a level solves to SEQUENCE_TOL only (it is
  just a guess) and by direct Newton only. If a level fails, the next one
  starts from the Hertz-like guess; if the finest level's direct solve fails,
  continuation takes over (``solvers.continuation``), its first state guessed
  from the coarser levels.
* Preconditioner: the dense reduced LU (``precond.ReducedLU``) up to
  DENSE_MAX nodes at C_r = 0 below TWO_LEVEL_MIN nodes; else the multilevel
  cycle (``precond.TwoLevel``) with the dense LU as its fallback for hard
  steps on grids up to DENSE_MAX.
* A permeable state builds its pore-flow map once per (grid, options) and
  keeps it in the cache; an impermeable one never builds one; coarse
  sequencing levels and preconditioner levels use the `coarse` cap.
"""
from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import replace

import numpy as np

from . import limits
from .io.result import Result
from .model import repulsion
from .model.coupled import CoupledProblem
from .model.grid import FilmGrid, load_presets
from .model.porous.bem_map import DarcyBEM
from .model.porous.fem_map import MAP_STORE, DarcyFEM
from .model.porous.meshes import CapMeshSpec
from .model.transfer import prolong_field
from .options import CAP_PRESETS, PoreFlowOptions, SolverOptions
from .params import ParameterError, State
from .solvers.adaptive import solve_adaptive
from .solvers.arclength import CoupledBranch, EndRules, trace_to_end
from .solvers.continuation import Start, solve_state
from .solvers.newton import LINALG_ERRORS
from .solvers.picard import picard
from .solvers.precond import ReducedLU, TwoLevel
from .solvers.report import PATH_STATUS_OF_END, residual_norm

DENSE_MAX = 3000        # grid nodes above which Newton never uses the dense reduced LU
TWO_LEVEL_MIN = 1500    # grid nodes from which C_r = 0 uses the two-level preconditioner
# Film nodes above which a permeable state is refused: the pore-flow map is a dense
# (nodes × nodes) matrix — `fine` 4753 nodes 0.18 GB, `weak` 8385 0.56 GB, `xfine`
# 18 721 2.8 GB, each of its columns a 3D solve (FEM) — the README's "xfine and
# weak rule out permeable particles".
PERMEABLE_MAX_NODES = 5000
SEQUENCE_MIN_N = 10     # coarsest level of grid sequencing (h = L/10 = 0.3 on L = 3)
SEQUENCE_TOL = 1e-6     # residual of a sequencing level: only a starting guess, whose
                        # interpolation error (residual ~5 on the next grid) dwarfs it


# -- the in-memory cache ------------------------------------------------------------
class Cache:
    """Problems (compiled film forms, elastic operator and its dense matrix) per
    film grid and pore-flow maps per (grid, engine, cap, degree, far condition),
    each kept in least-recently-used order up to its size limit. A problem is
    reused by every state on its grid, a map by every permeable state; neither
    depends on λ, κ̄ or C_r. ``clear()`` empties both. `store`: where FEM maps
    are kept between processes (a ``storage.DiskStore``; default
    ``fem_map.MAP_STORE`` in the user cache directory; None: nowhere) — the
    on-disk layer is pluggable and separate from this in-memory one."""

    def __init__(self, max_problems: int = 12, max_maps: int = 8, store=MAP_STORE):
        for name, v in (("max_problems", max_problems), ("max_maps", max_maps)):
            if int(v) != v or v < 1:
                raise ParameterError(f"{name}={v!r} is out of range; valid range: integer >= 1")
        self.max_problems, self.max_maps, self.store = int(max_problems), int(max_maps), store
        self._problems: OrderedDict = OrderedDict()
        self._maps: OrderedDict = OrderedDict()

    @staticmethod
    def _get(store, key, limit, build):
        if key in store:
            store.move_to_end(key)
            return store[key]
        value = store[key] = build()
        while len(store) > limit:
            store.popitem(last=False)
        return value

    def problem(self, grid: FilmGrid) -> CoupledProblem:
        """The CoupledProblem of `grid` (built on first use)."""
        return self._get(self._problems, grid, self.max_problems, lambda: CoupledProblem(grid))

    def pore_map(self, grid: FilmGrid, pore: PoreFlowOptions):
        """The pore-flow map of `grid` for options `pore` (built on first use)."""
        spec = cap_spec(grid, pore) if pore.engine == "fem" else None
        key = (grid, pore.engine, spec, pore.degree, pore.far_bc)
        if pore.engine == "bem":
            build = lambda: DarcyBEM(grid, film=self.problem(grid).film)
        else:
            build = lambda: DarcyFEM(grid, spec, pore.degree, pore.far_bc, store=self.store)
        return self._get(self._maps, key, self.max_maps, build)

    def clear(self):
        self._problems.clear()
        self._maps.clear()

    def info(self) -> dict:
        label = lambda g: f"{g.name}(L={g.L:g}, n={g.n})"
        return {"problems": [label(g) for g in self._problems],
                "pore_maps": [f"{label(k[0])}/{k[1]}" for k in self._maps],
                "max_problems": self.max_problems, "max_maps": self.max_maps}


CACHE = Cache()


def clear_cache():
    """Empty the default in-memory cache (problems and pore-flow maps)."""
    CACHE.clear()


def cap_spec(grid: FilmGrid, pore: PoreFlowOptions) -> CapMeshSpec:
    """The cap mesh of a FEM pore-flow map: pore.cap (a preset name or a
    CapMeshSpec), else the cap preset named like the film grid, else `default`."""
    if isinstance(pore.cap, CapMeshSpec):
        return pore.cap
    name = pore.cap or (grid.name if grid.name in CAP_PRESETS else "default")
    return CapMeshSpec.preset(name, geometry=pore.geometry)


# -- grids --------------------------------------------------------------------------
def resolve_grid(grid, state: State) -> FilmGrid:
    """A FilmGrid from a preset name, "auto" (``FilmGrid.auto``: `default`,
    refined for a neutral-wall weak flow it cannot resolve) or a FilmGrid;
    checks that λ is in the grid's range."""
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
    """Refuse (ParameterError, before any work) a dense pore-flow map whose
    projected memory (``limits.dense_map_gb``) exceeds the configured limit."""
    limit, need = limits.limit_gb(), limits.dense_map_gb(grid.size, engine)
    if limit is not None and need > limit:
        raise ParameterError(f"preset={grid.name!r} ({grid.size} nodes) with kappa > 0 and engine={engine}: its "
                             f"dense pore-flow map would need {need:.2f} GB (projected), over the memory limit "
                             f"max_memory={limit:.2f} GB; valid: a coarser preset, engine=fem, or accuracy=")


def coarser_grid(grid: FilmGrid) -> FilmGrid | None:
    """The next level of grid sequencing: same domain, half the resolution (its
    nodes are every other node of `grid`), or None below SEQUENCE_MIN_N."""
    if grid.n % 2 or grid.n // 2 < SEQUENCE_MIN_N:
        return None
    return FilmGrid(grid.L, grid.n // 2, grid.symmetric, name=f"{grid.name}/2", lam_max=grid.lam_max)


def hierarchy(grid: FilmGrid) -> list[FilmGrid]:
    """[grid, coarser_grid(grid), …] down to the coarsest sequencing level."""
    levels = [grid]
    while (c := coarser_grid(levels[-1])) is not None:
        levels.append(c)
    return levels


def uses_two_level(state: State, grid: FilmGrid) -> bool:
    """Multilevel rather than dense reduced LU: on grids above DENSE_MAX;
    with repulsion always (its m × m reduction costs m³ per refresh, the
    two-level cycle a coarse LU and sparse solves — 1.5–4× faster from
    `coarse` up, measured); at C_r = 0 from TWO_LEVEL_MIN nodes (`default`:
    2–3× faster than the dense Schur LU; on `coarse` the dense LU is 15–50 %
    faster). Used only where the grid has a coarser level."""
    return grid.size > DENSE_MAX or state.repulsive or grid.size >= TWO_LEVEL_MIN


def coarse_pore(pore: PoreFlowOptions) -> PoreFlowOptions:
    """Pore-flow options of a coarse level (sequencing or preconditioner): the
    coarse cap, as it only serves a guess or a correction."""
    return pore.with_(cap="coarse") if pore.engine == "fem" else pore


# -- one level ------------------------------------------------------------------------
class _Level:
    """A grid of the hierarchy set up for a state: its problem (with the
    pore-flow map when needed) and its preconditioner factory."""

    def __init__(self, grid, state, pore, needs_map, cache):
        self.grid, self.state = grid, state
        self.problem = cache.problem(grid)
        self.map = cache.pore_map(grid, pore) if needs_map else None
        if self.map is not None:          # impermeable states never read the map: keep it
            self.problem.set_darcy(self.map)
        if coarser_grid(grid) is not None and uses_two_level(state, grid):
            cpore = coarse_pore(pore)
            self.precond = lambda: _multilevel(grid, cpore, needs_map, cache)
        else:
            self.problem.K                # the dense elastic matrix, before the timer starts
            self.precond = None


def branch_setup(grid: FilmGrid, state: State, pore: PoreFlowOptions | None = None, cache: Cache | None = None):
    """(problem, preconditioner) for tracing the branch through `state` on
    `grid` (``solvers.arclength``): the cached CoupledProblem with its
    pore-flow map set, and a fresh preconditioner by ``_branch_precond``."""
    pore = PoreFlowOptions() if pore is None else pore
    level = _Level(grid, state, pore, state.permeable, CACHE if cache is None else cache)
    level.problem.set_state(state)
    return level.problem, _branch_precond(level)


def _branch_precond(level) -> "ReducedLU | TwoLevel":
    """The bordered solves of pseudo-arclength need a strong preconditioner:
    the dense reduced LU in double precision wherever it fits (DENSE_MAX; the
    two-level cycle failed them at 1e-9 with repulsion, measured), the
    level's multilevel cycle beyond."""
    if level.grid.size <= DENSE_MAX or level.precond is None:
        return ReducedLU(dtype=np.float64)
    return level.precond()


def _multilevel(grid, pore, needs_map, cache) -> TwoLevel:
    """TwoLevel on the coarser grid, nested (a V-cycle) while that grid is too
    large for a dense LU; the dense LU as fallback on grids small enough."""
    cg = coarser_grid(grid)
    cpb = cache.problem(cg)
    if needs_map:
        cpb.set_darcy(cache.pore_map(cg, pore))
    inner = (_multilevel(cg, pore, needs_map, cache)
             if cg.size > DENSE_MAX and coarser_grid(cg) is not None else None)
    return TwoLevel(cpb, inner, fallback=ReducedLU() if grid.size <= DENSE_MAX else None)


def _prolonged(problem, res_problem, z_coarse):
    """The converged coarse state z_coarse of res_problem prolonged onto the
    nested finer grid of `problem` (at its current state) as an unknown vector.

    Cubic midpoint interpolation: the fine-grid residual of the guess is 5×
    smaller than with bilinear interpolation (4.8 → 0.96 on `default`,
    C_r = 2), which saves a fine Newton iteration with repulsion. A cubic gap
    that undershoots (below half the coarse minimum near contact) falls back
    to bilinear. The Dirichlet data (B) are exact."""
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
    """Solve `state` on levels (coarsest first), each level started from the
    previous one's converged solution. Only the last level may continue
    (`continuation`), and only it uses `start` and the full tolerance.
    Returns (level, z, report) of the last level solved (the finest unless
    the `deadline` passed)."""
    prev = None                                   # (problem, z) of the last converged level
    coarse_iterations = 0
    tol_guess = max(solver.tol, SEQUENCE_TOL)     # the tolerance of every level but the last
    for k, grid in enumerate(levels):
        top = k == len(levels) - 1
        level = _Level(grid, state, pore if top else coarse_pore(pore), needs_map, cache)
        problem = level.problem
        tol = solver.tol if top else tol_guess
        begin = Start(lam_start=min(1.0, grid.lam_max))
        if prev is not None:
            problem.set_state(state)
            begin.guess = _prolonged(problem, *prev)
        elif top and k > 0:
            # the coarse levels failed: the first state of a continuation path
            # (impermeable, neutral wall) is guessed from them instead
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


# -- the public entry point --------------------------------------------------------------
def solve(state: State, grid=None, solver: SolverOptions | None = None,
          pore: PoreFlowOptions | None = None, *, start=None, cache: Cache | None = None,
          accuracy: float | None = None) -> Result:
    """Steady state of `state` (docs/formulation.md) on a film grid.

    grid    a preset name (``meshes/film_presets.toml``: coarse, default, fine,
            xfine, weak), "auto" (`default`, refined when a neutral-wall weak
            flow needs it) or a ``FilmGrid``; None: `default`
    accuracy  instead of a grid: refine locally (quadtree over `default`,
            ``solvers.adaptive``) until the estimated relative error of H_min,
            F_D, F_L and Q is ≤ accuracy (0 < accuracy < 1); the result carries
            ``error_estimate`` and ``mesh``. κ̄ > 0: pore flow by the
            half-space DtN map (``model.porous.halfspace_map``; `pore` unused).
    solver  ``SolverOptions`` (Newton by default; Picard as the published baseline)
    pore    ``PoreFlowOptions`` of the pore-flow map (used for κ̄ > 0 only: an
            impermeable state does no 3D work)
    start   a converged state on the same grid to continue from (a Result, or
            anything with .state, .P, .H, .converged; sweeps use it)
    cache   where problems and maps are kept (default: the module's ``CACHE``)

    Returns a ``Result`` (fields, observables, solver report). A
    non-converged result has ``converged == False`` and must not be used as
    a solution (the CLI writes nothing then); its ``last_converged`` is the
    last converged state of a continuation path (or None)."""
    if not isinstance(state, State):
        raise TypeError("state must be a fem_slip.State")
    solver = SolverOptions() if solver is None else solver
    pore = PoreFlowOptions() if pore is None else pore
    if not isinstance(solver, SolverOptions) or not isinstance(pore, PoreFlowOptions):
        raise TypeError("solver must be SolverOptions and pore PoreFlowOptions")
    cache = CACHE if cache is None else cache
    if accuracy is not None:
        return _solve_accurate(state, grid, solver, accuracy, start)
    grid = resolve_grid("default" if grid is None else grid, state)
    needs_map = state.permeable or (start is not None and start.state.permeable)
    if needs_map:
        check_map_fits(grid, pore.engine)
    # the finest level set up first: its forms, map and dense K before the timer
    level = _Level(grid, state, pore, needs_map, cache)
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
        levels = hierarchy(grid)[::-1] if solver.sequence and start is None else [grid]
        level, z, report = _sequence(state, levels, solver, pore, needs_map, cache,
                                     solver.continuation, start, deadline)
        problem = level.problem
        if report.status in ("stick", "fold"):
            _locate_transition(level, z, state, report, deadline)
    wall = time.perf_counter() - t0
    res = _result(problem, state, z, report, wall, level.map)
    if not res.converged and problem.state != state and report.lam_reached is not None:
        # the path stopped early: problem sits at its last converged state
        rn = residual_norm(problem.residual(z))
        if rn <= solver.tol:
            rep = replace(report, converged=True, status="converged", residual=rn, history=[])
            res.last_converged = _result(problem, problem.state, z, rep, wall, level.map)
    return res


def check_accuracy(accuracy) -> float:
    """A valid relative accuracy request, or ParameterError (``params.check_accuracy``)."""
    from .params import check_accuracy
    return check_accuracy(accuracy)


def check_accurate_request(state, grid, solver, accuracy, start=None) -> float:
    """What ``solve(…, accuracy=…)`` refuses, checked before any work (the CLI
    calls it too); returns the accuracy."""
    accuracy = check_accuracy(accuracy)
    if grid is not None:
        raise ParameterError("accuracy= refines its own grids from the `default` preset; "
                             "give either a grid (preset) or accuracy, not both")
    if solver.solver != "newton" or start is not None:
        raise ParameterError("accuracy= needs solver='newton' and no start= (it sequences its own grids)")
    return accuracy


def _solve_accurate(state, grid, solver, accuracy, start) -> Result:
    """``solve(…, accuracy=…)``: adaptive quadtree refinement (solvers.adaptive)."""
    accuracy = check_accurate_request(state, grid, solver, accuracy, start)
    root = FilmGrid.preset("default")
    deadline = None if solver.max_time is None else time.monotonic() + solver.max_time
    t0 = time.perf_counter()
    run = solve_adaptive(state, accuracy, root, tol=solver.tol, max_iterations=solver.max_iterations,
                         deadline=deadline)
    wall = time.perf_counter() - t0
    if run.stopped is not None:
        # the next level would not fit: the last converged level, with its
        # estimate, is the last_converged state of a non-converged result
        lc_report = replace(run.report, converged=True, status="converged")
        res = _result(run.problem, state, run.z, run.report, wall, run.problem.darcy)
        res.last_converged = _result(run.problem, state, run.z, lc_report, wall, run.problem.darcy)
        for r in (res, res.last_converged):
            _accuracy_fields(r, run, accuracy)
        return res
    res = _result(run.problem, state, run.z, run.report, wall, run.problem.darcy)
    _accuracy_fields(res, run, accuracy)
    return res


def _accuracy_fields(res, run, accuracy):
    res.error_estimate = {k: float(v) for k, v in run.error_estimate.items()}
    res.accuracy = {"requested": accuracy, "reached": run.accuracy_reached,
                    "levels": [{"tau": L.tau, "nodes": L.grid.size, "h_min": L.grid.h,
                                **L.observables, "time_s": L.time_s,
                                **({} if L.V_change is None else {"V_change": L.V_change})}
                               for L in run.levels],
                    "path_steps": run.path_steps}
    return res


TRANSITION_STEPS = 80     # arclength steps allowed to classify where a stopped λ path ends


def _locate_transition(level, z, target: State, report, deadline):
    """A λ path stopped (`stick`/`fold` by the natural continuation's fit):
    trace the branch on from its last converged state by pseudo-arclength
    (``solvers.arclength.trace_to_end``) and let the branch say how it ends —
    contact → `stick` at the contact λ, a located fold → `fold` at λ_f
    (``report.PATH_STATUS_OF_END``); the fit's status stays (with a note in
    report.message) when the trace cannot tell. The problem is left at the
    last converged state."""
    problem = level.problem
    last = problem.state
    if (last.Cr, last.kappa) != (target.Cr, target.kappa) or not last.lam > target.lam:
        return                                   # the path stopped in C_r or κ̄, not in λ
    rules = EndRules(ds=0.02, p_stop=float(np.log(target.lam)), max_steps=TRANSITION_STEPS, steps_after_fold=3,
                     deadline=deadline)
    try:
        end = trace_to_end(CoupledBranch(problem, last, _branch_precond(level)), z, float(np.log(last.lam)), rules)
    except LINALG_ERRORS as e:
        end = None
        report.message = f"branch trace failed ({type(e).__name__}: {e})"
    finally:
        problem.set_state(last)
    if end is not None and end.status in PATH_STATUS_OF_END:
        report.status, report.lam_critical = PATH_STATUS_OF_END[end.status], end.lambda_s
        report.message = (f"the branch reaches contact (H_min -> 0) at lam={end.lambda_s:.6g} without turning"
                          if end.status == "contact" else f"the branch turns at a fold lam={end.lambda_s:.6g}" +
                          (f"; beyond it contact at lam={end.contact_beyond:.6g}" if end.contact_beyond else ""))
    elif end is not None and end.status == "slips":
        report.message = "pseudo-arclength continues the branch below the target lam: solve again from there"
    elif not report.message:
        report.message = "the branch trace could not classify the end; status from the path fit"


def _result(problem, state, z, report, wall, dmap) -> Result:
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
                  darcy=None if dmap is None else dmap.info)
