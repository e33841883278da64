"""What both pore-flow engines share: the base pressure outside the film
domain, the bilinear film → base transfer, and the description of a map.

A pore-flow map reduces the Darcy problem (P) to the film grid (see
``fem_map`` and ``bem_map``): for nodal film pressure P the film load is

    b = c (D P + d0),   c = 12 κ̄ (R/h0)^{1/2},   b_j = ∫ V φ_j,

D (grid.size²) and d0 (grid.size) dense; the map depends on the meshes only,
never on λ, κ̄ or C_r. Both engines expose ``D``, ``d0``, ``info``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..film import boundary_pressure, rigid_gap
from ..grid import FilmGrid


def outer_pressure(X, Y):
    """Base pressure outside Ω₂: the outer solution (B), 0 where its rigid gap ≤ 0."""
    X, Y = np.asarray(X, float), np.asarray(Y, float)
    H = rigid_gap(X, Y)
    out = np.zeros_like(X)
    ok = H > 0.5
    out[ok] = boundary_pressure(X[ok], Y[ok])
    return out


def bilinear_transfer(grid: FilmGrid, x, y):
    """Sparse T (len(x) × grid.size): bilinear interpolation of film nodal values
    at points (x, y), with |y| used (symmetry); rows of points outside Ω₂ are
    empty. Returns (T, inside mask)."""
    y = np.abs(y)
    inside = (np.abs(x) <= grid.L + 1e-12) & (y <= grid.L + 1e-12)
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


@dataclass
class DarcyInfo:
    engine: str
    geometry: str
    cap_radius: float | None
    degree: int | None
    far_bc: str | None
    base_dofs: int
    volume_dofs: int
    factorizations: int
    setup_s: float
