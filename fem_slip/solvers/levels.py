"""Multilevel computations as a list of levels (as pyamg's
``MultilevelSolver.levels``): grid sequencing (the driver's uniform grids),
adaptive refinement (quadtrees, ``solvers.adaptive``) and the refined
stick-point levels (``workflows.sticking_adaptive``)."""
from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(eq=False)
class Level:
    """One grid of a multilevel computation and what was done on it."""
    grid: object                     # FilmGrid or QuadGrid
    problem: object = None           # its CoupledProblem, while set up for solving (grid sequencing)
    precond: object = None           # factory of its Newton preconditioner (None: the dense reduced LU)
    darcy: object = None             # the pore-flow map set on problem (None: impermeable)
    unknowns: int | None = None      # size of the Newton system solved on it
    time_s: float | None = None      # [s] wall time of its solve
    estimate: float | None = None    # estimated relative error after it (largest over the observables)
    tau: float | None = None         # refinement threshold that made the grid (adaptive)
    observables: dict = field(default_factory=dict)   # H_min, F_D, F_L, Q at the solved state
    V: object = None                 # [V_c] nodal pore inflow, an ndarray (κ̄ > 0)
    V_change: float | None = None    # relative L2 change of V from the previous level
    # Newton and GMRES iterations of its solve (adaptive: level 0 with the root's and the path's, the last
    # level with the final polish; a level that did not converge is no Level, its work only in the report)
    newton: int | None = None
    gmres: int | None = None
    preconditioner: str | None = None   # adaptive: the name of Newton's preconditioner on it
    fallback_steps: int = 0             # adaptive: Newton steps that took its fallback (near folds)

    @property
    def nodes(self) -> int:
        return int(self.grid.size)


class Levels(list):
    """The levels of one computation, coarsest first; printed as a table."""

    def __repr__(self) -> str:
        f = (lambda v, spec: "–" if v is None else format(v, spec))
        rows = [f"{'level':>5} {'nodes':>8} {'unknowns':>9} {'time [s]':>9} {'estimate':>9} {'Newton':>6} {'GMRES':>6}"]
        rows += [f"{k:>5} {L.nodes:>8} {f(L.unknowns, 'd'):>9} {f(L.time_s, '.2f'):>9} {f(L.estimate, '.2e'):>9} "
                 f"{f(L.newton, 'd'):>6} {f(L.gmres, 'd'):>6}" for k, L in enumerate(self)]
        return "\n".join(rows)
