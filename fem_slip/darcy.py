"""Pore flow (P): the Dirichlet-to-Neumann map P ↦ V of the particle, by 3D
finite elements on the cap mesh or by a half-space BEM on the base plane.

    ∇²p = 0 in Ω₃,   p = P on the base,   V = −12 κ̄ (R/h0)^{1/2} ∂p/∂z

(z into the particle; V > 0 = inflow; p, P in P_c; lengths in r0; V in V_c).
The map is linear and independent of λ, κ̄ and C_r, so each engine reduces it,
once per mesh, to a dense matrix on the film grid:

    b = c (D P + d0),   c = 12 κ̄ (R/h0)^{1/2},   b_j = ∫ V φ_j  (film Q1 test functions)

— exactly the load vector the film weak form (R) needs. P is the nodal film
pressure; on the base outside Ω₂ the pressure is the outer solution (B)
P = X / (5 H_rigid²), continuous with the film's Dirichlet data (its part is d0).

FEM (``DarcyFEM``): Lagrange P1/P2 on the gmsh cap (``meshes.py``). Base data by
bilinear interpolation of the film field, p_B = T P + p_out; the interior
solve A_II p_I = −A_IB p_B is factorised once (MUMPS Cholesky); the
**variationally consistent flux** is the weak-form residual at the base dofs,
R_B = A_BI p_I + A_BB p_B = ∫ ∂p/∂n ψ_B ds (n = −z there, so ∂p/∂n = −∂p/∂z),
the flux field v = M_B⁻¹ R_B (base mass) is integrated against the film
test functions on the base triangles by quadrature, b = c G v with
G_ji = ∫_base φ_j ψ_i (a mixed mass matrix; exact up to quadrature of the
piecewise-bilinear φ_j). Far boundary: ``robin`` ∂p/∂n + p/R_cap = 0 (the
monopole decay p ~ 1/r of a half-space solution) or ``dirichlet`` p = 0.

BEM (``DarcyBEM``): on the plane the double layer vanishes and the boundary
integral equation is ∬ q(Y)/|X − Y| dS = −2π P(X), q = ∂p/∂z (FORMULATION.md):
collocation at the grid nodes with the Q1 1/r coefficients of ``elastic.py``
on an extended grid (p = 0 beyond it), q = −2π K_e⁻¹ p, V = −12 κ̄ (R/h0)^{1/2} q.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .elastic import SymmetricElasticOperator
from .film import boundary_pressure
from .grid import FilmGrid
from .meshes import BASE, FAR, CapMeshSpec


def outer_pressure(X, Y):
    """Base pressure outside Ω₂: the outer solution (B), 0 where its rigid gap ≤ 0."""
    X, Y = np.asarray(X, float), np.asarray(Y, float)
    H = -1.0 + 0.5 * (X**2 + Y**2)
    out = np.zeros_like(X)
    ok = H > 0.5
    out[ok] = boundary_pressure(X[ok], Y[ok])
    return out


def bilinear_transfer(grid: FilmGrid, x, y):
    """Sparse T (len(x) × grid.size): bilinear interpolation of film nodal values
    at points (x, y), with |y| used (symmetry); rows of points outside Ω₂ are
    empty. Returns (T, inside mask)."""
    y = np.abs(y)
    inside = (np.abs(x) <= grid.L + 1e-12) & (y <= grid.L + 1e-12)
    fx = np.clip((x - grid.x[0]) / grid.h, 0, grid.nx - 1 - 1e-12)
    fy = np.clip((y - grid.y[0]) / grid.h, 0, grid.ny - 1 - 1e-12)
    i, j = np.floor(fx).astype(int), np.floor(fy).astype(int)
    s, t = fx - i, fy - j
    rows, cols, vals = [], [], []
    for di, dj, w in ((0, 0, (1 - s) * (1 - t)), (1, 0, s * (1 - t)), (0, 1, (1 - s) * t), (1, 1, s * t)):
        rows.append(np.flatnonzero(inside))
        cols.append(((i + di) * grid.ny + (j + dj))[inside])
        vals.append(w[inside])
    T = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(x.size, grid.size))
    return T, inside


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


class DarcyFEM:
    """FEM Dirichlet-to-Neumann map on a cap mesh, reduced to the film grid."""

    def __init__(self, grid: FilmGrid, spec: CapMeshSpec, degree: int = 1, far_bc: str = "robin",
                 reduce: bool = True, cache: bool = True):
        """reduce: build the dense map D, d0 (else only the 3D problem);
        cache: keep D, d0 on disk next to the cached mesh (keyed by mesh, film
        grid, degree and far condition) and reuse them in later processes."""
        from dolfinx import fem
        import ufl
        from petsc4py import PETSc

        from . import _dolfinx as dfx
        from .meshes import read_cap_mesh

        if degree not in (1, 2):
            raise ValueError(f"degree={degree!r} is out of range; valid: 1, 2")
        if far_bc not in ("robin", "dirichlet"):
            raise ValueError(f"far_bc={far_bc!r} is unknown; valid: robin, dirichlet")
        if spec.geometry == "sphere":
            far_bc = "dirichlet"      # the upper hemisphere faces the bulk fluid, p = 0
        t0 = time.perf_counter()
        self.grid, self.spec, self.degree, self.far_bc = grid, spec, degree, far_bc
        self.mesh, _, facets = read_cap_mesh(spec)
        self.space = dfx.lagrange_space(self.mesh, degree)
        p, q = ufl.TrialFunction(self.space), ufl.TestFunction(self.space)
        ds = ufl.Measure("ds", domain=self.mesh, subdomain_data=facets)
        a = ufl.inner(ufl.grad(p), ufl.grad(q)) * ufl.dx
        if far_bc == "robin":
            a += (1.0 / spec.radius) * p * q * ds(FAR)
        A = dfx.assemble_csr(fem.form(a))
        base = np.unique(fem.locate_dofs_topological(self.space, 2, facets.find(BASE)))
        fixed = base
        if far_bc == "dirichlet":
            far = fem.locate_dofs_topological(self.space, 2, facets.find(FAR))
            far = np.setdiff1d(far, base)
            fixed = np.union1d(base, far)
        interior = np.setdiff1d(np.arange(A.shape[0]), fixed)
        self.base, self.fixed, self.interior = base, fixed, interior
        self._base_in_fixed = np.searchsorted(fixed, base)
        xyz = self.space.tabulate_dof_coordinates()
        self.T, inside = bilinear_transfer(grid, xyz[base, 0], xyz[base, 1])
        self.G, self.M_B = _base_transfer(self.mesh, facets.find(BASE), xyz[base], degree, grid)
        self._mb_lu = spla.splu(self.M_B.tocsc())
        self.p_out = np.where(inside, 0.0, outer_pressure(xyz[base, 0], xyz[base, 1]))
        self.A_II, self.A_IF = A[interior][:, interior], A[interior][:, fixed]
        self.A_BI, self.A_BF = A[base][:, interior], A[base][:, fixed]
        self._ksp = None
        self.factorizations = 0
        self.solves = 0
        if reduce:
            self.D, self.d0 = _cached_map(self._map_key(), self._reduce) if cache else self._reduce()
        else:
            self.D, self.d0 = None, None
        self.info = DarcyInfo("fem", spec.geometry, spec.radius if spec.geometry == "halfspace" else spec.sphere_radius,
                              degree, far_bc, base.size, A.shape[0], self.factorizations,
                              time.perf_counter() - t0)

    def _map_key(self) -> str:
        g = self.grid
        return f"{self.spec.key()}-L{g.L:g}-n{g.n}-s{int(g.symmetric)}-p{self.degree}-{self.far_bc}-v{MAP_VERSION}"

    def _factorise(self):
        """One Cholesky factorisation (MUMPS) of the interior block, done on first
        need and reused for every solve afterwards."""
        from petsc4py import PETSc

        from . import _dolfinx as dfx
        M = PETSc.Mat().createAIJ(size=self.A_II.shape,
                                  csr=(self.A_II.indptr, self.A_II.indices, self.A_II.data),
                                  comm=dfx.COMM_SELF)
        M.setOption(PETSc.Mat.Option.SPD, True)
        M.assemble()
        ksp = PETSc.KSP().create(dfx.COMM_SELF)
        ksp.setOperators(M)
        ksp.setType("preonly")
        ksp.getPC().setType("cholesky")
        ksp.getPC().setFactorSolverType("mumps")
        ksp.setUp()
        self._ksp, self._mat = ksp, M
        self.factorizations += 1

    def _solve_interior(self, rhs: np.ndarray) -> np.ndarray:
        """A_II x = rhs for a block of right-hand sides (columns), by one MUMPS
        multi-right-hand-side solve (4x faster than column by column)."""
        from petsc4py import PETSc

        from . import _dolfinx as dfx
        if self._ksp is None:
            self._factorise()
        rhs = np.atleast_2d(np.asarray(rhs, float).T).T
        n, k = rhs.shape
        B = PETSc.Mat().createDense([n, k], array=np.asfortranarray(rhs).copy(), comm=dfx.COMM_SELF)
        X = PETSc.Mat().createDense([n, k], comm=dfx.COMM_SELF)
        X.setUp()
        self._ksp.getPC().getFactorMatrix().matSolve(B, X)
        out = X.getDenseArray().copy()
        B.destroy(), X.destroy()
        self.solves += k
        return out

    def fixed_values(self, p_base: np.ndarray) -> np.ndarray:
        """Values at all Dirichlet dofs: p_base on the base, 0 on a Dirichlet far boundary."""
        p_base = np.asarray(p_base)
        out = np.zeros((self.fixed.size,) + p_base.shape[1:])
        out[self._base_in_fixed] = p_base
        return out

    def consistent_flux(self, p_fixed: np.ndarray) -> np.ndarray:
        """R_B = ∫ ∂p/∂n ψ_B ds at the base dofs for Dirichlet values p_fixed
        (one per fixed dof; columns for several data sets): the weak-form
        residual of the discrete solution, not a derivative of it."""
        p_I = self._solve_interior(-(self.A_IF @ p_fixed))
        return self.A_BI @ p_I + self.A_BF @ p_fixed

    def base_flux(self, p_base: np.ndarray) -> np.ndarray:
        return self.consistent_flux(self.fixed_values(p_base))

    def _reduce(self, block=256):
        """(D, d0) with the fewest 3D solves: one per base dof (the Schur
        complement S of the base, then D = G M_B⁻¹ S T) when there are fewer
        base dofs than film nodes touching the base, else one per such film node."""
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
            D[:, c] = self.G @ self._mb_lu.solve(self.base_flux(T[:, c].toarray()))
        d0 = self.G @ self._mb_lu.solve(self.base_flux(self.p_out[:, None])[:, 0])
        return D, d0

    def pore_pressure(self, P: np.ndarray):
        """The 3D pore pressure p for film pressure P (a dolfinx Function)."""
        from dolfinx import fem
        p_F = self.fixed_values(self.T @ np.ravel(P) + self.p_out)
        f = fem.Function(self.space, name="p")
        f.x.array[self.fixed] = p_F
        f.x.array[self.interior] = self._solve_interior(-(self.A_IF @ p_F))[:, 0]
        return f


class DarcyBEM:
    """Half-space BEM map on the base plane, collocated on an extended film grid."""

    def __init__(self, grid: FilmGrid, extend: float = 1.5, film=None):
        """`film`: the grid's FilmProblem, if one exists already (for its mass matrix)."""
        from .film import FilmProblem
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


