"""What the pore-flow engines share: the base pressure outside the film
domain, the film → base transfer (``film_interpolation``), a map applied as an
operator (``MapOperator``) and the description of a map. A map reduces the Darcy problem (P) to the film
grid: for nodal film pressure P the film load is


    b = c (D P + d0),   c = 12 κ̄ (R/h0)^{1/2},   b_j = ∫ V φ_j,

D (grid.size²) dense on a uniform film grid, an operator (``MapOperator``, one
3D solve or convolution per product) on a quadtree, d0 (grid.size); the map
depends on the meshes only, never on λ, κ̄ or C_r. Every engine exposes ``D``,
``d0``, ``info``; on a quadtree also ``apply`` and ``near(w)`` (a sparse
approximation for preconditioners). A map may apply D through the film's own
convolution (``shares_convolution``: one pass for the deflection and D P).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

import scipy.sparse as sp

from ..film import boundary_pressure, rigid_gap
from ..grid import FilmGrid, bilinear_transfer


def outer_pressure(X, Y):
    """Base pressure outside Ω₂: the outer solution (B), 0 where its rigid gap ≤ 0."""
    X, Y = np.asarray(X, float), np.asarray(Y, float)
    H = rigid_gap(X, Y)
    out = np.zeros_like(X)
    ok = H > 0.5
    out[ok] = boundary_pressure(X[ok], Y[ok])
    return out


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
    cap_h_min: float | None = None   # fem: the smallest element size the cap mesh asks for [r0]
    cap_mesh: str | None = None      # fem: the mesh file's name (its spec's key) and content digest


def film_interpolation(grid, x, y) -> tuple[sp.csr_matrix, np.ndarray]:
    """(T, inside): the sparse (points × grid.size) Q1 interpolation of nodal film values at the
    points (x, y) [r0] (|y| on a symmetric half grid), hanging quadtree vertices resolved; rows
    of points outside Ω₂ are empty, `inside` marks the others."""
    if isinstance(grid, FilmGrid):
        return bilinear_transfer(grid, x, y)
    x = np.asarray(x, float)
    y = np.abs(y) if grid.symmetric else np.asarray(y, float)
    tol = 1e-12 * grid.L
    inside = (np.abs(x) <= grid.L + tol) & (np.abs(y) <= grid.L + tol)
    rows = np.flatnonzero(inside)
    Ti = grid.interpolation(np.clip(x[rows], -grid.L, grid.L), np.clip(y[rows], -grid.L, grid.L)).tocoo()
    T = sp.csr_matrix((Ti.data, (rows[Ti.row], Ti.col)), shape=(x.size, grid.size))
    return T, inside


def shares_convolution(darcy, elastic) -> bool:
    """Whether pore-flow map `darcy` applies D through `elastic`'s own convolution
    (``DarcyHalfSpace.shares_convolution``): then one ``elastic.apply(P, at="both")`` gives the
    deflection and, by ``darcy.load_of_potential``, D P. Maps without the method (FEM, BEM) do not."""
    test = getattr(darcy, "shares_convolution", None)
    return test is not None and test(elastic)


class MapOperator:
    """A map's D as an operator: ``D @ P`` = ``owner.apply(P)`` (P a nodal film field)."""

    def __init__(self, owner):
        self._owner = owner
        n = owner.grid.size
        self.shape = (n, n)

    def __matmul__(self, P):
        return self._owner.apply(P)
