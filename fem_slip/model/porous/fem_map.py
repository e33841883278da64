"""Pore flow (P) by 3D finite elements on the gmsh cap: the Dirichlet-to-Neumann
map P ↦ V of the particle reduced to the film grid (docs/formulation.md §5).

    ∇²p = 0 in Ω₃,   p = P on the base,   V = −12 κ̄ (R/h0)^{1/2} ∂p/∂z

(z into the particle; V > 0 = inflow; p, P in P_c; lengths in r0; V in V_c).

Lagrange P1/P2 on the cap (``meshes.py``). Base data by Q1 interpolation of
the film field (uniform grid or quadtree, hanging nodes resolved), p_B = T P + p_out; the interior solve
A_II p_I = −A_IB p_B is factorised once (MUMPS Cholesky); the **variationally
consistent flux** is the weak-form residual at the base dofs,
R_B = A_BI p_I + A_BB p_B = ∫ ∂p/∂n ψ_B ds (n = −z there), and the flux field
v = M_B⁻¹ R_B (base mass) gives b = c G v, G_ji = ∫_base φ_j ψ_i (mixed mass,
by quadrature on the base triangles). Far boundary: ``robin``
∂p/∂n + p/R_cap = 0 (the monopole decay p ~ 1/r) or ``dirichlet`` p = 0.

On a uniform film grid the map is reduced to a dense (D, d0), kept in a
``DiskStore`` (on-disk cache) keyed by mesh, film grid, degree and far
condition: later processes skip the 3D solves. On a quadtree film (a cap that
refines with it, ``meshes.FilmCapSpec``) D is an operator: D P = G M_B⁻¹ R_B(T P),
one solve with the kept factorisation per product, exact (the map is linear, so
c D is also the exact Jacobian block); ``near(w)`` hands preconditioners the
half-space map's sparse near field (the same operator in the limit R_cap → ∞).
"""
from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import ufl

from ... import limits
from ...fem import backend as fx
from ...storage import DiskStore
from ..grid import FilmGrid
from .base import DarcyInfo, MapOperator, film_interpolation, outer_pressure
from .meshes import BASE, FAR, FilmCapSpec, mesh_digest, mesh_name, read_cap_mesh

MAP_VERSION = 1      # bump when the reduction changes: invalidates cached maps
MAP_STORE = DiskStore(prefix="dtn")


