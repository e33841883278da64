"""Which preconditioner a solve uses, on the driver's uniform grids and the
quadtrees of ``solvers.adaptive`` alike (measured: docs/solver.md, performance.md)."""
from __future__ import annotations

from ...model.quadtree import QuadGrid

DENSE_MAX = 3000        # grid nodes above which Newton never uses the dense reduced LU
TWO_LEVEL_MIN = 1500    # grid nodes from which C_r = 0 uses the two-level preconditioner


def uses_two_level(grid, repulsive: bool = False, bordered: bool = False) -> bool:
    """Multilevel cycle rather than dense reduced LU, on a grid that has a coarse level. A
    quadtree: always (its coarse level is the root grid; O(N) memory). Pseudo-arclength's
    bordered solves (`bordered`): only where the dense LU in double precision does not fit
    (the two-level cycle fails them at 1e-9 with repulsion). Newton: with repulsion
    always (its m × m reduction costs m³ per refresh, the cycle a coarse LU and sparse solves:
    1.5–4× faster from `coarse` up), at C_r = 0 from TWO_LEVEL_MIN nodes (`default`: 2–3×
    faster than the dense Schur LU; on `coarse` the dense LU is 15–50 % faster)."""
    if isinstance(grid, QuadGrid):
        return True
    return grid.size > DENSE_MAX if bordered else repulsive or grid.size >= TWO_LEVEL_MIN


def uses_quadtree_cycle(grid, repulsive: bool, fem: bool, choice: str = "auto") -> bool:
    """Newton on a refined grid preconditioned by the multilevel cycle on its coarser quadtrees
    (``quadtree_cycle``) rather than the near-field LU, at C_r = 0 (with repulsion the gap is an
    unknown the cycle does not handle). `choice` (``SolverOptions.precond``): "cycle", "near", or
    "auto" — the cycle where a Jacobian product is a 3D solve (`fem`: the FEM pore flow), whose
    GMRES iterations it halves (λ = 0.05, κ̄ = 2.07e-4, accuracy 0.01: 338 → 216, 168 → 137 s with the
    exact near-field LU; with its incomplete LU, the pore block on the whole near-field pattern,
    282 → 212 GMRES, 207 → 189 s, one run each); not
    on the half-space path, where a cycle costs 3.3× a near-field ILU iteration and the run takes
    longer (8.2 → 10.1 s at λ = 0.05; near contact the cycle's iterations are not fewer: λ = 1e-3,
    κ̄ = 0: 8.9 → 24.8 s). Measured: benchmarks/results/multilevel.md."""
    if not isinstance(grid, QuadGrid) or repulsive:
        return False
    return choice == "cycle" or (choice == "auto" and fem)
