"""Coupled steady state of film (R), gap (G), deflection (E), repulsion (D) and
pore flow (P): the discrete system — residual, exact Jacobian (dense and
matrix-free) and the blocks a solver or preconditioner needs
(docs/formulation.md; docs/solver.md for the solvers built on it).

Unknowns (nodal values on the film grid):
  * C_r = 0: z = P on the free nodes. The gap is then an affine function of P,
    H = H_rigid + λ K P, so it is eliminated exactly (no repulsion work at all).
  * C_r > 0: z = (P_free, H) with the gap equation as a second block.

Residual (both blocks O(1) for all λ):
  r_P = [F(P, H; φ_i) + c (D P + d0)_i] / h²      film (+ pore-flow load), free nodes
  r_H = H − H_rigid − K (λ P + P_r(H))            gap, in units of h0, all nodes

Exact Jacobian
  [ (A + c D)/h²  B/h²             ]   A = ∂F/∂P (H³ stiffness), B = ∂F/∂H (sparse),
  [ −λ K_{:,f}    I − K diag(P_r')  ]   K the dense elastic matrix (half grid),
                                       c D the pore-flow map (κ̄ > 0 only)
(for C_r = 0 the Schur form (A + c D + λ B K_{:,f}) / h²), available dense
(``jacobian``) and matrix-free with K applied by FFT (``jacobian_operator``).

Accessors for solvers (nothing outside reads a private attribute): ``film_blocks(z)``,
``pore_scale``, ``pore_block()``, ``pore_block_entries(rows, cols)``,
``film_pressure_block(A)``, ``pore_proxy_map()``, ``K``, ``K_near(w)``; with ``elastic``, ``h2``,
``pore_factor``.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.sparse as sp

from ..analytic import hertz_load
from ..params import State
from . import repulsion
from .elastic import ElasticOperator, SymmetricElasticOperator
from .elastic_nested import quadtree_elastic
from .film import FilmProblem, boundary_pressure, rigid_gap
from .grid import FilmGrid
from .observables import ObservableForms
from .porous.base import shares_convolution


class FilmBlocks(NamedTuple):
    """The film's Jacobian blocks at an iterate, in residual units (/h²)."""
    H: np.ndarray            # the gap of the iterate (all nodes)
    A: sp.csr_matrix         # ∂r_P/∂P without pore flow: free rows × free columns
    B: sp.csr_matrix         # ∂r_P/∂H: free rows × all nodes


