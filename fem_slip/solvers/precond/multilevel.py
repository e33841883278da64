"""Two-level preconditioner for large film grids: no dense fine-grid matrix.

``dense.ReducedLU`` costs O(m³) flops and O(m²) memory, fine up to a few
thousand nodes; on larger grids the Jacobian is split by scale:

* smooth error components are governed by the elastic coupling (the 1/r
  kernel is smoothing) and the pore-flow map: they are corrected on the grid
  of half the resolution, where ``ReducedLU`` factorises the full coupled
  Jacobian (the coarse state is the fine state injected at the coarse nodes);
* oscillatory components see only nearby nodes: they are smoothed by an exact
  sparse LU (or, ``incomplete``, an ILU) of the Jacobian with K and D cut to their
  near field (|Δi|, |Δj| ≤ 1, ``near_jacobian``) — at C_r = 0 λ B K outweighs the film block
  A = ∂r_P/∂P in the contact (H³ is tiny) at every resolved wavenumber, and a
  smoother with A alone makes the cycle amplify the residual. With repulsion
  the film block with the gap block's diagonal (I − K_ii d_i) is enough.

One application is a symmetric two-grid cycle on the strong (point-wise)
residuals, which are level-independent by the scaling of ``CoupledProblem``:

    e₁ = S⁻¹ r,  e₂ = e₁ + Π J_c⁻¹ W (r − J e₁),  e = e₂ + S⁻¹ (r − J e₂)

with Π bilinear prolongation of nested grids and W full weighting (Πᵀ with
rows averaged; ``model.transfer``). Where the coarse grid is too large for a
dense LU, J_c⁻¹ is one cycle of the next level (a V-cycle). GMRES on the exact
matrix-free Jacobian (FFT) does the rest; where it fails with a fresh cycle
(J nearly singular near a fold or sticking point), Newton uses the
``fallback`` given at construction (the driver passes a dense ``ReducedLU`` on
grids small enough for it) for that step.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ...model import repulsion
from ...model.film import sparse_ilu, sparse_lu
from ...model.transfer import injection, prolongation, restriction
from .dense import ReducedLU
from .protocol import Preconditioner

NEAR_WIDTH = 1          # near-field window of the smoother [grid steps]


class TwoLevel(Preconditioner):
    """Two-grid (or, nested, multigrid) cycle on a coarse CoupledProblem."""

    def __init__(self, coarse_problem, coarse_solver: Preconditioner | None = None,
                 fallback: Preconditioner | None = None, transfer=None, cycle: str = "exact",
                 full_smoother: bool = False, incomplete: bool = False):
        """coarse_problem: the CoupledProblem of the nested grid of half the resolution (its
        pore-flow map set when permeable); coarse_solver: the coarse Jacobian's inverse — by
        default its dense reduced LU in double precision, or another TwoLevel (one cycle of it:
        a V-cycle); fallback: for hard steps (see the protocol); transfer: (Π, W, injection) for
        a fine grid that is not the nested uniform grid of half the spacing (a quadtree over the
        coarse grid: ``quadtree_transfer``); cycle: the Jacobian of the cycle's residual
        updates — "exact" (matrix-free, one elastic product each) or "near" (the sparse
        near-field Jacobian: on a quadtree the elastic product is an FFT on the finest lattice,
        and two updates would triple the cost of a GMRES iteration; with the exact near-field LU
        as smoother — C_r = 0 or full_smoother — the cycle is that LU alone, no coarse level);
        full_smoother: with repulsion too, smooth by the LU of the whole near-field Jacobian
        (pseudo-arclength's bordered solves near contact need it: with the film block alone the
        tangent's GMRES fails at H_min = 0.007, κ̄ = 2.07e-4, C_r = 0.15); incomplete: where the
        cycle is the near-field LU alone, an incomplete LU of the near-field Jacobian instead
        (``film.sparse_ilu``: as many GMRES iterations for a fifth of the build and of the
        solve; give an exact one as the `fallback`)."""
        super().__init__()
        self.full_smoother, self.incomplete = full_smoother, incomplete
        if cycle not in ("exact", "near"):
            raise ValueError(f"cycle={cycle!r}; valid: 'exact', 'near'")
        self.cycle = cycle
        self.coarse = coarse_problem
        gc = coarse_problem.grid
        if transfer is None:
            self.Pi = prolongation(gc)             # fine nodes × coarse nodes
            self.W = restriction(gc)
            self.inject = None
        else:
            self.Pi, self.W, self.inject = transfer
        self._fallback = fallback
        self._lu_c = coarse_solver or ReducedLU(dtype=np.float64)
        self._one_level = None          # set by _build
        self._split = False             # the last build's smoother: film block + gap diagonal
        self.split_switched = False     # a split cycle that failed switched itself to the whole LU
        self._incomplete_now = False    # the last build's smoother is the incomplete LU
        # the incomplete LU factorises the pore block on the whole near-field pattern (26 GMRES
        # iterations to 1e-6 instead of 41 at λ = 0.05, κ̄ = 2.07e-4, 27 k nodes) until that fails
        # once (near sticking at κ̄ = 2.07e-3 GMRES does not converge with it even exactly
        # factorised): then on K_near's, as the exact LU always does
        self.whole_pore = incomplete
        self._whole_now = False         # the last build used the whole pore block

    @property
    def name(self) -> str:
        """near_lu (the near-field LU alone: cycle "near" at C_r = 0 or with full_smoother; near_ilu
        its incomplete LU), else two_level (known once built: it depends on the state's repulsion)."""
        near = "near_ilu" if self._incomplete_now else "near_lu"
        return {True: near, False: "two_level", None: "two_level (not built)"}[self._one_level]

    def fallback(self):
        """Where the incomplete LU on the whole pore block failed: itself, switched for good to the
        pore block on K_near's pattern (refreshed by the caller; ``near_jacobian``); where the split
        cycle (repulsion, film block + gap diagonal) failed: itself, switched for good to the whole
        near-field Jacobian's LU (incomplete if `incomplete`); where those failed, the `fallback`
        given."""
        if self._whole_now:
            self.whole_pore = self._whole_now = False      # a second call goes on to the exact LU
            self.invalidate()
            return self
        if self._split:
            # the split smoother (film block + gap diagonal) leaves GMRES short on a repulsion-held
            # film with pore flow: the whole near-field Jacobian's (incomplete) LU, for good
            self.full_smoother, self._split, self.split_switched = True, False, True
            self.invalidate()
            return self
        return self._fallback if self._incomplete_now or not self.incomplete else None

    def _build(self, problem, z) -> int:
        g = problem.grid
        self._incomplete_now = self._whole_now = False
        if self.inject is None:
            self.inject = injection(self.coarse.grid, g)
        s = problem.state
        H, A, B = problem.film_blocks(z)
        P = problem.pressure(z)
        self._repulsive = s.repulsive                 # the unknowns include the gap
        self._split = s.repulsive and not self.full_smoother
        # with cycle="near" and the exact near-field LU as the smoother, the residual after the
        # first smoothing, r − J_near S⁻¹ r, is zero: the coarse correction and the second
        # smoothing add nothing (the same GMRES iterations to the count), so the cycle is the
        # near-field LU alone and the coarse level is not built
        self._one_level = self.cycle == "near" and not self._split
        if not self._one_level:
            self.coarse.set_state(s)
            self._lu_c.refresh(self.coarse, self.coarse.pack(P[self.inject], H[self.inject]))
        if self._split:
            # film block and the gap block's diagonal: the near-field (n + m)² LU would halve the
            # GMRES iterations but cost more than it saves
            self._S_lu = sparse_lu(A)
            self._B = B
            self._dH = 1.0 - problem.K_near(0).diagonal() * repulsion.derivative(H, s.Cr, s.Lr)
            Jn = near_jacobian(problem, z, NEAR_WIDTH) if self.cycle == "near" else None
        else:
            self._S_lu, self._incomplete_now = None, self.incomplete and self._one_level
            self._whole_now = self._incomplete_now and self.whole_pore and s.permeable
            Jn = near_jacobian(problem, z, NEAR_WIDTH, whole_pore=self._whole_now)
            if self._incomplete_now:
                try:
                    self._S_lu = sparse_ilu(Jn)
                except RuntimeError:        # PETSc's factorisation failed (e.g. a structural zero pivot)
                    self._S_lu = None
                if self._S_lu is None and self._whole_now:      # then on K_near's pattern, for good
                    self.whole_pore = self._whole_now = False
                    Jn = near_jacobian(problem, z, NEAR_WIDTH, whole_pore=False)
                    try:
                        self._S_lu = sparse_ilu(Jn)
                    except RuntimeError:
                        pass
                if self._S_lu is None:
                    self._incomplete_now = False
            if self._S_lu is None:
                self._S_lu = sparse_lu(Jn)
        self._matvec = (Jn.__matmul__ if self.cycle == "near"
                        else problem.jacobian_operator(z)[0])
        self._g, self._n = g, problem.n_free
        # cost: the near-field LU alone is kept by Newton's rule like the full cycle (the coarse
        # grid's reduced dimension); refreshing it whenever a step takes > 8 iterations costs 3 s
        # more at λ = 1e-3 (16.8 s vs 13.8 s)
        return self.coarse.grid.free.size if self._one_level else self._lu_c.cost

    # -- pieces ---------------------------------------------------------------------
    def _smooth(self, r):
        if not self._split:
            return self._S_lu.solve(r)
        n = self._n
        v2 = r[n:] / self._dH
        return np.concatenate([self._S_lu.solve(r[:n] - self._B @ v2), v2])

    def _coarse(self, r):
        g, gc, n = self._g, self.coarse.grid, self._n
        full = np.zeros(g.size)
        full[g.free] = r[:n]
        rc = (self.W @ full)[gc.free]
        if self._repulsive:
            rc = np.concatenate([rc, self.W @ r[n:]])
        ec = self._lu_c.apply(rc)
        nc = gc.free.size
        full_c = np.zeros(gc.size)
        full_c[gc.free] = ec[:nc]
        e = (self.Pi @ full_c)[g.free]
        if self._repulsive:
            e = np.concatenate([e, self.Pi @ ec[nc:]])
        return e

    def apply(self, r):
        if self._one_level:
            return self._S_lu.solve(r)
        e = self._smooth(r)
        e = e + self._coarse(r - self._matvec(e))
        return e + self._smooth(r - self._matvec(e))


def quadtree_prolongation(coarse_grid, fine_grid):
    """(Π, W) between a grid and a quadtree refined from it: Π the exact Q1 interpolation
    (fine nodes × coarse nodes), W its transpose with rows averaged."""
    Pi = fine_grid.transfer_from(coarse_grid)
    W = Pi.T.tocsr()
    W = sp.diags(1.0 / np.asarray(W.sum(axis=1)).ravel()) @ W
    return Pi.tocsr(), W.tocsr()


def quadtree_transfer(coarse_grid, fine_grid):
    """(Π, W, injection) between a uniform grid and a quadtree refined from it (every coarse
    node is a quadtree node; ``quadtree_prolongation``): injection[k] the fine node at coarse node k."""
    X, Y = coarse_grid.XY
    pts = fine_grid.interpolation(X.ravel(), Y.ravel())
    inject = np.asarray(pts.argmax(axis=1)).ravel()
    return (*quadtree_prolongation(coarse_grid, fine_grid), inject)


def near_jacobian(problem, z, w, whole_pore: bool = False):
    """The Jacobian at z with the dense couplings (elastic K, pore-flow D) cut to their near
    field |Δi|, |Δj| ≤ w: sparse, exact for the oscillatory error components (they see only
    nearby nodes). `whole_pore` (C_r = 0): the pore-flow block on the whole pattern of
    A + λ B K_near (nodes two leaves apart; the half-space map's near field S K_near has it)
    rather than on K_near's."""
    s, g = problem.state, problem.grid
    f = g.free
    H, A, B = problem.film_blocks(z)
    Kn = problem.K_near(w)

    def pore_on(pattern):
        pattern = pattern.tocoo()
        return sp.csr_matrix((problem.pore_block_entries(pattern.row, pattern.col),
                              (pattern.row, pattern.col)), shape=pattern.shape)
    if not s.repulsive:
        J = film_near_jacobian(A, B, Kn, s.lam, f)
        if not s.permeable:
            return J
        return (J + pore_on(J if whole_pore else Kn[f][:, f])).tocsr()
    pore = pore_on(Kn[f][:, f]) if s.permeable else None
    d = repulsion.derivative(H, s.Cr, s.Lr)
    gap = sp.identity(g.size, format="csr") - Kn @ sp.diags(d)
    return sp.bmat([[A if pore is None else A + pore, B], [-s.lam * Kn[:, f], gap]], format="csr")


def film_near_jacobian(A, B, K_near, lam, free, pore=None) -> sp.csr_matrix:
    """The C_r = 0 near-field Jacobian from film blocks (free × free A, free × all B, as
    ``CoupledProblem.film_blocks`` or Galerkin ones): A + λ B K_near[:, free] (+ `pore`, the
    pore-flow block's near field, free × free, already scaled by c/h²)."""
    J = A + lam * (B @ K_near[:, free])
    return (J if pore is None else J + pore).tocsr()
