"""Transfer between nested film grids (a grid and the grid of half its spacing
on the same domain), for grid sequencing and the multilevel preconditioner.

* ``prolongation(coarse)``: the sparse bilinear prolongation Π (fine nodes ×
  coarse nodes), ``restriction(coarse)``: full weighting W (Πᵀ with its rows
  averaged), ``injection(coarse, fine)``: the fine node of each coarse node;
* ``prolong_field``: a nodal field prolonged by the cubic (four-point)
  midpoint rule — second order better than bilinear where the field is
  smooth — or bilinearly (exactly Π applied to the field).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .grid import FilmGrid


def prolongation_1d(nc: int) -> sp.csr_matrix:
    """Linear interpolation from nc nodes to the 2 nc − 1 nested nodes."""
    nf = 2 * nc - 1
    even, odd = np.arange(0, nf, 2), np.arange(1, nf, 2)
    rows = np.concatenate([even, odd, odd])
    cols = np.concatenate([even // 2, odd // 2, odd // 2 + 1])
    vals = np.concatenate([np.ones(even.size), np.full(2 * odd.size, 0.5)])
    return sp.csr_matrix((vals, (rows, cols)), shape=(nf, nc))


def prolongation(coarse: FilmGrid) -> sp.csr_matrix:
    """Bilinear Π: coarse nodal values → nodal values of the nested fine grid
    (row-major node order i * ny + j on both)."""
    return sp.kron(prolongation_1d(coarse.nx), prolongation_1d(coarse.ny), format="csr")


def restriction(coarse: FilmGrid) -> sp.csr_matrix:
    """Full weighting W: Πᵀ with every row scaled to sum 1 (fine → coarse)."""
    W = prolongation(coarse).T.tocsr()
    return sp.diags(1.0 / np.asarray(W.sum(axis=1)).ravel()) @ W


def injection(coarse: FilmGrid, fine: FilmGrid) -> np.ndarray:
    """Index of the fine-grid node at every coarse-grid node."""
    i, j = np.divmod(np.arange(coarse.size), coarse.ny)
    return (2 * i) * fine.ny + 2 * j


def prolong_field(f: np.ndarray, symmetric: bool, cubic: bool = True) -> np.ndarray:
    """Nodal field (nx, ny) → the nested grid of half the spacing (1D midpoint rules along X,
    then Y; on the symmetric half grid the ghost of the Y = 0 row is its mirror image)."""
    return _prolong_1d(_prolong_1d(f, 0, False, cubic), 1, symmetric, cubic)


def _prolong_1d(a, axis, even_at_start, cubic):
    a = np.moveaxis(a, axis, 0)
    n = a.shape[0]
    if not cubic or n < 4:
        out = (prolongation_1d(n) @ a.reshape(n, -1)).reshape((2 * n - 1,) + a.shape[1:])
        return np.moveaxis(out, 0, axis)
    out = np.empty((2 * n - 1,) + a.shape[1:])
    out[::2] = a
    mid = np.empty((n - 1,) + a.shape[1:])
    # four-point (cubic) rule (−a₋₁ + 9a₀ + 9a₁ − a₂)/16 inside; at the ends the
    # three-point (quadratic) rule, or the mirror ghost on a symmetry line
    mid[1:-1] = (-a[:-3] + 9.0 * a[1:-2] + 9.0 * a[2:-1] - a[3:]) / 16.0
    ghost = a[1] if even_at_start else None
    mid[0] = ((-ghost + 9.0 * a[0] + 9.0 * a[1] - a[2]) / 16.0 if ghost is not None
              else (3.0 * a[0] + 6.0 * a[1] - a[2]) / 8.0)
    mid[-1] = (-a[-3] + 6.0 * a[-2] + 3.0 * a[-1]) / 8.0
    out[1::2] = mid
    return np.moveaxis(out, 0, axis)
