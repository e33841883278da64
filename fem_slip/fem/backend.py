"""The dolfinx/PETSc calls of fem_slip, written against dolfinx 0.5.2.

Every other module talks to dolfinx and PETSc only through these helpers, so
a port to a later dolfinx (0.9: ``fem.functionspace``, ``mesh.topology``
changes, ``gmshio.read_from_msh`` fixed, ``u.x.petsc_vec``) is a change to
this module alone; the import-layer test fails if any other module imports
dolfinx, petsc4py or mpi4py's MPI for FE work.

Weak forms themselves are written in UFL in the module of their equation
(film, observables, pore flow): the UFL calls used there (TestFunction,
TrialFunction, grad, inner, derivative, dx/ds with metadata and
subdomain_data) are the same from ufl 2022.2 to 2024.2 (dolfinx 0.9), so they
are not version-specific. Everything is serial (MPI.COMM_SELF): fem_slip
parallelises over states, not over meshes.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from mpi4py import MPI
from petsc4py import PETSc

import dolfinx
from dolfinx import fem, mesh as dmesh

COMM_SELF = MPI.COMM_SELF


# -- meshes and spaces -----------------------------------------------------------
def rectangle_quads(x0, x1, y0, y1, nx, ny, comm=COMM_SELF):
    """Structured quadrilateral mesh of [x0, x1] × [y0, y1] with nx × ny cells."""
    return dmesh.create_rectangle(comm, [np.array([x0, y0]), np.array([x1, y1])],
                                  [nx, ny], dmesh.CellType.quadrilateral)


def quad_mesh(x, cells, comm=COMM_SELF):
    """Quadrilateral mesh from vertex coordinates (nv, 2) and cells (nc, 4) in
    dolfinx's vertex order (x0,y0), (x1,y0), (x0,y1), (x1,y1). The cells need
    not be conforming: a vertex inside a neighbour's edge is simply not a
    vertex of that neighbour (the caller constrains such hanging vertices)."""
    import ufl
    domain = ufl.Mesh(ufl.VectorElement("Lagrange", ufl.quadrilateral, 1))
    return dmesh.create_mesh(comm, np.asarray(cells, dtype=np.int64), np.asarray(x, dtype=float), domain)


def lagrange_space(msh, degree=1):
    return fem.FunctionSpace(msh, ("Lagrange", degree))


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
    """(points (n, 3), cells (n_cells, vertices per cell), values (n,)) of the
    Function f interpolated to P1 on its mesh: a point cloud with its cells,
    for writing VTK (for P1 the dofs are the vertices)."""
    msh = f.function_space.mesh
    V1 = fem.FunctionSpace(msh, ("Lagrange", 1))
    q = fem.Function(V1)
    q.interpolate(f)
    cells = V1.dofmap.list.array.reshape(-1, V1.dofmap.dof_layout.num_dofs)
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
    geom = dolfinx.cpp.mesh.entities_to_geometry(getattr(msh, "_mesh", msh), 2,
                                                 np.asarray(facets, dtype=np.int32), False)
    return msh.geometry.x[geom]


# -- forms and assembly ----------------------------------------------------------
def compile_form(expr):
    """A UFL form compiled by ffcx (seconds at first use, cached on disk by ffcx)."""
    return fem.form(expr)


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
    """A bilinear form assembled to scipy CSR, again and again. Its PETSc
    matrix is created once and re-assembled in place (creating it costs as
    much as assembling it on the film grid); the matrix belongs to this
    object, so nothing outlives the form's owner."""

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


# -- a sparse direct solver -------------------------------------------------------
class CholeskySolver:
    """MUMPS Cholesky factorisation of a symmetric positive definite CSR
    matrix (done once, on construction), solving blocks of right-hand sides
    in one multi-RHS call (4× faster than column by column)."""

    def __init__(self, A: sp.csr_matrix):
        A = sp.csr_matrix(A)
        M = PETSc.Mat().createAIJ(size=A.shape, csr=(A.indptr, A.indices, A.data), comm=COMM_SELF)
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


# -- files --------------------------------------------------------------------------
def write_xdmf(path, msh, functions, comm=COMM_SELF):
    """Write a mesh and P1/Q1 point fields to one XDMF/HDF5 pair for ParaView."""
    with dolfinx.io.XDMFFile(comm, str(path), "w") as xdmf:
        xdmf.write_mesh(msh)
        for f in functions:
            xdmf.write_function(f)


def read_gmsh(path, comm=COMM_SELF):
    """(mesh, cell_tags, facet_tags) from a .msh file with physical groups.

    (0.5.2's gmshio.read_from_msh has a NameError bug; open the file in gmsh
    and convert the model instead.)"""
    import gmsh
    from dolfinx.io import gmshio
    gmsh.initialize(["-noenv"])
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.open(str(path))
        return gmshio.model_to_mesh(gmsh.model, comm, 0, gdim=3)
    finally:
        gmsh.finalize()
