"""The dolfinx/PETSc calls of fem_slip, for dolfinx 0.5.2 (Debian 12) and 0.9
(Debian 13), and every other call whose API differs between the two stacks.

Every other module talks to dolfinx and PETSc only through these helpers (the
import-layer test checks it). The differences are feature-detected once, at
import, never by version number:

| call | dolfinx 0.5.2 / ufl 2022.2 / scipy 1.10 | dolfinx 0.9 / ufl 2024.2 / scipy 1.15 |
|---|---|---|
| Lagrange space | ``fem.FunctionSpace(mesh, ("Lagrange", k))`` | ``fem.functionspace(...)`` |
| quadrilateral coordinate element | ``ufl.VectorElement`` | ``basix.ufl.element(..., shape=(2,))`` |
| dofmap cell list | ``AdjacencyList.array`` | a 2D array |
| facet geometry | ``cpp.mesh.entities_to_geometry`` | ``mesh.entities_to_geometry`` |
| GMRES tolerance keyword | ``tol=`` | ``rtol=`` (``tol`` removed in scipy 1.14) |
| JIT options of ``fem.form`` | ``jit_params=`` | ``jit_options=`` |

gmsh 4.8 and 4.13 and PETSc 3.18 and 3.22 need nothing here: every gmsh
option and PETSc call fem_slip uses is spelled the same in both.

Weak forms are written in UFL in the module of their equation (film,
observables, pore flow): the UFL calls used there are the same from ufl 2022.2
to 2024.2. Everything is serial (MPI.COMM_SELF): fem_slip parallelises over
states, not over meshes.
"""
from __future__ import annotations

import inspect
import os

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla


def mpi_init_environment(environ) -> dict:
    """The variables MPI_Init sees beyond `environ`. A process no MPI launcher started is a
    singleton on COMM_SELF: there Open MPI 4's default point-to-point layer (UCX) probes the
    network devices, 0.2 s of every command (0.33 → 0.11 s; Open MPI 5 is unaffected), for
    messages a singleton never sends, so it gets ob1 unless the user chose in the environment
    (the variable outranks a pml set in mca-params.conf, which only a singleton ignores here).
    Under a launcher (mpirun and the task farm, ``farm.py``) MPI's own choice stands."""
    launched = any(v in environ for v in ("OMPI_COMM_WORLD_SIZE", "PMIX_RANK", "PMI_RANK", "PMI_SIZE"))
    return {} if launched or "OMPI_MCA_pml" in environ else {"OMPI_MCA_pml": "ob1"}


def _init_mpi():
    """Import mpi4py (MPI_Init) with ``mpi_init_environment``; child processes inherit the
    environment as it was."""
    extra = mpi_init_environment(os.environ)
    os.environ.update(extra)
    try:
        from mpi4py import MPI
    finally:
        for k in extra:
            del os.environ[k]
    return MPI


MPI = _init_mpi()
from petsc4py import PETSc  # noqa: E402  (after MPI_Init above)

import dolfinx  # noqa: E402
import dolfinx.fem.petsc  # noqa: E402  (a submodule dolfinx 0.9 does not import with dolfinx.fem)
from dolfinx import fem, mesh as dmesh  # noqa: E402

COMM_SELF = MPI.COMM_SELF

# -- feature detection (see the table above) ---------------------------------------
_functionspace = getattr(fem, "functionspace", None) or fem.FunctionSpace
_GMRES_RTOL = "rtol" if "rtol" in inspect.signature(spla.gmres).parameters else "tol"
_JIT_KEYWORD = "jit_options" if "jit_options" in inspect.signature(fem.form).parameters else "jit_params"
# how long a process waits for another compiling the same form into the shared cache before
# ffcx raises TimeoutError (its default, 10 s, is less than a compile takes on a loaded machine:
# parallel test workers, farm workers and MPI ranks all compile the same forms at start-up)
JIT_TIMEOUT_S = 600


def _quad_coordinate_element():
    import ufl
    if hasattr(ufl, "VectorElement"):
        return ufl.VectorElement("Lagrange", ufl.quadrilateral, 1)
    import basix.ufl
    return basix.ufl.element("Lagrange", "quadrilateral", 1, shape=(2,))


def _entities_to_geometry(msh, dim, entities):
    if hasattr(dmesh, "entities_to_geometry"):
        return dmesh.entities_to_geometry(msh, dim, entities, False)
    return dolfinx.cpp.mesh.entities_to_geometry(getattr(msh, "_mesh", msh), dim, entities, False)


