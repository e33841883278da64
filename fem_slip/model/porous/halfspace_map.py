"""Pore flow (P) in the half-space z > 0 — the published geometry — by its
Dirichlet-to-Neumann operator written with the 1/r potential: no 3D mesh,
no dense map, exact on refined (quadtree) film grids.

For p harmonic in z > 0, p = P on z = 0 and p → 0 far away, the normal
derivative on the plane is ∂p/∂z = −(−Δ)^{1/2} P, and (−Δ)^{−1/2} f =
(1/2π) ∬ f/|X − X'| (the 2D Riesz potential; e.g. Stein, *Singular
Integrals*, 1970, §V.1). Hence

    V = −12 κ̄ (R/h0)^{1/2} ∂p/∂z = c (−Δ) u,   u = (1/2π) ∬ P/r,   c = 12 κ̄ (R/h0)^{1/2},

and the film load b_j = ∫ V φ_j = (c/2π) ∫ ∇φ_j · ∇(K P) for every free node
j (φ_j vanishes on ∂Ω₂), K the elastic influence operator (the same 1/r
integral of the Q1 load), with the film grid's Q1 stiffness matrix. The plane
pressure is P on Ω₂ and the outer solution (B) beyond (``outer_pressure``,
zero beyond `extend` · L, as ``DarcyBEM``), so b = c (D P + d0) with

    D P = (1/2π) S (K_plane P),   d0 = (1/2π) S u_out,

K_plane the convolution with the boundary hats' outside strip kept (it is the
outer pressure's continuation across ∂Ω₂), u_out the field of the outer
pressure's lattice hats outside Ω₂ (root spacing; smooth inside Ω₂, so
6-point interpolated to nodes finer than the root).

The BEM (``bem_map.py``) solves the first-kind equation K q = −2π P for the
same half-space; this engine applies (−Δ)^{1/2} = −Δ (−Δ)^{−1/2} instead (they
agree to their discretisation errors: tests/test_halfspace_map.py). D is dense
on a uniform grid, an operator on a quadtree (one convolution and one sparse
product per application).
"""
from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp

from ..elastic import SymmetricElasticOperator, lagrange6
from ..elastic_nested import quadtree_elastic
from ..film import FilmProblem
from ..grid import FilmGrid
from .base import DarcyInfo, MapOperator, outer_pressure


class DarcyHalfSpace:
    """Half-space DtN map (module docstring) on a symmetric FilmGrid or QuadGrid."""

    def __init__(self, grid, film: FilmProblem | None = None, elastic=None, extend: float = 1.5,
                 exterior=outer_pressure):
        """film, elastic: the grid's FilmProblem and (quadtree) elastic operator if they exist
        (their stiffness matrix and convolution are reused); exterior(X, Y): the base pressure
        outside Ω₂ (default: the outer solution (B); tests pass analytic fields)."""
        self._exterior = exterior
        t0 = time.perf_counter()
        if not grid.symmetric:
            raise ValueError("DarcyHalfSpace needs the symmetric half grid")
        self.grid = grid
        film = film or FilmProblem(grid)
        root = grid if isinstance(grid, FilmGrid) else grid.root
        # ∫ φ_j (−Δu) = ∫ ∇φ_j·∇u − ∮ φ_j ∂u/∂n: the boundary term matters at
        # the Dirichlet nodes only (V and Q there), not in the film equations
        Bn = _boundary_flux(grid, root)
        self.S = ((film.stiffness_matrix() - Bn) / (2 * np.pi)).tocsr()
        if isinstance(grid, FilmGrid):
            op = SymmetricElasticOperator(grid.nx, grid.ny, grid.h)
            X, Y = (np.ravel(a) for a in grid.XY)
            self.d0 = self.S @ self._exterior_field(root, extend, X, Y)
            self.D = self.S @ op.dense()
        else:
            # the potential at every vertex, hanging ones included (exact there: interpolating
            # from the edge's ends makes the nodal V first-order wrong at level transitions), and
            # the stiffness of its leaf-wise Q1 interpolant
            self._elastic = elastic if elastic is not None else quadtree_elastic(grid)
            self._Sv = (film.stiffness_vertex_matrix() / (2 * np.pi)).tocsr()
            self._Bn = (Bn / (2 * np.pi)).tocsr()
            self._node_vertex = grid._constraints[2]
            vx, vy = grid.vertex_xy.T
            self.d0 = self._vertex_load(self._exterior_field(root, extend, vx, vy))
            self.D = MapOperator(self)
        self.info = DarcyInfo("halfspace", "halfspace", None, None, None, grid.size, 0, 0,
                              time.perf_counter() - t0)

    def _vertex_load(self, u_v):
        return self._Sv @ u_v - self._Bn @ u_v[self._node_vertex]

    def apply(self, P) -> np.ndarray:
        """D P (nodal film pressure → the map's load, without the factor c)."""
        if isinstance(self.D, np.ndarray):
            return self.D @ np.ravel(P)
        return self._vertex_load(self._elastic.apply(np.ravel(P), strip=False, at="vertices"))

    def shares_convolution(self, elastic) -> bool:
        """Whether D's convolution is `elastic`'s (an operator map built with elastic=): then
        ``elastic.apply(P, at="both")`` gives the deflection and, through
        ``load_of_potential``, D P of one load in one pass."""
        return not isinstance(self.D, np.ndarray) and self._elastic is elastic

    def load_of_potential(self, u_v) -> np.ndarray:
        """D P from the potential u_v of P at every vertex (``elastic.apply(P, strip=False, at="vertices")``)."""
        return self._vertex_load(u_v)

    def near(self, w: int = 1) -> sp.csr_matrix:
        """A sparse approximation of D for preconditioners: S times K's near field."""
        if isinstance(self.D, np.ndarray):
            return sp.csr_matrix(self.D)
        return (self.S @ self._elastic.near(w)).tocsr()

    def _exterior_field(self, root: FilmGrid, extend: float, X, Y) -> np.ndarray:
        """u_out at the points (X, Y) of Ω₂: the field of the outer pressure's root-lattice hats
        outside Ω₂, on a lattice extended to `extend` · L (exact at root nodes, 6-point
        interpolated elsewhere)."""
        ne = int(round(extend * root.n))
        ext = FilmGrid(root.h * ne, ne, symmetric=True, name="halfspace-extended")
        Xe, Ye = ext.XY
        outside = (np.abs(Xe) > root.L * (1 + 1e-12)) | (Ye > root.L * (1 + 1e-12))
        p = np.where(outside, self._exterior(Xe, Ye), 0.0)
        u = SymmetricElasticOperator(ext.nx, ext.ny, ext.h).apply(p)
        off = ne - root.n
        u_root = u[off:off + root.nx, : root.ny]            # the field at the root nodes
        i, j, on_root = _root_index(root, X, Y)
        out = np.empty(X.size)
        out[on_root] = u_root[i[on_root], j[on_root]]
        rest = ~on_root
        if rest.any():
            d = np.minimum(root.L - np.abs(X[rest]), root.L - Y[rest])
            if d.min() < 3 * root.h:
                raise ValueError("DarcyHalfSpace: refined nodes within 3 root cells of the outer boundary")
            out[rest] = lagrange6(root, X[rest], Y[rest]) @ u_root.ravel()
        return out