MAP_VERSION = 1      # bump when the reduction changes: invalidates cached maps


def _cached_map(key: str, build):
    """(D, d0) from meshes/cache/dtn-<sha1>.npz, or built and stored atomically."""
    import hashlib

    from .io import atomic_write
    from .meshes import CACHE_DIR
    CACHE_DIR.mkdir(parents=True, exist_ok=True)
    path = CACHE_DIR / f"dtn-{hashlib.sha1(key.encode()).hexdigest()[:16]}.npz"
    if path.exists():
        with np.load(path) as f:
            if str(f["key"]) == key:
                return f["D"], f["d0"]
    D, d0 = build()
    atomic_write(path, lambda f: np.savez(f, D=D, d0=d0, key=np.array(key)))
    return D, d0


def _base_transfer(mesh, base_facets, base_xyz, degree, grid):
    """Mixed mass G (film nodes × base dofs), G_ji = ∫_base φ_j ψ_i ds, and the
    base mass M_B (base dofs²), by a degree-4 triangle rule on every base facet.

    The facet's dofs are found by their coordinates (vertices; for P2 also edge
    midpoints), which keeps this independent of dolfinx's dof layout. The film
    functions φ_j are evaluated at the projected (X, Y) of the quadrature points."""
    from scipy.spatial import cKDTree

    from . import _dolfinx as dfx
    tri = dfx.facet_vertex_coordinates(mesh, base_facets)          # (nf, 3, 3)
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
    Phi, _ = bilinear_transfer(grid, qpts[:, 0], qpts[:, 1])
    W = sp.diags(qw)
    return (Phi.T @ W @ Psi).tocsr(), (Psi.T @ W @ Psi).tocsr()