def _cell_dofs(dofmap) -> np.ndarray:
    """(cells, dofs per cell) array of a dofmap's cell list."""
    lst = dofmap.list
    return np.asarray(getattr(lst, "array", lst)).reshape(-1, dofmap.dof_layout.num_dofs)


# -- meshes and spaces -----------------------------------------------------------
def rectangle_quads(x0, x1, y0, y1, nx, ny, comm=COMM_SELF):
    """Structured quadrilateral mesh of [x0, x1] × [y0, y1] with nx × ny cells."""
    return dmesh.create_rectangle(comm, [np.array([x0, y0]), np.array([x1, y1])],
                                  [nx, ny], dmesh.CellType.quadrilateral)


def quad_mesh(x, cells, comm=COMM_SELF):
    """Quadrilateral mesh from vertex coordinates (nv, 2) and cells (nc, 4) in dolfinx's vertex
    order (x0,y0), (x1,y0), (x0,y1), (x1,y1); non-conforming cells allowed (the caller constrains
    hanging vertices)."""
    import ufl
    domain = ufl.Mesh(_quad_coordinate_element())
    return dmesh.create_mesh(comm, np.asarray(cells, dtype=np.int64), np.asarray(x, dtype=float), domain)


def lagrange_space(msh, degree=1):
    return _functionspace(msh, ("Lagrange", degree))


def mesh_of(space):
    return space.mesh


def dof_coordinates(space) -> np.ndarray:
    """(ndofs, 3) coordinates of the dofs of a scalar Lagrange space."""
    return space.tabulate_dof_coordinates()


def function(space, name: str, values=None):
    """A finite-element function of `space` named `name` (dof values, optional)."""
    f = fem.Function(space, name=name)
    if values is not None:
        f.x.array[:] = values
    return f


def values(f) -> np.ndarray:
    """The writable dof-value array of a Function (serial: no ghosts)."""
    return f.x.array


def function_space_of(f):
    return f.function_space


def interpolate(dst, src):
    """dst ← interpolation of Function src (same mesh) into dst's space."""
    dst.interpolate(src)
    return dst


def p1_point_data(f):
    """(points (n, 3), cells (n_cells, vertices per cell), values (n,)) of Function f
    interpolated to P1 on its mesh, for writing VTK (for P1 the dofs are the vertices)."""
    msh = f.function_space.mesh
    V1 = _functionspace(msh, ("Lagrange", 1))
    q = fem.Function(V1)
    q.interpolate(f)
    cells = _cell_dofs(V1.dofmap)
    return V1.tabulate_dof_coordinates().copy(), cells.astype(np.int64), q.x.array.copy()


def tagged_entities(tags, value) -> np.ndarray:
    """Indices of the mesh entities carrying tag `value`."""
    return tags.find(value)


def locate_dofs(space, facet_tags, value) -> np.ndarray:
    """Sorted dofs of `space` on the facets tagged `value` (3D mesh)."""
    facets = tagged_entities(facet_tags, value)
    return np.unique(fem.locate_dofs_topological(space, 2, facets))


def facet_vertex_coordinates(msh, facets):
    """(len(facets), 3, 3) vertex coordinates of triangular facets."""
    msh.topology.create_connectivity(2, 0)
    geom = _entities_to_geometry(msh, 2, np.asarray(facets, dtype=np.int32))
    return msh.geometry.x[geom]


# -- forms and assembly ----------------------------------------------------------
def compile_form(expr):
    """A UFL form compiled by ffcx (seconds at first use, cached on disk by ffcx)."""
    return fem.form(expr, **{_JIT_KEYWORD: {"timeout": JIT_TIMEOUT_S}})


def assemble_vector(form) -> np.ndarray:
    """Assemble a linear form to a numpy array (serial; no ghosts)."""
    vec = fem.petsc.assemble_vector(form)
    vec.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
    out = vec.array.copy()
    vec.destroy()
    return out


def assemble_scalar(form) -> float:
    return float(fem.assemble_scalar(form))


class MatrixAssembler:
    """A bilinear form assembled to scipy CSR, again and again: its PETSc matrix, owned by this
    object, is created once and re-assembled in place (creating it costs as much as assembling)."""

    def __init__(self, form):
        self.form = form
        self._mat = None

    def csr(self) -> sp.csr_matrix:
        if self._mat is None:
            self._mat = fem.petsc.create_matrix(self.form)
        mat = self._mat
        mat.zeroEntries()
        fem.petsc.assemble_matrix(mat, self.form)
        mat.assemble()
        indptr, indices, data = mat.getValuesCSR()
        return sp.csr_matrix((data.copy(), indices.copy(), indptr.copy()), shape=mat.getSize())


