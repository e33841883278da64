"""Field files: the film fields on a full-domain Q1 mesh and the 3D pore
pressure as XDMF (ParaView), and the reader of the ``fields.npz`` format
(also the format of ``compare-bem --bem-file``)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..fem import backend as fx
from ..model.film import grid_node_of_dof


def write_film_xdmf(path: Path, fields: dict) -> Path:
    """Write point fields (arrays of shape (len(X), len(Y))) on the uniform
    rectangle spanned by fields['X'], fields['Y']."""
    X, Y = fields["X"], fields["Y"]
    msh = fx.rectangle_quads(X[0], X[-1], Y[0], Y[-1], X.size - 1, Y.size - 1)
    space = fx.lagrange_space(msh, 1)
    node = grid_node_of_dof(space, X[0], Y[0], X[1] - X[0], Y.size)
    functions = [fx.function(space, name, np.ravel(fields[name])[node])
                 for name in ("P", "H", "U_Z", "P_r", "V")]
    fx.write_xdmf(path, msh, functions)
    return Path(path)


def write_pore_xdmf(path: Path, p) -> Path:
    """Write the 3D pore pressure p (P1 or P2 Function) as a P1 point field."""
    msh = fx.mesh_of(fx.function_space_of(p))
    q = fx.interpolate(fx.function(fx.lagrange_space(msh, 1), "p"), p)
    fx.write_xdmf(path, msh, [q])
    return Path(path)


def load_fields(path) -> dict:
    """Read a fields file (the format of ``fields.npz``, also the --bem-file format):

    X (nx,), Y (ny,) node coordinates [r0]; any of P [P_c], V [V_c], H, U_Z [h0],
    P_r as (nx, ny) arrays on X × Y; optional scalars H_min, F_D, F_L, Q.
    Fields must be given on a rectilinear point set covering the film domain."""
    with np.load(path) as f:
        d = {k: f[k] for k in f.files}
    for k in ("X", "Y"):
        if k not in d or d[k].ndim != 1:
            raise ValueError(f"fields file {path}: '{k}' must be a 1D array of node coordinates")
    for k in ("P", "V", "H", "U_Z", "P_r"):
        if k in d and d[k].shape != (d["X"].size, d["Y"].size):
            raise ValueError(f"fields file {path}: '{k}' must have shape (len(X), len(Y))")
    for k in ("H_min", "F_D", "F_L", "Q"):
        if k in d:
            d[k] = float(d[k])
    return d
