"""The in-memory cache of problems and pore-flow maps, shared by every solve."""
from __future__ import annotations

import math
from collections import OrderedDict

from ..model.coupled import CoupledProblem
from ..model.grid import FilmGrid
from ..model.porous.bem_map import DarcyBEM
from ..model.porous.fem_map import MAP_STORE, DarcyFEM
from ..model.porous.halfspace_map import DarcyHalfSpace
from ..model.porous.meshes import CapMeshSpec
from ..options import CAP_PRESETS, PoreFlowOptions
from ..params import ParameterError


class Cache:
    """Problems (compiled film forms, elastic operator and its dense matrix) per film grid and
    pore-flow maps per (grid, engine, cap, degree, far condition), each least-recently-used up
    to its size limit; neither depends on λ, κ̄ or C_r. ``clear()`` empties both. `store`:
    where FEM maps are kept between processes (a ``storage.DiskStore``; default
    ``fem_map.MAP_STORE`` in the user cache directory; None: nowhere)."""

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

    def pore_map(self, grid: FilmGrid, pore: PoreFlowOptions, R_over_h0: float | None = None):
        """The pore-flow map of `grid` for options `pore` (built on first use); R_over_h0, the
        state's R/h0, sizes a FEM sphere (``cap_spec``)."""
        spec = cap_spec(grid, pore, R_over_h0) if pore.engine == "fem" else None
        key = (grid, pore.engine, spec, pore.degree, pore.far_bc)
        if pore.engine == "bem":
            build = lambda: DarcyBEM(grid, film=self.problem(grid).film)
        elif pore.engine == "halfspace":
            build = lambda: DarcyHalfSpace(grid, film=self.problem(grid).film)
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


def cap_spec(grid: FilmGrid, pore: PoreFlowOptions, R_over_h0: float | None = None) -> CapMeshSpec:
    """The cap mesh of a FEM pore-flow map: pore.cap (a preset name or a
    CapMeshSpec), else the cap preset named like the film grid, else `default`.

    A sphere is the particle, so its radius is the state's: R_s = sqrt(R_over_h0) [r0]
    on a preset (needs R_over_h0), and a given CapMeshSpec whose sphere_radius is another
    is refused (ParameterError) rather than one of the two ignored. A half ball does not
    depend on R/h0."""
    if isinstance(pore.cap, CapMeshSpec):
        spec = pore.cap
        if (spec.geometry == "sphere" and R_over_h0 is not None
                and not math.isclose(spec.sphere_radius, sphere_radius(R_over_h0), rel_tol=1e-9)):
            raise ParameterError(f"cap.sphere_radius={spec.sphere_radius:g} disagrees with the state's "
                                 f"R_over_h0={R_over_h0:g}: the sphere is the particle; valid: "
                                 f"sphere_radius = sqrt(R_over_h0) = {sphere_radius(R_over_h0):.6g} [r0]")
        return spec
    name = pore.cap or (grid.name if grid.name in CAP_PRESETS else "default")
    if pore.geometry != "sphere":
        return CapMeshSpec.preset(name, geometry=pore.geometry)
    if R_over_h0 is None:
        raise ValueError("a sphere cap follows the state: give R_over_h0 (State.R_over_h0)")
    # at R/h0 = 10 this is the presets' spec, so their shipped meshes are read
    return CapMeshSpec.preset(name, geometry="sphere", sphere_radius=sphere_radius(R_over_h0))


def sphere_radius(R_over_h0: float) -> float:
    """The particle's radius in r0 = sqrt(R h0): R/r0 = sqrt(R/h0)."""
    return float(R_over_h0) ** 0.5