class CoupledProblem:
    """Residual and Jacobian of the coupled system for one grid; the film forms, the elastic
    operator and its dense matrix are built once per grid and reused for every state."""

    def __init__(self, grid: FilmGrid):
        self.grid = grid
        self.film = FilmProblem(grid)
        self.observables = ObservableForms(self.film)
        if isinstance(grid, FilmGrid):
            # on the half grid the mirror image is folded into the operator
            Op = SymmetricElasticOperator if grid.symmetric else ElasticOperator
            self.elastic = Op(grid.nx, grid.ny, grid.h)
            self.h2 = grid.h**2          # residual scale: r_P = F / h², pointwise
        else:
            # a quadtree: nested lattice boxes where they apply (O(N) per product, relative error
            # ~1e-6), the exact whole-lattice FFT otherwise; each node's residual scaled by its own
            # finest adjacent cell (point-wise units)
            self.elastic = quadtree_elastic(grid)
            self.h2 = grid.node_spacing[grid.free] ** 2
        X, Y = grid.XY
        self.H_rigid = rigid_gap(X, Y).ravel()
        b = grid.boundary
        self.P_boundary = np.zeros(grid.size)
        self.P_boundary[b] = boundary_pressure(X.ravel()[b], Y.ravel()[b])
        self._K = None
        self._K_near = {}
        self.state: State | None = None
        self._darcy = None               # the pore-flow map for κ̄ > 0 (``darcy``)
        self._darcy_factory = None       # set_darcy(lazy=True): builds it on first use
        self._D_ff = None
        self._D_near = None              # near field of an operator pore-flow map (preconditioners)
        self._blocks = None              # (state, z, blocks) of the last film_blocks call
        self._fields = None              # (state, z, P, H, D P or None) of the last fields call

    @property
    def darcy(self):
        """The pore-flow map (None: none); one given lazily is built on this first access."""
        if self._darcy_factory is not None:
            self.set_darcy(self._darcy_factory())      # (a factory that raises stays for the next access)
        return self._darcy

    def set_darcy(self, darcy, lazy: bool = False):
        """Use pore-flow map `darcy` (``model.porous``; None: none) for κ̄ > 0: a dense D, or an
        operator D with ``near(w)`` (``DarcyHalfSpace`` on a quadtree). lazy=True: `darcy` is a
        zero-argument factory, called when the map is first needed (a preconditioner's coarse
        problem that may never be solved: the root's dense D costs 0.2–0.4 s)."""
        if lazy:
            self.set_darcy(None)
            self._darcy_factory = darcy
            return
        self._darcy_factory = None
        if darcy is self._darcy:         # _D_ff is set with the map: nothing to redo
            return
        self._darcy = darcy
        self._D_near = None
        self._fields = None              # its D P belonged to the old map
        f = self.grid.free
        if darcy is None:
            self._D_ff = None
        elif isinstance(darcy.D, np.ndarray):
            self._D_ff = darcy.D[np.ix_(f, f)]
        else:
            self._D_ff = _FreeBlock(darcy.D, f, self.grid.size)

    @property
    def pore_factor(self) -> float:
        """c = 12 κ̄ (R/h0)^{1/2}; the pore-flow load is b = c (D P + d0)."""
        s = self.state
        return 12.0 * s.kappa * np.sqrt(s.R_over_h0)

    @property
    def pore_scale(self):
        """c / h²: the scaled film residual's pore-flow block is (c/h²) D_ff (quadtree: per node h²)."""
        return self.pore_factor / self.h2

    def _need_map(self):
        if self.darcy is None:
            raise RuntimeError("κ̄ > 0 needs a pore-flow map: CoupledProblem.set_darcy(...)")

    def pore_block(self) -> np.ndarray:
        """(c/h²) D_ff, dense (free × free): ∂(pore load)/∂P in residual units. An operator map
        (quadtree) is applied to the unit vectors: n products, for small grids (dense Jacobians, checks)."""
        self._need_map()
        D = self._D_ff
        if not isinstance(D, np.ndarray):
            n = self.grid.free.size
            D = np.column_stack([D @ e for e in np.eye(n)])
        return np.reshape(self.pore_scale, (-1, 1)) * D

    def pore_block_entries(self, rows, cols) -> np.ndarray:
        """Entries (c/h²) D_ff[rows, cols] (free-node indices) for sparse windows; an operator map
        gives its sparse near-field approximation."""
        self._need_map()
        scale = np.broadcast_to(self.pore_scale, (self.grid.free.size,))[rows]
        if isinstance(self._D_ff, np.ndarray):
            return scale * self._D_ff[rows, cols]
        if self._D_near is None:
            f = self.grid.free
            self._D_near = self.darcy.near(1)[f][:, f].tocsr()
        return scale * np.asarray(self._D_near[rows, cols]).ravel()

    def film_pressure_block(self, A):
        """∂r_P/∂P at the current state as an operator: the film block A (``film_blocks``) plus
        the dense pore-flow block, scaled per product rather than copied (it is n × n). A itself
        when impermeable."""
        if not self.state.permeable:
            return A
        self._need_map()
        return _SumOperator(A, self._D_ff, self.pore_scale)

    def pore_proxy_map(self):
        """The pore-flow map a preconditioner applies: the map itself, or for a map whose
        products are 3D solves (``DarcyFEM``) its half-space ``proxy``; None when impermeable."""
        return None if self.darcy is None else getattr(self.darcy, "proxy", self.darcy)

    def pore_inflow(self, P):
        """Nodal pore inflow V for film pressure P (the load by the lumped mass,
        ``FilmProblem.flux_field``; zeros for κ̄ = 0)."""
        if not self.state.permeable:
            return np.zeros(self.grid.size)
        return self.film.flux_field(self.pore_load(P))

    def pore_load(self, P):
        """b_j = ∫ V φ_j for film pressure P (zeros for κ̄ = 0: no 3D work)."""
        if not self.state.permeable:
            return np.zeros(self.grid.size)
        self._need_map()
        return self.pore_factor * (self.darcy.D @ P + self.darcy.d0)

    @property
    def K(self) -> np.ndarray:
        if self._K is None:
            self._K = self.elastic.dense()
        return self._K

    def K_near(self, w: int):
        """Sparse near field (|Δi|, |Δj| ≤ w) of K, cached per width."""
        if w not in self._K_near:
            self._K_near[w] = self.elastic.near(w)
        return self._K_near[w]

    def set_state(self, state: State):
        self.state = state

    # -- unknowns ↔ fields -------------------------------------------------------
    @property
    def n_free(self) -> int:
        return self.grid.free.size

    def n_unknowns(self) -> int:
        return self.n_free + (self.grid.size if self.state.repulsive else 0)

    def pressure(self, z):
        P = self.P_boundary.copy()
        P[self.grid.free] = z[: self.n_free]
        return P

    def repulsive_load(self, H):
        """P_r(H) at the nodes (zeros at C_r = 0: no repulsion work)."""
        s = self.state
        return repulsion.pressure(H, s.Cr, s.Lr) if s.repulsive else np.zeros(np.shape(H))

    def deflection(self, P, H=None):
        return self.elastic_apply(self.state.lam * P + self.repulsive_load(H))

    def _shares_convolution(self) -> bool:
        """C_r = 0 with a half-space map on this quadtree's own elastic operator: the deflection
        λ K P and the pore map's D P are of one load, so one nested-box pass gives both."""
        s = self.state
        return s.permeable and not s.repulsive and shares_convolution(self.darcy, self.elastic)

    def fields(self, z):
        """(P, H) nodal arrays for the unknown vector z. The last result is kept: Newton asks for
        an accepted line-search iterate's fields again (its Jacobian blocks): one elastic product
        at C_r = 0 (with the pore map's D P of the same pass where it shares the convolution)."""
        c = self._fields
        if c is not None and c[0] == self.state and np.array_equal(c[1], z):
            return c[2].copy(), c[3].copy()
        P = self.pressure(z)
        DP = None
        if self.state.repulsive:
            H = z[self.n_free:].copy()
        elif self._shares_convolution():
            u_n, u_v = self.elastic.apply(P, at="both")
            H = self.H_rigid + self.state.lam * u_n
            DP = self.darcy.load_of_potential(u_v)
        else:
            H = self.H_rigid + self.deflection(P)
        self._fields = (self.state, z.copy(), P.copy(), H.copy(), DP)
        return P, H

    def pack(self, P, H):
        z = P[self.grid.free]
        return np.concatenate([z, H]) if self.state.repulsive else z.copy()

    # -- residual and Jacobian ----------------------------------------------------
    def residual(self, z):
        P, H = self.fields(z)
        self.film.set_fields(P, H)
        r = self.film.residual()
        if self.state.permeable:
            DP = self._fields[4]          # fields(z) just set it: D P of its pass, if shared
            shared = DP is not None and self._shares_convolution()
            r += self.pore_factor * (DP + self.darcy.d0) if shared else self.pore_load(P)
        r_P = r[self.grid.free] / self.h2
        if not self.state.repulsive:
            return r_P
        r_H = H - self.H_rigid - self.deflection(P, H)
        return np.concatenate([r_P, r_H])

    def film_blocks(self, z) -> FilmBlocks:
        """(H, A/h², B/h²): the film's Jacobian blocks at z, free rows (A also free columns). The
        last result is kept: a Newton step asks for the same iterate's blocks twice (the
        preconditioner and the matrix-free Jacobian)."""
        c = self._blocks
        if c is not None and c[0] == self.state and np.array_equal(c[1], z):
            return c[2]
        f, h2 = self.grid.free, self.h2
        P, H = self.fields(z)
        self.film.set_fields(P, H)
        if np.ndim(h2):
            D = sp.diags(1.0 / h2)
            out = FilmBlocks(H, (D @ self.film.jacobian_P()[f][:, f]).tocsr(), (D @ self.film.jacobian_H()[f]).tocsr())
        else:
            out = FilmBlocks(H, self.film.jacobian_P()[f][:, f] / h2, self.film.jacobian_H()[f] / h2)
        self._blocks = (self.state, z.copy(), out)
        return out

    def jacobian(self, z):
        """Dense exact Jacobian at z."""
        s, f = self.state, self.grid.free
        H, A, B = self.film_blocks(z)
        K = self.K
        App = A.toarray()
        if s.permeable:
            App += self.pore_block()
        if not s.repulsive:
            J = B @ (s.lam * K[:, f])
            J += App
            return J
        n, m = f.size, self.grid.size
        J = np.empty((n + m, n + m))
        J[:n, :n] = App
        J[:n, n:] = B.toarray()
        J[n:, :n] = -s.lam * K[:, f]
        J[n:, n:] = -K * repulsion.derivative(H, s.Cr, s.Lr)[None, :]
        J[n:, n:][np.diag_indices(m)] += 1.0
        return J

    def jacobian_operator(self, z, single: bool = False):
        """Exact Jacobian-vector product at z, matrix-free: sparse film blocks and the elastic
        operator by FFT (nothing dense). single: at an impermeable state, the deflection's
        convolutions in float32 (``elastic.as_load``: ~4e-7 of max |U_Z|; J v for a smooth v within
        1.1e-6 at λ = 1e-3, 24 k nodes, below Newton's forcing floor 1e-5). Permeable states stay in
        double: where the half-space map shares the pass its D P differentiates the potential
        twice (in float32 D v is 2e-4 off, J v 3e-5, at λ = 0.05, κ̄ = 2.07e-4, 27 k nodes); with the
        FEM map, GMRES's computed residual missed the forcing term at 61 k nodes, and there the 3D
        solve, not the convolution, is the product's cost."""
        single = single and not self.state.permeable
        s, f = self.state, self.grid.free
        H, A, B = self.film_blocks(z)
        n, m = f.size, self.grid.size
        A = self.film_pressure_block(A)

        def embed(v):
            e = np.zeros(m)
            e[f] = v
            return e

        if not s.repulsive and self._shares_convolution():
            A_film, scale, darcy = self.film_blocks(z).A, self.pore_scale, self.darcy

            def matvec(v):              # the elastic and the pore-flow product of one pass
                u_n, u_v = self.elastic.apply(embed(v), at="both")
                return A_film @ v + scale * darcy.load_of_potential(u_v)[f] + B @ (s.lam * u_n)
            return matvec, n
        if not s.repulsive:
            def matvec(v):
                return A @ v + B @ (s.lam * self.elastic_apply(embed(v), single))
            return matvec, n
        dPr = repulsion.derivative(H, s.Cr, s.Lr)

        def matvec(v):
            v1, v2 = v[:n], v[n:]
            return np.concatenate([A @ v1 + B @ v2,
                                   v2 - self.elastic_apply(s.lam * embed(v1) + dPr * v2, single)])
        return matvec, n + m

    def elastic_apply(self, q, single: bool = False):
        return self.elastic.apply(np.reshape(q, self.grid.shape), single=single).ravel()

    # -- initial guess -------------------------------------------------------------
    def initial_guess(self, eps: float = 1.0):
        """Hertz-like start: the Hertz load (contact radius 1, indentation 1) scaled by (1 + eps)
        lifts the gap to ≥ eps/2 > 0 everywhere."""
        X, Y = self.grid.XY
        q = (1.0 + eps) * hertz_load(np.hypot(X, Y)).ravel()
        P = self.P_boundary.copy()
        P[self.grid.free] = q[self.grid.free] / self.state.lam
        return self.pack(P, self.H_rigid + self.elastic_apply(q))


class _FreeBlock:
    """The free × free block of an operator map: v ↦ (D (v on the free nodes))_free."""

    def __init__(self, D, free, n):
        self.D, self.free, self.n = D, free, n

    def __matmul__(self, v):
        e = np.zeros(self.n)
        e[self.free] = v
        return (self.D @ e)[self.free]


class _SumOperator:
    """sparse + scale · dense, applied to vectors (scale: scalar or per row)."""

    def __init__(self, sparse, dense, scale):
        self.sparse, self.dense, self.scale = sparse, dense, scale

    def __matmul__(self, v):
        return self.sparse @ v + self.scale * (self.dense @ v)