def _root_index(root: FilmGrid, X, Y):
    """(i, j, on): the nearest root-node indices of the points (X, Y), and whether they are root nodes."""
    i = np.rint((X + root.L) / root.h).astype(int)
    j = np.rint(Y / root.h).astype(int)
    on = (np.abs(X - (-root.L + i * root.h)) < 1e-9 * root.L) & (np.abs(Y - j * root.h) < 1e-9 * root.L)
    return i, j, on


def _boundary_flux(grid, root: FilmGrid) -> sp.csr_matrix:
    """(N × N) u ↦ ∮_{∂Ω₂} φ_j ∂u/∂n ds on the outer boundary (X = ±L, Y = L; the symmetry line
    carries ∂u/∂Y = 0): one-sided second-order normal differences (3u_b − 4u_{b−1} + u_{b−2})/(2h)
    at the boundary nodes (root spacing: the outer band is never refined) and the consistent 1D
    mass of the boundary hats."""
    X, Y = (np.ravel(a) for a in grid.XY)
    h = root.h
    key = {}
    ii, jj, on = _root_index(root, X, Y)
    for k in np.flatnonzero(on):
        key[(ii[k], jj[k])] = k
    nx, ny = root.nx - 1, root.ny - 1                     # last indices
    rows, cols, vals = [], [], []
    # edges: (nodes along the edge as (i, j), inward step)
    edges = [([(0, j) for j in range(ny + 1)], (1, 0)),
             ([(nx, j) for j in range(ny + 1)], (-1, 0)),
             ([(i, ny) for i in range(nx + 1)], (0, -1))]
    for nodes, (di, dj) in edges:
        idx = [key[n] for n in nodes]
        inner1 = [key[(i + di, j + dj)] for i, j in nodes]
        inner2 = [key[(i + 2 * di, j + 2 * dj)] for i, j in nodes]
        # ∂u/∂n at edge node m: (3u_m − 4u_inner1 + u_inner2) / (2h)
        for a in range(len(nodes) - 1):                   # segment (a, a+1): ∫ φ_j g = h/6 (2 g_j + g_k)
            for j_loc, k_loc in ((a, a + 1), (a + 1, a)):
                for m, w in ((j_loc, 2.0), (k_loc, 1.0)):
                    for col, c in ((idx[m], 3.0), (inner1[m], -4.0), (inner2[m], 1.0)):
                        rows.append(idx[j_loc]); cols.append(col); vals.append(h / 6 * w * c / (2 * h))
    return sp.csr_matrix((vals, (rows, cols)), shape=(grid.size, grid.size))
