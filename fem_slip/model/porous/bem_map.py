"""Pore flow (P) by a half-space boundary element method on the base plane
(the published model's engine; docs/formulation.md §5).

On the plane the double layer vanishes and the boundary integral equation is
∬ q(Y)/|X − Y| dS = −2π P(X), q = ∂p/∂z: collocation at the grid nodes with
the Q1 1/r coefficients of ``elastic.py`` on an extended grid (p = 0 beyond
it), q = −2π K_e⁻¹ p, V = −12 κ̄ (R/h0)^{1/2} q, reduced to the film load
b = c (D P + d0) with the film's consistent mass matrix.
"""
from __future__ import annotations

import time

import numpy as np
import scipy.linalg as sla

from ..elastic import SymmetricElasticOperator
from ..film import FilmProblem
from ..grid import FilmGrid
from .base import DarcyInfo, outer_pressure


class DarcyBEM:
    """Half-space BEM map on the base plane, collocated on an extended film grid."""

    def __init__(self, grid: FilmGrid, extend: float = 1.5, film=None):
        """`film`: the grid's FilmProblem, if one exists already (for its mass matrix)."""
        t0 = time.perf_counter()
        if not grid.symmetric:
            raise ValueError("DarcyBEM needs the symmetric half grid")
        self.grid = grid
        ne = int(round(extend * grid.n))
        self.ext = FilmGrid(grid.h * ne, ne, symmetric=True, name="bem-extended")
        K = SymmetricElasticOperator(self.ext.nx, self.ext.ny, grid.h).dense()
        self._lu = sla.lu_factor(K, check_finite=False)
        self.factorizations = 1
        # film node (i, j) sits at extended node (i + ne − n, j)
        off = ne - grid.n
        i, j = np.divmod(np.arange(grid.size), grid.ny)
        self.embed = (i + off) * self.ext.ny + j
        Xe, Ye = self.ext.XY
        inside = np.zeros(self.ext.size, bool)
        inside[self.embed] = True
        p_out = np.where(inside, 0.0, outer_pressure(Xe.ravel(), Ye.ravel()))
        M = (film or FilmProblem(grid)).mass_matrix().toarray()
        # q = −2π K⁻¹ p;  V = −12 κ̄ √(R/h0) q = c · 2π K⁻¹ p;  b = M V|Ω₂
        E = np.zeros((self.ext.size, grid.size))
        E[self.embed, np.arange(grid.size)] = 1.0
        Kinv_E = sla.lu_solve(self._lu, E, check_finite=False)[self.embed]
        self.D = 2 * np.pi * (M @ Kinv_E)
        self.d0 = 2 * np.pi * (M @ sla.lu_solve(self._lu, p_out, check_finite=False)[self.embed])
        self.info = DarcyInfo("bem", "halfspace", None, None, None, self.ext.size, 0,
                              self.factorizations, time.perf_counter() - t0)