class DarcyFEM:
    """FEM Dirichlet-to-Neumann map on a cap mesh, reduced to the film grid."""

    def __init__(self, grid, spec, degree: int = 1, far_bc: str = "robin",
                 reduce: bool = True, store: DiskStore | None = MAP_STORE, near=None):
        """grid: a FilmGrid or QuadGrid; spec: a CapMeshSpec or FilmCapSpec; reduce: build the
        dense map D, d0 (a FilmGrid only; else D is the operator); store: where a dense D, d0 are
        kept between processes (None: always rebuilt); near: the map whose ``near(w)`` this one
        hands to preconditioners (a DarcyHalfSpace on the same grid; an operator D needs one)."""
        if degree not in (1, 2):
            raise ValueError(f"degree={degree!r} is out of range; valid: 1, 2")
        if far_bc not in ("robin", "dirichlet"):
            raise ValueError(f"far_bc={far_bc!r} is unknown; valid: robin, dirichlet")
        if spec.geometry == "sphere":
            far_bc = "dirichlet"      # the upper hemisphere faces the bulk fluid, p = 0
        t0 = time.perf_counter()
        self.grid, self.spec, self.degree, self.far_bc = grid, spec, degree, far_bc
        self.mesh, _, facets = read_cap_mesh(spec)
        self.space = fx.lagrange_space(self.mesh, degree)
        p, q = ufl.TrialFunction(self.space), ufl.TestFunction(self.space)
        ds = ufl.Measure("ds", domain=self.mesh, subdomain_data=facets)
        a = ufl.inner(ufl.grad(p), ufl.grad(q)) * ufl.dx
        if far_bc == "robin":
            a += (1.0 / spec.radius) * p * q * ds(FAR)
        A = fx.assemble_csr(fx.compile_form(a))
        base = fx.locate_dofs(self.space, facets, BASE)
        fixed = base
        if far_bc == "dirichlet":
            far = np.setdiff1d(fx.locate_dofs(self.space, facets, FAR), base)
            fixed = np.union1d(base, far)
        interior = np.setdiff1d(np.arange(A.shape[0]), fixed)
        self.base, self.fixed, self.interior = base, fixed, interior
        self._base_in_fixed = np.searchsorted(fixed, base)
        xyz = fx.dof_coordinates(self.space)
        self.T, inside = film_interpolation(grid, xyz[base, 0], xyz[base, 1])
        self.G, self.M_B = _base_transfer(self.mesh, fx.tagged_entities(facets, BASE), xyz[base], degree, grid)
        self._mb_lu = spla.splu(self.M_B.tocsc())
        self.p_out = np.where(inside, 0.0, outer_pressure(xyz[base, 0], xyz[base, 1]))
        self.A_II, self.A_IF = A[interior][:, interior], A[interior][:, fixed]
        self.A_BI, self.A_BF = A[base][:, interior], A[base][:, fixed]
        self._chol = None
        self.factorizations = 0
        self.solves = 0
        self._near = near
        if reduce and isinstance(grid, FilmGrid):
            self.D, self.d0 = self._stored_map(store)
        elif reduce:
            self.D = MapOperator(self)
            self.d0 = self._load(self.p_out[:, None])[:, 0]
        else:
            self.D, self.d0 = None, None
        self.info = DarcyInfo("fem", spec.geometry, spec.radius if spec.geometry == "halfspace" else spec.sphere_radius,
                              degree, far_bc, base.size, A.shape[0], self.factorizations,
                              time.perf_counter() - t0, spec.h_min, f"{mesh_name(spec)} {mesh_digest(spec)}")

    def map_key(self) -> str:
        g = self.grid
        return (f"{self.spec.key()}-m{mesh_digest(self.spec)}-L{g.L:g}-n{g.n}-s{int(g.symmetric)}-p{self.degree}"
                f"-{self.far_bc}-v{MAP_VERSION}")

    def _stored_map(self, store):
        """(D, d0) from `store`, or reduced here and stored (atomically)."""
        key = self.map_key()
        entry = None if store is None else store.get(key)
        if entry is not None and {"D", "d0"} <= entry.keys():
            return entry["D"], entry["d0"]
        D, d0 = self._reduce()
        if store is not None:
            store.put(key, D=D, d0=d0)
        return D, d0

    def _solve_interior(self, rhs: np.ndarray) -> np.ndarray:
        """A_II x = rhs for a block of right-hand sides (columns); the MUMPS
        Cholesky factorisation is done on first need and reused afterwards."""
        if self._chol is None:
            # MemoryLimit rather than the kernel's OOM killer
            kind = "refined" if isinstance(self.spec, FilmCapSpec) else "preset"
            limits.check_cap(self.A_II.shape[0], kind)
            self._chol = fx.CholeskySolver(self.A_II)
            self.factorizations += 1
        out = self._chol.solve(rhs)
        self.solves += out.shape[1]
        return out

    def release(self):
        """Drop the factorisation (the largest part of the map); a later solve factorises again."""
        self._chol = None

    def fixed_values(self, p_base: np.ndarray) -> np.ndarray:
        """Values at all Dirichlet dofs: p_base on the base, 0 on a Dirichlet far boundary."""
        p_base = np.asarray(p_base)
        out = np.zeros((self.fixed.size,) + p_base.shape[1:])
        out[self._base_in_fixed] = p_base
        return out

    def consistent_flux(self, p_fixed: np.ndarray) -> np.ndarray:
        """R_B = ∫ ∂p/∂n ψ_B ds at the base dofs for Dirichlet values p_fixed (one per fixed dof;
        columns for several data sets): the discrete solution's weak-form residual, not a derivative."""
        p_I = self._solve_interior(-(self.A_IF @ p_fixed))
        return self.A_BI @ p_I + self.A_BF @ p_fixed

    def base_flux(self, p_base: np.ndarray) -> np.ndarray:
        return self.consistent_flux(self.fixed_values(p_base))

    def _reduce(self, block=256):
        """(D, d0) with the fewest 3D solves: one per base dof (the base's Schur complement S, then
        D = G M_B⁻¹ S T) when fewer than the film nodes touching the base, else one per such node."""
        T = self.T.tocsc()
        n = self.grid.size
        cols = np.flatnonzero(np.diff(T.indptr))        # film nodes that touch the base
        nb = self.base.size
        if nb <= cols.size:
            S = np.empty((nb, nb))
            for k in range(0, nb, block):
                unit = np.zeros((nb, min(block, nb - k)))
                unit[np.arange(k, k + unit.shape[1]), np.arange(unit.shape[1])] = 1.0
                S[:, k:k + unit.shape[1]] = self.base_flux(unit)
            F = self._mb_lu.solve(S)                     # M_B⁻¹ S: flux fields per unit base value
            D = self.G @ np.asarray((T.T @ F.T).T)
            d0 = self.G @ (F @ self.p_out)
            return D, d0
        D = np.zeros((n, n))
        for k in range(0, cols.size, block):
            c = cols[k:k + block]
            D[:, c] = self._load(T[:, c].toarray())
        return D, self._load(self.p_out[:, None])[:, 0]

    def _load(self, p_base: np.ndarray) -> np.ndarray:
        """G M_B⁻¹ R_B(p_base): the film load of base values (columns), without the factor c."""
        return self.G @ self._mb_lu.solve(self.base_flux(p_base))

    def apply(self, P) -> np.ndarray:
        """D P (nodal film pressure → the map's load without the factor c): one 3D solve."""
        return self._load((self.T @ np.ravel(P))[:, None])[:, 0]

    @property
    def proxy(self):
        """The map preconditioners apply instead of this one (a product here is a 3D solve): the
        `near` map of the constructor, the half-space map on the same grid."""
        if self._near is None:
            raise RuntimeError("DarcyFEM.proxy needs the near= map given at construction")
        return self._near

    def near(self, w: int = 1) -> sp.csr_matrix:
        """A sparse approximation of D for preconditioners: the `near` map's (constructor)."""
        if self._near is None:
            raise RuntimeError("DarcyFEM.near needs the near= map given at construction")
        return self._near.near(w)

    def pore_pressure(self, P: np.ndarray):
        """The 3D pore pressure p for film pressure P (a finite-element Function)."""
        p_F = self.fixed_values(self.T @ np.ravel(P) + self.p_out)
        f = fx.function(self.space, "p")
        fx.values(f)[self.fixed] = p_F
        fx.values(f)[self.interior] = self._solve_interior(-(self.A_IF @ p_F))[:, 0]
        return f


