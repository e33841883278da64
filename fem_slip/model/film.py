"""Reynolds film equation (R) by Q1 finite elements on the film grid.

Strong form (dimensionless, docs/formulation.md §2):

    ∇·(H³ ∇P) = −∂H/∂X + V      in Ω₂,      P = P_B on ∂Ω₂ (B)

Weak form used here (test functions φ vanishing on the Dirichlet boundary; the
Couette term integrated by parts so that H needs no derivative):

    F(P, H; φ) = ∫ H³ ∇P·∇φ + ∫ H ∂φ/∂X + ∫ V φ = 0.

P, H and V are Q1 fields on the grid nodes; on the symmetric half grid Y = 0
carries the natural condition ∂P/∂Y = 0 (exact by symmetry). `FilmProblem`
compiles the residual and its two Jacobian blocks once and re-assembles them
for new nodal values, in the grid's node order (i * ny + j), not dolfinx's.

"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import ufl

from ..fem import backend as fx
from .grid import FilmGrid

QUADRATURE_DEGREE = 4   # exact for the Q1 stiffness with a Q1 H³ up to O(h⁴) in smooth H


def rigid_gap(X, Y):
    """Gap of the undeformed particle, −1 + (X² + Y²)/2 (units h0; X, Y in r0)."""
    return -1.0 + 0.5 * (np.asarray(X) ** 2 + np.asarray(Y) ** 2)


def boundary_pressure(X, Y):
    """(B): outer solution of a rigid sphere sliding along a wall, P = X / (5 H²)
    with the rigid gap H (U_Z = 0 there); units P_c."""
    return X / (5.0 * rigid_gap(X, Y) ** 2)


def grid_node_of_dof(space, x0: float, y0: float, h: float, ny: int) -> np.ndarray:
    """Row-major grid node index (i * ny + j) of every dof of a Q1 space on a uniform rectangle
    with lower-left corner (x0, y0) and spacing h (dof coordinates are exact multiples of h)."""
    xy = fx.dof_coordinates(space)[:, :2]
    i = np.rint((xy[:, 0] - x0) / h).astype(int)
    j = np.rint((xy[:, 1] - y0) / h).astype(int)
    return i * ny + j


class FilmProblem:
    """Assembles F(P, H) and ∂F/∂P, ∂F/∂H for nodal P, H, V on a FilmGrid."""

    def __init__(self, grid):
        """grid: a uniform ``FilmGrid`` or a refined ``quadtree.QuadGrid`` (Q1 on
        its leaves, hanging vertices constrained by grid.T)."""
        self.grid = g = grid
        n = g.size
        if isinstance(g, FilmGrid):
            self.mesh = fx.rectangle_quads(-g.L, g.L, g.y0, g.L, g.nx - 1, g.ny - 1)
            self.space = fx.lagrange_space(self.mesh, 1)
            self.node_of_dof = grid_node_of_dof(self.space, -g.L, g.y0, g.h, g.ny)
            assert np.array_equal(np.sort(self.node_of_dof), np.arange(n)), "dof map is not a bijection"
            # permutation matrix dof → node, applied to assembled matrices
            self._perm = sp.csr_matrix((np.ones(n), (self.node_of_dof, np.arange(n))), shape=(n, n))
            self._Z = None
        else:
            self.mesh = fx.quad_mesh(g.vertex_xy, g.cell_vertices)
            self.space = fx.lagrange_space(self.mesh, 1)
            vertex_of_dof = grid_node_of_dof(self.space, -g.L, g.y0, g.h, g.lattice.ny)
            nv = g.vertex_xy.shape[0]
            # lattice index → vertex by a sorted lookup (a lattice-sized table is 67 MB at depth 6)
            li = g.vertex_lattice_index
            order = np.argsort(li)
            li_sorted = li[order]
            k = np.minimum(np.searchsorted(li_sorted, vertex_of_dof), nv - 1)
            assert np.array_equal(li_sorted[k], vertex_of_dof), "a dof is not at a vertex"
            vertex_of_dof = order[k]
            assert np.array_equal(np.sort(vertex_of_dof), np.arange(nv)), "dof map is not a bijection"
            nd = vertex_of_dof.size
            # Z: node values → dof values (hanging dofs interpolated); matrices and residuals go
            # back by Zᵀ (the conforming Q1 space's basis)
            E = sp.csr_matrix((np.ones(nd), (np.arange(nd), vertex_of_dof)), shape=(nd, nv))
            self._E = E
            self._Z = (E @ g.T).tocsr()
            self._perm = self._Z.T.tocsr()
            self.node_of_dof = None

        self.P = fx.function(self.space, "P")
        self.H = fx.function(self.space, "H")
        self.V = fx.function(self.space, "V")
        phi = ufl.TestFunction(self.space)
        du = ufl.TrialFunction(self.space)
        dx = ufl.dx(metadata={"quadrature_degree": QUADRATURE_DEGREE})
        P, H, V = self.P, self.H, self.V
        F = (H**3 * ufl.inner(ufl.grad(P), ufl.grad(phi)) + H * phi.dx(0) + V * phi) * dx
        self._F = fx.compile_form(F)
        self._dFdP = fx.MatrixAssembler(fx.compile_form(ufl.derivative(F, P, du)))
        self._dFdH = fx.MatrixAssembler(fx.compile_form(ufl.derivative(F, H, du)))

    # -- nodal values in grid order -------------------------------------------------
    def set_fields(self, P, H, V=None):
        """Copy nodal arrays (grid order, any shape with g.size entries) into the FE functions."""
        if self._Z is not None:
            Z = self._Z
            fx.values(self.P)[:] = Z @ np.ravel(P)
            fx.values(self.H)[:] = Z @ np.ravel(H)
            fx.values(self.V)[:] = 0.0 if V is None else Z @ np.ravel(V)
            return
        fx.values(self.P)[:] = np.ravel(P)[self.node_of_dof]
        fx.values(self.H)[:] = np.ravel(H)[self.node_of_dof]
        fx.values(self.V)[:] = 0.0 if V is None else np.ravel(V)[self.node_of_dof]

    def residual(self) -> np.ndarray:
        """F(P, H; φ_i) for every node i (grid order; Dirichlet rows included)."""
        if self._Z is not None:
            return self._perm @ fx.assemble_vector(self._F)
        out = np.empty(self.grid.size)
        out[self.node_of_dof] = fx.assemble_vector(self._F)
        return out

    def jacobian_P(self) -> sp.csr_matrix:
        """∂F_i/∂P_j (grid order): the H³-weighted stiffness matrix."""
        return self._to_grid(self._dFdP.csr())

    def jacobian_H(self) -> sp.csr_matrix:
        """∂F_i/∂H_j (grid order): 3H² ∇P·∇φ_i ψ_j + ψ_j ∂φ_i/∂X."""
        return self._to_grid(self._dFdH.csr())

    def _to_grid(self, m):
        return (self._perm @ m @ self._perm.T).tocsr()

    def mass_matrix(self) -> sp.csr_matrix:
        """Consistent Q1 mass matrix ∫ φ_i φ_j (grid order), assembled once."""
        if not hasattr(self, "_mass"):
            u, v = ufl.TrialFunction(self.space), ufl.TestFunction(self.space)
            self._mass = self._to_grid(fx.assemble_csr(fx.compile_form(u * v * ufl.dx)))
        return self._mass

    def _dof_stiffness(self) -> sp.csr_matrix:
        """∫ ∇ψ_a · ∇ψ_b over the dofs of the FE space, assembled once."""
        if not hasattr(self, "_stiffness_dof"):
            u, v = ufl.TrialFunction(self.space), ufl.TestFunction(self.space)
            self._stiffness_dof = fx.assemble_csr(fx.compile_form(ufl.inner(ufl.grad(u), ufl.grad(v)) * ufl.dx))
        return self._stiffness_dof

    def stiffness_matrix(self) -> sp.csr_matrix:
        """Q1 stiffness matrix ∫ ∇φ_i · ∇φ_j (grid order)."""
        return self._to_grid(self._dof_stiffness())

    def stiffness_vertex_matrix(self) -> sp.csr_matrix:
        """Quadtree only: (nodes × vertices) Zᵀ A E, the stiffness applied to a field given at
        every vertex (hanging ones included), Q1 on each leaf: ∫ ∇φ_j · ∇(I_leaf u)."""
        if self._Z is None:
            raise ValueError("stiffness_vertex_matrix: a quadtree grid only")
        return (self._Z.T @ self._dof_stiffness() @ self._E).tocsr()

    def flux_field(self, load):
        """Nodal field v from a load vector b_i = ∫ v φ_i by the lumped mass, v_i = b_i / ∫ φ_i
        (grid order): the pore inflow V from the load b that enters (R). The pore-flow mesh's base
        may be coarser than the film grid, and the consistent-mass inverse turns the unresolved
        part into node-to-node oscillations (40 % max difference to the BEM field at λ = 0.1,
        κ̄ = 2.07e-4 on `default`); the lumped one does not. Both keep ∫ v = Σ b_i (the same Q)."""
        if not hasattr(self, "_lumped"):
            self._lumped = np.asarray(self.mass_matrix().sum(axis=1)).ravel()
        return np.asarray(load, float) / self._lumped


def sparse_lu(A):
    """Sparse LU of a film-grid matrix (structurally symmetric): minimum degree on Aᵀ + A gives
    1.5–2× less fill and time than SuperLU's default COLAMD (the presets); SuperLU's symmetric
    mode (diagonal pivots preferred, threshold 0.1) another 1.6× less fill and 2× less time (the
    near-field Jacobian of a 16 k-node quadtree at λ = 1e-3: 3.7 M against 5.8 M factor
    entries, solve residual 5e-12)."""
    return spla.splu(sp.csc_matrix(A), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.1,
                     options=dict(SymmetricMode=True))


ILU_LEVELS = 3      # level of fill of ``sparse_ilu``


def sparse_ilu(A, levels: int = ILU_LEVELS):
    """Incomplete LU of a film-grid matrix, ILU(k) in the grid's node order (``fx.IncompleteLU``).
    On the near-field Jacobian of a 27 k-node quadtree (λ = 0.05, κ̄ = 2.07e-4) ILU(3) builds in
    0.15 s and applies in 2 ms, against 0.67 s and 12 ms for ``sparse_lu``, and GMRES takes the
    same 27 iterations to 1e-4; in the dry contact at λ = 1e-3 (24 k nodes) 15 against 14 (ILU(2):
    16, ILU(1): 18, ILU(0): 24; SuperLU's threshold ILUTP at drop 3e-4, 14, builds in 0.32 s)."""
    return fx.IncompleteLU(A, levels)
