"""The film grid: a uniform node grid on the rectangle Ω₂, shared by the
Reynolds finite elements (Q1 nodes) and the elastic convolution (quadrature
nodes). Lengths in units of r0 = sqrt(R h0).

Presets live in ``meshes/film_presets.toml``; a grid is ``FilmGrid.preset(name)``
or ``FilmGrid(L, n)`` directly."""
from __future__ import annotations

import tomllib
from dataclasses import dataclass
from functools import cached_property
import numpy as np
import scipy.sparse as sp

from ..params import ParameterError
from ..storage import preset_dir


# Neutral wall, impermeable particle: the discrete gap closes below λ_res(h) ≈ LAM_RES_COEF ·
# h^LAM_RES_EXP (bisection on h = 0.0625 and 0.042, benchmarks/bench_weak_flow.py): the grid
# cannot resolve the outlet constriction. Repulsion holds the gap open and pore flow makes the
# particle stick physically, so the law is for κ̄ = C_r = 0 only.
LAM_RES_COEF, LAM_RES_EXP = 0.6, 2.57
AUTO_SAFETY = 1.25          # resolve λ_res ≤ λ / AUTO_SAFETY


def lam_res(h: float) -> float:
    """λ below which a neutral-wall state has no discrete solution on spacing h."""
    return LAM_RES_COEF * h**LAM_RES_EXP


def resolving_spacing(lam: float) -> float:
    """Largest film spacing h whose λ_res(h) is λ / AUTO_SAFETY (the inverse of lam_res)."""
    return (lam / (AUTO_SAFETY * LAM_RES_COEF)) ** (1.0 / LAM_RES_EXP)


def load_presets() -> dict[str, dict]:
    with open(preset_dir() / "film_presets.toml", "rb") as f:
        return tomllib.load(f)


@dataclass(frozen=True)
class FilmGrid:
    """Uniform grid on [-L, L] × [-L, L] with spacing h = L / n.

    ``symmetric=True`` keeps only Y ≥ 0 (exact: the problem is invariant under Y → −Y), Y = 0
    a symmetry line with the natural (zero-flux) film condition. ``lam_max``: the largest λ the
    domain is meant for (the weak-flow presets' smaller Ω₂ truncates strong flows' pressure)."""
    L: float
    n: int
    symmetric: bool = True
    name: str = "custom"
    lam_max: float = np.inf

    def __post_init__(self):
        if not (np.isfinite(self.L) and self.L > 1.0):
            raise ValueError(f"domain half-width L={self.L!r} must be finite and > 1 (the facet radius)")
        if int(self.n) != self.n or self.n < 4:
            raise ValueError(f"grid resolution n={self.n!r} must be an integer >= 4")

    @classmethod
    def preset(cls, name: str, symmetric: bool = True) -> "FilmGrid":
        presets = load_presets()
        if name not in presets:
            raise ParameterError(f"preset={name!r} is unknown; valid presets: {', '.join(presets)}")
        p = presets[name]
        return cls(L=float(p["L"]), n=int(p["n"]), symmetric=symmetric, name=name,
                   lam_max=float(p.get("lam_max", np.inf)))

    @classmethod
    def auto(cls, state, symmetric: bool = True) -> "FilmGrid":
        """The `default` grid, refined (same domain, n a multiple of 8) for a neutral-wall weak
        flow (κ̄ = 0, C_r = 0) it cannot resolve."""
        base = cls.preset("default", symmetric)
        if state.permeable or state.repulsive or resolving_spacing(state.lam) >= base.h:
            return base
        n = 8 * int(np.ceil(base.L / resolving_spacing(state.lam) / 8))
        return cls(base.L, n, symmetric, name=f"auto(n={n})")

    @property
    def h(self) -> float:
        return self.L / self.n

    @property
    def nx(self) -> int:
        return 2 * self.n + 1

    @property
    def ny(self) -> int:
        return self.n + 1 if self.symmetric else 2 * self.n + 1

    @property
    def y0(self) -> float:
        return 0.0 if self.symmetric else -self.L

    @property
    def shape(self) -> tuple[int, int]:
        return (self.nx, self.ny)

    @property
    def size(self) -> int:
        return self.nx * self.ny

    @cached_property
    def x(self) -> np.ndarray:
        return -self.L + self.h * np.arange(self.nx)

    @cached_property
    def y(self) -> np.ndarray:
        return self.y0 + self.h * np.arange(self.ny)

    @cached_property
    def XY(self) -> tuple[np.ndarray, np.ndarray]:
        """Node coordinates as (nx, ny) arrays (index [i, j] ↔ (x_i, y_j))."""
        return np.meshgrid(self.x, self.y, indexing="ij")

    @cached_property
    def boundary(self) -> np.ndarray:
        """Flat mask of the Dirichlet nodes of (B): ∂Ω₂ minus the symmetry line."""
        b = np.zeros(self.shape, dtype=bool)
        b[0, :] = b[-1, :] = True
        b[:, -1] = True
        if not self.symmetric:
            b[:, 0] = True
        return b.ravel()

    @cached_property
    def free(self) -> np.ndarray:
        """Indices of the nodes where P is an unknown."""
        return np.flatnonzero(~self.boundary)

    @cached_property
    def weights(self) -> np.ndarray:
        """Trapezoidal weights (nx, ny) for ∬ over the full Ω₂ (symmetric half twice, Y = 0 once)."""
        wx = np.full(self.nx, self.h)
        wx[[0, -1]] *= 0.5
        wy = np.full(self.ny, self.h)
        wy[-1] *= 0.5
        if self.symmetric:
            wy *= 2.0
            wy[0] *= 0.5    # the symmetry line is shared by both halves
        else:
            wy[0] *= 0.5
        return np.outer(wx, wy)


def bilinear_transfer(grid: FilmGrid, x, y):
    """Sparse T (len(x) × grid.size): bilinear interpolation of film nodal values at points
    (x, y) (|y| on the symmetric half grid; rows outside Ω₂ empty). Returns (T, inside mask)."""
    x = np.asarray(x, float)
    y = np.abs(y) if grid.symmetric else np.asarray(y, float)
    inside = (np.abs(x) <= grid.L + 1e-12) & (np.abs(y) <= grid.L + 1e-12)
    fx = np.clip((x - grid.x[0]) / grid.h, 0, grid.nx - 1 - 1e-12)
    fy = np.clip((y - grid.y[0]) / grid.h, 0, grid.ny - 1 - 1e-12)
    i, j = np.floor(fx).astype(int), np.floor(fy).astype(int)
    s, t = fx - i, fy - j
    rows, cols, vals = [], [], []
    for di, dj, w in ((0, 0, (1 - s) * (1 - t)), (1, 0, s * (1 - t)), (0, 1, (1 - s) * t), (1, 1, s * t)):
        rows.append(np.flatnonzero(inside))
        cols.append(((i + di) * grid.ny + (j + dj))[inside])
        vals.append(w[inside])
    T = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(x.size, grid.size))
    return T, inside
