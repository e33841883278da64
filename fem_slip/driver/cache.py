"""The in-memory cache of problems and pore-flow maps, shared by every solve."""
from __future__ import annotations

from collections import OrderedDict

from ..model.coupled import CoupledProblem
from ..model.grid import FilmGrid
from ..model.porous.bem_map import DarcyBEM
from ..model.porous.fem_map import MAP_STORE, DarcyFEM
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