def assemble_csr(form) -> sp.csr_matrix:
    """Assemble a bilinear form once to a scipy CSR matrix (serial)."""
    return MatrixAssembler(form).csr()


# -- sparse factorisations ---------------------------------------------------------
def _aij(A) -> "PETSc.Mat":
    """A scipy sparse matrix as an assembled sequential PETSc AIJ matrix (its duplicates summed:
    PETSc inserts a CSR's entries, so a duplicate would replace the other, not add)."""
    A = sp.csr_matrix(A)
    A.sum_duplicates()
    M = PETSc.Mat().createAIJ(size=A.shape, csr=(A.indptr.astype(PETSc.IntType), A.indices.astype(PETSc.IntType),
                                                 A.data), comm=COMM_SELF)
    return M


class CholeskySolver:
    """MUMPS Cholesky factorisation of an SPD CSR matrix (once, on construction), solving blocks
    of right-hand sides in one multi-RHS call (4× faster than column by column)."""

    def __init__(self, A: sp.csr_matrix):
        M = _aij(A)
        M.setOption(PETSc.Mat.Option.SPD, True)
        M.assemble()
        ksp = PETSc.KSP().create(COMM_SELF)
        ksp.setOperators(M)
        ksp.setType("preonly")
        ksp.getPC().setType("cholesky")
        ksp.getPC().setFactorSolverType("mumps")
        ksp.setUp()
        self._ksp, self._mat = ksp, M

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """A x = rhs; rhs (n,) or (n, k) → x (n, k)."""
        rhs = np.atleast_2d(np.asarray(rhs, float).T).T
        n, k = rhs.shape
        B = PETSc.Mat().createDense([n, k], array=np.asfortranarray(rhs).copy(), comm=COMM_SELF)
        X = PETSc.Mat().createDense([n, k], comm=COMM_SELF)
        X.setUp()
        self._ksp.getPC().getFactorMatrix().matSolve(B, X)
        out = X.getDenseArray().copy()
        B.destroy(), X.destroy()
        return out


class IncompleteLU:
    """PETSc's ILU(k) of a CSR matrix (level-of-fill k, the matrix's own order, no pivoting: a
    zero pivot is shifted), built on construction; `solve` applies it. One application is a
    forward and a backward sweep (1–2 ms at 27 k film nodes)."""

    def __init__(self, A: sp.csr_matrix, levels: int):
        M = _aij(A)
        M.assemble()
        pc = PETSc.PC().create(COMM_SELF)
        pc.setType("ilu")
        pc.setOperators(M)
        pc.setFactorLevels(levels)
        pc.setFactorOrdering("natural")
        pc.setFactorShift(PETSc.Mat.FactorShiftType.NONZERO)
        pc.setUp()
        self._pc, self._mat = pc, M
        self._x, self._b = M.createVecs()

    def solve(self, b: np.ndarray) -> np.ndarray:
        self._b.setArray(np.asarray(b, float))
        self._pc.apply(self._b, self._x)
        return self._x.getArray().copy()


# -- Krylov ------------------------------------------------------------------------
def gmres(A, b, rtol, restart):
    """One cycle of scipy's GMRES with `restart` inner iterations, relative tolerance `rtol` and
    no absolute one: (x, info), info 0 when converged."""
    return spla.gmres(A, b, atol=0.0, restart=restart, maxiter=1, **{_GMRES_RTOL: rtol})


# -- files --------------------------------------------------------------------------
def write_xdmf(path, msh, functions, comm=COMM_SELF):
    """Write a mesh and P1/Q1 point fields to one XDMF/HDF5 pair for ParaView."""
    with dolfinx.io.XDMFFile(comm, str(path), "w") as xdmf:
        xdmf.write_mesh(msh)
        for f in functions:
            xdmf.write_function(f)


def read_gmsh(path, comm=COMM_SELF):
    """(mesh, cell_tags, facet_tags) from a .msh file with physical groups (through a gmsh
    model: 0.5.2's gmshio.read_from_msh has a NameError bug)."""
    import gmsh
    from dolfinx.io import gmshio
    gmsh.initialize(["-noenv"])
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.open(str(path))
        return gmshio.model_to_mesh(gmsh.model, comm, 0, gdim=3)
    finally:
        gmsh.finalize()
