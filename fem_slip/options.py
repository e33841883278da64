"""How to solve a state: small immutable option objects, validated once.

``SolverOptions``: which nonlinear solver runs and when it stops;
``PoreFlowOptions``: how a permeable particle's pore-flow map (P) is built.
Plain data (layer 0: no numerics imported), read by ``driver.solve``, built by
the CLI from its flags; an invalid value raises ``ParameterError`` naming the
option and its range.
"""
from __future__ import annotations

__all__ = ["SolverOptions", "PoreFlowOptions"]

from dataclasses import dataclass, replace

from .params import ParameterError, _check, check_integer

SOLVERS = ("newton", "picard")
PICARD_RULES = ("residual", "published")
PRECONDS = ("auto", "near", "cycle")
ENGINES = ("fem", "bem", "halfspace")
GEOMETRIES = ("halfspace", "sphere")
FAR_BCS = ("robin", "dirichlet")
CAP_PRESETS = ("coarse", "default", "fine")


def _choice(name, value, valid):
    if value not in valid:
        raise ParameterError(f"{name}={value!r} is unknown; valid: {', '.join(valid)}")
    return value


@dataclass(frozen=True)
class SolverOptions:
    """Nonlinear solver and stopping rule.

    Parameters
    ----------
    solver : {"newton", "picard"}
        Newton–GMRES, or the published under-relaxed fixed point (baseline)
    tol : float
        Max norm of the scaled full-system residual at which a state counts as converged, 0 < tol < 1
    max_iterations : int
        Newton iterations per solve or continuation step, >= 1
    picard_omega : float
        Under-relaxation of the deflection, 0 < omega <= 1 (picard only)
    picard_rule : {"residual", "published"}
        Stop on `tol` as Newton does, or on the pressure change and forces (picard only)
    picard_max_iterations : int
        Fixed-point iterations, >= 1 (picard only)
    sequence : bool
        Start Newton from the solution on the grid of half the resolution (recursively)
    continuation : bool
        When the direct solve fails, continue from an easy state (natural parameter: C_r, κ̄, ln λ)
    max_time : float or None
        Wall-clock budget of one solve [s] (None: none); past it, checked before every Newton
        iteration, the solve stops with status ``time_limit`` and its last converged state
    precond : {"auto", "near", "cycle"}
        Newton's preconditioner on refined films (accuracy= only): "near", the near-field
        incomplete LU (``multilevel.TwoLevel``; the exact LU for a step where it fails), or
        "cycle", at C_r = 0 the multilevel cycle on the film's coarser quadtrees
        (``quadtree_cycle``: GMRES iterations independent of the depth where the film carries the
        load, several times the work per iteration); auto: the cycle where a Jacobian product is a
        3D solve (the FEM pore flow), else near (``precond.policy``)
    """
    solver: str = "newton"
    tol: float = 1e-8
    max_iterations: int = 40
    picard_omega: float = 0.1
    picard_rule: str = "residual"
    picard_max_iterations: int = 20000
    sequence: bool = True
    continuation: bool = True
    max_time: float | None = None
    precond: str = "auto"

    def __post_init__(self):
        _choice("solver", self.solver, SOLVERS)
        _choice("precond", self.precond, PRECONDS)
        _choice("picard_rule", self.picard_rule, PICARD_RULES)
        object.__setattr__(self, "tol", _check("tol", self.tol, lambda v: 0 < v < 1, "0 < tol < 1"))
        object.__setattr__(self, "picard_omega", _check("picard_omega", self.picard_omega,
                                                        lambda v: 0 < v <= 1, "0 < omega <= 1"))
        object.__setattr__(self, "max_iterations", check_integer("max_iterations", self.max_iterations, 1))
        object.__setattr__(self, "picard_max_iterations",
                           check_integer("picard_max_iterations", self.picard_max_iterations, 1))
        if self.max_time is not None:
            object.__setattr__(self, "max_time", _check("max_time", self.max_time, lambda v: v > 0,
                                                        "max_time > 0 seconds (or None)"))
        if self.solver != "picard":          # options of the fixed point would not act: refused
            for name in ("picard_omega", "picard_rule", "picard_max_iterations"):
                if getattr(self, name) != getattr(SolverOptions, name):
                    raise ParameterError(f"{name}={getattr(self, name)!r} sets the fixed point and has no "
                                         f"effect with solver={self.solver!r}; valid: with solver='picard'")

    def with_(self, **changes) -> "SolverOptions":
        return replace(self, **changes)


@dataclass(frozen=True)
class PoreFlowOptions:
    """The pore-flow map of a permeable particle (κ̄ > 0 only; an impermeable
    state never builds one).

    Parameters
    ----------
    engine : {"fem", "bem", "halfspace"}
        3D Lagrange FE on a gmsh cap (on refined films a cap refined with the film), the half-space
        BEM on the base plane (uniform grids only), or the half-space map as the Laplacian of the 1/r
        potential (no 3D mesh; the default of refined films)
    geometry : {"halfspace", "sphere"}
        fem: the cap, a half ball of radius R_cap or the particle itself (radius √(R/h0) r0)
    degree : {1, 2}
        fem: Lagrange degree of the pore pressure
    far_bc : {"robin", "dirichlet"}
        fem halfspace: monopole decay or p = 0 on the far boundary
    cap : None, str or CapMeshSpec
        fem: the cap mesh; None (the preset of the film grid's name, else ``default``), a preset
        name (coarse, default, fine), or a ``fem_slip.model.porous.meshes.CapMeshSpec``
    """
    engine: str = "fem"
    geometry: str = "halfspace"
    degree: int = 1
    far_bc: str = "robin"
    cap: object = None

    def __post_init__(self):
        _choice("engine", self.engine, ENGINES)
        _choice("geometry", self.geometry, GEOMETRIES)
        _choice("far_bc", self.far_bc, FAR_BCS)
        if self.degree not in (1, 2) or isinstance(self.degree, bool):
            raise ParameterError(f"degree={self.degree!r} is out of range; valid: 1, 2")
        if self.engine != "fem":            # the 3D options would not act: refused
            for name in ("geometry", "degree", "far_bc", "cap"):
                if getattr(self, name) != getattr(PoreFlowOptions, name):
                    raise ParameterError(f"{name}={getattr(self, name)!r} sets the 3D FEM pore flow and has no "
                                         f"effect with engine={self.engine!r}; valid: with engine='fem'")
        if isinstance(self.cap, str):
            _choice("cap", self.cap, CAP_PRESETS)
        elif self.cap is not None and not hasattr(self.cap, "key"):
            raise ParameterError(f"cap={self.cap!r} is not a cap preset name or CapMeshSpec")

    def with_(self, **changes) -> "PoreFlowOptions":
        return replace(self, **changes)
