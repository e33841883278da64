"""Multilevel cycle on a film's own coarser quadtrees (C_r = 0).

The near-field LU of ``multilevel.TwoLevel`` (the exact Jacobian with K and D
cut to nodes sharing a leaf) leaves the error that the elastic far field
couples: it is smooth on the scale of the leaves, and every refinement level
adds a band of such scales. Its GMRES iterations grow with the depth of the
tree (to a relative residual 1e-6 at (λ, κ̄) = (0.05, 2.07e-4): 17, 23, 31,
41 at 3 k … 27 k nodes). This cycle corrects that error on the coarser
quadtrees the adaptive loop has already solved on (each a refinement of the
one below, so the Q1 spaces are nested), down to the root grid:

    V(0, 1) at level k:  e = Π_k V_{k−1}(W_k r);   e ← e + S_k⁻¹ (r − J_k e)
    level 0 (the root):  e = J_0⁻¹ r               (dense LU)

* Π_k the exact Q1 interpolation from level k−1, W_k its transpose with rows
  averaged (the residuals are point-wise, ``CoupledProblem``'s scaling).
* **Galerkin film blocks**: A_{k−1} = W A_k Π, B_{k−1} = W B_k Π from the top's
  exact blocks. The H³ stiffness of a constriction a few leaves wide is what
  a coarse grid gets wrong when rediscretised at the injected state (the
  rediscretised cycle takes 36 iterations at λ = 1e-3 where this one takes 18).
* The smooth operators are rediscretised on each level: the elastic product
  (nested boxes) and the pore-flow map. With the FEM pore flow that is the
  half-space map (``CoupledProblem.pore_proxy_map``): no 3D solve inside the
  cycle; GMRES on the exact Jacobian corrects the difference.
* S_k the sparse LU of level k's near-field Jacobian (as ``near_jacobian``).

One application costs, per level, one elastic and one pore product and one
sparse solve: about 2× the top level's, against one sparse solve for the
near-field LU alone (2.1× its time per GMRES iteration at 27 k nodes, 3.3× the
incomplete one's that Newton uses).
Measured (benchmarks/results/multilevel.md): iterations independent of the
depth where the film block carries the pressure (λ = 0.05: 7–9 to 1e-6 at
every level, against 17 → 40); in a dry contact at a neutral wall
(λ = 1e-3) and on the approach to sticking they are not fewer in Newton's
solves, so a run takes longer.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from ...model.film import sparse_lu
from ...model.porous.base import shares_convolution
from .multilevel import film_near_jacobian, near_jacobian, quadtree_prolongation
from .protocol import Preconditioner

# a solved grid joins the cycles of the grids refined from it when it has ≥ RATIO × the nodes of
# the last level (path steps refine by 1.1–1.3× in nodes: every one a level would double the cost
# of a cycle); the grid being solved is ≥ adaptive.GROWTH (1.3) × its parent, path steps 1.1×
RATIO = 1.7


@dataclass
class CycleLevel:
    """What the cycle keeps of one coarser grid: never its problem (a FEM map's factorisation is
    the problem's); the transfer from the level below it (None at the root)."""
    grid: object
    elastic: object             # .apply(field on grid.shape) → deflection
    K_near: sp.csr_matrix       # K between nodes sharing a leaf (all × all)
    pore: object                # the pore-flow map for preconditioning (None: impermeable)
    h2: np.ndarray | float      # the residual scale per free node (CoupledProblem.h2)
    K: np.ndarray | None = None  # the root's dense K (the root only)
    transfer: "Transfer | None" = None
    pore_near: sp.csr_matrix | None = None   # the pore map's near field, free × free (not the root)

    @classmethod
    def of(cls, problem, below: "CycleLevel | None" = None, dense: bool = False) -> "CycleLevel":
        pore, f = problem.pore_proxy_map(), problem.grid.free
        near = None if pore is None or dense else pore.near(1)[f][:, f].tocsr()
        return cls(problem.grid, problem.elastic, problem.K_near(1), pore, problem.h2,
                   problem.K if dense else None, None if below is None else Transfer(below.grid, problem.grid),
                   near)


class Transfer:
    """Π (exact Q1 interpolation) and W (Πᵀ, rows averaged) between nested grids: Π_ff, W_ff on
    the free nodes (the corrections vanish on the Dirichlet boundary), Π on all nodes (the gap)."""

    def __init__(self, coarse, fine):
        Pi, W = quadtree_prolongation(coarse, fine)
        self.Pi = Pi
        self.Pi_ff = Pi[fine.free][:, coarse.free].tocsr()
        self.W_ff = W[coarse.free][:, fine.free].tocsr()
        self.coarse, self.fine = coarse, fine

    def galerkin(self, A, B):
        """The film blocks one level down: W A Π (free × free), W B Π (free × all)."""
        return (self.W_ff @ A @ self.Pi_ff).tocsr(), (self.W_ff @ B @ self.Pi).tocsr()


def chain(levels: list[CycleLevel], problem) -> list[CycleLevel]:
    """The levels of a cycle for a grid refined from `problem`'s, given `problem`'s own cycle
    levels: `problem`'s grid joins when it has ≥ RATIO × the nodes of the last."""
    if problem.grid.size >= RATIO * levels[-1].grid.size:
        return [*levels, CycleLevel.of(problem, levels[-1])]
    return list(levels)


class _Operator:
    """The cycle's Jacobian on one level: Galerkin film blocks, elastic and pore products of
    the level's own grid: v ↦ A v + (c/h²) D v + λ B K v (free nodes)."""

    def __init__(self, grid, elastic, pore, c, h2, A, B, lam):
        self.grid, self.elastic, self.A, self.B, self.lam = grid, elastic, A, B, lam
        self.pore = pore if c else None
        self.scale = c / h2 if c else 0.0
        # a half-space map on the level's own elastic operator: both products from one pass
        self.shared = self.pore is not None and shares_convolution(pore, elastic)

    def __call__(self, v):
        g = self.grid
        e = np.zeros(g.size)
        e[g.free] = v
        if self.shared:
            u_n, u_v = self.elastic.apply(e, at="both")
            return self.A @ v + self.B @ (self.lam * u_n) + self.scale * self.pore.load_of_potential(u_v)[g.free]
        out = self.A @ v + self.B @ (self.lam * self.elastic.apply(e.reshape(g.shape)).ravel())
        if self.pore is not None:
            out += self.scale * (self.pore.D @ e)[g.free]
        return out


class QuadtreeCycle(Preconditioner):
    """V(0, 1) cycle over `levels` (coarsest first: the root, then coarser quadtrees of the grid
    being solved, each nested in the next; module docstring)."""

    name = "cycle"
    # its corrections carry the smooth modes, whose J v cancels: with single-precision products
    # GMRES's true residual missed the forcing term at λ = 1e-3 (24 k nodes: 4/136 GMRES on the
    # finest level against 4/61 in double)
    single_products = False

    def __init__(self, levels: list[CycleLevel], dtype=np.float32, fallback: Preconditioner | None = None):
        """dtype: of the root's dense LU (single: half the time, enough for Newton; double for
        the bordered solves of pseudo-arclength, which single precision caps at ~1e-7)."""
        super().__init__()
        if levels[0].K is None:
            raise ValueError("the coarsest level needs its dense K (CycleLevel.of(root, dense=True))")
        self.levels, self.dtype, self._fallback = list(levels), dtype, fallback
        self._top = None            # (grid, its Transfer from the last level)

    def fallback(self):
        return self._fallback

    def _build(self, problem, z) -> int:
        s = problem.state
        if s.repulsive:
            raise ValueError("QuadtreeCycle is for C_r = 0 (the gap eliminated); with repulsion use TwoLevel")
        g = problem.grid
        if self._top is None or self._top[0] is not g:
            self._top = (g, Transfer(self.levels[-1].grid, g))
        H, A, B = problem.film_blocks(z)
        lam, c = s.lam, (problem.pore_factor if s.permeable else 0.0)
        # the top: its exact film blocks, the proxy pore map; then Galerkin blocks level by level
        self._J = [_Operator(g, problem.elastic, problem.pore_proxy_map(), c, problem.h2, A, B, lam)]
        self._S = [sparse_lu(near_jacobian(problem, z, 1))]
        self._T = [self._top[1]]
        for k in range(len(self.levels) - 1, 0, -1):
            L = self.levels[k]
            A, B = self._T[-1].galerkin(A, B)
            f = L.grid.free
            pore = sp.diags(np.broadcast_to(c / L.h2, (f.size,))) @ L.pore_near if c else None
            self._J.append(_Operator(L.grid, L.elastic, L.pore, c, L.h2, A, B, lam))
            self._S.append(sparse_lu(film_near_jacobian(A, B, L.K_near, lam, f, pore)))
            self._T.append(L.transfer)
        R = self.levels[0]
        A, B = self._T[-1].galerkin(A, B)
        f = R.grid.free
        M = A.toarray() + lam * (B @ R.K[:, f])
        if c:
            M += np.reshape(np.broadcast_to(c / R.h2, (f.size,)), (-1, 1)) * R.pore.D[np.ix_(f, f)]
        M = M.astype(self.dtype)
        M[np.abs(M) < 1e-20 * np.abs(M).max()] = 0.0    # no denormals (dense.ReducedLU)
        self._lu0 = sla.lu_factor(M, check_finite=False)
        return f.size

    def _cycle(self, i, r):
        """V(0, 1) on the i-th level from the top (the root below the last)."""
        T = self._T[i]
        rc = T.W_ff @ r
        ec = (sla.lu_solve(self._lu0, rc.astype(self.dtype), check_finite=False).astype(float)
              if i == len(self._T) - 1 else self._cycle(i + 1, rc))
        e = T.Pi_ff @ ec
        return e + self._S[i].solve(r - self._J[i](e))

    def apply(self, r):
        return self._cycle(0, r)
