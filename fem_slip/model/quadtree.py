"""A locally refined film grid: a 2:1-balanced quadtree of square Q1 cells.

The root is the uniform grid of ``FilmGrid(L, n0)`` (cells of size h0 = L/n0 on
[-L, L] × [0, L], or [-L, L]² without the Y → −Y symmetry); a cell of level l
has size h0 / 2^l. Every vertex lies on the *lattice* of the finest level
present, h_f = h0 / 2^m — which is what makes the elastic convolution exact and
fast on this mesh (``elastic.LatticeElastic``: a Q1 field on the quadtree is
bilinear on every lattice cell).

Hanging vertices (the midpoint of a leaf's edge where the neighbour is
finer) carry no unknown: their value is the mean of the edge's end values,
so the Q1 space stays conforming (continuous). ``T`` maps node values (the
unknowns) to vertex values, composed until no hanging vertex refers to
another. Nodes are ordered by (X, Y), so an unrefined quadtree numbers its
nodes exactly as ``FilmGrid`` (row-major i * ny + j).

Why a quadtree (docs/refinement.md): the outlet constriction (a horseshoe band
~0.05 r0 wide at λ = 1e-3 along the lagging rim) is thin radially only, so
tensor-product grading would refine the whole quarter disc; a quadtree refines
just there, its nodes on the lattice the FFT needs.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import scipy.sparse as sp

from .grid import FilmGrid, bilinear_transfer

MAX_DEPTH = 12          # deepest leaf (refinements of a root cell) the integer coordinates can hold


@dataclass(frozen=True, eq=False)
class QuadGrid:
    """Leaves (depth, i, j) of a quadtree over the root grid ``FilmGrid(L, n0)``.

    Cell (l, i, j) is [x0 + i s, x0 + (i+1) s] × [y0 + j s, y0 + (j+1) s] with
    s = h0 / 2^l. Build with ``QuadGrid.uniform(L, n0)`` and ``refine``."""
    L: float
    n0: int
    depths: np.ndarray = field(repr=False)
    ii: np.ndarray = field(repr=False)
    jj: np.ndarray = field(repr=False)
    symmetric: bool = True
    name: str = "quadtree"
    lam_max: float = np.inf

    # -- construction ----------------------------------------------------------
    @classmethod
    def uniform(cls, L: float, n0: int, symmetric: bool = True, name: str = "quadtree"):
        root = FilmGrid(L, n0, symmetric)        # validates L and n0
        nyc = root.ny - 1
        i, j = np.meshgrid(np.arange(2 * n0), np.arange(nyc), indexing="ij")
        return cls(L, n0, np.zeros(i.size, int), i.ravel(), j.ravel(), symmetric, name)

    @property
    def root(self) -> FilmGrid:
        return FilmGrid(self.L, self.n0, self.symmetric)

    @property
    def h0(self) -> float:
        return self.L / self.n0

    @property
    def y0(self) -> float:
        return 0.0 if self.symmetric else -self.L

    @cached_property
    def depth(self) -> int:
        """Finest level present, m (lattice spacing h0 / 2^m)."""
        return int(self.depths.max())

    @property
    def h(self) -> float:
        """Finest cell size h_f (the lattice spacing)."""
        return self.h0 / 2**self.depth

    @property
    def h_max(self) -> float:
        return self.h0 / 2 ** int(self.depths.min())

    @property
    def n_cells(self) -> int:
        return self.depths.size

    def refine(self, mark: np.ndarray) -> "QuadGrid":
        """Split the marked leaves into four, then more until the tree is 2:1 balanced (leaves
        sharing an edge or a corner differ by at most one level). Returns a new QuadGrid."""
        mark = np.asarray(mark, bool) & (self.depths < MAX_DEPTH)
        lev, i, j = _balance(*_split(self.depths, self.ii, self.jj, mark))
        return QuadGrid(self.L, self.n0, lev, i, j, self.symmetric, self.name, self.lam_max)

    # -- integer geometry (unit: h0 / 2^MAX_DEPTH) --------------------------------
    @cached_property
    def _corners(self):
        """(n_cells, 4) integer (x, y) keys of the cell corners in dolfinx's
        quadrilateral order (x0,y0), (x1,y0), (x0,y1), (x1,y1)."""
        s = 2 ** (MAX_DEPTH - self.depths)
        x0, y0 = self.ii * s, self.jj * s
        xs = np.stack([x0, x0 + s, x0, x0 + s], axis=1)
        ys = np.stack([y0, y0, y0 + s, y0 + s], axis=1)
        return xs, ys

    @cached_property
    def _vertices(self):
        """(vertex integer coords (nv, 2), cell→vertex (n_cells, 4)); vertices sorted by (x, y)."""
        xs, ys = self._corners
        key = _key(xs.ravel(), ys.ravel())
        uniq, inv = np.unique(key, return_inverse=True)
        return np.stack(_unkey(uniq), axis=1), inv.reshape(-1, 4)

    @cached_property
    def _constraints(self):
        """(is_hanging (nv,), T: vertices × nodes, node → vertex index)."""
        vxy, cv = self._vertices
        nv = vxy.shape[0]
        vkey = _key(vxy[:, 0], vxy[:, 1])
        xs, ys = self._corners
        # edge midpoints of every leaf: bottom, top, left, right; a midpoint that
        # is a vertex hangs, constrained to the mean of the edge's ends
        ends = [(0, 1), (2, 3), (0, 2), (1, 3)]
        hv, pa, pb = [], [], []
        for a, b in ends:
            mx, my = (xs[:, a] + xs[:, b]) // 2, (ys[:, a] + ys[:, b]) // 2
            pos = np.searchsorted(vkey, _key(mx, my))
            pos = np.minimum(pos, nv - 1)
            hit = vkey[pos] == _key(mx, my)
            hv.append(pos[hit]); pa.append(cv[hit, a]); pb.append(cv[hit, b])
        hv, pa, pb = (np.concatenate(v) for v in (hv, pa, pb))
        hv, first = np.unique(hv, return_index=True)
        pa, pb = pa[first], pb[first]
        hanging = np.zeros(nv, bool)
        hanging[hv] = True
        nodes = np.flatnonzero(~hanging)
        node_of_vertex = -np.ones(nv, int)
        node_of_vertex[nodes] = np.arange(nodes.size)
        # vertex → (vertex) averaging matrix, applied until only nodes remain
        rows = np.concatenate([nodes, hv, hv])
        cols = np.concatenate([nodes, pa, pb])
        vals = np.concatenate([np.ones(nodes.size), np.full(2 * hv.size, 0.5)])
        S = sp.csr_matrix((vals, (rows, cols)), shape=(nv, nv))
        M = S
        for _ in range(MAX_DEPTH + 1):
            nz = M.tocoo()
            if not hanging[nz.col].any():
                break
            M = (M @ S).tocsr()
        else:                                               # pragma: no cover
            raise RuntimeError("hanging-vertex constraints do not terminate")
        M = M.tocoo()
        T = sp.csr_matrix((M.data, (M.row, node_of_vertex[M.col])), shape=(nv, nodes.size))
        T.eliminate_zeros()
        return hanging, T, nodes

    # -- the interface CoupledProblem and the film use ------------------------------
    @property
    def T(self) -> sp.csr_matrix:
        """Vertex values = T @ node values (hanging vertices interpolated)."""
        return self._constraints[1]

    @property
    def cell_vertices(self) -> np.ndarray:
        """(n_cells, 4) vertex indices of every leaf (dolfinx quadrilateral order)."""
        return self._vertices[1]

    @cached_property
    def vertex_xy(self) -> np.ndarray:
        """(nv, 2) vertex coordinates (units r0)."""
        u = self.h0 / 2**MAX_DEPTH
        v = self._vertices[0]
        return np.stack([-self.L + u * v[:, 0], self.y0 + u * v[:, 1]], axis=1)

    @cached_property
    def xy(self) -> np.ndarray:
        """(N, 2) node coordinates, sorted by (X, Y)."""
        return self.vertex_xy[self._constraints[2]]

    @property
    def XY(self) -> tuple[np.ndarray, np.ndarray]:
        """Node coordinates as two flat arrays (the quadtree has no (nx, ny) shape)."""
        return self.xy[:, 0], self.xy[:, 1]

    @property
    def size(self) -> int:
        return self.xy.shape[0]

    @property
    def shape(self) -> tuple[int]:
        return (self.size,)

    @cached_property
    def boundary(self) -> np.ndarray:
        """Mask of the Dirichlet nodes of (B): ∂Ω₂ minus the symmetry line."""
        X, Y = self.XY
        tol = 1e-9 * self.L
        b = (np.abs(np.abs(X) - self.L) < tol) | (np.abs(Y - self.L) < tol)
        if not self.symmetric:
            b |= np.abs(Y + self.L) < tol
        return b

    @cached_property
    def free(self) -> np.ndarray:
        return np.flatnonzero(~self.boundary)

    @cached_property
    def cell_size(self) -> np.ndarray:
        return self.h0 / 2.0**self.depths

    @cached_property
    def leaf_boundary_distance(self) -> np.ndarray:
        """Per leaf: its distance from ∂Ω₂ (|X| = L, Y = L; Y = −L without the symmetry) [r0]."""
        s = self.cell_size
        x0 = -self.L + self.ii * s
        y0 = self.y0 + self.jj * s
        d = np.minimum(self.L - np.maximum(np.abs(x0), np.abs(x0 + s)), self.L - (y0 + s))
        return d if self.symmetric else np.minimum(d, y0 + self.L)

    @cached_property
    def node_spacing(self) -> np.ndarray:
        """Smallest size of the leaves touching each node (through T: a node's basis function
        reaches the cells of the hanging vertices it constrains)."""
        s = self.cell_node_incidence.multiply(self.cell_size[:, None]).tocsc()
        return np.minimum.reduceat(s.data, s.indptr[:-1])

    @cached_property
    def cell_node_incidence(self) -> sp.csr_matrix:
        """(n_cells × N) 0/1: node k's basis function is nonzero on the cell."""
        cv = self.cell_vertices
        rows = np.repeat(np.arange(self.n_cells), 4)
        V = sp.csr_matrix((np.ones(cv.size), (rows, cv.ravel())), shape=(self.n_cells, self.vertex_xy.shape[0]))
        C = (V @ (self.T != 0).astype(float)).tocsr()
        C.data[:] = 1.0
        return C

    @property
    def mesh_info(self) -> dict:
        return {"kind": "quadtree", "nodes": int(self.size), "cells": int(self.n_cells),
                "h_min": float(self.h), "h_max": float(self.h_max), "levels": int(self.depth) + 1,
                "L": float(self.L), "n0": int(self.n0)}

    # -- transfer ----------------------------------------------------------------
    @cached_property
    def _leaf_keys(self) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """Per leaf level: (lattice step in units h0 / 2^MAX_DEPTH, the leaves' sorted keys, their
        leaf indices), for ``locate`` (a nested-box operator locates ~30 point sets per grid)."""
        out = []
        for lev in np.unique(self.depths):
            sel = self.depths == lev
            keys = _key(self.ii[sel], self.jj[sel])
            order = np.argsort(keys)
            out.append((2 ** (MAX_DEPTH - int(lev)), keys[order], np.flatnonzero(sel)[order]))
        return out

    def locate(self, x, y) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(leaf index, local s, local t ∈ [0, 1]) of points (x, y) in the domain."""
        x = np.asarray(x, float); y = np.asarray(y, float)
        u = self.h0 / 2**MAX_DEPTH
        kx = np.clip(np.floor((x + self.L) / u).astype(np.int64), 0, 2 * self.n0 * 2**MAX_DEPTH - 1)
        ky = np.clip(np.floor((y - self.y0) / u).astype(np.int64), 0, (self.root.ny - 1) * 2**MAX_DEPTH - 1)
        leaf = -np.ones(x.shape, int)
        for s, keys, idx in self._leaf_keys:
            q = _key(kx // s, ky // s)
            pos = np.minimum(np.searchsorted(keys, q), keys.size - 1)
            hit = (keys[pos] == q) & (leaf < 0)
            leaf[hit] = idx[pos[hit]]
        assert (leaf >= 0).all(), "point outside the quadtree"
        s = self.cell_size[leaf]
        x0 = -self.L + self.ii[leaf] * s
        y0 = self.y0 + self.jj[leaf] * s
        return leaf, np.clip((x - x0) / s, 0, 1), np.clip((y - y0) / s, 0, 1)

    def _bilinear(self, x, y):
        """(the vertices of the leaf holding each point (x, y), their bilinear weights): (n, 4) each."""
        leaf, s, t = self.locate(x, y)
        return self.cell_vertices[leaf], np.stack([(1 - s) * (1 - t), s * (1 - t), (1 - s) * t, s * t], axis=1)

    def interpolation(self, x, y) -> sp.csr_matrix:
        """Sparse (points × nodes) evaluation of the Q1 field at points (x, y)."""
        cv, w = self._bilinear(x, y)
        rows = np.repeat(np.arange(cv.shape[0]), 4)
        V = sp.csr_matrix((w.ravel(), (rows, cv.ravel())), shape=(cv.shape[0], self.vertex_xy.shape[0]))
        return (V @ self.T).tocsr()

    def evaluate(self, x, y, fields) -> list[np.ndarray]:
        """The Q1 fields (nodal, flat) at points (x, y), one point location for all and no matrix
        (``interpolation``'s rows applied directly: a 1025 × 513 resampling in 0.14 s, not 0.28)."""
        cv, w = self._bilinear(x, y)
        return [np.einsum("ij,ij->i", w, (self.T @ np.ravel(f))[cv]) for f in fields]

    def transfer_from(self, other) -> sp.csr_matrix:
        """(N × N_other) Q1 interpolation at this grid's nodes of a field on `other` (a FilmGrid
        or QuadGrid on a domain containing this one)."""
        X, Y = self.XY
        if isinstance(other, QuadGrid):
            return other.interpolation(X, Y)
        return bilinear_transfer(other, X, Y)[0]

    @cached_property
    def vertex_lattice_index(self) -> np.ndarray:
        """Flat index (i * ny_f + j) of every vertex on the finest lattice (exact: integer coordinates)."""
        step = 2 ** (MAX_DEPTH - self.depth)
        v = self._vertices[0]
        return (v[:, 0] // step) * self.lattice.ny + v[:, 1] // step

    @property
    def lattice_index(self) -> np.ndarray:
        """Flat index (i * ny_f + j) of every node on the finest lattice."""
        return self.vertex_lattice_index[self._constraints[2]]

    @cached_property
    def lattice(self) -> FilmGrid:
        """The uniform grid of the finest spacing on the same domain."""
        return FilmGrid(self.L, self.n0 * 2**self.depth, self.symmetric)

    @cached_property
    def to_lattice(self) -> sp.csr_matrix:
        """(lattice nodes × N): the Q1 field on the lattice, exactly (bilinear on every lattice cell)."""
        lat = self.lattice
        rows, cols, vals = [], [], []
        T = self.T
        cv = self.cell_vertices
        for lev in np.unique(self.depths):
            sel = np.flatnonzero(self.depths == lev)
            r = 2 ** (self.depth - int(lev))            # lattice steps per cell
            a = np.arange(r + 1)
            sa, sb = np.meshgrid(a / r, a / r, indexing="ij")
            w = np.stack([(1 - sa) * (1 - sb), sa * (1 - sb), (1 - sa) * sb, sa * sb], axis=-1).reshape(-1, 4)
            li = (self.ii[sel] * r)[:, None] + np.repeat(a, r + 1)[None, :]
            lj = (self.jj[sel] * r)[:, None] + np.tile(a, r + 1)[None, :]
            rows.append(np.repeat((li * lat.ny + lj).ravel(), 4))
            cols.append(np.broadcast_to(cv[sel][:, None, :], (sel.size, w.shape[0], 4)).ravel())
            vals.append(np.broadcast_to(w[None], (sel.size,) + w.shape).ravel())
        rows, cols, vals = (np.concatenate(v) for v in (rows, cols, vals))
        # lattice points on shared edges appear once per cell: keep one copy
        V = sp.csr_matrix((vals, (rows, cols)), shape=(lat.size, self.vertex_xy.shape[0]))
        count = np.zeros(lat.size)
        np.add.at(count, rows[::4], 1.0)
        V = sp.diags(1.0 / count) @ V
        return (V @ T).tocsr()


def refinement_indicator(grid: QuadGrid, H, q) -> np.ndarray:
    """Per leaf: the larger of the estimated Q1 interpolation errors of the gap (relative to the
    leaf's smallest gap) and of the elastic load q = λP + P_r (relative to max |q|).

    The measure is the gradient recovery of Zienkiewicz & Zhu (Int. J. Numer. Meth. Eng. 24
    (1987) 337): s · max over the leaf's corners of |G_v − g_c|, g_c the leaf's gradient, G_v
    the area-weighted mean gradient of the leaves at corner v; ∝ s² |∇²f|. (A first-order
    measure ∝ s |∇H| / H refines the whole outer film, where the pressure is nil:
    docs/refinement.md.) The gap's term is large in the outlet constriction, where H_min and
    the flux H³∇P are set; the load's where the pressure spike is curved."""
    Hv = grid.T @ np.ravel(H)
    qv = grid.T @ np.ravel(q)
    eH = _recovery_error(grid, Hv) / np.clip(Hv[grid.cell_vertices].min(1), 1e-12, None)
    eq = _recovery_error(grid, qv) / max(np.abs(qv).max(), 1e-300)
    return np.maximum(eH, eq)


def _recovery_error(grid: QuadGrid, fv: np.ndarray) -> np.ndarray:
    """Per leaf s · max_corners |G_v − g_c| for vertex values fv (see ``refinement_indicator``)."""
    cv = grid.cell_vertices
    s = grid.cell_size
    f = fv[cv]                                     # corners (x0,y0), (x1,y0), (x0,y1), (x1,y1)
    gx = (f[:, 1] - f[:, 0] + f[:, 3] - f[:, 2]) / (2 * s)
    gy = (f[:, 2] - f[:, 0] + f[:, 3] - f[:, 1]) / (2 * s)
    w = np.repeat(s**2, 4)
    nv = fv.size
    area = np.bincount(cv.ravel(), w, nv)
    Gx = np.bincount(cv.ravel(), w * np.repeat(gx, 4), nv) / area
    Gy = np.bincount(cv.ravel(), w * np.repeat(gy, 4), nv) / area
    dev = np.hypot(Gx[cv] - gx[:, None], Gy[cv] - gy[:, None])
    return s * dev.max(1)


# -- helpers -----------------------------------------------------------------------
_SHIFT = np.int64(2) ** 31


def _key(x, y):
    return np.asarray(x, np.int64) * _SHIFT + np.asarray(y, np.int64)


def _unkey(k):
    return k // _SHIFT, k % _SHIFT


def _balance(lev, i, j):
    """Refine leaves until no leaf has a same-level neighbour (edge or corner) with a refined
    child (2:1 balance). Vectorised per level: a neighbour's child is refined iff a leaf two or
    more levels finer lies in it, i.e. iff the neighbour is the level-L ancestor of such a leaf."""
    while True:
        mark = np.zeros(lev.size, bool)
        for L in np.unique(lev):
            deep = lev >= L + 2
            if not deep.any():
                continue
            u = lev[deep] - L
            # level-L cells with a refined child (sorted, unique)
            parents = np.unique(_key(i[deep] >> u, j[deep] >> u))
            sel = np.flatnonzero(lev == L)
            a, b = i[sel], j[sel]
            hit = np.zeros(sel.size, bool)
            for da in (-1, 0, 1):
                for db in (-1, 0, 1):
                    if da == 0 and db == 0:
                        continue
                    x, y = a + da, b + db
                    k = _key(x, y)
                    pos = np.minimum(np.searchsorted(parents, k), parents.size - 1)
                    hit |= (x >= 0) & (y >= 0) & (parents[pos] == k)
            mark[sel] = hit
        if not mark.any():
            return lev, i, j
        lev, i, j = _split(lev, i, j, mark)


def _split(lev, i, j, mark):
    """Leaves (lev, i, j) with the marked ones replaced by their four children."""
    keep = ~mark
    cl, ci, cj = [lev[keep]], [i[keep]], [j[keep]]
    for a in (0, 1):
        for b in (0, 1):
            cl.append(lev[mark] + 1)
            ci.append(2 * i[mark] + a)
            cj.append(2 * j[mark] + b)
    return tuple(np.concatenate(v) for v in (cl, ci, cj))