def _base_transfer(mesh, base_facets, base_xyz, degree, grid):
    """Mixed mass G (film nodes × base dofs), G_ji = ∫_base φ_j ψ_i ds, and the
    base mass M_B (base dofs²), by a degree-4 triangle rule on every base facet.

    The facet's dofs are found by their coordinates (vertices; P2 also edge midpoints),
    independent of dolfinx's dof layout; φ_j at the quadrature points' projected (X, Y)."""
    from scipy.spatial import cKDTree

    tri = fx.facet_vertex_coordinates(mesh, base_facets)          # (nf, 3, 3)
    tree = cKDTree(base_xyz)
    # degree-4 rule on the reference triangle (Dunavant, 6 points)
    a, b = 0.445948490915965, 0.091576213509771
    wa, wb = 0.223381589678011, 0.109951743655322
    bary = np.array([[a, a, 1 - 2 * a], [a, 1 - 2 * a, a], [1 - 2 * a, a, a],
                     [b, b, 1 - 2 * b], [b, 1 - 2 * b, b], [1 - 2 * b, b, b]])
    w = np.array([wa] * 3 + [wb] * 3) * 0.5                       # reference area 1/2
    if degree == 1:
        nodes_bary = np.eye(3)
        basis = bary                                               # (nq, 3)
    else:
        nodes_bary = np.vstack([np.eye(3), [[0.5, 0.5, 0], [0, 0.5, 0.5], [0.5, 0, 0.5]]])
        L = bary
        basis = np.column_stack([L[:, 0] * (2 * L[:, 0] - 1), L[:, 1] * (2 * L[:, 1] - 1),
                                 L[:, 2] * (2 * L[:, 2] - 1), 4 * L[:, 0] * L[:, 1],
                                 4 * L[:, 1] * L[:, 2], 4 * L[:, 0] * L[:, 2]])
    nf = tri.shape[0]
    area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)  # 2 × area
    dof_pts = np.einsum("kv,fvd->fkd", nodes_bary, tri)            # (nf, ndof, 3)
    dist, dofs = tree.query(dof_pts.reshape(-1, 3))
    if dist.max() > 1e-8 * (1 + np.abs(base_xyz).max()):
        raise RuntimeError("base facet dofs not found among the base dof coordinates")
    dofs = dofs.reshape(nf, -1)
    qpts = np.einsum("qv,fvd->fqd", bary, tri).reshape(-1, 3)     # (nf*nq, 3)
    qw = (area2[:, None] * w[None, :]).ravel()
    nq, nd = bary.shape[0], dofs.shape[1]
    rows = np.repeat(np.arange(nf * nq), nd)
    cols = np.repeat(dofs, nq, axis=0).ravel()
    vals = np.tile(basis, (nf, 1)).ravel()
    Psi = sp.csr_matrix((vals, (rows, cols)), shape=(nf * nq, base_xyz.shape[0]))
    Phi, _ = film_interpolation(grid, qpts[:, 0], qpts[:, 1])
    W = sp.diags(qw)
    return (Phi.T @ W @ Psi).tocsr(), (Psi.T @ W @ Psi).tocsr()
